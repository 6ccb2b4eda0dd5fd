"""paper_figures: the registry, stage 1 (smoke), stage 2 (summary, markdown, figures), CI thresholds.

Every test writes into tmp_path through --results/--figures; none touches the real results/ or
paper_figures/*.png.
"""
from __future__ import annotations

import json
import math
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from agents.config import config_from_dict
from benchmark.evaluate import COLUMNS
from benchmark.stats import bootstrap_mean_ci, wilson_ci
from paper_figures.__main__ import main
from paper_figures.experiments import REPO, RegistryError, file_sha256, load_registry
from paper_figures.thresholds import Z, wilson_lower

UAVS = (2, 3, 4, 5, 6)
ANNEAL_RTN = "results/checkpoints/cpu_anneal/s0/agent.pt"
RTN = ANNEAL_RTN  # Table 2's RTN-Explorer: the headline's seed-0 agent


def synthetic(policy, *, explore, ret, n=20, uavs=UAVS, variant="", penalty="shortest_path", difficulty="1,1",
              sha="", seed=0, rng_seed=0, action_selection=None):
    """A per-episode table (benchmark.evaluate.COLUMNS) with exploration ~ explore and return ~ ret."""
    rng = np.random.default_rng(rng_seed)
    rows = []
    for k in uavs:
        for ep in range(n):
            returned = int(rng.binomial(k, ret))
            rows.append({"policy": policy, "variant": variant, "penalty": penalty, "difficulty": difficulty,
                         "world": "paper", "uavs": k, "seed": seed, "episode": ep,
                         "exploration_rate": float(np.clip(explore + rng.normal(0, 0.03), 0, 1)),
                         "coverage_all": 0.9, "returned": returned, "launched": k, "crashed": k - returned,
                         "steps": 400, "safety_interventions": 0, "energy_left_at_landing": 10.0,
                         "penalty_paid": 0.0, "checkpoint_sha256": sha,
                         "action_selection": ("greedy" if sha else "") if action_selection is None else action_selection})
    return pd.DataFrame(rows)[list(COLUMNS)]


def write_episodes(results: Path, experiment: str, entry: str, df: pd.DataFrame) -> Path:
    path = results / experiment / "episodes" / f"{entry}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(path, index=False)
    return path


def fake_checkpoint(results: Path, rel: str, preset="cpu", budget=250_000) -> str:
    path = results / rel[len("results/"):]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not a real checkpoint: stage 2 only hashes it " + rel.encode())
    (path.parent / "run.json").write_text(json.dumps({"train": {"preset": preset, "total_gradient_steps": budget}}))
    return file_sha256(path)


def table2_inputs(results: Path) -> dict[str, pd.DataFrame]:
    sha = fake_checkpoint(results, RTN)
    frames = {"global_local+centering": synthetic("rtn", explore=0.95, ret=0.9, variant="global_local+centering",
                                                  sha=sha, rng_seed=1),
              "frontier": synthetic("frontier", explore=0.99, ret=1.0, rng_seed=2),
              "random": synthetic("random", explore=0.1, ret=0.8, rng_seed=3)}
    for name, df in frames.items():
        write_episodes(results, "table2", name, df)
    return frames


def read_summary(results: Path, experiment: str) -> pd.DataFrame:
    return pd.read_csv(results / experiment / "summary.csv", dtype={"difficulty": str})


# ------------------------------------------------------------------------------------------------


