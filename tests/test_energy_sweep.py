"""The energy-budget sweep (paper_figures.energy, paper_figures.energy_figure, `make fig-energy`).

A tiny sweep (budgets 5 and 15, 2 UAVs, 2 episodes) into tmp_path, run once for the module with the
harness's `run_episodes` watched: every policy of a cell plays the same episodes; the drawing stage
works from the summary CSV alone. Nothing touches the real results/ or paper_figures/*.png.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import benchmark.evaluate as harness
from benchmark.env import WORLD_PRESETS, sample_episodes
from paper_figures.__main__ import main
from paper_figures.energy import (SWEEP_COLUMNS, check_agent, load_sweep, spec_path, summary_path)
from paper_figures.experiments import REPO

RTN = "checkpoints/cpu_anneal/s0/agent.pt"
BUDGETS = (5, 15)
UNTRAINED = ("rtn_tight", "rtn_tight@softmax0.1", "rtn_tight_constant", "rtn_tight_constant@softmax0.1")
ENTRIES = ("rtn", "rtn@softmax0.1", *UNTRAINED, "half_energy_return",
           "half_energy_return@softmax0.1", "map_aware", "frontier", "random")


def tiny_spec(path: Path, **changes) -> Path:
    """The repository's spec with tiny settings (and `changes`)."""
    raw = json.loads(spec_path(REPO / "results").read_text())
    raw.update({"budgets": list(BUDGETS), "uavs": [2], "episodes": 2, **changes})
    path.write_text(json.dumps(raw))
    return path


def with_rtn(results: Path) -> None:
    """The published RTN-Explorer under a tmp results folder (the tight-budget agents stay missing)."""
    dst = results / RTN
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(REPO / "results" / RTN, dst)


def _digest(episodes) -> str:
    h = hashlib.sha256()
    for a in (episodes.obstacles, episodes.landing, episodes.starts, episodes.energies, episodes.num_uavs,
              episodes.ids):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """One tiny sweep: (results folder, its stderr-free report, the episodes each policy played)."""
    root = tmp_path_factory.mktemp("energy")
    results = root / "results"
    with_rtn(results)
    spec = tiny_spec(root / "sweep.json")
    seen = []
    original = harness.run_episodes

    def watched(policy, episodes, config, recorder=None, bar=None):
        info = policy.describe()
        seen.append({"policy": info["name"], "selection": info.get("action_selection", ""),
                     "energy_range": tuple(config.energy_range), "uavs": int(episodes.num_uavs[0]),
                     "digest": _digest(episodes), "obstacles": _digest_maps(episodes),
                     "energies": episodes.energies.copy()})
        return original(policy, episodes, config, recorder=recorder, bar=bar)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(harness, "run_episodes", watched)
        code = main(["energy-sweep", "--spec", str(spec), "--results", str(results)])
    return {"results": results, "spec": spec, "code": code, "seen": seen, "root": root}


def _digest_maps(episodes) -> str:
    return hashlib.sha256(np.ascontiguousarray(episodes.obstacles).tobytes()
                          + np.ascontiguousarray(episodes.starts).tobytes()).hexdigest()


def test_a_budget_is_the_paper_world_with_another_energy_range():
    s = load_sweep()
    paper = WORLD_PRESETS["paper"]
    for b in s.budgets:
        w = s.world(b)
        assert w.energy_range == (b, b + 50) and w.energy_norm == paper.energy_norm == 450
        assert w.energy_scale == paper.energy_scale and w.reward == paper.reward and w.size == paper.size
    assert s.world(400).energy_range == paper.energy_range and s.world(400) == paper
    assert WORLD_PRESETS["tight"] == paper.with_energy_budget(150) and WORLD_PRESETS["tight"].energy_range == (150, 200)
    assert s.seed == 0 and s.budgets[0] == 100 and s.budgets[-1] == 400 and s.uavs == (2, 4)
    # one range width: episode i has the same map, starts and energy offsets at every budget
    a = sample_episodes(s.seed, np.arange(4), s.world(100), num_uavs=4)
    b = sample_episodes(s.seed, np.arange(4), s.world(300), num_uavs=4)
    assert (a.obstacles == b.obstacles).all() and (a.starts == b.starts).all()
    assert ((b.energies - a.energies)[:, :4] == 200).all()


