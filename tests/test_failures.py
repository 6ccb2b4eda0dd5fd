"""benchmark.failures: the crash causes on hand-made trajectories, and on real episodes of a hovering policy."""
from __future__ import annotations

import numpy as np
import pandas as pd

from benchmark.env import world_preset
from benchmark.failures import LOOP_STEPS, analyse, classify, detour, failure_table


def test_a_uav_circling_two_cells_with_energy_to_spare_is_a_loop():
    # 20 steps flying home-ward from 30 cells away, then 40 steps between two cells 10 from home
    cells = [(i, 0) for i in range(20)] + [(20 + (k % 2), 0) for k in range(40)]
    distance = [30 - i for i in range(20)] + [10 - (k % 2) for k in range(40)]
    energy = list(range(60, 0, -1))
    r = classify(cells, energy, distance, [0] * 60)
    # the longest final stretch within 8 cells: the 40 circling steps and the last 6 of the approach
    assert r["cause"] == "loop" and (r["loop_steps"], r["loop_cells"]) == (46, 8)
    assert r["loop_period"] == 2  # back and forth between (20, 0) and (21, 0)
    assert r["loop_start_margin"] == energy[14] - distance[14] - 1 == 29  # 1 to land
    # the last step it could still get home: energy e >= distance + 1, here at step 54 (energy 6, 5 cells)...
    ok = [t for t in range(60) if energy[t] >= distance[t] + 1]
    assert r["last_home_step"] == ok[-1] and (r["energy_then"], r["distance_then"]) == (energy[ok[-1]], distance[ok[-1]])


