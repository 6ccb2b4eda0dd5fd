"""CI thresholds: derive them from the full evaluation summaries, check shipped agents against them.

Rule (every rate in percent; n_ci = episodes per UAV count of the check, default 10):

    exploration:  threshold = lo95_full - 1.96 * sd / sqrt(n_ci)
    return:       threshold = lo95_full - (p - wilson_lo(p, n_ci * launches_per_episode))

lo95_full is the lower end of the full evaluation's 95 % interval (bootstrap for exploration, Wilson for
the pooled return rate), sd the per-episode standard deviation of the exploration rate in the full
evaluation, p its pooled return rate, wilson_lo(p, n) the lower end of the 95 % Wilson interval of a
rate p observed on n UAV launches: the margin is what a mean of the smaller check sample may fall
below the population value by chance (one-sided, about 2.5 %). Thresholds are floored to 0.01
points and clipped at 0. The check set is episodes 0..n_ci-1 of the evaluation seed, i.e. the first
episodes of the full evaluation: the unchanged policy gives exactly those episodes' numbers, so
`derive` also computes them (check_set_value) and, where a row's own check set would fall below the
rule's threshold, lowers that threshold to it (said in that row's `rule`). The check is then
deterministic for a given checkpoint and kernel path. Other machines' kernels (bf16 where it is native,
fp32 elsewhere; `agents.fast.kernels`) may change a rare greedy argmax, so the check set's value is the
lowest over the current table and every kept evaluation of the same entry on another kernel path
(`results/kernel_paths/<path>/<experiment>/<entry>.csv`).

Cells whose rule gives 0 get no row: a rate cannot fall below 0, so such a row could not fail.

`check` evaluates every (experiment, entry) that has thresholds (the frontier baseline always), each
distinct evaluation once, and exits 1 with a table of the rows that fell short, or when a row could not
be checked (its checkpoint is gone, or its entry is no longer in the registry). `--policy random
--judge-as frontier` runs `random` in place of every `frontier` row (the test that a degraded policy
fails).
"""
from __future__ import annotations

import csv
import io
import math
import sys
from pathlib import Path

import pandas as pd

from .experiments import (DEFAULT_RESULTS, DEFAULT_THREADS, Entry, atomic_write_text, check_run_args, episodes_csv,
                          evaluate_entry, file_sha256, kernel_path_csvs, load_registry, log, select_experiments)
from .tables import OK, read_summary

Z = 1.959963984540054  # two-sided 95 % normal quantile
DEFAULT_N_CI = 10
DEFAULT_POLICIES = ("rtn", "half_energy_return", "frontier")
#: The action selections of learned entries that get thresholds: greedy only, so that the check evaluates
#: each shipped checkpoint once (the Eq. 28 rows double the evaluation time; pass more to guard them).
DEFAULT_SELECTIONS = ("greedy",)
THRESHOLD_COLUMNS = ("experiment", "policy", "entry", "uavs", "metric", "threshold", "derived_from", "margin",
                     "rule", "n_ci", "seed", "penalty", "difficulty", "checkpoint", "checkpoint_sha256",
                     "full_value", "full_ci_lo", "check_set_value")
CHECK_COLUMNS = ("experiment", "entry", "judged_as", "evaluated", "uavs", "metric", "value", "threshold",
                 "shortfall", "status")
TOLERANCE = 1e-6


def thresholds_path(results=DEFAULT_RESULTS) -> Path:
    return Path(results) / "thresholds.csv"


def wilson_lower(p: float, n: float, z: float = Z) -> float:
    """Lower end of the Wilson score interval of a rate p seen on n trials (n may be fractional)."""
    if n <= 0:
        return 0.0
    denom = 1 + z * z / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - half) / denom)


def _floor2(v: float) -> float:
    return math.floor(v * 100 + 1e-9) / 100


def _check_set_value(results, experiment: str, entry: str, uavs: int, metric: str, n_ci: int, seed: int):
    """This row's lowest value on episodes 0..n_ci-1 of `seed` over the stage-1 table and the same
    entry's tables from other kernel paths (`kernel_path_csvs`: another CPU's kernels may change a
    rare argmax, and the check must pass on every machine), if they hold them."""
    values = [v for path in [episodes_csv(results, experiment, entry), *kernel_path_csvs(results, experiment, entry)]
              if (v := _table_value(path, uavs, metric, n_ci, seed)) is not None]
    return min(values) if values else None


