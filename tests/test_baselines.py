"""Baselines and the registry: random floor, frontier (returns, never crashes, known info only), half energy."""
from __future__ import annotations

import copy
import sys

import numpy as np
import pytest

from baselines.frontier import FrontierConfig, FrontierPolicy, bfs_until
from baselines.half_energy import HalfEnergyReturn
from baselines.random_policy import RandomPolicy
from benchmark.env import Action, Scenario, WorldConfig, distance_fields, observe, reset, sample_episodes, step
from benchmark.evaluate import evaluate, run_episodes
from benchmark.policy import Policy
from conftest import ScriptedPolicy
from suite.registry import POLICY_NAMES, make_policy

A = Action


class Trajectory:
    """Recorder that keeps positions, energies and applied actions after every step (env 0)."""

    def __init__(self):
        self.position, self.energy, self.applied = [], [], []

    def begin(self, state, envs):
        pass

    def step(self, prev, new, result, envs):
        self.position.append([tuple(p) for p in new.position[0].tolist()])
        self.energy.append(new.energy[0].tolist())
        self.applied.append(result.applied[0].tolist())

    def end(self, state, envs, metrics):
        pass


def open_scenario(size, landing_cells, starts, energies, obstacles=()):
    obs = np.zeros((size, size), dtype=bool)
    for x, y in obstacles:
        obs[y, x] = True
    landing = np.zeros((size, size), dtype=bool)
    for x, y in landing_cells:
        landing[y, x] = True
    return Scenario(obs, landing, starts, energies)


ZONE = [(x, y) for y in range(3) for x in range(3)]


# ------------------------------------------------------------------------------------------------
# registry


def test_registry_builds_every_baseline_as_a_policy():
    for name, kw in [("random", {}), ("frontier", {}), ("half_energy_return", {"inner": "frontier"})]:
        policy = make_policy(name, seed=1, **kw)
        assert isinstance(policy, Policy) and policy.name == name
        assert policy.describe()["name"] == name
    assert make_policy("half_energy_return", inner="random").describe()["variant"] == "random"


def test_registry_errors():
    with pytest.raises(ValueError) as err:
        make_policy("greedy")
    assert all(name in str(err.value) for name in POLICY_NAMES)
    with pytest.raises(ValueError, match="--checkpoint"):
        make_policy("rtn")
    with pytest.raises(ValueError, match="--checkpoint"):
        make_policy("half_energy_return")
    with pytest.raises(ValueError, match="inner"):
        make_policy("half_energy_return", inner="half_energy_return")


def test_registry_rtn_needs_agents_policy(monkeypatch):
    monkeypatch.setitem(sys.modules, "agents.policy", None)
    with pytest.raises(ImportError, match="agents.policy"):
        make_policy("rtn", checkpoint="x.pt")


# ------------------------------------------------------------------------------------------------
# random


def test_random_policy_is_uniform_seeded_and_shaped():
    """Uniform over 0..5; keyed by (seed, episode, step): the same for the same key whatever the
    batch or the calls before, different for another step or seed."""
    import dataclasses

    state = reset(sample_episodes(0, range(4), num_uavs=3), WorldConfig())
    a, b = RandomPolicy(5), RandomPolicy(5)
    at = [dataclasses.replace(state, t=state.t + k) for k in range(200)]
    acts = [a.act(s, None) for s in at]
    assert all(x.shape == (4, 6) and x.dtype == np.int64 for x in acts)
    np.testing.assert_array_equal(acts[7], b.act(at[7], None))  # b has made no call before
    assert not np.array_equal(acts[0], acts[1]) and not np.array_equal(acts[0], RandomPolicy(6).act(state, None))
    # episode 2 alone, as the only environment of a batch: the same actions as in the batch of four
    alone = reset(sample_episodes(0, [2], num_uavs=3), WorldConfig())
    np.testing.assert_array_equal(b.act(alone, None)[0], acts[0][2])
    counts = np.bincount(np.concatenate([x.ravel() for x in acts]), minlength=6)
    assert counts.min() > 0.8 * counts.mean() and counts.max() < 1.2 * counts.mean()


# ------------------------------------------------------------------------------------------------
# frontier


def test_bfs_until_matches_the_world_distance_field():
    ep = sample_episodes(0, range(3))
    here = np.zeros((3, 1), dtype=np.int64)
    d = bfs_until(~ep.obstacles, ep.landing, here, np.zeros((3, 1), dtype=bool))  # no goals -> stop at once
    assert (d[:, :-1].reshape(3, 32, 32) == np.where(ep.landing, 0, -1)).all()
    far = np.argmax(ep.distance.reshape(3, -1), axis=1)[:, None]
    d = bfs_until(~ep.obstacles, ep.landing, far, np.ones((3, 1), dtype=bool))
    np.testing.assert_array_equal(d[:, :-1].reshape(3, 32, 32), distance_fields(ep.obstacles, ep.landing))