def test_registry_matches_the_paper():
    reg = load_registry()
    assert list(reg) == ["table2", "fig3", "fig4", "fig5", "headline", "headline_scratch", "headline_cpu_al",
                         "fig3_tight", "fig4_tight"]
    # ours: Fig. 3 and Fig. 4 where energy binds, the same entries and claims without the paper's cells;
    # Fig. 3's twin adds the agent trained there (and return on half energy around it) before the baselines,
    # Fig. 4's the agents trained there with the shortest-path and the constant penalty
    tight_agents = {"rtn_tight": "tight", "half_energy_return_tight": "tight", "shortest_path_tight": "tight",
                    "constant_tight": "tight_constant"}
    for name, own in (("fig3", ["rtn_tight", "half_energy_return_tight"]),
                      ("fig4", ["shortest_path_tight", "constant_tight"])):
        tight = reg[f"{name}_tight"]
        assert (tight.world, tight.like, tight.figure, tight.claims) == ("tight", name, f"{name}_tight", reg[name].claims)
        kept = [e for e in tight.entries if e.name.split("@")[0] not in own]
        assert [replace(e, experiment=name, paper=None) for e in kept] == [replace(e, paper=None) for e in reg[name].entries]
        assert all(e.paper is None for e in tight.entries)
        added = [e for e in tight.entries if e.name.split("@")[0] in own]
        assert len(added) == 2 * len(own) and all(e.trained_world == "tight" for e in added)
        assert all(e.checkpoint == f"results/checkpoints/cpu_anneal/energy/{tight_agents[e.name.split('@')[0]]}/agent.pt"
                   for e in added)
        assert [e.is_baseline for e in tight.entries][-2:] == [True, True]
    assert [e.penalty for e in reg["fig4_tight"].entries if e.name in ("shortest_path_tight", "constant_tight")] == [
        "shortest_path", "constant"]
    t2 = reg["table2"]
    # the headline: the three training seeds of `make headline`, tabulated from the sweep's evaluation,
    # beside the paper's Table 2 row of RTN-Explorer
    head = reg["headline"]
    assert (head.sweep, head.paper_experiment, head.episodes) == ("results/cpu_anneal/episodes.csv", "table2", 200)
    assert [(e.name, e.checkpoint) for e in head.entries if e.action_selection == "greedy"] == [
        (f"s{n}", f"results/checkpoints/cpu_anneal/s{n}/agent.pt") for n in (0, 1, 2)]
    assert all(e.variant == "global_local+centering" and e.paper == "global_local+centering" and
               e.train_target == "headline" for e in head.entries if e.needs_checkpoint)
    # the same recipe with every seed trained from the first gradient step (make headline HEADLINE_FROM=scratch)
    scratch = reg["headline_scratch"]
    assert (scratch.sweep, scratch.paper_experiment, scratch.episodes) == (
        "results/cpu_anneal_scratch/episodes.csv", "table2", 200)
    assert [(e.name, e.checkpoint) for e in scratch.entries if e.action_selection == "greedy"] == [
        (f"s{n}", f"results/checkpoints/cpu_anneal_scratch/s{n}/agent.pt") for n in (1, 2, 3)]
    assert all(e.variant == "global_local+centering" and e.train_target == "headline HEADLINE_FROM=scratch"
               for e in scratch.entries if e.needs_checkpoint)
    assert [e.name for e in scratch.entries if not e.needs_checkpoint] == ["frontier", "random"]
    # every learned entry twice: greedy under its own name, the paper's Eq. 28 soft-max as name@softmax0.1
    for exp in reg.values():
        learned = [e for e in exp.entries if e.needs_checkpoint]
        greedy = [e for e in learned if e.action_selection == "greedy"]
        assert [e.name for e in learned if e.action_selection == "softmax:0.1"] == [
            e.name + "@softmax0.1" for e in greedy] and len(learned) == 2 * len(greedy)
        for e in greedy:
            twin = exp.entry(e.name + "@softmax0.1")
            assert (twin.checkpoint, twin.variant, twin.penalty, twin.difficulty) == (
                e.checkpoint, e.variant, e.penalty, e.difficulty)
        assert all(e.action_selection == "" for e in exp.entries if not e.needs_checkpoint)
    rtn = [e for e in t2.entries if e.policy == "rtn" and e.paper  # the paper's rows (ours beside them have none)
           and e.action_selection == "greedy"]
    assert [e.variant for e in rtn] == ["none", "global_local", "centering", "global_local+centering"]
    ours = [e for e in t2.entries if e.policy == "rtn" and not e.paper and e.action_selection == "greedy"]
    assert [e.name for e in ours] == ["no_action_mask"]
    # continued with its own action set (agents.run.continuation_config keeps the published action_mask)
    unmasked = json.loads((REPO / ours[0].train["continue_from"] / "run.json").read_text())["train"]
    assert config_from_dict(unmasked).action_mask is False  # a config older than the field reads as off
    # the centering-only network's budget is matched by wall-clock (~8.5x the cost per step, bench), and says so
    centering = t2.entry("centering")
    assert centering.train["set"][0] == "total_gradient_steps=20000" and "wall-clock" in centering.note
    assert all(e.penalty == "shortest_path" and e.difficulty == (1, 1) and e.paper == e.variant for e in rtn)
    for exp in reg.values():
        assert {"frontier", "random"} <= {e.policy for e in exp.entries}, exp.name
        assert exp.uavs == UAVS
    # fig3 compares the headline's seed-0 agent (cpu_anneal) with return-on-half-energy around it, and
    # fig4's shortest path and fig5's [1,1] (and its transfer entries) are that agent
    assert reg["fig3"].entry("rtn").checkpoint == ANNEAL_RTN == reg["headline"].entry("s0").checkpoint
    assert t2.entry("global_local+centering").checkpoint == ANNEAL_RTN
    her = reg["fig3"].entry("half_energy_return")
    assert her.policy == "half_energy_return" and her.inner == "rtn" and her.checkpoint == ANNEAL_RTN
    assert reg["fig4"].entry("shortest_path").checkpoint == ANNEAL_RTN
    assert reg["fig5"].entry("d1_1").checkpoint == ANNEAL_RTN
    # Table 2's other ablations (but `centering`, whose budget is matched by wall-clock), fig4's other
    # penalties and fig5's other difficulties: their `cpu` agents continued with cpu_anneal's last steps
    for exp, names in (("table2", ("none", "global_local", "no_action_mask")),
                       ("fig4", ("constant", "euclidean", "manhattan")), ("fig5", ("d1_2", "d2_1", "d2_2"))):
        for name in names:
            e = reg[exp].entry(name)
            assert (e.checkpoint, e.train_target, e.train["preset"], e.train["continue_from"]) == (
                f"results/checkpoints/cpu_anneal/{exp}/{name}/agent.pt", f"train-{exp}-anneal", "cpu_anneal",
                f"results/checkpoints/{exp}/{name}")
    assert {e.penalty for e in reg["fig4"].entries if e.policy == "rtn"} == {"shortest_path", "constant", "euclidean",
                                                                             "manhattan"}
    trained = [e for e in reg["fig5"].entries if e.policy == "rtn" and not e.is_transfer and e.action_selection == "greedy"]
    assert sorted(e.difficulty for e in trained) == [(1, 1), (1, 2), (2, 1), (2, 2)]
    # ours beside Fig. 5: the [1,1] agent evaluated at the three other difficulties
    transfer = [e for e in reg["fig5"].entries if e.is_transfer and e.action_selection == "greedy"]
    assert sorted(e.difficulty for e in transfer) == [(1, 2), (2, 1), (2, 2)]
    assert all(e.checkpoint == ANNEAL_RTN and e.training_difficulty == (1, 1) and not e.train for e in transfer)
    # every claim names an existing reported.csv row
    reported = pd.read_csv(REPO / "results" / "paper" / "reported.csv", dtype=str)
    for exp in reg.values():
        for c in exp.claims:
            e, v, m = c["reported"]
            assert ((reported.experiment == e) & (reported.variant == v) & (reported.metric == m)
                    & (reported.uavs == "all")).sum() == 1, c