def _table_value(path: Path, uavs: int, metric: str, n_ci: int, seed: int):
    if not path.is_file():
        return None
    df = pd.read_csv(path, usecols=["uavs", "seed", "episode", "exploration_rate", "returned", "launched"])
    part = df[(df["uavs"] == uavs) & (df["seed"] == seed) & (df["episode"] < n_ci)]
    if len(part) != n_ci:
        return None
    if metric == "exploration_rate":
        return 100 * float(part["exploration_rate"].mean())
    launched = int(part["launched"].sum())
    return 100 * int(part["returned"].sum()) / launched if launched else None


def derive(results=DEFAULT_RESULTS, *, n_ci: int = DEFAULT_N_CI, seed: int | None = None, policies=DEFAULT_POLICIES,
           experiments=None, registry=None, out=None, selections=DEFAULT_SELECTIONS) -> tuple[Path, list[dict]]:
    results = Path(results)
    if int(n_ci) <= 0:
        raise ValueError(f"--episodes={n_ci} must be > 0")
    reg = load_registry(registry, results)
    rows, unguarded = [], []
    for exp in select_experiments(reg, experiments):
        path = results / exp.name / "summary.csv"
        if not path.is_file():
            log(f"[thresholds] no {path}; run `make {exp.name}` first (skipped)")
            continue
        summary = read_summary(path)
        exp_seed = exp.seed if seed is None else int(seed)
        for r in summary.itertuples():
            if r.status != OK or pd.isna(r.value) or r.policy not in policies:
                continue
            selection = exp.entry(r.entry).action_selection
            if selection and selection not in selections:
                continue
            n = int(r.n)
            if r.metric == "exploration_rate":
                margin = Z * float(r.sd) / math.sqrt(n_ci)
                rule = (f"lo95 of the full evaluation (bootstrap, N={n}) - 1.96*sd/sqrt(n_ci); sd={float(r.sd):.4f} "
                        f"points per episode, n_ci={n_ci}")
            else:
                p = float(r.value) / 100
                per_episode = float(r.trials) / n
                trials = n_ci * per_episode
                margin = 100 * (p - wilson_lower(p, trials))
                rule = (f"lo95 of the full evaluation (Wilson, N={n} episodes, {int(r.trials)} launches) - "
                        f"(p - wilson_lo95(p, n_ci*launches/episode)); p={p:.6f}, n={trials:g} launches")
            threshold = max(0.0, _floor2(float(r.ci_lo) - margin))
            own = _check_set_value(results, exp.name, r.entry, int(r.uavs), r.metric, n_ci, exp_seed)
            if own is not None and own + TOLERANCE < threshold:
                threshold = max(0.0, _floor2(own))
                rule += f"; lowered to the check set's own value {own:.4f} (the rule gave more)"
            if threshold <= 0.0:  # a rate can never fall below 0: such a row would guard nothing
                unguarded.append(f"{exp.name}/{r.entry}/{int(r.uavs)}/{r.metric}")
                continue
            rows.append({"experiment": exp.name, "policy": r.policy, "entry": r.entry, "uavs": int(r.uavs),
                         "metric": r.metric, "threshold": threshold,
                         "derived_from": f"results/{exp.name}/summary.csv (N={n})", "margin": margin, "rule": rule,
                         "n_ci": int(n_ci), "seed": exp_seed, "penalty": r.penalty, "difficulty": r.difficulty,
                         "checkpoint": r.checkpoint if isinstance(r.checkpoint, str) else "",
                         "checkpoint_sha256": r.checkpoint_sha256 if isinstance(r.checkpoint_sha256, str) else "",
                         "full_value": float(r.value), "full_ci_lo": float(r.ci_lo), "check_set_value": own})
    if unguarded:
        log(f"[thresholds] no threshold for {len(unguarded)} cell(s) whose rule gives 0 (a check that cannot "
            f"fail): {', '.join(unguarded)}")
    out = Path(out) if out is not None else thresholds_path(results)
    atomic_write_text(out, _csv_text(rows, THRESHOLD_COLUMNS))
    return out, rows


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6f}"
    return str(v)


def _csv_text(rows, columns) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in columns])
    return buf.getvalue()


