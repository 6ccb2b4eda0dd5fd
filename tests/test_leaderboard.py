"""paper_figures.leaderboard: the README's leaderboard is generated from results/ and is current."""
from __future__ import annotations

import csv
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from benchmark.evaluate import COLUMNS
from paper_figures import leaderboard as lb

ROOT = Path(__file__).resolve().parents[1]


def _episodes(path: Path, policy: str, world: str, cells: dict, seed: int = 0, selection: str = "",
              sha: str = "") -> None:
    """A per-episode CSV as `python -m benchmark evaluate --out` writes it: cells {uavs: [(exploration,
    returned, launched), ...]}, one tuple per episode."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for n, episodes in cells.items():
            for i, (explored, returned, launched) in enumerate(episodes):
                w.writerow({"policy": policy, "variant": "", "penalty": "shortest_path", "difficulty": "1,1",
                            "world": world, "uavs": n, "seed": seed, "episode": i, "exploration_rate": explored,
                            "coverage_all": explored, "returned": returned, "launched": launched,
                            "crashed": launched - returned, "steps": 10, "safety_interventions": 0,
                            "energy_left_at_landing": 1.0, "penalty_paid": 0.0, "checkpoint_sha256": sha,
                            "action_selection": selection})


def _tiny(tmp_path: Path) -> Path:
    """A results folder: 2 episodes at 2 and 3 UAVs; `frontier` read from another experiment's folder in
    the paper world and from leaderboard/tight/ (2 UAVs only) in the tight world; `random` never evaluated;
    and an added row `mine` (paper only)."""
    results = tmp_path / "results"
    (results / "leaderboard").mkdir(parents=True)
    (results / "leaderboard" / "rows.json").write_text(json.dumps({
        "episodes": 2, "seed": 0, "uavs": [2, 3], "worlds": ["paper", "tight"], "penalty": "shortest_path",
        "difficulty": "1,1", "rows": [
            {"id": "random", "label": "Random", "kind": "reference", "evaluate": ["--policy", "random"]},
            {"id": "frontier", "label": "Frontier", "kind": "classical", "evaluate": ["--policy", "frontier"],
             "sources": {"paper": "table2/episodes/frontier.csv"}}]}))
    _episodes(results / "table2" / "episodes" / "frontier.csv", "frontier", "paper",
              {2: [(0.5, 2, 2), (0.7, 1, 2)], 3: [(1.0, 3, 3), (0.9, 3, 3)]})
    _episodes(results / "leaderboard" / "tight" / "frontier.csv", "frontier", "tight", {2: [(0.25, 0, 2), (0.5, 2, 2)]})
    _episodes(results / "leaderboard" / "paper" / "mine.csv", "mine", "paper",
              {2: [(0.1, 1, 2), (0.2, 1, 2)], 3: [(0.3, 3, 3), (0.4, 0, 3)]})
    (tmp_path / "README.md").write_text(f"# x\n\nbefore\n\n{lb.BEGIN}\nold\n{lb.END}\n\nafter\n")
    return results


def test_two_tiny_csvs_give_a_known_row(tmp_path):
    results = _tiny(tmp_path)
    text = lb.render(results)
    lines = text.splitlines()
    assert "| policy | kind | paper 2 | paper 3 | tight 2 | tight 3 |" in lines
    # exploration: mean of the episodes; return: pooled returned / launched
    assert "| Frontier | classical | 60.0 / 75.0 | 95.0 / 100.0 | 37.5 / 50.0 | – |" in lines
    assert "| `mine` | added | 15.0 / 50.0 | 35.0 / 50.0 | – | – |" in lines
    assert "| Random | reference | – | – | – | – |" in lines
    order = [next(i for i, line in enumerate(lines) if line.startswith(f"| {name} |"))
             for name in ("Frontier", "`mine`", "Random")]
    assert order == sorted(order)  # classical, added, reference
    assert "over 2 episodes per UAV count of seed 0" in text and "initial energy 400–450" in text \
        and "initial energy 150–200" in text
    # every missing cell has its command: whole rows, a partial file with --force, an added row's template
    assert ("- Frontier (tight, UAVs 3): `python -m benchmark evaluate --policy frontier --world tight --uavs 2 3 "
            "--episodes 2 --seed 0 --out results/leaderboard/tight/frontier.csv --force`") in lines
    assert ("- Random (paper): `python -m benchmark evaluate --policy random --world paper --uavs 2 3 --episodes 2 "
            "--seed 0 --out results/leaderboard/paper/random.csv`") in lines
    assert any(line.startswith("- `mine` (tight): `python -m benchmark evaluate <its --policy ...> --world tight")
               for line in lines)
    commands = [shlex.split(c) for c in lb.missing_commands(results, python="py")]
    folder = results / "leaderboard"
    assert [(c[c.index("--out") + 1], "--force" in c) for c in commands] == [
        (str(folder / "tight" / "frontier.csv"), True), (str(folder / "paper" / "random.csv"), False),
        (str(folder / "tight" / "random.csv"), False)]
    commands = lb.missing_commands(results, python="py")
    assert all(c.startswith("py -m benchmark evaluate --policy ") for c in commands)


def test_update_rewrites_only_the_region_and_check_sees_staleness(tmp_path):
    results = _tiny(tmp_path)
    readme = tmp_path / "README.md"
    assert lb.update(results, readme, check=True) == (readme, False)
    assert "old" in readme.read_text()
    assert lb.update(results, readme) == (readme, False)
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n\n" + lb.BEGIN + "\n") and text.endswith(lb.END + "\n\nafter\n")
    assert lb.render(results) in text and "old" not in text
    assert lb.update(results, readme, check=True) == (readme, True)
    assert lb.update(results) == (readme, True)  # default: the README beside the results folder


def test_the_command_writes_checks_and_prints_commands(tmp_path, capsys):
    from paper_figures.__main__ import main

    results = _tiny(tmp_path)
    args = ["leaderboard", "--results", str(results)]
    assert main(args + ["--check"]) == 1
    assert main(args) == 0
    assert main(args + ["--check"]) == 0
    capsys.readouterr()
    assert main(args + ["--commands", "--python", ".venv/bin/python"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and all(line.startswith(".venv/bin/python -m benchmark evaluate") for line in out)
    (tmp_path / "README.md").write_text("no markers\n")
    assert main(args) == 2


@pytest.mark.parametrize("change,message", [
    (dict(seed=1), "seed is '1'"),
    (dict(world="tight"), "world is 'tight'"),
    (dict(policy="random"), "policy is 'random'"),
    (dict(cells={2: [(0.5, 2, 2)], 3: [(1.0, 3, 3), (0.9, 3, 3)]}), "1 episodes at 2 UAVs"),
])
def test_a_file_that_is_not_the_rows_evaluation_is_an_error(tmp_path, change, message):
    results = _tiny(tmp_path)
    kw = dict(policy="frontier", world="paper", cells={2: [(0.5, 2, 2), (0.7, 1, 2)], 3: [(1.0, 3, 3), (0.9, 3, 3)]})
    kw.update(change)
    _episodes(results / "table2" / "episodes" / "frontier.csv", kw.pop("policy"), kw.pop("world"), kw.pop("cells"),
              **kw)
    with pytest.raises(lb.LeaderboardError, match=message):
        lb.render(results)


def test_two_files_for_one_cell_and_a_missing_named_source_are_errors(tmp_path):
    results = _tiny(tmp_path)
    _episodes(results / "leaderboard" / "paper" / "frontier.csv", "frontier", "paper", {2: [(0.5, 2, 2), (0.7, 1, 2)]})
    with pytest.raises(lb.LeaderboardError, match="both evaluate row 'frontier'"):
        lb.render(results)
    (results / "leaderboard" / "paper" / "frontier.csv").unlink()
    (results / "table2" / "episodes" / "frontier.csv").unlink()
    with pytest.raises(lb.LeaderboardError, match="does not exist"):
        lb.render(results)


def test_the_committed_rows_are_evaluate_commands_of_registered_policies():
    """Every row of results/leaderboard/rows.json parses as `python -m benchmark evaluate` flags of a
    registered policy, its checkpoint exists, and each named source is the same protocol's evaluation."""
    from suite.evaluate_cli import _parser
    from suite.registry import POLICY_NAMES

    proto = lb.protocol(ROOT / "results")
    assert (proto.episodes, proto.seed, proto.uavs, proto.worlds) == (100, 0, (2, 3, 4, 5, 6), ("paper", "tight"))
    rows = lb.load_rows(ROOT / "results")
    assert rows[0].id == "map_aware" and rows[0].kind == "bound"
    for row in rows:
        if row.kind == "added":
            continue
        args = _parser().parse_args(list(row.evaluate))
        assert args.policy in POLICY_NAMES and args.world is None and args.out is None, row.id
        for path in args.checkpoint or []:
            assert (ROOT / path).is_file(), row.id
        if args.policy in ("rtn", "half_energy_return", "return_shield"):
            assert args.action_selection and (row.kind in ("learned", "hybrid")), row.id
        for world, path in row.sources.items():
            assert world in proto.worlds and (ROOT / "results" / path).is_file(), (row.id, world)