def test_stage2_numbers_markdown_and_missing(tmp_path):
    results = tmp_path / "results"
    frames = table2_inputs(results)
    assert main(["report", "table2", "--results", str(results), "--figures", str(tmp_path / "fig")]) == 0
    s = read_summary(results, "table2")
    rtn = frames["global_local+centering"]
    for n in UAVS:
        part = rtn[rtn.uavs == n]
        row = s[(s.entry == "global_local+centering") & (s.uavs == n) & (s.metric == "exploration_rate")].iloc[0]
        mean, lo, hi = bootstrap_mean_ci(part.exploration_rate.to_numpy())
        assert row.value == pytest.approx(100 * part.exploration_rate.mean(), abs=1e-5)
        assert (row.ci_lo, row.ci_hi) == (pytest.approx(100 * lo, abs=1e-5), pytest.approx(100 * hi, abs=1e-5))
        assert row.n == 20 and row.sd == pytest.approx(100 * part.exploration_rate.std(ddof=1), abs=1e-5)
        row = s[(s.entry == "global_local+centering") & (s.uavs == n) & (s.metric == "return_rate")].iloc[0]
        pooled = part.returned.sum() / part.launched.sum()  # pooled over UAVs, not a mean of per-episode rates
        rate, rlo, rhi = wilson_ci(part.returned.sum(), part.launched.sum())
        assert row.value == pytest.approx(100 * pooled, abs=1e-5)
        assert (row.ci_lo, row.ci_hi) == (pytest.approx(100 * rlo, abs=1e-5), pytest.approx(100 * rhi, abs=1e-5))
        assert row.trials == 20 * n and row.successes == part.returned.sum()
    paper = {2: 92.85, 3: 96.00, 4: 97.67, 5: 98.40, 6: 98.84}
    ex = s[(s.entry == "global_local+centering") & (s.metric == "exploration_rate")].set_index("uavs")
    for n, pv in paper.items():
        assert ex.loc[n, "paper_value"] == pytest.approx(pv)
        assert ex.loc[n, "diff_points"] == pytest.approx(ex.loc[n, "value"] - pv, abs=1e-5)
    assert set(ex["preset"]) == {"cpu"} and set(ex["budget"]) == {250000}
    assert set(ex["checkpoint_sha256"]) == {file_sha256(results / RTN[len("results/"):])}
    none = s[s.entry == "none"]
    assert set(none.status) == {"not trained yet"} and none.value.isna().all()
    assert none[(none.metric == "return_rate") & (none.uavs == 3)].paper_value.iloc[0] == pytest.approx(0.10)
    assert set(s[s.policy.isin(["frontier", "random"])].preset) == {"baseline"}

    md = (results / "table2" / "table2.md").read_text()
    v2 = ex.loc[2, "value"]
    assert f"{v2:.2f} [{ex.loc[2, 'ci_lo']:.2f}, {ex.loc[2, 'ci_hi']:.2f}]" in md
    assert "92.85" in md and "93.10" in md and "86.25" in md  # the paper's values, trained or not
    assert f"{v2 - 92.85:+.2f}" in md  # the difference in points
    assert "**not trained yet**: no checkpoint at `results/checkpoints/cpu_anneal/table2/none/agent.pt`; train it " \
           "with `make train-table2-anneal`" in md
    assert "preset `cpu`, budget 250,000 gradient steps" in md
    assert "wall-clock, not by gradient steps" in md  # the centering entry's note, trained or not
    assert "Frontier (baseline)" in md and "Random (baseline)" in md and "baseline (no training)" in md
    assert (tmp_path / "fig" / "table2.png").stat().st_size > 10_000
    assert (tmp_path / "fig" / "table2.pdf").read_bytes().startswith(b"%PDF")


def test_stage2_outputs_are_byte_identical(tmp_path):
    outs = []
    for k in range(2):
        results = tmp_path / f"r{k}"
        table2_inputs(results)
        write_episodes(results, "fig4", "frontier", synthetic("frontier", explore=0.99, ret=1.0, rng_seed=2))
        for exp in ("table2", "fig4"):
            assert main(["report", exp, "--results", str(results), "--figures", str(results / "figs")]) == 0
        outs.append(results)
    files = ["table2/summary.csv", "table2/table2.md", "figs/table2.png", "figs/table2.pdf",
             "fig4/summary.csv", "fig4/fig4.md", "figs/fig4.png", "figs/fig4.pdf"]
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f
    pdf = (outs[0] / "figs/table2.pdf").read_bytes()
    assert b"CreationDate" not in pdf and b"ModDate" not in pdf
    assert b"Software" not in (outs[0] / "figs/table2.png").read_bytes()[:4096]


def test_a_derived_experiment_takes_its_base_and_refuses_what_it_cannot_mean(tmp_path):
    base = {"entries": [{"name": "a", "policy": "rtn", "variant": "none", "penalty": "shortest_path",
                         "difficulty": [1, 1], "paper": "none", "checkpoint": "results/a.pt"},
                        {"name": "frontier", "policy": "frontier", "penalty": "shortest_path", "difficulty": [1, 1]},
                        {"name": "random", "policy": "random", "penalty": "shortest_path", "difficulty": [1, 1]}],
            "episodes": 7, "uavs": [2, 3], "figure": "fig3"}
    for derived, needle in [({"like": "b", "world": "tight"}, None),
                            ({"like": "nope"}, "like='nope' must name an experiment"),
                            ({"like": "b", "entries": []}, "cannot list its own"),
                            ({"like": "b", "more_entries": {"name": "x"}}, "more_entries must be a list"),
                            ({"like": "b", "more_entries": [{"name": "t", "policy": "rtn", "penalty": "shortest_path",
                                                             "difficulty": [1, 1], "checkpoint": "results/t.pt",
                                                             "trained_world": "nowhere"}]},
                             "trained_world 'nowhere'; allowed: paper, tight")]:
        path = tmp_path / "registry.json"
        path.write_text(json.dumps({"experiments": {"b": base, "d": derived}}))
        if needle:
            with pytest.raises(RegistryError, match=needle):
                load_registry(path)
            continue
        d = load_registry(path)["d"]
        assert (d.world, d.episodes, d.uavs, d.like, d.figure) == ("tight", 7, (2, 3), "b", "d")
        assert d.entry("a").paper is None and d.entry("a").checkpoint == "results/a.pt"
    # more_entries: the base's entries, then an agent of the derived experiment's own (trained in its world)
    tight_agent = {"name": "t", "policy": "rtn", "variant": "global_local+centering", "penalty": "shortest_path",
                   "difficulty": [1, 1], "checkpoint": "results/t.pt", "trained_world": "tight"}
    path.write_text(json.dumps({"experiments": {"b": base, "d": {"like": "b", "world": "tight",
                                                                 "more_entries": [tight_agent]}}}))
    d = load_registry(path)["d"]
    assert [e.name for e in d.entries] == ["a", "a@softmax0.1", "t", "t@softmax0.1", "frontier", "random"]
    assert d.entry("t").trained_world == "tight" and d.entry("a").trained_world == "paper"
    from paper_figures.experiments import _check_trained_for
    info = {"variant": "global_local+centering", "penalty": "shortest_path", "difficulty": [1, 1], "world": "paper"}
    assert "trained in world 'paper' (registry: 'tight')" in _check_trained_for(d.entry("t"), info)
    assert _check_trained_for(d.entry("t"), {**info, "world": "tight"}) is None
    assert _check_trained_for(d.entry("a"), {**info, "variant": "none"}) is None