def _table(rows, columns) -> str:
    if not rows:
        return "(none)"
    text = [[str(c) for c in columns]]
    for r in rows:
        text.append([f"{r[c]:.2f}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in columns])
    widths = [max(len(row[i]) for row in text) for i in range(len(columns))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in text)


def _evaluate_jobs(jobs: list[dict], seeds, results, *, n_ci: int, device: str, progress: bool, threads,
                   workers: int) -> dict:
    """{(job index, seed): per-episode table of the job's UAV counts}. One task per (job, seed): its UAV
    counts share batches (`benchmark.evaluate.evaluate`), which with n_ci episodes per count is about
    twice as fast as one task per count; with workers > 1 the tasks spread over worker processes."""
    def describe(entry, uavs, s):
        return (f"{entry.policy} (penalty {entry.penalty}, difficulty [{entry.difficulty_text}]"
                f"{', ' + entry.checkpoint if entry.needs_checkpoint else ''}) on {n_ci} episodes x UAVs "
                f"{list(uavs)}, seed {s}")

    tasks = []
    for i, job in enumerate(jobs):
        uavs = sorted(job["uavs"])
        tasks += [(i, s, tuple(uavs)) for s in seeds]
    # the learned policies' tasks, the longest, go first
    tasks.sort(key=lambda t: not jobs[t[0]]["entry"].needs_checkpoint)
    parts: dict[tuple, list] = {}
    if workers <= 1:
        for i, s, counts in tasks:
            entry = jobs[i]["entry"]
            log(f"[check] evaluate {describe(entry, counts, s)}")
            parts[i, s] = [(counts, evaluate_entry(entry, results, world=jobs[i]["world"], seed=s, episodes=n_ci,
                                                   uavs=counts, device=device, progress=progress, threads=threads))]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from .experiments import _shard
        log(f"[check] {len(tasks)} evaluations on {workers} worker processes")
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_shard, jobs[i]["entry"], str(results), jobs[i]["world"], s, n_ci, counts, device,
                                   256, threads): (i, s, counts) for i, s, counts in tasks}
            for future in as_completed(futures):
                i, s, counts = futures[future]
                parts.setdefault((i, s), []).append((counts, future.result()[0]))
                log(f"[check] done: {describe(jobs[i]['entry'], counts, s)}")
    return {k: pd.concat([df for _, df in sorted(v, key=lambda p: p[0])], ignore_index=True) for k, v in parts.items()}