def test_the_committed_readme_leaderboard_is_current():
    path, current = lb.update(ROOT / "results", ROOT / "README.md", check=True)
    assert current, f"{path}: the leaderboard is stale: run `python -m paper_figures leaderboard`"


def test_a_row_evaluated_with_another_checkpoint_is_an_error(tmp_path):
    """A learned row's file must hold the hash of the checkpoint file the row names now."""
    import hashlib

    results = _tiny(tmp_path)
    (results / "ck.pt").write_bytes(b"weights")
    manifest = json.loads((results / "leaderboard" / "rows.json").read_text())
    manifest["rows"].append({"id": "learned", "label": "Learned", "kind": "learned",
                             "evaluate": ["--policy", "rtn", "--checkpoint", "results/ck.pt",
                                          "--action-selection", "greedy"]})
    (results / "leaderboard" / "rows.json").write_text(json.dumps(manifest))
    path = results / "leaderboard" / "paper" / "learned.csv"
    _episodes(path, "rtn", "paper", {2: [(0.5, 2, 2), (0.7, 1, 2)]}, selection="greedy")
    with pytest.raises(lb.LeaderboardError, match="checkpoint_sha256 is '', .* needs the checkpoint file's hash"):
        lb.render(results)
    _episodes(path, "rtn", "paper", {2: [(0.5, 2, 2), (0.7, 1, 2)]}, selection="greedy",
              sha=hashlib.sha256(b"weights").hexdigest())
    assert "| Learned | learned | 60.0 / 75.0 | – |" in lb.render(results)


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_make_leaderboard_evaluates_the_missing_cells_then_rewrites_the_table(tmp_path):
    """`make leaderboard` end to end on a one-row leaderboard (random, 1 episode at 2 UAVs, both worlds):
    it runs the two evaluate commands, then stage 2 fills the README beside the results folder."""
    results = tmp_path / "results"
    (results / "leaderboard").mkdir(parents=True)
    (results / "leaderboard" / "rows.json").write_text(json.dumps({
        "episodes": 1, "seed": 0, "uavs": [2], "worlds": ["paper", "tight"], "penalty": "shortest_path",
        "difficulty": "1,1", "rows": [{"id": "random", "label": "Random", "kind": "reference",
                                      "evaluate": ["--policy", "random"]}]}))
    (tmp_path / "README.md").write_text(f"{lb.BEGIN}\n{lb.END}\n")
    stamp = tmp_path / "stamp"
    stamp.touch()
    top = tmp_path / "Makefile"
    top.write_text(f"PYTHON := {sys.executable}\nSTAMP := {stamp}\ninclude {ROOT / 'mk' / 'reproduce.mk'}\n")
    run = subprocess.run(["make", "-f", str(top), "-C", str(ROOT), "leaderboard", f"RESULTS={results}"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "leaderboard: 2 evaluation(s) to run" in run.stdout
    for world in ("paper", "tight"):
        assert (results / "leaderboard" / world / "random.csv").is_file()
        assert (results / "leaderboard" / world / "random_summary.csv").is_file()
    text = (tmp_path / "README.md").read_text()
    assert "| Random | reference | " in text and "| – |" not in text and "not evaluated yet" not in text
    assert lb.update(results, check=True)[1]
    again = subprocess.run(["make", "-f", str(top), "-C", str(ROOT), "leaderboard", f"RESULTS={results}"],
                           capture_output=True, text=True, check=True)
    assert "leaderboard: 0 evaluation(s) to run" in again.stdout  # nothing is evaluated twice
