"""The rules of the world (docs/spec.md §1, §3–§7) on tiny hand-drawn scenarios with hand-computed values.

Pictures: row = y, column = x; '#' obstacle, '.' free, 'L' landing cell, digit i = landing cell where
UAV i starts (see conftest.py). Actions: 0 hover, 1 +x, 2 +y, 3 -x, 4 -y, 5 land.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from benchmark.env import (CHANNELS, PAD_VALUES, RewardConfig, Scenario, WorldConfig, episode_metrics,
                           explorable_mask, generate_map, observe, reset, sample_episodes, step, world_preset)
from benchmark.env.metrics import crash_positions
from conftest import acts, assert_states_equal, block, mask, pos, run, scenario, start, world

H, PX, PY, MX, MY, LAND = range(6)
EPS = -0.2    # default energy penalty
BETA = -1.0   # default safety penalty
ALPHA = 0.4   # default reward per new cell

def picture_with(cells, m=5, base=None):
    """An m x m picture of free cells (or `base`) with UAV digit i on cells[i]."""
    rows = [list(r.replace(" ", "")) for r in (base or [". " * m] * m)]
    for i, (x, y) in enumerate(cells):
        rows[y][x] = str(i)
    return ["".join(r) for r in rows]


# ----------------------------------------------------------------------------------------------
# 1. Safety controller (docs/spec.md §3, Eq. 13)
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("radius", [0, 1])
def test_move_into_obstacle_is_hover_and_penalised(radius):
    # with radius 0 the obstacle is not even known yet: the controller uses the true map
    st, cfg = start(["0 # . . .",
                     "L L . . .",
                     ". . . . .",
                     ". . . . .",
                     ". . . . ."], sensing_radius=radius)
    st2, res = step(st, acts([PX]), cfg)
    assert res.proposed[0, 0] == PX and res.applied[0, 0] == H and res.replaced[0, 0]
    assert pos(st2) == [(0, 0)]
    assert res.terms["safety"][0, 0] == BETA
    assert res.terms["explore"][0, 0] == 0.0
    assert res.reward[0, 0] == pytest.approx(BETA + EPS)
    assert st2.safety_interventions[0, 0] == 1
    # a legal move from the same cell is not replaced
    _, res = step(st, acts([PY]), cfg)
    assert not res.replaced[0, 0] and res.applied[0, 0] == PY


@pytest.mark.parametrize("cell,action", [
    ((0, 2), MX), ((4, 2), PX), ((2, 0), MY), ((2, 4), PY),        # mid-edge: a flat index would wrap
    ((0, 0), MX), ((0, 0), MY), ((4, 4), PX), ((4, 4), PY),        # corners
])
def test_move_off_each_edge_is_hover(cell, action):
    st, cfg = start(picture_with([cell]))
    st2, res = step(st, acts([action]), cfg)
    assert res.replaced[0, 0] and res.applied[0, 0] == H
    assert pos(st2) == [cell]
    assert res.reward[0, 0] == pytest.approx(BETA + EPS)
    assert res.newly_explored[0, 0] == 0
    assert st2.energy[0, 0] == 49


def test_move_into_cell_of_hovering_uav_is_blocked():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4)
    st2, res = step(st, acts([PX, H]), cfg)
    assert res.replaced[0].tolist()[:2] == [True, False]
    assert pos(st2) == [(0, 0), (1, 0)]
    assert res.reward[0, :2] == pytest.approx([BETA + EPS, EPS])


def test_uav_that_lands_this_step_still_blocks_then_stops_blocking():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4)
    st, res = step(st, acts([PX, LAND]), cfg)
    assert res.replaced[0, 0] and res.landed[0, 1] and not res.replaced[0, 1]
    assert pos(st) == [(0, 0), (1, 0)]
    # next step the landed UAV is inactive and blocks nobody: UAV 0 moves onto its cell
    st, res = step(st, acts([PX, H]), cfg)
    assert not res.replaced[0, 0] and res.applied[0, 0] == PX
    assert pos(st) == [(1, 0), (1, 0)]
    assert st.active[0].tolist()[:2] == [True, False]


def test_crashed_uav_blocks_during_its_last_step_then_nobody():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4, energies=(10, 1))
    st, res = step(st, acts([PX, H]), cfg)            # UAV 1 runs dry hovering: still active now
    assert res.crashed[0, 1] and res.replaced[0, 0]
    st, res = step(st, acts([PX, H]), cfg)
    assert not res.replaced[0, 0]
    assert pos(st) == [(1, 0), (1, 0)]


def test_inactive_uav_actions_are_ignored_and_claim_nothing():
    # UAV 1 landed; afterwards it proposes a move into (1, 1), the cell UAV 2 also enters.
    st, cfg = start([". 1 . . .",
                     ". . 2 . .",
                     "0 . . . .",
                     ". . . . .",
                     ". . . . ."])
    st, _ = step(st, acts([H, LAND, H]), cfg)
    st, res = step(st, acts([H, PY, MX]), cfg)
    assert res.applied[0, 1] == H and not res.replaced[0, 1] and res.reward[0, 1] == 0.0
    assert not res.replaced[0, 2] and res.applied[0, 2] == MX
    assert pos(st) == [(0, 2), (1, 0), (1, 1)]


@pytest.mark.parametrize("picture,actions,winner", [
    # UAV 0 from the left, UAV 1 from the right into (1, 1): UAV 0 (lower index) moves
    ([". . . . .", "0 . 1 . .", ". . . . .", ". . . . .", ". . . . ."], [PX, MX], 0),
    # the same with indices swapped spatially: still UAV 0 moves, now from the right
    ([". . . . .", "1 . 0 . .", ". . . . .", ". . . . .", ". . . . ."], [MX, PX], 0),
])
def test_same_target_conflict_lowest_index_moves(picture, actions, winner):
    st, cfg = start(picture)
    st2, res = step(st, acts(actions), cfg)
    loser = 1 - winner
    assert not res.replaced[0, winner] and res.applied[0, winner] == actions[winner]
    assert res.replaced[0, loser] and res.applied[0, loser] == H
    assert tuple(st2.position[0, winner]) == (1, 1)
    assert res.terms["safety"][0].tolist()[:2] == [BETA if i == loser else 0.0 for i in range(2)]


def test_three_uavs_into_one_cell():
    # UAV 0 hovers far away; UAVs 1 (from the right), 2 (from above), 3 (from the left) all enter (1, 1).
    st, cfg = start([". 2 . . .",
                     "3 . 1 . .",
                     ". . . . .",
                     ". . . . .",
                     ". . . . 0"])
    st2, res = step(st, acts([H, MX, PY, PX]), cfg)
    assert res.replaced[0].tolist() == [False, False, True, True, False, False]
    assert res.applied[0].tolist() == [H, MX, H, H, H, H]
    assert pos(st2) == [(4, 4), (1, 1), (1, 0), (0, 1)]
    assert res.reward[0, 2:4] == pytest.approx([BETA + EPS] * 2)
    # never two active UAVs on one cell
    assert len(set(pos(st2))) == 4


def test_swap_of_adjacent_uavs_is_blocked_for_both():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4)
    st2, res = step(st, acts([PX, MX]), cfg)
    assert res.replaced[0].tolist()[:2] == [True, True]
    assert pos(st2) == [(0, 0), (1, 0)]


def test_chain_move_is_blocked_because_eq13_uses_current_positions():
    st, cfg = start(["0 1 2 . ."] + [". . . . ."] * 4)
    st2, res = step(st, acts([PX, PX, PX]), cfg)
    # UAV 2 moves into a free cell; 1 and 0 target cells occupied at the start of the step
    assert res.replaced[0].tolist()[:3] == [True, True, False]
    assert pos(st2) == [(0, 0), (1, 0), (3, 0)]


def test_landing_outside_zone_is_hover_inside_is_return():
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4)
    st, res = step(st, acts([PX]), cfg)
    st, res = step(st, acts([LAND]), cfg)               # at (1, 0): not a landing cell
    assert res.replaced[0, 0] and res.applied[0, 0] == H and not res.landed[0, 0]
    assert st.active[0, 0] and not st.returned[0, 0]
    assert res.reward[0, 0] == pytest.approx(BETA + EPS)
    st, res = step(st, acts([MX]), cfg)
    st, res = step(st, acts([LAND]), cfg)               # at (0, 0): landing cell
    assert not res.replaced[0, 0] and res.applied[0, 0] == LAND and res.landed[0, 0]
    assert not st.active[0, 0] and st.returned[0, 0] and not st.crashed[0, 0]
    assert res.reward[0, 0] == pytest.approx(EPS)
    assert pos(st) == [(0, 0)]
    assert st.safety_interventions[0, 0] == 1


def test_replaced_action_costs_exactly_the_configured_safety_penalty():
    cfg = world(5, reward=RewardConfig(safety_penalty=-2.5, energy_penalty=-0.125))
    st, _ = start([". . . . .", "0 . 1 . .", ". . . . .", ". . . . .", ". . . . ."], config=cfg)
    _, res = step(st, acts([PX, MX]), cfg)
    assert res.terms["safety"][0].tolist() == [0.0, -2.5, 0, 0, 0, 0]
    assert res.terms["energy"][0].tolist() == [-0.125, -0.125, 0, 0, 0, 0]
    # UAV 1 hovers: nothing new; reward = beta_s + epsilon exactly
    assert res.reward[0, 1] == -2.5 - 0.125


# ----------------------------------------------------------------------------------------------
# 2. Energy (docs/spec.md §4, Eq. 8)
# ----------------------------------------------------------------------------------------------

def test_energy_costs_one_per_active_step_hover_move_land_and_replaced():
    st, cfg = start(["0 1 2 3 .", ". . . . .", ". . . . .", ". . . . .", ". . . . ."],
                    energies=(7, 8, 9, 11))
    st, res = step(st, acts([H, PY, LAND, MY]), cfg)      # hover, move, land, replaced (off the map)
    assert st.energy[0].tolist() == [6, 7, 8, 10, 0, 0]
    assert res.terms["energy"][0].tolist() == [EPS] * 4 + [0.0, 0.0]
    assert res.replaced[0].tolist() == [False, False, False, True, False, False]
    st, res = step(st, acts([H, H, H, H]), cfg)
    assert st.energy[0].tolist() == [5, 6, 8, 9, 0, 0]     # the landed UAV keeps its energy
    assert res.terms["energy"][0].tolist() == [EPS, EPS, 0.0, EPS, 0.0, 0.0]
    assert res.reward[0, 2] == 0.0
    assert st.initial_energy[0].tolist() == [7, 8, 9, 11, 0, 0]


def test_energy_penalty_is_configurable():
    cfg = world(5, reward=RewardConfig(energy_penalty=-0.7))
    st, _ = start(["0 . . . ."] + [". . . . ."] * 4, config=cfg)
    _, res = step(st, acts([H]), cfg)
    assert res.terms["energy"][0, 0] == -0.7 and res.reward[0, 0] == -0.7


# ----------------------------------------------------------------------------------------------
# 3. Crash at zero energy and the landing-failure penalty (docs/spec.md §4, §5, Eq. 16)
# ----------------------------------------------------------------------------------------------

WALL = ["L L L . .",
        "L L L . .",
        "L L 0 . .",
        "# # # . .",
        ". . . . ."]
# BFS distance to the landing zone, by hand: the wall forces the path around through x = 3.
WALL_DISTANCE = [[0, 0, 0, 1, 2],
                 [0, 0, 0, 1, 2],
                 [0, 0, 0, 1, 2],
                 [-1, -1, -1, 2, 3],
                 [6, 5, 4, 3, 4]]
WALL_PATH = [PX, PY, PY, MX, MX, MX]   # (2,2) -> (3,2) (3,3) (3,4) (2,4) (1,4) (0,4)


def test_distance_field_by_hand_around_a_wall():
    assert scenario(WALL).distance.tolist() == WALL_DISTANCE


@pytest.mark.parametrize("penalty,lam,const,expected", [
    # crash cell p = (0, 4); landing centre s = (1, 1); d_sp = 6, |p-s|_1 = 4, |p-s|_2 = sqrt(10)
    ("shortest_path", 0.2, 150.0, -0.2 * 6),
    ("euclidean", 0.2, 150.0, -0.2 * math.sqrt(10)),
    ("manhattan", 0.2, 150.0, -0.2 * 4),
    ("constant", 0.2, 150.0, -150.0),
    ("shortest_path", 0.5, 150.0, -3.0),
    ("manhattan", 0.5, 150.0, -2.0),
    ("constant", 0.2, 7.0, -7.0),
])
def test_crash_penalty_from_crash_cell(penalty, lam, const, expected):
    cfg = world(5, reward=RewardConfig(penalty=penalty, distance_multiplier=lam, constant_penalty=const))
    st, _ = start(WALL, energies=6, config=cfg)
    assert st.landing_center[0].tolist() == [1.0, 1.0]
    for k, a in enumerate(WALL_PATH):
        st, res = step(st, acts([a]), cfg)
        last = k == len(WALL_PATH) - 1
        assert not res.replaced[0, 0]
        assert res.crashed[0, 0] == last and res.done[0] == last
        assert res.terms["landing_failure"][0, 0] == (pytest.approx(expected) if last else 0.0)
    assert pos(st) == [(0, 4)]
    assert st.crashed[0, 0] and not st.returned[0, 0] and not st.active[0, 0]
    assert st.energy[0, 0] == 0
    assert st.penalty_paid[0, 0] == pytest.approx(expected)
    # the last move revealed nothing (footprint seen from (1, 4)): reward = epsilon + gamma
    assert res.newly_explored[0, 0] == 0
    assert res.reward[0, 0] == pytest.approx(EPS + expected)


def test_landing_centre_is_mean_of_cells_for_irregular_zone():
    # L-shaped zone {(0,0), (1,0), (0,1)}: centre (1/3, 1/3), not the bounding-box centre (0.5, 0.5)
    pic = ["0 L . . .", "L . . . .", ". . . . .", ". . . . .", ". . . . ."]
    sc = scenario(pic)
    assert sc.landing_center == pytest.approx((1 / 3, 1 / 3))
    for penalty, expected in [("manhattan", -0.2 * 10 / 3), ("euclidean", -0.2 * 5 * math.sqrt(2) / 3),
                              ("shortest_path", -0.2 * 3)]:
        cfg = world(5, reward=RewardConfig(penalty=penalty))
        st, _ = start(pic, energies=4, config=cfg)
        assert st.landing_center[0] == pytest.approx([1 / 3, 1 / 3])
        st, results = run(st, cfg, [PX], [PX], [PY], [PY])       # crash at (2, 2)
        assert pos(st) == [(2, 2)] and results[-1].crashed[0, 0]
        assert results[-1].terms["landing_failure"][0, 0] == pytest.approx(expected)
        assert crash_positions(st) == [[(2, 2)]]  # docs/spec.md §6: crash positions per episode


def test_landing_with_last_unit_of_energy_is_a_return():
    st, cfg = start(["0 L . . ."] + [". . . . ."] * 4, energies=1)
    st, res = step(st, acts([LAND]), cfg)
    assert res.landed[0, 0] and not res.crashed[0, 0] and res.done[0]
    assert st.returned[0, 0] and not st.crashed[0, 0] and st.energy[0, 0] == 0
    assert res.terms["landing_failure"][0, 0] == 0.0 and st.penalty_paid[0, 0] == 0.0
    assert res.reward[0, 0] == pytest.approx(EPS)


def test_replaced_landing_with_last_unit_is_a_crash_with_both_penalties():
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4, energies=2)
    st, res = step(st, acts([PX]), cfg)
    st, res = step(st, acts([LAND]), cfg)                 # outside the zone: hover, then runs dry at (1, 0)
    assert res.replaced[0, 0] and res.crashed[0, 0] and not res.landed[0, 0]
    assert res.terms["landing_failure"][0, 0] == pytest.approx(-0.2 * 1)
    assert res.reward[0, 0] == pytest.approx(BETA + EPS - 0.2)
    assert st.crashed[0, 0] and not st.returned[0, 0]


# ----------------------------------------------------------------------------------------------
# 4. Exploration credit (docs/spec.md §1 sensing, §5 n_i)
# ----------------------------------------------------------------------------------------------

def test_explored_after_reset_is_union_of_clipped_start_footprints():
    # UAV 0 at (0,1), UAV 1 at (4,3). A flat-index footprint would wrap to (4,0),(4,1) and (0,3),(0,4);
    # unused slots sit at (0,0) in the arrays but must not scan (here (0,0) is covered by UAV 0 anyway,
    # so check a map where it is not).
    st, cfg = start([". . . . .",
                     "0 . . . .",
                     ". . . . .",
                     ". . . . 1",
                     ". . . . ."])
    expected = block(5, 0, 1, 0, 2) | block(5, 3, 4, 2, 4)
    assert st.explored[0].tolist() == expected.tolist()
    assert st.explored[0].sum() == 12
    st, _ = start([". . . . .", ". . . . .", ". . . . .", ". . . . .", ". . . . 0"])
    assert st.explored[0].tolist() == block(5, 3, 4, 3, 4).tolist()   # nothing at the unused slots' (0, 0)


def test_newly_explored_counts_unexplored_footprint_cells_including_obstacles():
    st, cfg = start(["0 . . . .",
                     ". . # . .",
                     ". . . . .",
                     ". . . . .",
                     ". . . . ."])
    st, res = step(st, acts([PX]), cfg)     # (1,0): new (2,0) and the obstacle (2,1)
    assert res.newly_explored[0, 0] == 2
    assert res.terms["explore"][0, 0] == pytest.approx(2 * ALPHA)
    assert res.reward[0, 0] == pytest.approx(2 * ALPHA + EPS)
    assert st.explored[0].tolist() == block(5, 0, 2, 0, 1).tolist()
    assert st.known_obstacles[0].tolist() == mask(5, [(2, 1)]).tolist()
    st, res = step(st, acts([PX]), cfg)     # (2,0): new (3,0), (3,1)
    assert res.newly_explored[0, 0] == 2
    st, res = step(st, acts([H]), cfg)
    assert res.newly_explored[0, 0] == 0 and res.terms["explore"][0, 0] == 0.0


def test_two_uavs_revealing_the_same_cells_are_both_credited():
    st, cfg = start(["0 . . . 1"] + [". . . . ."] * 4)
    assert st.explored[0].sum() == 8
    st, res = step(st, acts([PX, MX]), cfg)   # (1,0) and (3,0) both see (2,0), (2,1) first
    assert res.newly_explored[0].tolist()[:2] == [2, 2]
    assert res.terms["explore"][0, :2] == pytest.approx([2 * ALPHA] * 2)
    assert st.explored[0].sum() == 10         # the joint map gains the two cells once


def test_crashing_uav_scans_its_crash_cell():
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4, energies=1)
    st, res = step(st, acts([PX]), cfg)
    assert res.crashed[0, 0] and res.newly_explored[0, 0] == 2
    assert res.terms["explore"][0, 0] == pytest.approx(2 * ALPHA)
    assert st.explored[0, 0:2, 2].all()


def test_landing_uav_scans_but_its_footprint_is_already_known():
    # A landing UAV scans from the cell it already scanned from last step: n = 0 by construction.
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4)
    st, res = step(st, acts([LAND]), cfg)
    assert res.landed[0, 0] and res.newly_explored[0, 0] == 0


def test_sensing_radius_two():
    st, cfg = start(["0 . . . . . ."] + [". . . . . . ."] * 6, sensing_radius=2)
    assert st.explored[0].tolist() == block(7, 0, 2, 0, 2).tolist()
    st, res = step(st, acts([PX]), cfg)      # (1,0): footprint x in -1..3 clipped, y in 0..2: new column x=3
    assert res.newly_explored[0, 0] == 3
    assert st.explored[0].tolist() == block(7, 0, 3, 0, 2).tolist()
    # the same move with r = 1 reveals 2 cells
    st1, cfg1 = start(["0 . . . . . ."] + [". . . . . . ."] * 6, sensing_radius=1)
    _, res1 = step(st1, acts([PX]), cfg1)
    assert res1.newly_explored[0, 0] == 2
    # a UAV in the middle of the map sees the whole 5x5 block
    mid = [". . . . . . ."] * 3 + [". . . 0 . . ."] + [". . . . . . ."] * 3
    st, _ = start(mid, sensing_radius=2)
    assert st.explored[0].sum() == 25 and st.explored[0].tolist() == block(7, 1, 5, 1, 5).tolist()


# ----------------------------------------------------------------------------------------------
# 5. Episode end (docs/spec.md §4)
# ----------------------------------------------------------------------------------------------

def test_done_when_all_inactive_and_finished_env_is_frozen():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4, energies=10)
    dones = []
    for row in ([LAND, H], [H, PX], [H, MX], [H, LAND]):
        st, res = step(st, acts(row), cfg)
        dones.append(bool(res.done[0]))
        assert bool(st.done[0]) == dones[-1]
    assert dones == [False, False, False, True]
    assert st.t[0] == 4
    assert st.returned[0].tolist()[:2] == [True, True]
    frozen = st
    for row in ([PX, PY], [LAND, LAND], [MX, MY]):
        st, res = step(st, acts(row), cfg)
        assert res.done[0] and not res.was_active.any() and not res.replaced.any()
        assert not res.reward.any() and not any(v.any() for v in res.terms.values())
        assert not res.newly_explored.any() and (res.applied == H).all()
    assert_states_equal(st, frozen)
    assert st.t[0] == 4


def test_t_counts_steps_until_last_uav_stops():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4, energies=(3, 5))
    k = 0
    while not st.done[0]:
        st, _ = step(st, acts([H, H]), cfg)
        k += 1
    assert k == 5 and st.t[0] == 5       # the episode lasts max(b0) steps when nobody lands
    assert st.crashed[0].tolist()[:2] == [True, True]


# ----------------------------------------------------------------------------------------------
# 6. Reward = sum of the four terms; invariants on random rollouts (property checks)
# ----------------------------------------------------------------------------------------------

def independent_penalty(state, e, i, cfg: RewardConfig):
    """gamma from the crash cell, written from docs/spec.md §5 with a fresh landing-centre computation."""
    x, y = state.position[e, i]
    ys, xs = np.nonzero(state.landing[e])
    sx, sy = xs.mean(), ys.mean()
    if cfg.penalty == "constant":
        return -cfg.constant_penalty
    if cfg.penalty == "shortest_path":
        return -cfg.distance_multiplier * state.distance[e, y, x]
    if cfg.penalty == "euclidean":
        return -cfg.distance_multiplier * math.hypot(x - sx, y - sy)
    return -cfg.distance_multiplier * (abs(x - sx) + abs(y - sy))


@pytest.mark.parametrize("penalty", ["shortest_path", "euclidean", "manhattan", "constant"])
def test_random_rollout_reward_terms_and_invariants(penalty):
    cfg = WorldConfig(energy_range=(15, 35)).with_penalty(penalty)
    st = reset(sample_episodes(7, range(12), cfg), cfg)
    rng = np.random.default_rng(["shortest_path", "euclidean", "manhattan", "constant"].index(penalty))
    e_idx = np.arange(st.num_envs)[:, None]
    landed_seen = crashed_seen = replaced_seen = 0
    while not st.done.all():
        # bias towards moves; land more often so that both returns and crashes happen
        a = rng.choice(6, size=(st.num_envs, 6), p=[0.1, 0.2, 0.2, 0.2, 0.2, 0.1])
        new, res = step(st, a, cfg)
        act = res.was_active
        assert (act == st.active).all()
        total = sum(res.terms.values())
        np.testing.assert_allclose(res.reward, total, rtol=0, atol=1e-12)
        assert not res.reward[~act].any()
        for name, v in res.terms.items():
            assert not v[~act].any(), name
        np.testing.assert_array_equal(res.terms["safety"], cfg.reward.safety_penalty * res.replaced)
        np.testing.assert_array_equal(res.terms["energy"], cfg.reward.energy_penalty * act)
        np.testing.assert_allclose(res.terms["explore"], cfg.reward.alpha * res.newly_explored)
        assert not res.terms["landing_failure"][~res.crashed].any()
        for e, i in zip(*np.nonzero(res.crashed)):
            assert res.terms["landing_failure"][e, i] == pytest.approx(independent_penalty(new, e, i, cfg.reward))
        # dynamics
        np.testing.assert_array_equal(new.energy, st.energy - act)
        moved = new.position - st.position
        np.testing.assert_array_equal(moved, np.array([(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1), (0, 0)])[res.applied])
        assert (res.applied[res.replaced] == 0).all()
        np.testing.assert_array_equal(res.applied[~res.replaced & act], a[~res.replaced & act])
        assert (new.explored >= st.explored).all()
        np.testing.assert_array_equal(new.explored.sum(axis=(1, 2)) - st.explored.sum(axis=(1, 2)) <=
                                      res.newly_explored.sum(axis=1), True)
        np.testing.assert_allclose(new.episode_return, st.episode_return + res.reward)
        # safety invariants: on the map, never on an obstacle, never two active UAVs on one cell
        x, y = new.position[..., 0], new.position[..., 1]
        assert ((x >= 0) & (x < cfg.size) & (y >= 0) & (y < cfg.size)).all()
        assert not new.obstacles[e_idx, y, x][new.present].any()
        for e in range(st.num_envs):
            cells = [tuple(p) for p in new.position[e][act[e]]]   # UAVs active during the step
            assert len(cells) == len(set(cells))
        assert new.landing[e_idx, y, x][res.landed].all()
        # bookkeeping: every present UAV is exactly one of active / returned / crashed
        status = new.active.astype(int) + new.returned + new.crashed
        np.testing.assert_array_equal(status, new.present.astype(int))
        landed_seen += res.landed.sum(); crashed_seen += res.crashed.sum(); replaced_seen += res.replaced.sum()
        st = new
    assert landed_seen > 0 and crashed_seen > 0 and replaced_seen > 0   # the rollout exercised every rule
    assert (st.t <= st.initial_energy.max(axis=1)).all()


# ----------------------------------------------------------------------------------------------
# 7. Metrics (docs/spec.md §6) on a hand-computed episode
# ----------------------------------------------------------------------------------------------

POCKET = ["0 1 . . .",
          "L L . . .",
          ". . . # #",
          ". . . # .",
          ". . . # ."]
# (4,3), (4,4) form a free pocket walled off from the landing zone.
POCKET_DISTANCE = [[0, 0, 1, 2, 3],
                   [0, 0, 1, 2, 3],
                   [1, 1, 2, -1, -1],
                   [2, 2, 3, -1, -1],
                   [3, 3, 4, -1, -1]]


def test_explorable_mask_excludes_enclosed_pocket_includes_visible_walls():
    sc = scenario(POCKET)
    assert sc.distance.tolist() == POCKET_DISTANCE
    expected = ~mask(5, [(4, 3), (4, 4)])          # obstacles (3,*), (4,2) are seen from reachable cells
    assert explorable_mask(sc.distance, 1).tolist() == expected.tolist()
    assert explorable_mask(sc.distance, 2).all()   # r = 2 sees over the wall from x = 2
    assert explorable_mask(sc.distance, 0).tolist() == (sc.distance >= 0).tolist()
    st, _ = start(POCKET)
    assert st.explorable[0].tolist() == expected.tolist()


def test_metrics_of_hand_computed_episode():
    st, cfg = start(POCKET, energies=(10, 3))
    plan = [([PY, PX], [2, 2]),      # UAV0 -> (0,1) sees (0,2),(1,2); UAV1 -> (2,0) sees (3,0),(3,1)
            ([MX, PX], [0, 2]),      # UAV0 off the map: replaced; UAV1 -> (3,0) sees (4,0),(4,1)
            ([PY, PY], [2, 3]),      # UAV0 -> (0,2) sees (0,3),(1,3); UAV1 -> (3,1) sees (2,2),(3,2),(4,2); runs dry
            ([MY, H], [0, 0]),       # UAV0 -> (0,1)
            ([LAND, H], [0, 0])]     # UAV0 lands with 10 - 5 = 5 energy left
    for k, (row, newly) in enumerate(plan):
        st, res = step(st, acts(row), cfg)
        assert res.newly_explored[0].tolist()[:2] == newly, k
    assert res.done[0]
    assert pos(st) == [(0, 1), (3, 1)]
    assert st.crashed[0].tolist()[:2] == [False, True] and st.returned[0].tolist()[:2] == [True, False]
    explored = block(5, 0, 4, 0, 2) | mask(5, [(0, 3), (1, 3)])
    assert st.explored[0].tolist() == explored.tolist()
    m = episode_metrics(st)
    assert m["exploration_rate"][0] == pytest.approx(17 / 23)
    assert m["coverage_all"][0] == pytest.approx(17 / 25)
    assert m["returned"][0] == 1 and m["launched"][0] == 2 and m["crashed"][0] == 1
    assert m["steps"][0] == 5
    assert m["safety_interventions"][0] == 1
    assert m["energy_left_at_landing"][0] == 5.0
    assert m["penalty_paid"][0] == pytest.approx(-0.2 * 2)       # d_sp((3,1)) = 2
    # episode returns by hand: UAV0 0.6 - 1.2 + 0.6 - 0.2 - 0.2, UAV1 0.6 + 0.6 + (1.2 - 0.2 - 0.4)
    assert st.episode_return[0, :2] == pytest.approx([-0.4, 1.8])


def test_energy_left_at_landing_mean_and_nan():
    st, cfg = start(["0 1 . . ."] + [". . . . ."] * 4, energies=(10, 7))
    st, _ = run(st, cfg, [LAND, H], [H, LAND])
    m = episode_metrics(st)
    assert m["energy_left_at_landing"][0] == pytest.approx((9 + 5) / 2)
    assert m["returned"][0] == 2 and m["crashed"][0] == 0
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4, energies=1)
    st, _ = run(st, cfg, [H])
    m = episode_metrics(st)
    assert math.isnan(m["energy_left_at_landing"][0])
    assert m["returned"][0] == 0 and m["crashed"][0] == 1 and m["launched"][0] == 1


def test_metrics_are_per_env_in_a_batch():
    pics = [["0 1 . . ."] + [". . . . ."] * 4, ["0 . . . ."] + [". . . . ."] * 4]
    st, cfg = start(pics, energies=[(10, 7), (1,)])
    st, _ = step(st, acts([LAND, LAND], [H]), cfg)
    m = episode_metrics(st)
    assert m["returned"].tolist() == [2, 0]
    assert m["launched"].tolist() == [2, 1]
    assert m["energy_left_at_landing"][0] == pytest.approx((9 + 6) / 2) and math.isnan(m["energy_left_at_landing"][1])


# ----------------------------------------------------------------------------------------------
# 8. Observation (docs/spec.md §7)
# ----------------------------------------------------------------------------------------------

def test_observation_channels_by_hand():
    st, cfg = start(["0 1 2 3 .",
                     "L . . # .",
                     ". . . . .",
                     ". # . . .",
                     ". . . . #"], energies=(1, 200, 450, 300))
    assert CHANNELS == ("no_fly", "known_obstacles", "landing_zone", "explored", "active_uavs", "uav_energy")
    assert PAD_VALUES == (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
    st, res = step(st, acts([H, LAND, PY, H]), cfg)    # UAV0 runs dry, UAV1 lands, UAV2 -> (2,1)
    assert res.crashed[0, 0] and res.landed[0, 1]
    obs = observe(st, cfg)
    maps = obs.maps[0]
    assert obs.maps.shape == (1, 6, 5, 5) and obs.maps.dtype == np.float32
    assert not maps[0].any()                                                   # no-fly: 0 inside the map
    assert maps[1].tolist() == mask(5, [(3, 1)]).astype(float).tolist()        # (1,3), (4,4) not yet seen
    assert maps[2].tolist() == mask(5, [(0, 0), (1, 0), (2, 0), (3, 0), (0, 1)]).astype(float).tolist()
    explored = block(5, 0, 4, 0, 1) | block(5, 1, 3, 2, 2)
    assert maps[3].tolist() == explored.astype(float).tolist()
    assert maps[4].tolist() == mask(5, [(2, 1), (3, 0)]).astype(float).tolist()  # crashed / landed absent
    ch5 = np.zeros((5, 5), dtype=np.float32)
    ch5[1, 2], ch5[0, 3] = 449 / 450, 299 / 450
    np.testing.assert_allclose(maps[5], ch5, rtol=1e-6)
    np.testing.assert_allclose(obs.energy[0, 2:4], [449 / 450, 299 / 450], rtol=1e-6)
    assert obs.active[0].tolist() == [False, False, True, True, False, False]
    assert obs.position[0, 2].tolist() == [2, 1]


def test_observation_energy_scale_follows_config():
    assert WorldConfig().energy_scale == 450.0
    assert world_preset("tight").energy_scale == 450.0   # one scale for every preset, so networks transfer
    cfg = world(5, energy_norm=100.0)
    st, _ = start(["0 . . . ."] + [". . . . ."] * 4, energies=40, config=cfg)
    obs = observe(st, cfg)
    assert obs.energy[0, 0] == pytest.approx(0.4)
    assert obs.maps[0, 5, 0, 0] == pytest.approx(0.4)


# ----------------------------------------------------------------------------------------------
# 9. Bad input
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [
    np.full((1, 6), 6), np.full((1, 6), -1), np.zeros((1, 5), int), np.zeros((2, 6), int), np.zeros(6, int),
    np.full((1, 6), 1.5), np.full((1, 6), np.nan), np.ones((1, 6), dtype=bool),
])
def test_bad_actions_raise(bad):
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4)
    with pytest.raises(ValueError, match="actions"):
        step(st, bad, cfg)


@pytest.mark.parametrize("good", [np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([[1, 0, 0, 0, 0, 5]], np.int32),
                                  np.array([[1, 0, 0, 0, 0, 5]], np.uint8), [[1, 0, 0, 0, 0, 5]]])
def test_integer_valued_actions_of_any_dtype_are_accepted(good):
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4)
    _, res = step(st, good, cfg)
    assert res.applied[0, 0] == PX and res.proposed.tolist() == [[1, 0, 0, 0, 0, np.asarray(good)[0, 5]]]


def test_bad_negative_small_int_actions_raise():
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4)
    with pytest.raises(ValueError, match="actions"):
        step(st, np.array([[-1, 0, 0, 0, 0, 0]], np.int8), cfg)


def test_step_result_does_not_alias_the_callers_actions():
    st, cfg = start(["0 . . . ."] + [". . . . ."] * 4)
    a = acts([PX])
    _, res = step(st, a, cfg)
    a[0, 0] = MX
    assert res.proposed[0, 0] == PX


def free(m):
    return np.zeros((m, m), dtype=bool)


@pytest.mark.parametrize("kwargs,match", [
    (dict(obstacles=mask(5, [(0, 0)]), landing_zone=block(5, 0, 1, 0, 1), starts=((1, 1),), energies=(5,)),
     "landing_zone"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((5, 0),), energies=(5,)), "start"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((-1, 0),), energies=(5,)), "start"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((2, 2),), energies=(5,)), "start"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((0, 0), (0, 0)), energies=(5, 5)),
     "distinct"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 4, 0, 1), starts=tuple((x, 0) for x in range(5)) +
          ((0, 1), (1, 1)), energies=(5,) * 7), "UAVs"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 0, 0, 1), starts=((0, 0), (0, 1), (1, 1)),
          energies=(5,) * 3), "UAVs"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((0, 0), (1, 0)), energies=(5, 0)),
     "energies"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((0, 0),), energies=(-3,)), "energies"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((0, 0),), energies=(2.5,)), "energies"),
    (dict(obstacles=free(5), landing_zone=block(5, 0, 1, 0, 1), starts=((0, 0),), energies=(5, 5)), "energies"),
    (dict(obstacles=free(5), landing_zone=free(5), starts=((0, 0),), energies=(5,)), "landing_zone"),
    (dict(obstacles=np.zeros((4, 5), bool), landing_zone=block(5, 0, 1, 0, 1), starts=((0, 0),), energies=(5,)),
     "obstacles"),
])
def test_bad_scenario_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Scenario(**kwargs)


def test_reset_rejects_scenario_not_matching_config():
    sc = scenario(["0 . . . ."] + [". . . . ."] * 4)
    with pytest.raises(ValueError, match="size"):
        reset([sc], WorldConfig(size=6))
    sc3 = scenario(["0 1 2 . ."] + [". . . . ."] * 4)
    with pytest.raises(ValueError, match="max_uavs"):
        reset([sc3], WorldConfig(size=5, max_uavs=2, uav_range=(1, 2)))


@pytest.mark.parametrize("difficulty", [(0, 1), (3, 1), (1, 0), (1, 3), (1.5, 1), (1, 2, 1), (1,), "x"])
def test_bad_difficulty_raises(difficulty):
    with pytest.raises(ValueError, match="difficulty"):
        generate_map(0, difficulty)


@pytest.mark.parametrize("size", [3, 5, 11])
def test_generator_rejects_too_small_maps(size):
    with pytest.raises(ValueError, match="size"):
        generate_map(0, (1, 1), size)


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="penalty"):
        RewardConfig(penalty="nearest")
    with pytest.raises(ValueError, match="penalty"):
        WorldConfig().with_penalty("Shortest_Path")
    with pytest.raises(ValueError, match="penalty"):
        world_preset("paper", penalty="l2")
    with pytest.raises(ValueError, match="world"):
        world_preset("loose")
    assert world_preset("paper") == WorldConfig()
    assert world_preset("tight").energy_range == (150, 200)
    assert world_preset("paper", penalty="constant").reward.penalty == "constant"