def test_the_sweep_writes_every_cell_and_lists_the_untrained_agent(sweep):
    results = sweep["results"]
    assert sweep["code"] == 0
    df = pd.read_csv(summary_path(results), keep_default_na=False, na_values=[""])
    assert list(df.columns) == list(SWEEP_COLUMNS)
    assert list(dict.fromkeys(df.entry)) == list(ENTRIES) and len(df) == len(ENTRIES) * len(BUDGETS)
    ok = df[df.status == "ok"]
    assert set(df[df.status != "ok"].entry) == set(UNTRAINED)
    assert set(df[df.entry.isin(UNTRAINED)].status) == {"not trained yet"}
    assert "make train-fig-energy-anneal" in df[df.entry == "rtn_tight"].detail.iloc[0]
    assert "make train-fig-energy-constant" in df[df.entry == "rtn_tight_constant"].detail.iloc[0]
    assert (ok.episodes == 2).all() and (ok.launched == 4).all() and set(ok.seed) == {0}
    assert set(zip(ok.budget_lo, ok.budget_hi)) == {(5, 55), (15, 65)}
    assert ok[["exploration_pct", "return_pct"]].notna().all().all()
    assert ((ok.exploration_lo_pct <= ok.exploration_pct) & (ok.exploration_pct <= ok.exploration_hi_pct)).all()
    assert ((ok.return_lo_pct <= ok.return_pct) & (ok.return_pct <= ok.return_hi_pct)).all()
    assert set(ok[ok.policy == "rtn"].action_selection) == {"greedy", "softmax:0.1"}
    assert set(df.command) == {f"python -m paper_figures energy-sweep --budgets 5 15 --uavs 2 --episodes 2 "
                               f"--seed 0 --results {results}"}
    missing = json.loads((results / "energy" / "missing.json").read_text())["missing"]
    assert [m["entry"] for m in missing] == list(UNTRAINED)
    # the per-episode table of an entry matches its summary row
    ep = pd.read_csv(results / "energy" / "episodes" / "frontier.csv")
    cell = ep[ep.budget_lo == 15]
    row = ok[(ok.entry == "frontier") & (ok.budget_lo == 15)].iloc[0]
    assert row.exploration_pct == pytest.approx(100 * cell.exploration_rate.mean())
    assert row.return_pct == pytest.approx(100 * cell.returned.sum() / cell.launched.sum())
    assert set(ep.world) == {"paper_energy_5_55", "paper_energy_15_65"}


def test_every_policy_sees_the_same_episodes_in_each_cell(sweep):
    seen = sweep["seen"]
    played = {(s["policy"], s["selection"]) for s in seen}
    assert played == {("rtn", "greedy"), ("rtn", "softmax:0.1"), ("half_energy_return", "greedy"),
                      ("half_energy_return", "softmax:0.1"), ("map_aware", ""), ("frontier", ""), ("random", "")}
    cells = {}
    for s in seen:
        cells.setdefault((s["energy_range"], s["uavs"]), {})[(s["policy"], s["selection"])] = s["digest"]
    assert set(cells) == {((5, 55), 2), ((15, 65), 2)}
    for cell, digests in cells.items():
        assert set(digests) == played and len(set(digests.values())) == 1, cell
    # and across budgets the same maps and starts, with energies shifted by the budget difference
    by_range = {s["energy_range"]: s for s in seen if s["policy"] == "frontier"}
    assert by_range[(5, 55)]["obstacles"] == by_range[(15, 65)]["obstacles"]
    e5, e15 = by_range[(5, 55)]["energies"][:, :2], by_range[(15, 65)]["energies"][:, :2]
    assert ((e15 - e5) == 10).all()
    # the saved tables agree: one (seed, episode) list per cell, the same for every entry
    tables = {p.stem: pd.read_csv(p) for p in (sweep["results"] / "energy" / "episodes").glob("*.csv")}
    keys = {name: sorted(zip(t.budget_lo, t.uavs, t.seed, t.episode)) for name, t in tables.items()}
    assert len(tables) == 7 and len({tuple(k) for k in keys.values()}) == 1