def _sweep_registry(tmp_path: Path, results: Path) -> Path:
    """A registry of one experiment whose learned entry comes from the sweep table results/sw/episodes.csv."""
    reg = {"experiments": {"head": {
        "sweep": "results/sw/episodes.csv", "paper_experiment": "table2", "episodes": 3, "uavs": [2, 3],
        "action_selections": ["greedy"],
        "entries": [{"name": "s0", "policy": "rtn", "variant": "global_local+centering", "penalty": "shortest_path",
                     "difficulty": [1, 1], "paper": "global_local+centering", "checkpoint": "results/ck/s0/agent.pt"},
                    {"name": "frontier", "policy": "frontier", "penalty": "shortest_path", "difficulty": [1, 1]},
                    {"name": "random", "policy": "random", "penalty": "shortest_path", "difficulty": [1, 1]}]}}}
    path = tmp_path / "registry.json"
    path.write_text(json.dumps(reg))
    return path


def _sweep_episodes(results: Path, sha: str, episodes: int) -> pd.DataFrame:
    """A sweep's episodes.csv (suite.sweep's CELL_COLUMNS, then COLUMNS with seed as eval_seed): the
    entry's rows for two action selections and another checkpoint's, shuffled."""
    from suite.sweep import CELL_COLUMNS
    parts = []
    for k, (s, sel) in enumerate([(sha, "greedy"), (sha, "softmax:0.1"), ("f" * 64, "greedy")]):
        df = synthetic("rtn", explore=0.9, ret=0.8, n=episodes, uavs=(2, 3), variant="global_local+centering",
                       sha=s, rng_seed=10 + k, action_selection=sel)
        df = df.rename(columns={"seed": "eval_seed"})
        df.insert(0, "cell", f"cell{k}")
        for c, v in (("preset", "cpu_anneal"), ("train_seed", k), ("gradient_steps", 220000)):
            df.insert(1, c, v)
        parts.append(df)
    out = pd.concat(parts, ignore_index=True).sample(frac=1.0, random_state=0)
    cols = list(CELL_COLUMNS) + [c for c in out.columns if c not in CELL_COLUMNS]
    path = results / "sw" / "episodes.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    out[cols].to_csv(path, index=False)
    return parts[0]


def test_stage1_takes_a_learned_entry_from_its_sweep(tmp_path):
    results = tmp_path / "results"
    sha = fake_checkpoint(results, "results/ck/s0/agent.pt", preset="cpu_anneal", budget=220000)
    own = _sweep_episodes(results, sha, episodes=3)
    registry = _sweep_registry(tmp_path, results)
    args = ["--results", str(results), "--registry", str(registry)]
    assert main(["evaluate", "head", "--policies", "rtn", *args]) == 0
    got = pd.read_csv(results / "head" / "episodes" / "s0.csv", dtype={"difficulty": str}, keep_default_na=False)
    want = own.drop(columns=["cell", "preset", "train_seed", "gradient_steps"]).rename(columns={"eval_seed": "seed"})
    assert got.to_csv(index=False) == want[list(COLUMNS)].to_csv(index=False)  # its own rows, in order
    meta = json.loads((results / "head" / "episodes" / "s0.meta.json").read_text())
    assert meta["reused_from"] == "results/sw/episodes.csv" and meta["key"]["checkpoint_sha256"] == sha
    assert meta["policy_info"]["evaluated_by"] == "sweep" and meta["policy_info"]["gradient_steps"] == 220000
    assert main(["report", "head", "--no-figures", *args]) == 0
    s = read_summary(results, "head")
    row = s[(s.entry == "s0") & (s.uavs == 2) & (s.metric == "exploration_rate")].iloc[0]
    assert row.status == "ok" and row.paper_value == pytest.approx(92.85)  # Table 2's RTN-Explorer row
    assert row.value == pytest.approx(100 * want[want.uavs == 2].exploration_rate.mean(), abs=1e-5)


def test_stage1_evaluates_what_its_sweep_lacks(tmp_path):
    """A sweep with fewer episodes than the experiment stands in for nothing: the entry is evaluated
    (here: a fake checkpoint, so it fails and is listed, never filled with the sweep's partial rows)."""
    results = tmp_path / "results"
    sha = fake_checkpoint(results, "results/ck/s0/agent.pt")
    _sweep_episodes(results, sha, episodes=2)
    registry = _sweep_registry(tmp_path, results)
    main(["evaluate", "head", "--policies", "rtn", "--results", str(results), "--registry", str(registry)])
    assert not (results / "head" / "episodes" / "s0.csv").exists()
    missing = json.loads((results / "head" / "missing.json").read_text())["missing"]
    assert [(m["entry"], m["reason"]) for m in missing] == [("s0", "wrong checkpoint")]


def test_stale_checkpoint_is_not_shown(tmp_path):
    results = tmp_path / "results"
    table2_inputs(results)
    ckpt = results / RTN[len("results/"):]
    ckpt.write_bytes(b"retrained since the evaluation")
    assert main(["report", "table2", "--results", str(results), "--no-figures"]) == 0
    s = read_summary(results, "table2")
    rows = s[s.entry == "global_local+centering"]
    assert set(rows.status) == {"stale"} and rows.value.isna().all()
    assert "changed since its evaluation" in (results / "table2" / "table2.md").read_text()


def test_text_claims(tmp_path):
    results = tmp_path / "results"
    fig4 = load_registry()["fig4"]
    cells = {name: (fig4.entry(name).checkpoint, None, ret)
             for name, ret in (("shortest_path", 0.95), ("constant", 0.05), ("euclidean", 0.70), ("manhattan", 0.90))}
    frames = {}
    for k, (name, (rel, sha, ret)) in enumerate(cells.items()):
        sha = sha or fake_checkpoint(results, rel)
        frames[name] = synthetic("rtn", explore=0.9, ret=ret, penalty=name, variant="global_local+centering", sha=sha,
                                 n=200, rng_seed=10 + k)
        write_episodes(results, "fig4", name, frames[name])
    assert main(["report", "fig4", "--results", str(results), "--figures", str(tmp_path / "fig")]) == 0
    md = (results / "fig4" / "fig4.md").read_text()
    s = read_summary(results, "fig4")
    ret = s[s.metric == "return_rate"].set_index(["entry", "uavs"])
    worst = max(UAVS, key=lambda n: ret.loc[("constant", n), "value"])
    v, lo, hi = (ret.loc[("constant", worst), c] for c in ("value", "ci_lo", "ci_hi"))
    assert (f"paper: Constant < 11.88 % (the constant penalty yields a return rate below 11.88 % at every UAV "
            f"count); ours: {v:.2f} % [{lo:.2f}, {hi:.2f}] (max over UAV counts, at {worst} UAVs) -> **holds**") in md
    assert "paper: Manhattan < 60 %" in md and "-> **does not hold**" in md  # ours is ~90 %
    # the gap claim: shortest path - euclidean >= 7.67 points (ours ~25 points, far above)
    gaps = {n: ret.loc[("shortest_path", n), "value"] - ret.loc[("euclidean", n), "value"] for n in UAVS}
    n_min = min(gaps, key=gaps.get)
    assert f"{gaps[n_min]:.2f} points" in md and "7.67 points" in md
    assert md.count("-> **holds**") == 2
    # the paper's Fig. 4 constant values (2 and 3 UAVs) beside ours, with the difference
    assert ret.loc[("constant", 2), "paper_value"] == 0.0 and ret.loc[("constant", 3), "paper_value"] == 0.41
    assert f"{ret.loc[('constant', 3), 'value'] - 0.41:+.2f}" in md


