"""The return shield (an inner explorer, the frontier's return rule): hand-computed turn, the inner's
actions until the turn and the frontier's after it, known information only, the registry."""
from __future__ import annotations

import numpy as np
import pytest

from baselines.frontier import FrontierPolicy
from baselines.random_policy import RandomPolicy
from baselines.return_shield import ReturnShield
from benchmark.env import Action, Scenario, WorldConfig, observe, reset, sample_episodes, step
from benchmark.evaluate import run_episodes
from benchmark.policy import Policy
from conftest import ScriptedPolicy
from suite.registry import make_policy

A = Action
ZONE = [(x, y) for y in range(3) for x in range(3)]


def _open(size, starts, energies):
    landing = np.zeros((size, size), dtype=bool)
    for x, y in ZONE:
        landing[y, x] = True
    return Scenario(np.zeros((size, size), dtype=bool), landing, starts, energies)


def test_the_shield_turns_at_the_frontier_margin_and_descends_home():
    """One UAV at (1, 1), b0 = 12, the inner always +x; margin 3 (one UAV). At step t it stands on
    x = 1 + t with energy 12 - t and H = t - 1 cells from the landing cell (2, 1): the turn condition
    12 - t <= t - 1 + 3 first holds at t = 5 (x = 6, energy 7). Then -x four times and land: 10 steps,
    landing with 2 units left."""
    positions, applied = [], []

    class Trace:
        def begin(self, state, envs): pass
        def end(self, state, envs, metrics): pass
        def step(self, prev, new, result, envs):
            positions.append(tuple(new.position[0, 0].tolist()))
            applied.append(int(result.applied[0, 0]))

    config = WorldConfig(size=8)
    shield = ReturnShield(ScriptedPolicy([[A.PLUS_X] * 30]), world_config=config)
    state, metrics = run_episodes(shield, [_open(8, [(1, 1)], [12])], config, recorder=Trace())
    assert positions == [(2, 1), (3, 1), (4, 1), (5, 1), (6, 1), (5, 1), (4, 1), (3, 1), (2, 1), (2, 1)]
    assert applied == [A.PLUS_X] * 5 + [A.MINUS_X] * 4 + [A.LAND]
    assert metrics["returned"][0] == 1 and metrics["steps"][0] == 10 and state.energy[0, 0] == 2


def test_the_inner_acts_until_the_turn_and_the_frontier_after_it():
    """On seeded episodes with a random inner: every UAV that has not turned takes the inner's action,
    every turned one the action a frontier baseline fed the same states chooses; turns are sticky."""
    config = WorldConfig(energy_range=(60, 80))
    state = reset(sample_episodes(3, range(6), config, num_uavs=4), config)
    inner, twin_inner, twin_frontier = RandomPolicy(5), RandomPolicy(5), FrontierPolicy(world_config=config)
    shield = ReturnShield(inner, world_config=config)
    envs = np.arange(6)
    for p in (shield, twin_inner, twin_frontier):
        p.begin(state, envs)
    turned_before = np.zeros(state.active.shape, dtype=bool)
    for _ in range(80):
        obs = observe(state, config)
        want_inner, want_home = twin_inner.act(state, obs), twin_frontier.act(state, obs)
        actions = shield.act(state, obs)
        turned = shield.returning & state.active
        assert (shield.returning | ~turned_before).all()  # sticky
        np.testing.assert_array_equal(actions[state.active & ~turned], want_inner[state.active & ~turned])
        np.testing.assert_array_equal(actions[turned], want_home[turned])
        turned_before = shield.returning.copy()
        state, _ = step(state, actions, config)
    assert turned_before.any() and state.done.all()


def test_registry_builds_the_shield_around_an_inner_policy():
    shield = make_policy("return_shield", inner="random", seed=1)
    assert isinstance(shield, Policy) and shield.describe()["name"] == "return_shield"
    assert shield.describe()["inner"]["name"] == "random"
    with pytest.raises(ValueError, match="--checkpoint"):
        make_policy("return_shield")  # inner rtn by default
    for bad in ("map_aware", "return_shield", "half_energy_return"):
        with pytest.raises(ValueError, match=f"inner='{bad}' is not valid"):
            make_policy("return_shield", inner=bad)
    with pytest.raises(ValueError, match="does not use"):
        make_policy("return_shield", inner="frontier", action_selection="softmax:0.1")