def test_the_drawing_stage_needs_only_the_csv(sweep, tmp_path):
    csv = tmp_path / "alone" / "energy_sweep.csv"
    csv.parent.mkdir()
    shutil.copyfile(summary_path(sweep["results"]), csv)
    outs = []
    for k in range(2):
        fig = tmp_path / f"fig{k}"
        assert main(["fig-energy", "--csv", str(csv), "--figures", str(fig),
                     "--results", str(tmp_path / "empty")]) == 0
        outs.append({p.name: p.read_bytes() for p in fig.iterdir()})
    assert set(outs[0]) == {"fig_energy.png", "fig_energy.pdf"} and outs[0] == outs[1]  # byte-identical
    assert len(outs[0]["fig_energy.png"]) > 20_000 and outs[0]["fig_energy.pdf"].startswith(b"%PDF")
    assert main(["fig-energy", "--results", str(tmp_path / "empty")]) == 2  # no CSV: an error, not a figure


def test_reuse_keeps_matching_tables_and_rewrites_the_same_summary(sweep, capsys):
    results, spec = sweep["results"], sweep["spec"]
    before = summary_path(results).read_bytes()
    capsys.readouterr()
    assert main(["energy-sweep", "--spec", str(spec), "--results", str(results), "--reuse"]) == 0
    assert f"evaluated 0, reused 7, missing {len(UNTRAINED)}" in capsys.readouterr().out
    assert summary_path(results).read_bytes() == before
    # other settings make the saved tables stale: shown as such, never mixed into the rows
    assert main(["energy-sweep", "--spec", str(spec), "--results", str(results), "--reuse", "--episodes", "1",
                 "--policies", "random"]) == 0
    df = pd.read_csv(summary_path(results), keep_default_na=False, na_values=[""])
    assert set(df[df.entry == "random"].status) == {"ok"} and set(df[df.entry == "random"].episodes) == {1}
    assert set(df[df.entry == "frontier"].status) == {"stale"} and df[df.entry == "frontier"].exploration_pct.isna().all()
    assert main(["energy-sweep", "--spec", str(spec), "--results", str(results), "--reuse"]) == 0  # back


def test_worker_processes_write_the_same_tables(sweep, tmp_path):
    results = tmp_path / "r2"
    assert main(["energy-sweep", "--spec", str(sweep["spec"]), "--results", str(results), "--jobs", "2",
                 "--policies", "random", "frontier"]) == 0
    for name in ("random", "frontier"):
        assert (results / "energy" / "episodes" / f"{name}.csv").read_bytes() == \
               (sweep["results"] / "energy" / "episodes" / f"{name}.csv").read_bytes()


def test_a_checkpoint_of_another_world_or_energy_scale_is_refused(sweep, tmp_path, capsys):
    results = tmp_path / "r"
    with_rtn(results)
    spec = json.loads(sweep["spec"].read_text())
    for e in spec["entries"]:
        if e["name"] == "rtn":
            e["trained_world"] = "tight"  # the published agent was trained in the paper's world
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    assert main(["energy-sweep", "--spec", str(path), "--results", str(results), "--entries", "rtn"]) == 1
    assert "trained in world 'paper' (registry: 'tight')" in capsys.readouterr().err
    df = pd.read_csv(summary_path(results), keep_default_na=False, na_values=[""])
    assert set(df[df.entry == "rtn"].status) == {"wrong checkpoint"}
    s = load_sweep(sweep["spec"])
    entry = s.entry("rtn")
    info = {"name": "rtn", "variant": "global_local+centering", "penalty": "shortest_path", "difficulty": [1, 1],
            "world": "paper", "energy_scale": 450}
    assert check_agent(entry, info, s.world(100)) is None
    assert "divided by 200" in check_agent(entry, {**info, "energy_scale": 200}, s.world(100))
    her = s.entry("half_energy_return")
    assert "trained in world 'tight'" in check_agent(her, {"name": "half_energy_return",
                                                           "inner": {**info, "world": "tight"}}, s.world(100))