def test_thresholds_derive_rule(tmp_path):
    results = tmp_path / "results"
    table2_inputs(results)
    assert main(["report", "table2", "--results", str(results), "--no-figures"]) == 0
    assert main(["thresholds", "derive", "--results", str(results), "--episodes", "5"]) == 0
    th = pd.read_csv(results / "thresholds.csv", dtype={"difficulty": str})
    assert set(th.policy) == {"rtn", "frontier"}  # random gets none by default
    s = read_summary(results, "table2").set_index(["entry", "uavs", "metric"])
    row = th[(th.entry == "global_local+centering") & (th.uavs == 4) & (th.metric == "exploration_rate")].iloc[0]
    cell = s.loc[("global_local+centering", 4, "exploration_rate")]
    rule = max(0.0, math.floor((cell.ci_lo - Z * cell.sd / math.sqrt(5)) * 100 + 1e-9) / 100)
    assert row.threshold == pytest.approx(min(rule, math.floor(row.check_set_value * 100 + 1e-9) / 100))
    assert row.derived_from == "results/table2/summary.csv (N=20)" and row.n_ci == 5
    row = th[(th.entry == "global_local+centering") & (th.uavs == 4) & (th.metric == "return_rate")].iloc[0]
    cell = s.loc[("global_local+centering", 4, "return_rate")]
    p = cell.value / 100
    margin = 100 * (p - wilson_lower(p, 5 * 4))
    assert row.margin == pytest.approx(margin, abs=1e-5)
    assert row.threshold <= cell.ci_lo - margin + 1e-9
    assert wilson_lower(0.5, 100) == pytest.approx(wilson_ci(50, 100)[1])


def test_thresholds_are_never_zero(tmp_path, capsys):
    """A cell whose rule gives 0 (an agent that never returns) gets no row: it could not fail."""
    results = tmp_path / "results"
    table2_inputs(results)
    sha = fake_checkpoint(results, load_registry()["table2"].entry("no_action_mask").checkpoint)
    write_episodes(results, "table2", "no_action_mask",
                   synthetic("rtn", explore=0.95, ret=0.0, variant="global_local+centering", sha=sha, rng_seed=4))
    assert main(["report", "table2", "--results", str(results), "--no-figures"]) == 0
    assert main(["thresholds", "derive", "--results", str(results), "--episodes", "5"]) == 0
    th = pd.read_csv(results / "thresholds.csv", dtype={"difficulty": str})
    mask = th[th.entry == "no_action_mask"]
    assert set(mask.metric) == {"exploration_rate"} and len(mask) == len(UAVS)
    assert (th.threshold > 0).all()
    assert "no threshold for 5 cell(s) whose rule gives 0" in capsys.readouterr().err


def test_stage1_smoke_and_thresholds_check(tmp_path, capsys):
    results = tmp_path / "results"
    args = ["--results", str(results)]
    assert main(["evaluate", "table2", "--episodes", "2", "--uavs", "2", "3", "--record", *args]) == 0
    err = capsys.readouterr().err
    assert sorted(p.name for p in (results / "table2" / "recordings").iterdir()) == [
        "frontier_uavs2.mcap", "frontier_uavs3.mcap", "random_uavs2.mcap", "random_uavs3.mcap"]
    assert "no checkpoint at" in err and "train it with make train-table2" in err
    missing = json.loads((results / "table2" / "missing.json").read_text())["missing"]
    agents = ["none", "global_local", "centering", "global_local+centering", "no_action_mask"]
    assert [m["entry"] for m in missing] == [n for a in agents for n in (a, a + "@softmax0.1")]
    ep = results / "table2" / "episodes"
    assert sorted(p.name for p in ep.glob("*.csv")) == ["frontier.csv", "random.csv"]
    df = pd.read_csv(ep / "frontier.csv")
    assert list(df.columns) == list(COLUMNS) and len(df) == 4 and sorted(set(df.uavs)) == [2, 3]
    # fig3's baselines are the same evaluation: copied, byte for byte
    assert main(["evaluate", "fig3", "--episodes", "2", "--uavs", "2", "3", "--policies", "frontier", *args]) == 0
    assert (results / "fig3/episodes/frontier.csv").read_bytes() == (ep / "frontier.csv").read_bytes()

    assert main(["report", "table2", *args, "--no-figures"]) == 0
    md = (results / "table2" / "table2.md").read_text()
    assert md.count("**not trained yet**") == 10  # the four variants and ours without the action mask, x 2 selections
    assert main(["thresholds", "derive", "--episodes", "2", "--experiments", "table2", *args]) == 0
    capsys.readouterr()
    # the unchanged policy on the check's episodes meets its thresholds ...
    assert main(["thresholds", "check", *args]) == 0
    assert "all 4 rows met their thresholds" in capsys.readouterr().out
    assert main(["thresholds", "check", "--jobs", "0", *args]) == 2
    assert "--jobs=0 must be >= 1" in capsys.readouterr().err
    # ... a degraded one does not: random judged against the frontier's thresholds
    assert main(["thresholds", "check", "--policy", "random", "--judge-as", "frontier", *args]) == 1
    out = capsys.readouterr().out
    assert "FAILED:" in out and "FAIL" in out.split("FAILED:")[1] and "exploration_rate" in out.split("FAILED:")[1]
    # margins depend on n_ci: another --episodes is refused
    assert main(["thresholds", "check", "--episodes", "3", *args]) == 2
    # a row whose checkpoint is gone cannot be checked, and that fails the check too
    th = pd.read_csv(results / "thresholds.csv", dtype=str, keep_default_na=False)
    lost = th.iloc[[0]].copy()
    lost["policy"], lost["entry"], lost["checkpoint"] = "rtn", "global_local+centering", RTN
    pd.concat([th, lost]).to_csv(results / "thresholds.csv", index=False)
    capsys.readouterr()
    assert main(["thresholds", "check", *args]) == 1
    out = capsys.readouterr().out
    assert "skipped table2/global_local+centering: no checkpoint" in out and "could not be checked" in out


