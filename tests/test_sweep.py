"""suite.sweep: grid parsing, the local and Ray backends on tiny smoke runs, rerun/kill/resume, failures.

Every sweep here trains `smoke` runs of 60 gradient steps on the `tight` world and evaluates them on
2 episodes x UAV counts 2, 3; one local sweep of 2 variants x 2 seeds (module fixture) is the
reference the killed-and-resumed sweep and the Ray sweep are compared with.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from suite import sweep

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ["--preset", "smoke", "--world", "tight", "--steps", "60", "--penalties", "shortest_path",
         "--difficulties", "1,1", "--episodes", "2", "--uavs", "2", "3",
         "--action-selections", "greedy",
         "--set", "eval_episodes=0", "checkpoint_interval=20", "keep_checkpoints=1"]
VARIANTS = ["global_local", "global_local+centering"]
GRID = [*SMOKE, "--variants", *VARIANTS, "--seeds", "0", "1"]
SMALL = [*SMOKE, "--variants", "global_local", "--seeds", "0", "1"]  # 2 cells, a subset of GRID
SMALL_IDS = [f"global_local__shortest_path__d1-1__s{s}" for s in (0, 1)]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _episodes(out: Path, cells=None) -> pd.DataFrame:
    df = pd.read_csv(out / "episodes.csv", dtype={"difficulty": str})
    if cells is not None:
        df = df[df["cell"].isin(cells)]
    df = df.drop(columns=list(sweep.EXCLUDE_FROM_COMPARISON))
    return df.sort_values(["cell", "uavs", "episode"]).reset_index(drop=True)


def _weights(run: Path) -> dict:
    import torch
    return torch.load(run / "policy.pt", map_location="cpu", weights_only=True)["body"]["online"]


def _same_weights(a: Path, b: Path) -> bool:
    import torch
    wa, wb = _weights(a), _weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def _mtimes(out: Path, cid: str) -> dict:
    run = out / "runs" / cid
    files = [run / "evaluation.csv", run / "metrics.csv", run / "policy.pt", out / "cells" / f"{cid}.json"]
    return {f.name: f.stat().st_mtime_ns for f in files}


# ----------------------------------------------------------------------------------------------
# Grid parsing and validation (nothing is trained)
# ----------------------------------------------------------------------------------------------


def _resolve(argv):
    return sweep.resolve(sweep._parser().parse_args(argv))


def test_cell_ids_are_stable():
    assert sweep.cell_id("global_local+centering", "shortest_path", (1, 1), 0) == \
        "global_local+centering__shortest_path__d1-1__s0"
    assert sweep.cell_id("none", "constant", [2, 1], 12) == "none__constant__d2-1__s12"


@pytest.mark.parametrize("argv, flag, allowed", [
    (["--variants", "none", "bogus"], "--variants", "none, global_local, centering, global_local+centering"),
    (["--penalties", "quadratic"], "--penalties", "shortest_path, euclidean, manhattan, constant"),
    (["--difficulties", "1,1", "3,1"], "--difficulties", "1,1 1,2 2,1 2,2"),
    (["--preset", "fast"], "--preset", "paper, cpu, cpu_anneal, cpu_al, cpu_al_d4, smoke"),
    (["--world", "mars"], "--world", "paper"),
    (["--backend", "spark"], "--backend", "local, ray"),
    (["--set", "learning_rate=1"], "--set", "batch_size"),
    (["--set", "seed=3"], "--set", "--seeds"),
    (["--uavs", "2", "7"], "--uavs", "1..6"),
])
def test_bad_values_name_the_flag_and_the_allowed_values(tmp_path, capsys, argv, flag, allowed):
    with pytest.raises(SystemExit) as exc:
        sweep.main_sweep([*argv, "--out", str(tmp_path / "s"), "--dry-run"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and allowed in err, err
    assert not (tmp_path / "s").exists()


def test_sweep_and_train_parse_set_alike():
    """`sweep --set` and `train --set` share one parser: the same text gives the same typed values,
    and a config file's JSON values give them too."""
    from suite.train_cli import parse_overrides

    items = ["temperature=1.5", "compile=on", "num_envs=8", "lr=3e-5", "checkpoint_interval=2e4",
             "precision=bf16", "save_replay=0"]
    want = {"temperature": 1.5, "compile": True, "num_envs": 8, "lr": 3e-5, "checkpoint_interval": 20_000,
            "precision": "bf16", "save_replay": False}
    assert parse_overrides(items) == want == sweep._overrides(items)
    assert sweep._overrides({"temperature": 1.5, "compile": True, "num_envs": 8.0, "lr": 3e-5,
                             "checkpoint_interval": 20000, "precision": "bf16", "save_replay": False}) == want
    for bad in ("num_envs=1.5", "compile=maybe", "temperature=true"):
        with pytest.raises(ValueError, match="not a valid"):
            parse_overrides([bad])
        with pytest.raises(sweep.SweepError, match="not a valid"):
            sweep._overrides([bad])