def check(results=DEFAULT_RESULTS, *, thresholds=None, n_ci: int | None = None, seed: int | None = None,
          policies=None, judge_as: str | None = None, policy: str | None = None, registry=None, device: str = "cpu",
          out=None, progress: bool = False, stream=None, threads: int | None = DEFAULT_THREADS,
          jobs: int = 1) -> tuple[int, list[dict]]:
    """(exit code, check rows). Exit 0 when every checked row meets its threshold, 1 when some fell
    short, 2 when nothing could be checked (no thresholds file, no rows selected, n_ci mismatch).
    jobs > 1: the evaluations run in that many worker processes (the same numbers as jobs=1)."""
    check_run_args(episodes=n_ci, seed=seed, device=device, threads=threads)
    if int(jobs) < 1:
        raise ValueError(f"--jobs={jobs} must be >= 1")
    stream = stream or sys.stdout
    results = Path(results)
    tpath = Path(thresholds) if thresholds is not None else thresholds_path(results)
    if not tpath.is_file():
        print(f"no thresholds at {tpath}; run `make thresholds` (python -m paper_figures thresholds derive) "
              "after the full evaluation", file=stream)
        return 2, []
    table = pd.read_csv(tpath, dtype={"difficulty": str, "checkpoint": str, "checkpoint_sha256": str},
                        keep_default_na=False)
    if table.empty:
        print(f"{tpath} holds no thresholds", file=stream)
        return 2, []
    file_n = sorted(set(int(v) for v in table["n_ci"]))
    if n_ci is None:
        if len(file_n) != 1:
            print(f"{tpath} mixes n_ci values {file_n}; give --episodes", file=stream)
            return 2, []
        n_ci = file_n[0]
    elif [int(n_ci)] != file_n:
        print(f"the thresholds in {tpath} were derived for n_ci={file_n} episodes per UAV count; --episodes "
              f"{n_ci} would need other margins: rerun `python -m paper_figures thresholds derive --episodes {n_ci}`",
              file=stream)
        return 2, []
    if (policy is None) != (judge_as is None):
        raise ValueError("--policy and --judge-as go together (run --policy in place of the --judge-as rows)")
    if judge_as is not None:
        table = table[table["policy"] == judge_as]
    elif policies:
        table = table[table["policy"].isin(list(policies))]
    if table.empty:
        print(f"no thresholds selected in {tpath} (policies: {judge_as or policies})", file=stream)
        return 2, []
    reg = load_registry(registry, results)
    # one evaluation per distinct (policy, inner, checkpoint, penalty, difficulty, world)
    evaluations: dict[tuple, dict] = {}
    skipped = []
    for r in table.itertuples():
        exp = reg.get(r.experiment)
        if exp is None:
            skipped.append((r.experiment, r.entry, "experiment not in the registry"))
            continue
        try:
            entry = exp.entry(r.entry)
        except KeyError:
            skipped.append((r.experiment, r.entry, "entry not in the registry"))
            continue
        run = entry
        if policy is not None:
            run = Entry(experiment=entry.experiment, name=entry.name, label=entry.label, policy=policy,
                        penalty=entry.penalty, difficulty=entry.difficulty, variant="" if policy in (
                            "frontier", "random") else entry.variant, inner=entry.inner, checkpoint=entry.checkpoint)
        ckpt = run.checkpoint_path(results) if run.needs_checkpoint else None
        if run.needs_checkpoint and not (ckpt and ckpt.is_file()):
            skipped.append((r.experiment, r.entry, f"no checkpoint at {run.checkpoint}"))
            continue
        key = (run.policy, run.inner if run.policy == "half_energy_return" else None, str(ckpt or ""),
               run.action_selection or "", run.penalty, run.difficulty, exp.world)
        job = evaluations.setdefault(key, {"entry": run, "world": exp.world, "rows": [], "uavs": set()})
        job["rows"].append(r)
        job["uavs"].add(int(r.uavs))
        if run.needs_checkpoint and r.checkpoint_sha256 and file_sha256(ckpt) != r.checkpoint_sha256:
            log(f"[check] note: {r.experiment}/{r.entry}: thresholds were derived for checkpoint "
                f"{r.checkpoint_sha256[:12]}, {run.checkpoint} is now {file_sha256(ckpt)[:12]}")
    seeds = sorted(set(int(v) for v in table["seed"])) if seed is None else [int(seed)]
    tables = _evaluate_jobs(list(evaluations.values()), seeds, results, n_ci=n_ci, device=device, progress=progress,
                            threads=threads, workers=int(jobs))
    out_rows = []
    for i, job in enumerate(evaluations.values()):
        entry = job["entry"]
        for s in seeds:
            df = tables[i, s]
            for r in job["rows"]:
                if seed is None and int(r.seed) != s:
                    continue
                part = df[df["uavs"] == int(r.uavs)]
                if r.metric == "exploration_rate":
                    value = 100 * float(part["exploration_rate"].mean())
                else:
                    launched = int(part["launched"].sum())
                    value = 100 * int(part["returned"].sum()) / launched if launched else float("nan")
                ok = value + TOLERANCE >= float(r.threshold)
                out_rows.append({"experiment": r.experiment, "entry": r.entry, "judged_as": r.policy,
                                 "evaluated": entry.policy, "uavs": int(r.uavs), "metric": r.metric, "value": value,
                                 "threshold": float(r.threshold), "shortfall": max(0.0, float(r.threshold) - value),
                                 "status": "ok" if ok else "FAIL"})
    order = {(e, n): i for i, (e, n) in enumerate((r.experiment, r.entry) for r in table.itertuples())}
    out_rows.sort(key=lambda r: (order.get((r["experiment"], r["entry"]), 0), r["metric"], r["uavs"]))
    for exp_name, entry_name, why in skipped:
        print(f"skipped {exp_name}/{entry_name}: {why}", file=stream)
    if out is not None:
        atomic_write_text(Path(out), _csv_text(out_rows, CHECK_COLUMNS))
    if not out_rows:
        print("nothing was checked (every selected row was skipped)", file=stream)
        return 2, out_rows
    failed = [r for r in out_rows if r["status"] != "ok"]
    print(_table(out_rows, CHECK_COLUMNS), file=stream)
    if failed:
        print(f"\nFAILED: {len(failed)} of {len(out_rows)} (experiment, policy, UAVs, metric) rows fell short of "
              f"their thresholds ({tpath}):", file=stream)
        print(_table(failed, CHECK_COLUMNS), file=stream)
        return 1, out_rows
    if skipped:  # a lost checkpoint or a stale thresholds file must not pass unnoticed
        print(f"\nFAILED: {len(skipped)} (experiment, entry) pair(s) of {tpath} could not be checked (see "
              "'skipped' above); restore the checkpoint or rerun `make thresholds`", file=stream)
        return 1, out_rows
    print(f"\nall {len(out_rows)} rows met their thresholds ({tpath}, n_ci={n_ci})", file=stream)
    return 0, out_rows