def test_thresholds_check_in_workers_gives_the_same_tables():
    """--jobs 2 splits a learned entry's UAV counts over worker processes; the tables equal the in-order ones."""
    from paper_figures.thresholds import _evaluate_jobs
    exp = load_registry()["table2"]
    rtn = next(e for e in exp.entries if e.name == "global_local+centering")
    frontier = next(e for e in exp.entries if e.policy == "frontier")
    jobs = [{"entry": e, "world": exp.world, "uavs": {2, 3}} for e in (rtn, frontier)]
    kw = dict(n_ci=1, device="cpu", progress=False, threads=1)
    in_order = _evaluate_jobs(jobs, [0], REPO / "results", workers=1, **kw)
    in_workers = _evaluate_jobs(jobs, [0], REPO / "results", workers=2, **kw)
    assert sorted(in_order) == sorted(in_workers) == [(0, 0), (1, 0)]
    for k in in_order:
        assert list(in_order[k]["uavs"]) == [2, 3]
        pd.testing.assert_frame_equal(in_order[k], in_workers[k])


@pytest.mark.parametrize("argv,needle", [
    (["--uavs", "9"], "--uavs: [9] not allowed"), (["--seed", "-1"], "--seed=-1 must be >= 0"),
    (["--batch-size", "0"], "--batch-size=0 must be >= 1"), (["--device", "tpu"], "allowed values: auto"),
    (["--threads", "-3"], "--threads=-3 must be >= 0"), (["--episodes", "0"], "--episodes=0 must be >= 1"),
])
def test_evaluate_typo_fails_before_any_entry_and_records_nothing(tmp_path, capsys, argv, needle):
    results = tmp_path / "results"
    assert main(["evaluate", "table2", "--policies", "random", *argv, "--results", str(results)]) == 2
    assert needle in capsys.readouterr().err
    assert not (results / "table2" / "missing.json").exists()  # never listed as a wrong checkpoint


def test_thresholds_check_names_a_bad_device(tmp_path, capsys):
    assert main(["thresholds", "check", "--device", "tpu", "--results", str(tmp_path)]) == 2
    assert "--device='tpu'" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_makefile_trains_every_registry_agent(tmp_path):
    stamp = tmp_path / "stamp"
    stamp.touch()
    top = tmp_path / "Makefile"
    top.write_text(f"PYTHON := .venv/bin/python\nSTAMP := {stamp}\ninclude {REPO / 'mk' / 'reproduce.mk'}\n")
    reg = load_registry()
    by_target = {}
    for exp in reg.values():
        base = {e.name for e in reg[exp.like].entries} if exp.like else set()
        for e in exp.entries:
            if e.name in base:  # a derived experiment's are its base's; its more_entries are its own
                continue
            if e.needs_checkpoint and e.action_selection == "greedy":  # its soft-max twin shares the checkpoint
                by_target.setdefault(e.train_target, []).append(e)
    assert set(by_target) <= {"headline", "headline HEADLINE_FROM=scratch",
                              "headline HEADLINE_PRESET=cpu_al HEADLINE_FROM=scratch", "train-table2", "train-fig4", "train-fig5", "train-table2-anneal",
                              "train-fig4-anneal", "train-fig5-anneal", "train-fig-energy-anneal",
                              "train-fig-energy-constant"}
    for target in ("train-table2", "train-fig4", "train-fig5", "train-table2-anneal", "train-fig4-anneal",
                   "train-fig5-anneal", "train-fig-energy-anneal", "train-fig-energy-constant"):
        dry = subprocess.run(["make", "-n", "-f", str(top), "-C", str(tmp_path), target, "RESULTS=results"],
                             capture_output=True, text=True, check=True).stdout
        for e in by_target.get(target, []):
            continued = "continue_from" in (e.train or {})
            # the two largest networks in bf16; a continuation is published in fp32
            dtype = "bf16" if e.name in ("centering", "none") and not continued else "fp32"
            folder = e.checkpoint.rsplit("/", 1)[0]  # results/checkpoints/[<preset>/]<experiment>/<entry>
            run = "runs/" + folder[len("results/checkpoints/"):]
            assert f"agents.checkpoint publish {run} {folder} --dtype {dtype}" in dry, (target, e.name)
            if continued:  # another preset's recipe on a published agent (agents.run.continuation_config)
                cmd = (f"--preset {e.train['preset']} --continue-from {e.train['continue_from']} --threads 1 "
                       f"--out {run} --resume-if-started")
                assert any(" ".join(line.split()).endswith(cmd) for line in dry.replace("\\\n", " ").splitlines()), (
                    target, e.name)
            elif e.train:  # the entry that owns the checkpoint: trained with its registry arguments
                d = " ".join(map(str, e.train["difficulty"]))
                extra = "".join(f" --{k} {e.train[k]}" for k in ("world", "seed") if k in e.train)
                sets = "".join(f" --set {kv}" for kv in e.train.get("set", []))
                cmd = (f"--preset {e.train.get('preset', 'cpu')} --variant {e.train['variant']} "
                       f"--penalty {e.train['penalty']} --difficulty {d} --out {run} --resume-if-started{extra}{sets}")
                # the whole command, no more: trained, resumed or left as it is by agents.run.train_cell
                assert any(" ".join(line.split()).endswith(cmd) for line in dry.replace("\\\n", " ").splitlines()), (
                    target, e.name)
    dry = subprocess.run(["make", "-n", "-f", str(top), "-C", str(tmp_path), "table2", "EPISODES=7", "RECORD=1"],
                         capture_output=True, text=True, check=True).stdout
    want = "paper_figures evaluate --episodes 7 --seed 0 --threads 1 --jobs 2 --results results --progress --record table2"
    assert want in " ".join(dry.split()), dry
    assert "--reuse" not in dry and "--reuse" in subprocess.run(
        ["make", "-n", "-f", str(top), "-C", str(tmp_path), "table2", "REUSE=1"], capture_output=True, text=True,
        check=True).stdout
    assert "paper_figures report table2 --results results" in dry


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_make_headline_continues_or_trains_from_scratch(tmp_path):
    """`make headline` continues the Table 2 agent (seeds 0 1 2, results/cpu_anneal/, experiment `headline`);
    HEADLINE_FROM=scratch trains every seed from the first step (seeds 1 2 3, results/cpu_anneal_scratch/,
    experiment `headline_scratch`); any other value stops make, naming the allowed ones."""
    stamp = tmp_path / "stamp"
    stamp.touch()
    top = tmp_path / "Makefile"
    top.write_text(f"PYTHON := .venv/bin/python\nSTAMP := {stamp}\ninclude {REPO / 'mk' / 'reproduce.mk'}\n")

    def dry(*extra):
        res = subprocess.run(["make", "-n", "-f", str(top), "-C", str(tmp_path), "headline", *extra],
                             capture_output=True, text=True)
        return res.returncode, " ".join(res.stdout.replace("\\\n", " ").split()), res.stderr

    rc, out, _ = dry()
    assert rc == 0
    assert ("--continue-from results/checkpoints/table2/global_local+centering --variants global_local+centering "
            "--penalties shortest_path --difficulties 1,1 --seeds 0 1 2") in out
    assert "--out runs/sweep_cpu_anneal_continued" in out and "results/checkpoints/cpu_anneal/s$s " in out
    assert "paper_figures evaluate headline " in out and "paper_figures report headline " in out
    rc, out, _ = dry("HEADLINE_FROM=scratch")
    assert rc == 0 and "--continue-from" not in out
    assert "--preset cpu_anneal --variants global_local+centering --penalties shortest_path --difficulties 1,1 " \
           "--seeds 1 2 3" in out
    assert "--out runs/sweep_cpu_anneal_scratch" in out and "results/checkpoints/cpu_anneal_scratch/s$s " in out
    assert "--out results/cpu_anneal_scratch/failures/s{}" in out
    assert "paper_figures evaluate headline_scratch " in out and "paper_figures report headline_scratch " in out
    # the cpu_al recipe from scratch: its own folders and the registry's headline_cpu_al experiment
    rc, out, _ = dry("HEADLINE_PRESET=cpu_al", "HEADLINE_FROM=scratch")
    assert rc == 0 and "--continue-from" not in out and "--preset cpu_al --variants" in out
    assert "--out runs/sweep_cpu_al_scratch" in out and "results/checkpoints/cpu_al_scratch/s$s " in out
    assert "paper_figures evaluate headline_cpu_al " in out and "paper_figures report headline_cpu_al " in out
    # a preset without a registry experiment gets the sweep, the agents and the failures, no experiment
    rc, out, _ = dry("HEADLINE_PRESET=cpu_al_d4", "HEADLINE_FROM=scratch")
    assert rc == 0 and "--out runs/sweep_cpu_al_d4_scratch" in out and "paper_figures evaluate" not in out
    rc, _, err = dry("HEADLINE_FROM=fresh")
    assert rc != 0 and "HEADLINE_FROM=fresh is not valid; allowed values: continued, scratch" in err