def test_config_file_with_flag_overrides(tmp_path):
    cfg = tmp_path / "grid.json"
    cfg.write_text(json.dumps({"variants": ["none", "centering"], "penalties": "constant", "difficulties": [[2, 1]],
                               "seeds": [4, 5], "preset": "smoke", "episodes": 3, "out": str(tmp_path / "s"),
                               "set": {"eval_episodes": 0, "lr": 0.001}}))
    plan = _resolve(["--config", str(cfg), "--seeds", "7", "--set", "lr=0.002"])
    assert [c["id"] for c in plan["cells"]] == ["none__constant__d2-1__s7", "centering__constant__d2-1__s7"]
    assert plan["out"] == tmp_path / "s"
    assert plan["settings"]["episodes"] == 3 and plan["settings"]["set"] == {"eval_episodes": 0, "lr": 0.002}
    c = plan["cells"][0]["config"]
    assert (c["preset"], c["penalty"], c["difficulty"], c["seed"], c["eval_episodes"], c["lr"]) == \
        ("smoke", "constant", [2, 1], 7, 0, 0.002)
    assert (c["threads"], c["device"]) == (1, "cpu")
    cfg.write_text(json.dumps({"variant": ["none"]}))
    with pytest.raises(sweep.SweepError, match="unknown key.*variant.*allowed values: variants"):
        _resolve(["--config", str(cfg)])


def test_default_grid_is_the_whole_grid_with_three_seeds(tmp_path):
    plan = _resolve(["--out", str(tmp_path / "s")])
    assert len(plan["cells"]) == 4 * 4 * 4 * 3 == 192
    assert len({c["id"] for c in plan["cells"]}) == 192
    assert plan["settings"]["preset"] == "cpu" and plan["settings"]["steps"] == 200_000