@pytest.mark.parametrize("world", ["paper", "tight"])
def test_frontier_returns_and_never_crashes_small(world):
    df = evaluate(FrontierPolicy(), uavs=(2, 4, 6), episodes=6, world=world, seed=11, progress=False)
    assert df["crashed"].sum() == 0 and (df["returned"] == df["launched"]).all()
    assert df["safety_interventions"].sum() == 0          # it plans collision-free moves
    assert df["exploration_rate"].mean() > (0.95 if world == "paper" else 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("world", ["paper", "tight"])
@pytest.mark.parametrize("difficulty", [(1, 1), (2, 2)])
def test_frontier_returns_at_least_99_percent(world, difficulty):
    df = evaluate(FrontierPolicy(), uavs=(2, 3, 4, 5, 6), episodes=30, world=world, difficulty=difficulty,
                  seed=3, progress=False)
    assert df["crashed"].sum() == 0
    rate = df.groupby("uavs")["returned"].sum() / df.groupby("uavs")["launched"].sum()
    assert (rate >= 0.99).all()


def test_frontier_queues_through_a_one_cell_gap():
    """A wall with a single gap between the landing zone and the rest: every UAV squeezes through both ways."""
    m = 14
    walls = [(5, y) for y in range(m) if y != 6] + [(x, 3) for x in range(6, 12)] + [(x, 9) for x in range(6, 12)]
    zone = [(x, y) for y in range(5, 8) for x in range(3)]
    scenarios = [open_scenario(m, zone, zone[:n], [e] * n, walls) for n in range(1, 7) for e in (40, 50, 80)]
    config = WorldConfig(size=m)
    _, metrics = run_episodes(FrontierPolicy(world_config=config), scenarios, config)
    assert metrics["crashed"].sum() == 0
    np.testing.assert_array_equal(metrics["returned"], metrics["launched"])
    assert metrics["safety_interventions"].sum() == 0


def _perturb_unknown(state, seed=0):
    """The same state with the true map changed on every cell the UAVs have not explored."""
    rng = np.random.default_rng(seed)
    unknown = ~state.explored
    obstacles = np.where(unknown, rng.random(state.obstacles.shape) < 0.5, state.obstacles)
    obstacles &= ~state.landing
    e = state.num_envs
    return state.replace(obstacles=obstacles,
                         walls=np.concatenate([obstacles.reshape(e, -1), np.ones((e, 1), dtype=bool)], axis=1),
                         distance=np.full_like(state.distance, 7), explorable=~state.explorable)


@pytest.mark.parametrize("make", [lambda: FrontierPolicy(), lambda: HalfEnergyReturn(FrontierPolicy())])
def test_policies_use_only_what_the_uavs_know(make):
    config = WorldConfig(energy_range=(60, 80))
    state = reset(sample_episodes(4, range(6), config, num_uavs=4), config)
    policy = make()
    policy.begin(state, np.arange(6))
    for t in range(80):  # the whole episodes: exploring, turning home, returning
        if t % 2 == 0:
            twin = copy.deepcopy(policy)
            other = _perturb_unknown(state, t)
            expected = copy.deepcopy(policy).act(state, observe(state, config))
            np.testing.assert_array_equal(twin.act(other, observe(other, config)), expected)
        state, _ = step(state, policy.act(state, observe(state, config)), config)


def test_frontier_config_is_validated():
    with pytest.raises(ValueError, match="claim_radius"):
        FrontierConfig(claim_radius=-1)
    with pytest.raises(ValueError, match="return_margin"):
        FrontierConfig(return_margin=1)
    with pytest.raises(ValueError, match="sensing_radius"):
        FrontierPolicy(world_config=WorldConfig(sensing_radius=0))


# ------------------------------------------------------------------------------------------------
# half energy return


def test_half_energy_turns_exactly_at_half_and_retraces_in_reverse():
    # UAV 0 from (1, 1), b0 = 12: +x, +x, +y, hover, +y, +x, then the inner keeps saying +x.
    script = [A.PLUS_X, A.PLUS_X, A.PLUS_Y, A.HOVER, A.PLUS_Y, A.PLUS_X] + [A.PLUS_X] * 20
    scenario = open_scenario(8, ZONE, [(1, 1)], [12])
    config = WorldConfig(size=8)
    trace = Trajectory()
    state, metrics = run_episodes(HalfEnergyReturn(ScriptedPolicy([script]), reserve=0), [scenario], config, recorder=trace)
    out = [(2, 1), (3, 1), (3, 2), (3, 2), (3, 3), (4, 3)]          # 6 steps: energy 12 -> 6 = b0 / 2
    back = [(3, 3), (3, 2), (3, 1), (2, 1), (1, 1)]                   # the recorded cells in reverse
    assert [p[0] for p in trace.position] == out + back + [(1, 1)]
    assert [a[0] for a in trace.applied][5:] == [A.PLUS_X, A.MINUS_X, A.MINUS_Y, A.MINUS_Y, A.MINUS_X, A.MINUS_X,
                                                 A.LAND]
    assert trace.energy[5][0] == 6 and trace.energy[4][0] == 7       # the inner acted until energy 6
    assert metrics["returned"][0] == 1 and metrics["crashed"][0] == 0 and metrics["steps"][0] == 12


@pytest.mark.parametrize("reserve, returned", [(0, 0), (1, 1)])
def test_half_energy_reserve_keeps_the_landing_step(reserve, returned):
    # b0 = 10, the inner always moves +x. reserve=0 turns at energy 5 after 5 moves: 5 moves back plus
    # the landing step need 6 > 5, so it runs dry; reserve=1 turns at energy 6 after 4 moves and lands.
    scenario = open_scenario(8, ZONE, [(1, 1)], [10])
    state, metrics = run_episodes(HalfEnergyReturn(ScriptedPolicy([[A.PLUS_X] * 20]), reserve=reserve), [scenario],
                                  WorldConfig(size=8))
    assert metrics["returned"][0] == returned and metrics["crashed"][0] == 1 - returned
    if returned:
        assert state.energy[0, 0] == 1 and state.position[0, 0].tolist() == [1, 1]


def test_half_energy_hovers_when_the_next_cell_is_taken():
    # UAV 1 parks on (2, 1), a cell of UAV 0's path, after UAV 0 has passed it; UAV 0 waits there.
    s0 = [A.PLUS_X, A.PLUS_X, A.PLUS_Y, A.HOVER, A.PLUS_Y, A.PLUS_X]
    s1 = [A.HOVER, A.HOVER, A.HOVER, A.MINUS_Y]
    scenario = open_scenario(8, ZONE, [(1, 1), (2, 2)], [12, 40])
    config = WorldConfig(size=8)
    trace = Trajectory()
    state, metrics = run_episodes(HalfEnergyReturn(ScriptedPolicy([s0, s1]), reserve=0), [scenario], config, recorder=trace)
    assert trace.position[3][1] == (2, 1)
    # UAV 0 comes back to (3, 1) after step 9 and hovers there until it runs dry (step 12).
    assert [p[0] for p in trace.position[8:12]] == [(3, 1)] * 4
    assert [a[0] for a in trace.applied[9:12]] == [A.HOVER] * 3
    assert state.crashed[0, 0] and state.position[0, 0].tolist() == [3, 1]
    assert state.safety_interventions[0, 0] == 0
    # UAV 1 turns at 20 energy, retraces (2, 1) -> (2, 2) and lands there.
    assert state.returned[0, 1] and state.position[0, 1].tolist() == [2, 2]


def test_half_energy_land_on_first_landing_cell():
    script = [A.PLUS_X, A.PLUS_X, A.PLUS_X, A.PLUS_X] + [A.PLUS_X] * 10
    scenario = open_scenario(8, ZONE, [(0, 1)], [10])
    trace = Trajectory()
    _, metrics = run_episodes(HalfEnergyReturn(ScriptedPolicy([script]), land_on="first_landing_cell", reserve=0), [scenario],
                              WorldConfig(size=8), recorder=trace)
    # Out (1,1) (2,1) (3,1) (4,1) (5,1); back (4,1) (3,1) (2,1) = the first landing cell; land.
    assert [p[0] for p in trace.position] == [(1, 1), (2, 1), (3, 1), (4, 1), (5, 1), (4, 1), (3, 1), (2, 1), (2, 1)]
    assert metrics["returned"][0] == 1
    with pytest.raises(ValueError, match="land_on"):
        HalfEnergyReturn(RandomPolicy(), land_on="nearest")


def test_half_energy_describe_carries_the_inner_checkpoint():
    d = HalfEnergyReturn(ScriptedPolicy([])).describe()
    assert d["name"] == "half_energy_return" and d["checkpoint_sha256"] == "abc" and d["variant"] == "v"