def test_stage1_copies_only_identical_evaluations(tmp_path, capsys):
    """fig4's shortest-path entry copies fig3's evaluation of the same checkpoint bytes; table2's
    `none` entry (same bytes at its own path, but the registry expects another variant) is never a copy:
    it is loaded, fails, and is listed as a wrong checkpoint."""
    from paper_figures.experiments import evaluation_key
    results = tmp_path / "results"
    reg = load_registry()
    sha = fake_checkpoint(results, ANNEAL_RTN)
    none_rel = reg["table2"].entry("none").checkpoint
    (results / none_rel[len("results/"):]).parent.mkdir(parents=True)
    shutil.copyfile(results / ANNEAL_RTN[len("results/"):], results / none_rel[len("results/"):])
    gc = reg["fig3"].entry("rtn")
    key = evaluation_key(gc, results, world="paper", seed=0, episodes=20, uavs=UAVS)
    src = write_episodes(results, "fig3", gc.name, synthetic("rtn", explore=0.9, ret=0.9, sha=sha,
                                                             variant=gc.variant))
    src.with_name(f"{gc.name}.meta.json").write_text(json.dumps({"key": key, "policy_info": {"preset": "cpu"}}))
    assert main(["evaluate", "fig4", "--entries", "shortest_path", "--episodes", "20", "--results", str(results),
                 "--reuse"]) == 0
    assert (results / "fig4/episodes/shortest_path.csv").read_bytes() == src.read_bytes()
    # without --reuse a table on disk is never taken for this machine's evaluation (here: it is loaded and fails)
    assert main(["evaluate", "fig4", "--entries", "shortest_path", "--episodes", "20", "--results", str(results)]) == 1
    assert main(["evaluate", "table2", "--entries", "none", "--episodes", "20", "--results", str(results)]) == 1
    assert not (results / "table2/episodes/none.csv").exists()
    missing = {m["entry"]: m for m in json.loads((results / "table2/missing.json").read_text())["missing"]}
    assert missing["none"]["reason"] == "wrong checkpoint" and "FAILED none" in capsys.readouterr().err
    assert main(["report", "table2", "--results", str(results), "--no-figures"]) == 0
    assert "**wrong checkpoint**" in (results / "table2/table2.md").read_text()


def test_run_record_reads_training_wall_clock_up_to_the_checkpoint(tmp_path):
    """wall_s is the last metrics.csv row at or before the checkpoint's gradient steps (rows written
    after an export, by a run that went on, do not count)."""
    from paper_figures.experiments import run_record
    from paper_figures.tables import _budget_text
    ckpt = tmp_path / "agent.pt"
    ckpt.write_bytes(b"x")
    (tmp_path / "run.json").write_text(json.dumps({"train": {"preset": "cpu", "total_gradient_steps": 30},
                                                   "counters": {"grad_steps": 20}}))
    (tmp_path / "metrics.csv").write_text("grad_step,loss,wall_s\n10,0.5,100.0\n20,0.4,250.5\n30,0.3,400.0\n")
    rec = run_record(ckpt)
    assert (rec["budget"], rec["gradient_steps"], rec["wall_s"]) == (30, 20, 250.5)
    assert "20 gradient steps done, 250 s of training wall-clock" in _budget_text(rec)
    (tmp_path / "metrics.csv").write_text("grad_step,loss\n10,0.5\n")  # no wall_s column: left out
    assert "wall_s" not in run_record(ckpt)


