"""The map-aware upper bound (baselines/map_aware.py): brute-force optimum on tiny maps, returns and
exploration against frontier on seeded episodes, and that it really reads the true map.

Pictures: row = y, column = x; '#' obstacle, '.' free, 'L' landing cell, digit i = landing cell where
UAV i starts (see conftest.py).
"""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import baselines.map_aware as map_aware
from baselines.frontier import FrontierPolicy
from baselines.map_aware import MAX_BRUTE_FORCE_GAP, MapAwareConfig, MapAwarePolicy
from benchmark.env import (Scenario, WorldConfig, distance_fields, explorable_mask, observe, reset, sample_episodes,
                           step, world_preset)
from benchmark.evaluate import run_episodes
from conftest import scenario, world


# ------------------------------------------------------------------------------------------------
# brute force: a lone UAV on a tiny map


def brute_force_best(sc: Scenario, radius: int = 1) -> int:
    """Most explorable cells a lone UAV can have seen when it lands, over all its action sequences.

    Exhaustive search over (cell, explored set, energy) with memo. Hovers, moves the safety controller
    replaces and landings outside the zone only spend energy, so sequences of moves ending in a landing
    reach every outcome. A move needs energy >= 2 (a move that leaves 0 in the air is a crash), the
    landing needs >= 1. Returns -1 when no sequence lands."""
    m = sc.size
    explorable = explorable_mask(sc.distance, radius)
    want = sum(1 << c for c in np.flatnonzero(explorable.ravel()))
    foot, nbrs = [], []
    for c in range(m * m):
        y, x = divmod(c, m)
        foot.append(sum(1 << (yy * m + xx) for yy in range(y - radius, y + radius + 1)
                        for xx in range(x - radius, x + radius + 1) if 0 <= yy < m and 0 <= xx < m))
        nbrs.append([(y + dy) * m + x + dx for dx, dy in ((1, 0), (0, 1), (-1, 0), (0, -1))
                     if 0 <= x + dx < m and 0 <= y + dy < m and not sc.obstacles[y + dy, x + dx]])
    landing = sc.landing_zone.ravel()
    memo: dict = {}

    def best(cell, seen, energy):
        key = (cell, seen, energy)
        if key not in memo:
            value = bin(seen & want).count("1") if landing[cell] else -1
            if energy >= 2:
                for nxt in nbrs[cell]:
                    value = max(value, best(nxt, seen | foot[nxt], energy - 1))
            memo[key] = value
        return memo[key]

    (x, y), = sc.starts
    return best(y * m + x, foot[y * m + x], sc.energies[0])


def play(scenarios, config=None, policy=None):
    """(explored explorable cells [E], metrics) of the map-aware policy on explicit scenarios."""
    config = config or world(scenarios[0].size)
    policy = policy or MapAwarePolicy(world_config=config)
    state, metrics = run_episodes(policy, scenarios, config)
    return (state.explored & state.explorable).sum(axis=(1, 2)), metrics