def test_loop_period_is_the_smallest_repeat_of_the_last_steps():
    square = [(0, 0), (1, 0), (1, 1), (0, 1)]
    ring = [square[k % 4] for k in range(40)]
    assert classify(ring, [100] * 40, [5] * 40, [0] * 40)["loop_period"] == 4
    wander = [(k % 7, k // 7) for k in range(40)]  # never repeats
    assert classify(wander, [100] * 40, [5] * 40, [0] * 40)["loop_period"] == 0
    # too short to tell: fewer than LOOP_STEPS steps
    assert classify([(0, 0), (1, 0)] * 5, [100] * 10, [5] * 10, [0] * 10)["loop_period"] == 0


def test_a_loop_begun_without_the_energy_to_get_home_is_not_a_loop_failure():
    cells = [(5 + (k % 2), 5) for k in range(40)]
    r = classify(cells, list(range(40, 0, -1)), [50] * 40, [0] * 40)
    assert r["loop_steps"] == 40 and r["cause"] == "other" and r["last_home_step"] == -1


def test_blocked_by_the_safety_controller_and_turned_too_late():
    cells = [(0, 0)] * 40
    r = classify(cells, list(range(40, 0, -1)), [5] * 40, [0] * 10 + [1] * 30)
    assert r["cause"] == "blocked" and r["safety_last"] == LOOP_STEPS
    # 20 steps away from home (10 -> 29 cells, energy 45 -> 26), then straight home until it runs dry 6
    # cells short: its last chance was step 17 (energy 28 >= 27 + 1), after which it mostly closed in
    cells = [(k, 0) for k in range(20)] + [(19 - k, 0) for k in range(25)]
    distance = [10 + k for k in range(20)] + [29 - k for k in range(25)]
    energy = [45 - t for t in range(45)]
    r = classify(cells, energy, distance, [0] * 45)
    assert (r["last_home_step"], r["energy_then"], r["distance_then"]) == (17, 28, 27)
    assert r["cause"] == "turned too late"


def test_detour_is_how_far_obstacles_lengthen_the_way_home():
    # landing zone: cell (0, 0); a wall in column x = 2 from y = 0 to y = 3 forces the way round at y = 4
    d = np.array([[0, 1, -1, 9],
                  [1, 2, -1, 8],
                  [2, 3, -1, 7],
                  [3, 4, -1, 6],
                  [4, 5, 6, 7]])
    assert detour((1, 1), d) == 0           # 2 cells, Manhattan 2
    assert detour((3, 0), d) == 9 - 3       # round the wall: 9 cells where a free map would take 3
    assert detour((3, 4), d) == 7 - 7
    assert detour((2, 0), d) == -1          # an obstacle cell: unreachable


class Hover:
    name = "hover"

    def begin(self, state, envs):
        pass

    def act(self, state, obs):
        return np.zeros(obs.active.shape, dtype=np.int64)

    def describe(self):
        return {"name": self.name}


def test_hovering_uavs_all_crash_in_a_one_cell_loop():
    episodes, crashes = analyse(Hover(), uavs=(2, 3), episodes=2, seed=0, difficulty=(1, 1), world="tight",
                                penalty="shortest_path")
    assert len(crashes) == 2 * 2 + 2 * 3 and set(crashes["cause"]) == {"loop"}
    assert (crashes["loop_cells"] == 1).all() and (crashes["steps_flown"] >= 150).all()
    assert (crashes["loop_period"] == 1).all()
    cfg = world_preset("tight")
    assert (crashes["steps_flown"] <= cfg.energy_range[1]).all()
    episodes["action_selection"] = ""
    crashes.insert(0, "action_selection", "")
    table = failure_table(episodes, crashes)
    assert table["crashed"].tolist() == [4, 6] and table["loop"].tolist() == [4, 6]
    assert table["loops between 2 cells"].tolist() == [0, 0]
    # a hovering UAV loops where it took off, on a landing-zone cell (docs/spec.md §1): no detour home
    assert (crashes["loop_detour"] == 0).all() and table["loops with no detour home"].tolist() == [4, 6]
    assert table["return %"].tolist() == [0.0, 0.0] and isinstance(table, pd.DataFrame)


def test_the_pooled_evaluation_counts_loops_as_the_failure_analysis_does():
    """evaluate_pooled (the trainer's in-training evaluation) reports the crashed UAVs that `classify`
    calls a loop: every hovering UAV, at team sizes drawn from the stream, in batches of 2."""
    from benchmark.evaluate import evaluate_pooled

    cfg = world_preset("tight")
    res = evaluate_pooled(Hover(), cfg, (1, 1), 3, seed=0, max_envs=2)
    assert res["returned"] == 0 and res["launched"] >= 6 and res["loops"] == res["launched"]


def test_cli_writes_its_files_and_refuses_to_overwrite(tmp_path, capsys):
    from suite.failures_cli import main_failures

    out = tmp_path / "f"
    args = ["--policy", "random", "--uavs", "2", "--episodes", "2", "--world", "tight", "--out", str(out)]
    assert main_failures(args) == 0
    assert {p.name for p in out.iterdir()} == {"crashes.csv", "table.csv", "table.md", "failures.png"}
    try:
        main_failures(args)
        raise AssertionError("an existing --out was overwritten")
    except SystemExit as exit_:
        assert exit_.code == 2 and "--force" in capsys.readouterr().err


def test_collate_makes_one_row_per_candidate_and_selection(tmp_path):
    from benchmark.failures import collate
    from suite.failures_cli import main_failures

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "change.txt").write_text(f"change {name}\n")
        assert main_failures(["--policy", "random", "--uavs", "2", "3", "--episodes", "2", "--world", "tight",
                              "--out", str(tmp_path / name / "failures")]) == 0
    text = collate(tmp_path).read_text()
    summary, full = text.split("## Every row")
    rows = [line for line in full.splitlines() if line.startswith("| a ") or line.startswith("| b ")]
    assert len(rows) == 2 and "change a" in rows[0] and "2 UAVs | 3 UAVs" in full
    short = [line for line in summary.splitlines() if line.startswith("| a ") or line.startswith("| b ")]
    assert len(short) == 2 and "change" not in summary and "return % at 2 / 3 UAVs" in summary
    table = __import__("pandas").read_csv(tmp_path / "a" / "failures" / "table.csv")
    assert short[0].split(" | ")[3] == " / ".join(f"{v:.1f}" for v in table["return %"])