def test_help_and_dry_run_import_neither_torch_nor_ray():
    code = ("import sys, suite.sweep as s\n"
            "assert not any(m in sys.modules for m in ('torch', 'ray')), sorted(sys.modules)\n"
            "try:\n    s.main_sweep(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            "assert not any(m in sys.modules for m in ('torch', 'ray'))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "--backend" in res.stdout and "--dry-run" in res.stdout


def test_the_cost_estimate_reads_the_bench_file_of_this_cpu(tmp_path, monkeypatch):
    """The newest bench file with a train section measured on this CPU model with these flags; else the
    reference file."""
    import suite.bench
    import agents.fast.kernels

    monkeypatch.setattr(sweep, "BENCH_DIR", tmp_path)
    monkeypatch.setattr(suite.bench, "_cpu_model", lambda: "Fake CPU 9000")
    monkeypatch.setattr(agents.fast.kernels, "cpu_flags", lambda: ["avx2", "fma"])
    assert sweep.default_bench_file() == sweep.BENCH_FILE
    mine = {"train_steps_per_s": 7.0, "machine": {"cpu": "Fake CPU 9000"}, "train_config": {"mode": "fp32_eager"}}
    wider = {"cpu": "Fake CPU 9000", "kernels": {"cpu_flags": ["avx2", "fma", "avx512f"]}}  # same name, other CPU
    for name, data in (("bench-2026-12-01-aaaaaaa.json", mine),
                       ("bench-2026-12-02-bbbbbbb.json", {**mine, "train_steps_per_s": 8.0,
                                                          "machine": {**wider, "kernels": {"cpu_flags": ["avx2", "fma"]}}}),
                       ("bench-2026-12-03-ccccccc.json", {**mine, "machine": {"cpu": "Other CPU"}}),
                       ("bench-2026-12-04-ddddddd.json", {"machine": {"cpu": "Fake CPU 9000"}}),  # no train section
                       ("bench-2026-12-05-eeeeeee.json", {**mine, "machine": wider})):
        (tmp_path / name).write_text(json.dumps(data))
    assert sweep.default_bench_file() == tmp_path / "bench-2026-12-02-bbbbbbb.json"
    rate, where = sweep.measured_rate({"precision": "fp32", "threads": 1})
    assert rate == 8.0 and "bench-2026-12-02-bbbbbbb.json" in where


def test_dry_run_prints_runs_and_cost_from_the_bench_file(tmp_path, capsys):
    bench_file = sweep.default_bench_file()
    bench = json.loads(bench_file.read_text())
    from agents.config import make_config
    from agents.fast.kernels import resolve_precision

    mode = f"{resolve_precision(make_config('cpu').speed.precision)}_eager"  # the cpu preset here: eager, 1 thread
    rate = bench["train_steps_per_s_by_mode"][mode]
    out = tmp_path / "s"
    assert sweep.main_sweep(["--dry-run", "--out", str(out), "--preset", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "192 cells (4 variants x 4 penalties x 4 difficulties x 3 seeds)" in text
    assert "runs: 192 (192 to run), 200,000 gradient steps each, 38,400,000 in all" in text
    assert f"{rate:.2f} gradient steps/s" in text and bench_file.name in text
    def run_hours(mode, steps):  # each network at its own measured rate where the file has one (48 cells each)
        rate = bench["train_steps_per_s_by_mode"][mode]
        measured = bench.get("train_steps_per_s_by_variant", {}) if mode == bench["train_config"]["mode"] else {}
        by_variant = {v: measured.get(v, rate) for v in ("none", "global_local", "centering")}
        by_variant["global_local+centering"] = rate
        return f"{sum(48 * steps / r for r in by_variant.values()) / 3600:,.1f} run-hours"

    assert run_hours(mode, 200_000) in text
    assert "no GPU rate measured" in text
    assert "global_local+centering__shortest_path__d1-1__s0" in text
    assert not out.exists()  # a dry run writes nothing
    # the paper preset is fp32: its own measured mode
    assert sweep.main_sweep(["--dry-run", "--out", str(out), "--preset", "paper"]) == 0
    assert run_hours("fp32_eager", 3_000_000) in capsys.readouterr().out
    # a user-measured (e.g. GPU) rate
    assert sweep.main_sweep(["--dry-run", "--out", str(out), "--rate", "500", "--gpus-per-run", "1",
                             "--variants", "none", "--seeds", "0"]) == 0
    text = capsys.readouterr().out
    assert "runs: 16 (16 to run)" in text and "500.00 gradient steps/s per run (--rate)" in text
    assert f"{16 * 200_000 / 500 / 3600:,.1f} GPU-hours" in text
    assert sweep.main_sweep(["--dry-run", "--out", str(out), "--gpus-per-run", "1", "--seeds", "0"]) == 0
    assert "no GPU rate has been measured in this project; pass --rate" in capsys.readouterr().out


def test_local_workers_take_the_visible_gpus_in_turn():
    assert [sweep.gpu_for_worker(i, None, 2) for i in range(4)] == ["0", "1", "0", "1"]
    assert [sweep.gpu_for_worker(i, "3,5", 2) for i in range(3)] == ["3", "5", "3"]


# ----------------------------------------------------------------------------------------------
# Local backend: the reference sweep (2 variants x 2 seeds), rerun, gather
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "local"
    t0 = time.perf_counter()
    rc = sweep.main_sweep([*GRID, "--out", str(out), "--workers", "2"])
    assert rc == 0
    return out, time.perf_counter() - t0


def test_local_grid_completes_with_every_cell_and_episode(local):
    out, _ = local
    ids = [sweep.cell_id(v, "shortest_path", (1, 1), s) for v in VARIANTS for s in (0, 1)]
    df = pd.read_csv(out / "episodes.csv", dtype={"difficulty": str})
    assert set(df["cell"]) == set(ids)
    assert len(df) == 4 * 2 * 2 and not df.duplicated(["cell", "uavs", "episode"]).any()
    for col in ("variant", "penalty", "difficulty", "train_seed", "eval_seed", "uavs", "exploration_rate",
                "returned", "launched", "gradient_steps"):
        assert col in df.columns
    assert set(df["gradient_steps"]) == {60} and set(df["eval_seed"]) == {0} and set(df["difficulty"]) == {"1,1"}
    for cid in ids:
        rec = json.loads((out / "cells" / f"{cid}.json").read_text())
        assert rec["status"] == "done" and rec["action"] == "trained" and rec["gradient_steps"] == 60
        run = out / "runs" / cid
        assert (run / "policy.pt").is_file() and (run / "evaluation.csv").is_file()
        assert json.loads((run / "config.json").read_text())["train"]["seed"] == rec["seed"]
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["format"] == sweep.SWEEP_FORMAT and [c["id"] for c in meta["cells"]] == ids
    assert meta["settings"]["steps"] == 60 and "commit" in meta["git"] and "sweep" in meta["command"]


def test_summary_has_across_seed_mean_and_t_interval(local):
    from scipy import stats

    out, _ = local
    summary = pd.read_csv(out / "summary.csv", dtype={"difficulty": str})
    per_seed = pd.read_csv(out / "per_seed.csv", dtype={"difficulty": str})
    assert len(summary) == 2 * 2 and set(summary["seeds"]) == {2} and set(summary["train_seeds"]) == {"0 1"}
    for col in ("exploration_rate", "exploration_rate_ci_lo", "exploration_rate_ci_hi", "return_rate",
                "return_rate_ci_half_width", "return_rate_ci_lo", "return_rate_ci_hi"):
        assert col in summary.columns
    row = summary[(summary["variant"] == "global_local") & (summary["uavs"] == 2)].iloc[0]
    x = per_seed[(per_seed["variant"] == "global_local") & (per_seed["uavs"] == 2)]["exploration_rate"].to_numpy()
    half = stats.t.ppf(0.975, 1) * x.std(ddof=1) / math.sqrt(2)
    assert math.isclose(row["exploration_rate"], x.mean()) and math.isclose(row["exploration_rate_ci_half_width"], half)
    assert math.isclose(row["exploration_rate_ci_lo"], x.mean() - half)
    md = (out / "summary.md").read_text()
    assert "## Penalty: Shortest path, difficulty [d_m, d_t] = [1, 1]" in md
    assert "### Exploration rate (%)" in md and "### Return rate (%)" in md and "Student-t" in md
    assert "| Global-Local + Centering (RTN-Explorer) |" in md and "| Global-Local |" in md
    assert "(n=2)" in md and "| 2 UAVs | 3 UAVs |" in md


def test_continued_sweep_goes_on_from_a_published_run_under_each_action_selection(local, tmp_path, capsys):
    from agents.checkpoint import publish_run
    from agents.run import CONTINUE_EPISODE_OFFSET

    out, _ = local
    base = out / "runs" / SMALL_IDS[0]
    published = tmp_path / "published"
    publish_run(base, published)
    argv = list(SMALL)  # one seed, 20 gradient steps beyond the published 60, both action selections
    i = argv.index("--action-selections")
    argv[i + 1:i + 2] = ["greedy", "softmax:0.1"]
    argv[argv.index("--steps") + 1] = "80"
    i = argv.index("--seeds")
    argv[i + 1:i + 3] = ["5"]
    cont = tmp_path / "continued"
    assert sweep.main_sweep([*argv, "--continue-from", str(published), "--out", str(cont), "--workers", "1"]) == 0
    cid = sweep.cell_id("global_local", "shortest_path", (1, 1), 5)
    rec = json.loads((cont / "cells" / f"{cid}.json").read_text())
    assert rec["action"] == f"continued from {published}" and rec["gradient_steps"] == 80
    config = json.loads((cont / "runs" / cid / "config.json").read_text())
    base_config = json.loads((base / "config.json").read_text())
    assert config["train"]["seed"] == 5
    assert config["train"]["env_first_episode"] == base_config["train"]["env_first_episode"] + CONTINUE_EPISODE_OFFSET
    assert config["resumes"][-1]["grad_step"] == 60 and "from_policy_export" in config["resumes"][-1]
    df = pd.read_csv(cont / "episodes.csv", dtype={"difficulty": str})
    assert df.groupby("action_selection").size().to_dict() == {"greedy": 4, "softmax:0.1": 4}
    summary = pd.read_csv(cont / "summary.csv", dtype={"difficulty": str})
    assert sorted(summary["action_selection"]) == ["greedy", "greedy", "softmax:0.1", "softmax:0.1"]
    md = (cont / "summary.md").read_text()
    assert "| Global-Local, greedy |" in md and "| Global-Local, softmax:0.1 |" in md
    assert f"continues the published run `{published}`" in md
    # a continuation keeps the published run's problem: another variant is refused, naming the flag
    other = [*argv, "--continue-from", str(published), "--out", str(tmp_path / "other")]
    other[other.index("--variants") + 1] = "none"
    with pytest.raises(SystemExit):
        sweep.main_sweep(other)
    err = capsys.readouterr().err
    assert "--continue-from" in err and "variant (published 'global_local', asked 'none')" in err


def test_rerun_skips_finished_cells_without_training(local, capsys):
    out, _ = local
    ids = [sweep.cell_id(v, "shortest_path", (1, 1), s) for v in VARIANTS for s in (0, 1)]
    before = {cid: _mtimes(out, cid) for cid in ids}
    episodes = (out / "episodes.csv").read_text()
    t0 = time.perf_counter()
    assert sweep.main_sweep([*GRID, "--out", str(out)]) == 0
    assert sweep.main_sweep(["--out", str(out)]) == 0  # a plain rerun takes the folder's grid and settings
    assert time.perf_counter() - t0 < 30
    text = capsys.readouterr().out
    assert text.count("4 done, 0 to run") == 2 and "[1/" not in text
    assert {cid: _mtimes(out, cid) for cid in ids} == before
    assert (out / "episodes.csv").read_text() == episodes
    assert len(json.loads((out / "sweep.json").read_text())["history"]) == 3


def test_gather_only_rebuilds_the_tables(local, capsys):
    out, _ = local
    episodes, md = (out / "episodes.csv").read_text(), (out / "summary.md").read_text()
    (out / "episodes.csv").unlink()
    (out / "summary.md").unlink()
    assert sweep.main_sweep(["--gather-only", "--out", str(out)]) == 0
    assert (out / "episodes.csv").read_text() == episodes and (out / "summary.md").read_text() == md
    assert "gathered 16 episodes of 4 cells (4 done)" in capsys.readouterr().out


def test_rerun_with_other_settings_is_an_error_and_a_grid_may_grow(local, capsys):
    out, _ = local
    with pytest.raises(SystemExit):
        sweep.main_sweep([*GRID, "--out", str(out), "--steps", "61", "--dry-run"])
    err = capsys.readouterr().err
    assert "--steps=61 differs from the sweep" in err and "use another --out" in err
    plan = _resolve([*GRID, "--out", str(out), "--seeds", "0", "1", "2"])
    assert [c["id"] for c in plan["new_cells"]] == [sweep.cell_id(v, "shortest_path", (1, 1), 2) for v in VARIANTS]
    assert len(plan["all_cells"]) == 6


def test_a_sweep_recorded_before_action_selections_keeps_greedy(local, tmp_path, capsys):
    """A sweep.json without the newer settings stands for what such a sweep did: greedy evaluation only,
    no continuation; a rerun that asks for more is refused with the recorded value."""
    out, _ = local
    old = tmp_path / "old"
    old.mkdir()
    meta = json.loads((out / "sweep.json").read_text())
    for key in ("action_selections", "continue_from"):
        meta["settings"].pop(key)
    (old / "sweep.json").write_text(json.dumps(meta))
    plan = _resolve(["--out", str(old)])
    assert plan["settings"]["action_selections"] == ["greedy"] and plan["settings"]["continue_from"] is None
    with pytest.raises(SystemExit):
        sweep.main_sweep(["--out", str(old), "--action-selections", "greedy", "softmax:0.1", "--dry-run"])
    assert "--action-selections=['greedy', 'softmax:0.1'] differs from the sweep" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# A sweep killed with SIGKILL resumes: finished cells are kept, the running one resumes exactly
# ----------------------------------------------------------------------------------------------


def test_killed_sweep_resumes_without_redoing_finished_cells(local, tmp_path):
    ref, _ = local
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "benchmark", "sweep", *SMALL, "--out", str(out), "--workers", "1"]
    first, second = (out / "runs" / cid for cid in SMALL_IDS)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 600
    caught = False
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            if ((first / "evaluation.csv").is_file() and list((second / "checkpoints").glob("ckpt_*.pt"))
                    and not (second / "policy.pt").exists()):
                caught = True
                break
            time.sleep(0.005)
    finally:
        proc.send_signal(signal.SIGKILL)
        log = proc.communicate()[0].decode()
    assert caught, f"sweep ended before it could be killed mid-run:\n{log}"
    assert proc.returncode == -signal.SIGKILL
    kept = _mtimes(out, SMALL_IDS[0])
    res = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 done, 1 to run" in res.stdout and SMALL_IDS[0] not in res.stdout.split("cost (")[1]
    assert _mtimes(out, SMALL_IDS[0]) == kept
    rec = json.loads((out / "cells" / f"{SMALL_IDS[1]}.json").read_text())
    assert rec["status"] == "done" and rec["action"].startswith("resumed from gradient step"), rec
    assert json.loads((second / "config.json").read_text())["resumes"][-1]["replay_restored"] is True
    # the interrupted sweep ends where the uninterrupted one did
    pd.testing.assert_frame_equal(_episodes(out), _episodes(ref, SMALL_IDS))
    for cid in SMALL_IDS:
        assert _same_weights(out / "runs" / cid, ref / "runs" / cid), cid


def test_snapshot_keeps_what_a_later_machine_needs_to_finish_the_sweep(local, tmp_path, capsys):
    """--snapshot keeps a finished cell's policy.pt and evaluation without checkpoints, an unfinished
    one's newest checkpoint, nothing of a new one; copied back, the sweep skips the finished cells,
    resumes the unfinished and trains the new one as an uninterrupted sweep would; a finished cell
    without checkpoints publishes its policy.pt as it is; a folder that is not its snapshot is refused."""
    import shutil

    from agents.checkpoint import publish_run

    ref, _ = local
    ids = [sweep.cell_id(v, "shortest_path", (1, 1), s) for v in VARIANTS for s in (0, 1)]
    done, unfinished, new = ids[:2], ids[2], ids[3]
    out = tmp_path / "busy"
    shutil.copytree(ref, out)
    for name in ("policy.pt", "evaluation.csv"):
        (out / "runs" / unfinished / name).unlink()
    shutil.rmtree(out / "runs" / new)
    (out / "cells" / f"{new}.json").unlink()
    snap = tmp_path / "snap"
    assert sweep.main_sweep(["--out", str(out), "--snapshot", str(snap)]) == 0
    for cid in done:
        assert (snap / "runs" / cid / "policy.pt").is_file() and not (snap / "runs" / cid / "checkpoints").exists()
    assert [f.name for f in (snap / "runs" / unfinished / "checkpoints").iterdir()] == ["ckpt_000000060.pt"]
    assert not (snap / "runs" / new).exists()
    assert (snap / "summary.md").read_text() == (out / "summary.md").read_text()
    readme = (snap / "README.md").read_text()
    assert f"`{unfinished}`: unfinished, checkpoint at gradient step 60" in readme and f"`{new}`: not started" in readme
    assert f"cp -r {snap} {out}" in readme and "--snapshot" not in readme.split("To continue it:")[1]
    assert sweep.main_sweep(["--out", str(out), "--snapshot", str(snap)]) == 0  # its own snapshot: replaced
    with pytest.raises(sweep.SweepError, match="--snapshot"):
        sweep.snapshot_sweep(out, out / "runs")

    back = tmp_path / "back"
    shutil.copytree(snap, back)
    capsys.readouterr()
    assert sweep.main_sweep([*GRID, "--out", str(back), "--workers", "1"]) == 0
    assert "2 done, 2 to run" in capsys.readouterr().out
    rec = json.loads((back / "cells" / f"{unfinished}.json").read_text())
    assert rec["action"] == "resumed from gradient step 60", rec
    pd.testing.assert_frame_equal(_episodes(back), _episodes(ref))
    assert _same_weights(back / "runs" / new, ref / "runs" / new)
    agent = publish_run(back / "runs" / done[0], tmp_path / "published")
    assert agent.read_bytes() == (ref / "runs" / done[0] / "policy.pt").read_bytes()
    assert json.loads((tmp_path / "published" / "published.json").read_text())["grad_step"] == 60
    import torch
    half = publish_run(back / "runs" / done[0], tmp_path / "published_bf16", dtype="bf16")
    w16 = torch.load(half, map_location="cpu", weights_only=True)["body"]["online"]
    assert all(torch.equal(w16[k], v.to(torch.bfloat16)) for k, v in _weights(ref / "runs" / done[0]).items())


# ----------------------------------------------------------------------------------------------
# A failing cell is reported and does not stop the others
# ----------------------------------------------------------------------------------------------


def test_failing_cell_is_reported_and_the_others_finish(local, tmp_path, capsys):
    ref, _ = local
    out = tmp_path / "failing"
    # a copy of the reference sweep (big .pt files hard-linked; no file is modified in place)
    shutil.copytree(ref, out, copy_function=lambda s, d: os.link(s, d) if s.endswith(".pt") else shutil.copy2(s, d))
    bad, redo = (out / "runs" / cid for cid in SMALL_IDS)
    for f in (bad / "evaluation.csv", bad / "policy.pt", redo / "evaluation.csv"):
        f.unlink()
    newest = sorted((bad / "checkpoints").glob("ckpt_*.pt"))[-1]
    newest.unlink()
    newest.write_bytes(b"not a checkpoint")  # a damaged checkpoint: resuming it fails at run time
    rc = sweep.main_sweep(["--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 1
    assert "1 cell(s) failed" in text and f"{SMALL_IDS[0]}: CheckpointError" in text
    rec = json.loads((out / "cells" / f"{SMALL_IDS[0]}.json").read_text())
    assert rec["status"] == "failed" and rec["stage"] == "train" and "CheckpointError" in rec["error"]
    assert "Traceback" in rec["traceback"]
    rec = json.loads((out / "cells" / f"{SMALL_IDS[1]}.json").read_text())
    assert rec["status"] == "done" and rec["action"] == "training skipped (policy.pt exists)"
    df = _episodes(out)
    assert SMALL_IDS[0] not in set(df["cell"]) and len(df) == 3 * 4
    pd.testing.assert_frame_equal(_episodes(out, [SMALL_IDS[1]]), _episodes(ref, [SMALL_IDS[1]]))
    md = (out / "summary.md").read_text()
    assert "## Cells not in the tables" in md and f"`{SMALL_IDS[0]}`: failed: CheckpointError" in md


# ----------------------------------------------------------------------------------------------
# Ray backend on a real local cluster of 2 CPUs
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_cluster():
    pytest.importorskip("ray")
    ray, started, context = sweep.ray_init(None, num_cpus=2)
    assert started
    try:
        yield ray, context
    finally:
        ray.shutdown()


def test_ray_local_cluster_is_private(ray_cluster):
    ray, context = ray_cluster
    from ray._common.usage import usage_lib

    info = context.address_info
    assert info["node_ip_address"] == "127.0.0.1" and info["gcs_address"].startswith("127.0.0.1:")
    assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
    assert not context.dashboard_url  # no dashboard
    assert usage_lib.usage_stats_enabled() is False
    assert ray.cluster_resources()["CPU"] == 2


def test_ray_backend_gives_the_local_results(ray_cluster, local, tmp_path, capsys):
    ref, _ = local
    out = tmp_path / "ray"
    assert sweep.main_sweep([*SMALL, "--out", str(out), "--backend", "ray"]) == 0
    text = capsys.readouterr().out
    assert "2 CPUs" in text and "each run: 1 CPU, 0 GPU" in text and "[2/2] done" in text
    pd.testing.assert_frame_equal(_episodes(out), _episodes(ref, SMALL_IDS))
    for cid in SMALL_IDS:
        assert _same_weights(out / "runs" / cid, ref / "runs" / cid), cid
        assert json.loads((out / "cells" / f"{cid}.json").read_text())["status"] == "done"