def random_tiny_maps(seed: int, count: int):
    """Seeded random 4x4 and 5x5 maps: ~20 % obstacles, a one- or two-cell landing zone, energy 3..13
    (4x4) or 3..11 (5x5)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        m = int(rng.choice([4, 5]))
        obstacles = rng.random((m, m)) < 0.2
        x, y = (int(v) for v in rng.integers(0, m, 2))
        landing = np.zeros((m, m), dtype=bool)
        landing[y, x] = True
        if rng.random() < 0.5 and x + 1 < m:
            landing[y, x + 1] = True
        out.append(Scenario(obstacles & ~landing, landing, ((x, y),), (int(rng.integers(3, 14 if m == 4 else 12)),)))
    return out


# (picture, energies, how many cells short of the optimum the policy may be at each energy)
HAND_DRAWN = [
    # an open 4x4 field from a corner
    (["0 . . .",
      ". . . .",
      ". . . .",
      ". . . ."], (4, 5, 6, 7, 9), (0, 0, 0, 0, 0)),
    # a ring around an obstacle block. Not exact: greedy walks up the left side first (its nearest
    # gain) and, with too little energy for the whole ring, comes back the same way; the optimum mixes
    # both sides. 2 cells short at 11 and 13.
    ([". . . . .",
      ". # # # .",
      ". # # # .",
      ". # # # .",
      "0 L . . ."], (5, 7, 9, 11, 13), (0, 0, 0, 2, 2)),
    # a pocket behind a wall, a two-cell zone
    (["0 L # . .",
      ". . # . .",
      ". . # . .",
      ". . . . .",
      ". # . . ."], (4, 6, 8, 10, 12), (0, 0, 0, 0, 0)),
    # cells seen only diagonally past a corner
    (["L 0 . # .",
      ". . . # .",
      "# # . # .",
      ". . . . .",
      ". # # # ."], (5, 7, 9, 11), (0, 0, 0, 0)),
]


@pytest.mark.parametrize("picture, energies, short", HAND_DRAWN)
def test_hand_drawn_tiny_maps_against_the_brute_force_optimum(picture, energies, short):
    scenarios = [scenario(picture, e) for e in energies]
    got, metrics = play(scenarios)
    best = np.array([brute_force_best(sc) for sc in scenarios])
    np.testing.assert_array_equal(metrics["returned"], 1)
    assert metrics["safety_interventions"].sum() == 0
    assert (got <= best).all()
    assert (best - got <= np.array(short)).all(), (best.tolist(), got.tolist())


def _brute_force_gaps(seed, count):
    """(optimum - policy's explored cells [count], returned [count]) on `random_tiny_maps`."""
    scenarios = random_tiny_maps(seed, count)
    gap, returned = np.zeros(count, dtype=np.int64), np.zeros(count, dtype=np.int64)
    for m in (4, 5):  # one batch per map size
        idx = [i for i, sc in enumerate(scenarios) if sc.size == m]
        got, metrics = play([scenarios[i] for i in idx], world(m))
        gap[idx] = [brute_force_best(scenarios[i]) for i in idx] - got
        returned[idx] = metrics["returned"]
    return gap, returned


def test_random_tiny_maps_within_the_stated_bound_of_the_optimum():
    """300 seeded maps: every UAV lands, at most MAX_BRUTE_FORCE_GAP cells short, >= 90 % exact.
    Measured: 287 exact; 1 cell short 6 times, 2 cells 4 times, 3 cells twice, 4 cells once."""
    gap, returned = _brute_force_gaps(seed=1, count=300)
    np.testing.assert_array_equal(returned, 1)
    assert gap.min() >= 0                        # the search is exhaustive: nothing beats it
    assert gap.max() <= MAX_BRUTE_FORCE_GAP
    assert (gap == 0).mean() >= 0.9


# ------------------------------------------------------------------------------------------------
# seeded episodes: returns every UAV, explores at least as much as frontier


def _compare(world_name, counts, episodes, seed, difficulty=(1, 1)):
    config = world_preset(world_name)
    rows = {}
    for n in counts:
        eps = sample_episodes(seed, range(episodes), config, difficulty, num_uavs=n)
        _, ours = run_episodes(MapAwarePolicy(world_config=config), eps, config)
        _, base = run_episodes(FrontierPolicy(world_config=config), eps, config)
        rows[n] = (ours, base)
    return rows


@pytest.mark.parametrize("world_name", ["paper", "tight"])
@pytest.mark.parametrize("uavs", [2, 4])
def test_returns_every_uav_and_explores_at_least_frontier(world_name, uavs):
    """20 seeded episodes per cell. Measured (map_aware vs frontier, mean exploration): paper 1.000 vs
    1.000 at 2 and 4 UAVs; tight 0.874 vs 0.529 at 2, 1.000 vs 0.913 at 4."""
    (ours, base), = _compare(world_name, (uavs,), episodes=20, seed=0).values()
    assert ours["crashed"].sum() == 0
    np.testing.assert_array_equal(ours["returned"], ours["launched"])
    assert ours["safety_interventions"].sum() == 0
    assert ours["exploration_rate"].mean() >= base["exploration_rate"].mean()


def test_a_lone_uav_always_returns_with_no_margin():
    """The energy check is exact for one UAV: with return_margin = 0, on 20 seeded episodes of the tight
    world (where the budget binds), it never crashes and lands with its last unit of energy."""
    config = world_preset("tight")
    policy = MapAwarePolicy(MapAwareConfig(return_margin=0), world_config=config)
    state, metrics = run_episodes(policy, sample_episodes(2, range(20), config, num_uavs=1), config)
    assert metrics["crashed"].sum() == 0 and metrics["returned"].sum() == 20
    np.testing.assert_array_equal(state.energy[:, 0], 0)


@pytest.mark.slow
@pytest.mark.parametrize("world_name", ["paper", "tight"])
@pytest.mark.parametrize("difficulty", [(1, 1), (2, 2)])
def test_returns_every_uav_and_explores_at_least_frontier_all_counts(world_name, difficulty):
    for n, (ours, base) in _compare(world_name, (2, 3, 4, 5, 6), episodes=30, seed=3,
                                     difficulty=difficulty).items():
        assert ours["crashed"].sum() == 0, (world_name, difficulty, n)
        np.testing.assert_array_equal(ours["returned"], ours["launched"])
        assert ours["exploration_rate"].mean() >= base["exploration_rate"].mean(), (world_name, difficulty, n)


# ------------------------------------------------------------------------------------------------
# it reads the true map


WALL = [
    "0 L L . . . # . . . . . .",
    "L L L . . . # . . . . . .",
    "L L L . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    "# # # # # . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . # . . . . . .",
    ". . . . . . . . . . . . .",
]


def test_it_explores_behind_a_wall_where_frontier_cannot():
    """The way behind the wall is long; knowing it (and the exact way home) pays: with 60 steps the
    map-aware UAV sees 20 cells behind the wall and frontier none."""
    sc = scenario(WALL, 60)
    config = world(13)
    out = {}
    for policy in (MapAwarePolicy(world_config=config), FrontierPolicy(world_config=config)):
        state, metrics = run_episodes(policy, [sc], config)
        assert metrics["returned"][0] == 1
        seen = state.explored[0] & state.explorable[0]
        out[policy.name] = (int(seen[:, 7:].sum()), int(seen.sum()))
    assert out["map_aware"][0] >= 20 and out["frontier"][0] == 0
    assert out["map_aware"][1] > out["frontier"][1]


def _perturb_unknown(state, seed):
    """The same state with the true map changed on every cell the UAVs have not explored."""
    rng = np.random.default_rng(seed)
    obstacles = np.where(state.explored, state.obstacles, rng.random(state.obstacles.shape) < 0.3) & ~state.landing
    e = state.num_envs
    distance = distance_fields(obstacles, state.landing)
    return state.replace(obstacles=obstacles, distance=distance,
                         walls=np.concatenate([obstacles.reshape(e, -1), np.ones((e, 1), dtype=bool)], axis=1),
                         explorable=explorable_mask(distance, 1))


def test_its_actions_depend_on_the_unexplored_true_map():
    config = WorldConfig()
    state = reset(sample_episodes(4, range(6), config, num_uavs=3), config)
    policy = MapAwarePolicy(world_config=config)
    policy.begin(state, np.arange(6))
    differ = 0
    for t in range(12):
        twin = copy.deepcopy(policy)
        other = _perturb_unknown(state, t)
        expected = policy.act(state, observe(state, config))
        differ += int((twin.act(other, observe(other, config)) != expected).any())
        state, _ = step(state, expected, config)
    assert differ > 0


def test_describe_is_json_and_says_it_reads_the_true_map():
    d = MapAwarePolicy().describe()
    assert json.loads(json.dumps(d)) == d
    assert d["name"] == "map_aware" and "true_map" in d["variant"]
    assert "TRUE map" in MapAwarePolicy.__doc__ and "UPPER BOUND" in map_aware.__doc__


def test_config_is_validated_and_act_needs_begin():
    with pytest.raises(ValueError, match="margin_per_uav"):
        MapAwareConfig(margin_per_uav=-1)
    with pytest.raises(ValueError, match="step_cost"):
        MapAwareConfig(step_cost=-1)
    config = WorldConfig()
    state = reset(sample_episodes(0, range(2), config, num_uavs=2), config)
    with pytest.raises(RuntimeError, match="begin"):
        MapAwarePolicy().act(state, None)


def test_the_registry_builds_it_and_refuses_it_as_an_inner_policy():
    from benchmark.env import world_preset
    from suite.registry import make_policy

    p = make_policy("map_aware", world_config=world_preset("tight"))
    assert p.name == "map_aware"
    with pytest.raises(ValueError, match="inner='map_aware' is not valid"):
        make_policy("half_energy_return", inner="map_aware")