def test_the_make_target_runs_both_stages_and_trains_the_tight_agent(tmp_path):
    stamp = tmp_path / "stamp"
    stamp.touch()
    top = tmp_path / "Makefile"
    top.write_text(f"PYTHON := .venv/bin/python\nSTAMP := {stamp}\ninclude {REPO / 'mk' / 'reproduce.mk'}\n")

    def dry(*args):
        return " ".join(subprocess.run(["make", "-n", "-f", str(top), "-C", str(tmp_path), *args],
                                       capture_output=True, text=True, check=True).stdout.replace("\\\n", " ").split())

    out = dry("fig-energy")
    assert "paper_figures energy-sweep --threads 1 --jobs 2 --results results --progress" in out
    assert out.index("energy-sweep") < out.index("paper_figures fig-energy --results results")
    assert "--episodes" not in out and "--reuse" not in out  # the spec's episodes unless ENERGY_EPISODES is given
    assert "--episodes 7" in dry("fig-energy", "ENERGY_EPISODES=7") and "--reuse" in dry("fig-energy", "REUSE=1")
    train = dry("train-fig-energy", "RESULTS=results")
    assert "--out runs/energy/tight --resume-if-started --world tight" in train
    assert "agents.checkpoint publish runs/energy/tight results/checkpoints/energy/tight --dtype fp32" in train
    # the sweep's tight agent: the tight-world `cpu` run continued with cpu_anneal's last 20,000 steps
    anneal = dry("train-fig-energy-anneal", "RESULTS=results")
    assert ("--preset cpu_anneal --continue-from results/checkpoints/energy/tight --threads 1 "
            "--out runs/cpu_anneal/energy/tight --resume-if-started") in anneal
    assert "publish runs/cpu_anneal/energy/tight results/checkpoints/cpu_anneal/energy/tight --dtype fp32" in anneal
    assert load_sweep().entry("rtn_tight").checkpoint == "results/checkpoints/cpu_anneal/energy/tight/agent.pt"
    assert load_sweep().entry("rtn").checkpoint == "results/checkpoints/cpu_anneal/s0/agent.pt"


def test_the_map_aware_bound_is_at_or_above_every_policy_that_returns_as_much():
    """The committed sweep (seeded episodes, the same for every policy): in every (budget, UAV count)
    cell `map_aware` explores at least as much as every policy that returns at least as large a share
    of its UAVs. The one kind of exception is a policy that explores by not coming back: RTN-Explorer
    trained at 400-450 out-explores the bound at budget 100-150 with 2 UAVs while returning none."""
    d = pd.read_csv(summary_path(REPO / "results"), keep_default_na=False, na_values=[""])
    d = d[d.status == "ok"]
    bound = d[d.entry == "map_aware"].set_index(["budget_lo", "uavs"])
    assert len(bound) == len(d[["budget_lo", "uavs"]].drop_duplicates()) >= 12
    exceptions = []
    for r in d[d.entry != "map_aware"].itertuples():
        b = bound.loc[(r.budget_lo, r.uavs)]
        if r.exploration_pct > b.exploration_pct + 1e-9:
            assert r.return_pct < b.return_pct, (r.entry, r.budget_lo, r.uavs)
            exceptions.append((r.entry, int(r.budget_lo), int(r.uavs), r.return_pct))
    assert all(e[0].startswith("rtn") and e[3] == 0.0 for e in exceptions), exceptions