def test_transfer_entries_accept_the_training_difficulty_only():
    """Fig. 5's rtn11_* entries evaluate the [1,1] agent at another difficulty: a checkpoint trained at
    [1,1] is theirs, one trained at [2,2] is not; the trained-per-difficulty entry wants [2,2]."""
    from paper_figures.experiments import _check_trained_for
    fig5 = load_registry()["fig5"]
    info = {"variant": "global_local+centering", "penalty": "shortest_path"}
    transfer, own = fig5.entry("rtn11_d2_2"), fig5.entry("d2_2")
    assert transfer.is_transfer and transfer.difficulty == (2, 2) and transfer.training_difficulty == (1, 1)
    assert not own.is_transfer
    assert _check_trained_for(transfer, {**info, "difficulty": [1, 1]}) is None
    assert "trained at difficulty [2, 2] (registry: [1, 1])" in _check_trained_for(transfer, {**info, "difficulty": [2, 2]})
    assert _check_trained_for(own, {**info, "difficulty": [2, 2]}) is None
    assert "registry: [2, 2]" in _check_trained_for(own, {**info, "difficulty": [1, 1]})


def test_thresholds_guard_greedy_entries_unless_asked(tmp_path):
    """By default only greedy learned entries (and the baselines) get thresholds; --action-selections adds
    the Eq. 28 twins."""
    results = tmp_path / "results"
    frames = table2_inputs(results)
    twin = frames["global_local+centering"].assign(action_selection="softmax:0.1")
    write_episodes(results, "table2", "global_local+centering@softmax0.1", twin)
    assert main(["report", "table2", "--results", str(results), "--no-figures"]) == 0
    s = read_summary(results, "table2")
    assert set(s[s.entry == "global_local+centering@softmax0.1"].action_selection) == {"softmax:0.1"}
    assert main(["thresholds", "derive", "--results", str(results), "--episodes", "5"]) == 0
    th = pd.read_csv(results / "thresholds.csv")
    assert "global_local+centering" in set(th.entry) and "global_local+centering@softmax0.1" not in set(th.entry)
    assert main(["thresholds", "derive", "--results", str(results), "--episodes", "5",
                 "--action-selections", "greedy", "softmax:0.1"]) == 0
    assert "global_local+centering@softmax0.1" in set(pd.read_csv(results / "thresholds.csv").entry)


def test_stage1_in_worker_processes_writes_the_same_tables(tmp_path, capsys):
    """--jobs 2 (entries x UAV counts in worker processes) gives byte-identical per-episode tables, and
    the log gives each entry's time in the workers (not the ~0 s of writing it out)."""
    import re

    tables = {}
    for jobs in (1, 2):
        results = tmp_path / f"r{jobs}"
        capsys.readouterr()
        assert main(["evaluate", "table2", "--episodes", "3", "--uavs", "2", "3", "--jobs", str(jobs),
                     "--results", str(results)]) == 0
        tables[jobs] = {p.name: p.read_bytes() for p in (results / "table2" / "episodes").glob("*.csv")}
    assert tables[1] == tables[2] and set(tables[1]) == {"frontier.csv", "random.csv"}
    log = capsys.readouterr()
    seconds = re.findall(r"\] frontier: evaluated in ([0-9.]+) s of worker time", log.out + log.err)
    assert len(seconds) == 1 and float(seconds[0]) > 0, log
    assert main(["evaluate", "table2", "--jobs", "0", "--results", str(tmp_path / "x")]) == 2


def test_worker_tasks_hand_out_the_longest_first():
    """Table 2's worker tasks: one per learned entry and UAV count, the costliest first (the centering
    network, the largest checkpoint, at 6 UAVs), each entry's larger teams before its smaller ones,
    and the baselines, one task for all counts, last."""
    from paper_figures.experiments import worker_tasks

    exp = load_registry()["table2"]
    entries = exp.entries                             # with the Eq. 28 twin of every learned entry
    tasks = worker_tasks(entries, REPO / "results", UAVS)
    learned = [t for t in tasks if t[0].needs_checkpoint]
    assert len(learned) == len(UAVS) * sum(e.needs_checkpoint for e in entries)
    assert tasks[0][0].name.startswith("centering") and tasks[0][1] == (6,)
    assert [t[0].needs_checkpoint for t in tasks] == sorted((t[0].needs_checkpoint for t in tasks), reverse=True)
    assert all(t[1] == UAVS for t in tasks if not t[0].needs_checkpoint)
    for e in entries:
        if e.needs_checkpoint:
            assert [t[1][0] for t in tasks if t[0] is e] == sorted(UAVS, reverse=True), e.name
    sizes = [t[0].checkpoint_path(REPO / "results").stat().st_size * t[1][0] for t in learned]
    assert sizes == sorted(sizes, reverse=True)


def test_kernel_paths_counts_differing_episodes_and_cell_moves(tmp_path):
    """One of 20 episodes at 2 UAVs differs (one more UAV home): 1 differing episode, a return move of
    +2.5 points at 2 UAVs and none elsewhere; a kept table of another checkpoint is not compared."""
    from paper_figures.kernel_paths import compare, render

    results = tmp_path / "results"
    frames = table2_inputs(results)
    other = frames["global_local+centering"].copy()
    row = other.index[(other.uavs == 2) & (other.episode == 0)][0]
    cur = frames["global_local+centering"]
    if cur.loc[row, "returned"] == 0:  # make sure the current table has one more UAV home there
        cur.loc[row, ["returned", "crashed"]] = 1, 1
        write_episodes(results, "table2", "global_local+centering", cur)
    other.loc[row, ["returned", "crashed"]] = cur.loc[row, "returned"] - 1, cur.loc[row, "crashed"] + 1
    kept = results / "kernel_paths" / "p" / "table2"
    kept.mkdir(parents=True)
    other.to_csv(kept / "global_local+centering.csv", index=False)
    frames["frontier"].assign(checkpoint_sha256="another").to_csv(kept / "frontier.csv", index=False)
    entries, cells = compare(results, "table2", "p")
    assert entries == [{"entry": "global_local+centering", "label": entries[0]["label"], "episodes": 100,
                        "differing": 1}]
    moves = {(c["uavs"], c["metric"]): c["move"] for c in cells}
    assert moves[(2, "return_rate")] == pytest.approx(100 / 40)
    assert all(v == 0 for k, v in moves.items() if k != (2, "return_rate"))
    assert "| global_local+centering | 100 | 1 | 1.0 % |" in render(results, "table2", "p").read_text()
