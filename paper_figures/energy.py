"""The energy-budget sweep (`make fig-energy`): exploration and return rate against the initial energy.

Every entry of the sweep spec (results/energy/sweep.json: the paper's RTN-Explorer, return on half
energy around it, agents trained at another budget, the map-aware bound and the frontier and random
baselines; learned entries once per action selection) is evaluated in the paper's world with the
initial energies drawn in [b, b + 50] for each budget b (`WorldConfig.with_energy_budget`), for each
UAV count, on episodes 0..episodes-1 of one seed stream (0 by default: the test stream of the tables
and the leaderboard, apart from the training streams 1,000,000 + seed, the validation streams
2,000,000 + seed and the selection stream 3,000,000). Every policy of a cell plays the same episodes; with one range width, episode i also has the
same map, starts and energy offsets at every budget.

Energies in observations are divided by the world's `energy_norm`, which `with_energy_budget` keeps
at the paper world's 450: every budget's observations are on the scale the published agents were
trained with. A learned entry whose checkpoint expects another scale, or was trained in another world
than the spec's `trained_world`, is refused ("wrong checkpoint").

Stage 1, `python -m paper_figures energy-sweep`, writes under the results folder:

    energy/episodes/<entry>.csv        per-episode table: budget_lo, budget_hi, benchmark.evaluate.COLUMNS
    energy/episodes/<entry>.meta.json  what was evaluated (`sweep_key`) and the policy's facts
    energy/missing.json                entries that could not be evaluated (no checkpoint yet, wrong checkpoint)
    energy/energy_sweep.csv            one row per entry x budget x UAV count (SWEEP_COLUMNS), rates in percent

Each (entry, budget, UAV count) cell builds its policy afresh, so a cell's episodes do not depend on
which cells ran before it or in which worker process (the random baseline's draws included). As in
`paper_figures.experiments`, every entry is evaluated afresh by default; --reuse keeps an entry whose
saved table has the same key (policy, checkpoint bytes, budgets, UAV counts, episodes, seed).

Stage 2, `python -m paper_figures fig-energy` (`paper_figures.energy_figure`), draws
paper_figures/fig_energy.png/.pdf from energy_sweep.csv alone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from .experiments import (DEFAULT_RESULTS, DEFAULT_THREADS, REPO, Entry, RegistryError, _check_trained_for, _entry,
                          _same_key, atomic_write_text, check_run_args, dumps, file_sha256, log, policy_facts,
                          read_missing, read_spec_json, set_torch_threads, with_action_selections, write_missing)

FOLDER = "energy"
"""The sweep's folder under the results folder (and its name in missing.json)."""
SPEC_NAME = "sweep.json"
SUMMARY_NAME = "energy_sweep.csv"
FIGURE = "fig_energy"
BASE_WORLD = "paper"
"""The world every budget is derived from."""
SWEEP_COLUMNS = ("entry", "label", "policy", "variant", "trained_world", "action_selection", "budget_lo", "budget_hi",
                 "uavs", "episodes", "exploration_pct", "exploration_lo_pct", "exploration_hi_pct", "return_pct",
                 "return_lo_pct", "return_hi_pct", "returned", "launched", "crashed", "mean_steps", "status", "detail",
                 "seed", "checkpoint", "checkpoint_sha256", "command")
"""Columns of energy/energy_sweep.csv. Exploration: mean of the per-episode rate with a 95 % percentile
bootstrap interval; return: returned / launched pooled over the cell's episodes with a 95 % Wilson
interval (`benchmark.evaluate.summarize`); both in percent, empty where status is not "ok"."""
OK = "ok"
NOT_TRAINED = "not trained yet"
NOT_EVALUATED = "not evaluated yet"
STALE = "stale"
WRONG = "wrong checkpoint"
_FAILURES = (ValueError, RuntimeError, OSError, ImportError)


# ------------------------------------------------------------------------------------------------
# The spec


@dataclass(frozen=True)
class Sweep:
    title: str
    budgets: tuple[int, ...]
    uavs: tuple[int, ...]
    episodes: int
    seed: int
    penalty: str
    difficulty: tuple[int, int]
    entries: tuple[Entry, ...]  # each learned one names the world its checkpoint was trained in (trained_world)

    def world(self, budget: int):
        """The paper's world with initial energies in [budget, budget + 50] (its energy_norm unchanged)."""
        from benchmark.env import world_preset
        return world_preset(BASE_WORLD, self.penalty).with_energy_budget(int(budget))

    def entry(self, name: str) -> Entry:
        for e in self.entries:
            if e.name == name:
                return e
        raise KeyError(name)


def spec_path(results=DEFAULT_RESULTS, explicit=None) -> Path:
    """--spec, else <results>/energy/sweep.json, else the repository's results/energy/sweep.json."""
    if explicit is not None:
        return Path(explicit)
    own = Path(results) / FOLDER / SPEC_NAME
    return own if own.is_file() else REPO / "results" / FOLDER / SPEC_NAME


def _positive_ints(name: str, values, where: str) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in values)
    except (TypeError, ValueError):
        raise RegistryError(f"{where}: {name}={values!r} must be a list of positive integers") from None
    if not out or any(v < 1 for v in out) or any(float(a) != b for a, b in zip(values, out)):
        raise RegistryError(f"{where}: {name}={list(values)!r} must be a non-empty list of positive integers")
    return out


def load_sweep(path=None, results=DEFAULT_RESULTS) -> Sweep:
    """The sweep spec (see spec_path)."""
    from benchmark.env.config import check_difficulty
    path = spec_path(results, path)
    raw = read_spec_json(path, "energy sweep spec")
    where = f"energy sweep spec {path}"
    try:
        difficulty = check_difficulty(raw.get("difficulty", [1, 1]))
    except ValueError as err:
        raise RegistryError(f"{where}: {err}") from None
    penalty = str(raw.get("penalty", "shortest_path"))
    entries = [_entry(FOLDER, {"penalty": penalty, "difficulty": list(difficulty), **e})
               for e in raw.get("entries", [])]
    try:
        entries = with_action_selections(tuple(entries), raw.get("action_selections", ["greedy", "softmax:0.1"]))
    except ValueError as err:
        raise RegistryError(f"{where}: action_selections: {err}") from None
    names = [e.name for e in entries]
    if not names or len(set(names)) != len(names):
        raise RegistryError(f"{where}: entry names must be unique and at least one; got {names}")
    seed = int(raw.get("seed", 0))
    if seed < 0:
        raise RegistryError(f"{where}: seed={seed} must be >= 0")
    return Sweep(title=str(raw.get("title", "Energy-budget sweep")),
                 budgets=tuple(sorted(set(_positive_ints("budgets", raw.get("budgets", []), where)))),
                 uavs=_positive_ints("uavs", raw.get("uavs", [2, 4]), where),
                 episodes=_positive_ints("episodes", [raw.get("episodes", 50)], where)[0], seed=seed,
                 penalty=penalty, difficulty=difficulty, entries=entries)


# ------------------------------------------------------------------------------------------------
# Files


def sweep_dir(results) -> Path:
    return Path(results) / FOLDER


def episodes_csv(results, entry: str) -> Path:
    return sweep_dir(results) / "episodes" / f"{entry}.csv"


def meta_path(results, entry: str) -> Path:
    return sweep_dir(results) / "episodes" / f"{entry}.meta.json"


def summary_path(results) -> Path:
    return sweep_dir(results) / SUMMARY_NAME


def world_name(lo: int, hi: int) -> str:
    """The `world` column of a budget's episodes: the paper's world at energy lo..hi."""
    return f"{BASE_WORLD}_energy_{int(lo)}_{int(hi)}"


def sweep_key(sweep: Sweep, entry: Entry, results, *, budgets, uavs, episodes: int, seed: int) -> dict:
    """What determines an entry's per-episode table (two equal keys give equal tables)."""
    ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
    worlds = [sweep.world(b) for b in budgets]
    return {"policy": entry.policy, "inner": entry.inner if entry.policy == "half_energy_return" else None,
            "variant": entry.variant if entry.needs_checkpoint else "",
            "trained_world": trained_world(entry),
            "checkpoint_sha256": file_sha256(ckpt) if ckpt and ckpt.is_file() else "",
            "action_selection": entry.action_selection, "penalty": sweep.penalty,
            "difficulty": list(sweep.difficulty), "energy_ranges": [list(w.energy_range) for w in worlds],
            "energy_norm": worlds[0].energy_norm, "uavs": [int(n) for n in uavs], "episodes": int(episodes),
            "seed": int(seed)}


def sweep_command(budgets, uavs, episodes: int, seed: int, results=DEFAULT_RESULTS) -> str:
    """The command line that makes these rows (the `command` column)."""
    out = (f"python -m paper_figures energy-sweep --budgets {' '.join(map(str, budgets))} "
           f"--uavs {' '.join(map(str, uavs))} --episodes {int(episodes)} --seed {int(seed)}")
    if Path(results).resolve() != DEFAULT_RESULTS.resolve():
        out += f" --results {results}"
    return out


# ------------------------------------------------------------------------------------------------
# Stage 1


def make_entry_policy(entry: Entry, results, config, *, seed: int, device: str = "auto",
                      threads: int | None = DEFAULT_THREADS):
    """The entry's policy for a world `config` (built through suite.registry)."""
    if entry.needs_checkpoint:
        set_torch_threads(threads)
    from suite.registry import make_policy
    ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
    return make_policy(entry.policy, checkpoint=str(ckpt) if ckpt else None, device=device, world_config=config,
                       seed=seed, inner=entry.inner or "rtn", action_selection=entry.action_selection or None)


def trained_world(entry: Entry) -> str:
    """The world preset the entry's checkpoint was trained in ("" for a baseline)."""
    return entry.trained_world if entry.needs_checkpoint else ""


def check_agent(entry: Entry, info: dict, config) -> str | None:
    """Why a loaded learned policy is not the entry's agent (variant, penalty, difficulty, training world)
    or cannot read this world's energies (another energy scale); None when it is fine."""
    problems = [p for p in [_check_trained_for(entry, info)] if p]
    inner = info.get("inner", {}) if entry.policy == "half_energy_return" else info
    scale = inner.get("energy_scale")
    if scale is not None and float(scale) != float(config.energy_scale):
        problems.append(f"reads energies divided by {scale}, but the sweep's worlds divide them by "
                        f"{config.energy_scale:g}")
    return "; ".join(problems) or None


def evaluate_cell(entry: Entry, results, config, *, uavs: int, episodes: int, seed: int, difficulty, penalty: str,
                  device: str = "auto", batch_size: int = 256, threads: int | None = DEFAULT_THREADS,
                  progress: bool = False):
    """Per-episode DataFrame of one entry in one budget's world at one UAV count (a fresh policy)."""
    from benchmark.evaluate import evaluate
    policy = make_entry_policy(entry, results, config, seed=seed, device=device, threads=threads)
    df = evaluate(policy, uavs=[int(uavs)], episodes=episodes, seed=seed, difficulty=difficulty, world=config,
                  penalty=penalty, batch_size=batch_size, progress=progress)
    lo, hi = (int(v) for v in config.energy_range)
    df["world"] = world_name(lo, hi)
    df.insert(0, "budget_hi", hi)
    df.insert(0, "budget_lo", lo)
    df.attrs["policy_info"] = policy_facts(policy.describe())
    return df


def _cell_task(entry, results, config, uavs, episodes, seed, difficulty, penalty, device, batch_size, threads):
    """One cell in a worker process: (per-episode rows, policy facts, wall s)."""
    t0 = time.perf_counter()
    df = evaluate_cell(entry, results, config, uavs=uavs, episodes=episodes, seed=seed, difficulty=difficulty,
                       penalty=penalty, device=device, batch_size=batch_size, threads=threads)
    return df, df.attrs.get("policy_info", {}), time.perf_counter() - t0


def _cell_line(df) -> str:
    ret = df["returned"].sum() / max(int(df["launched"].sum()), 1)
    return f"exploration {100 * df['exploration_rate'].mean():.1f} %, return {100 * ret:.1f} %"


def _run_cells(cells, results, sweep: Sweep, *, episodes: int, seed: int, device: str, batch_size: int, threads,
               jobs: int, progress: bool) -> dict:
    """{(entry name, budget, uavs): (df, facts) or the exception it raised}, with a log line per cell."""
    out = {}
    total, t_all = len(cells), time.perf_counter()

    def done_line(k, entry, budget, n, wall, text):
        elapsed = time.perf_counter() - t_all
        left = elapsed / k * (total - k)
        w = sweep.world(budget)
        log(f"[fig-energy] {k}/{total} cells: {entry.name}, energy {w.energy_range[0]}-{w.energy_range[1]}, "
            f"{n} UAVs: {text} ({wall:.1f} s; {elapsed:.0f} s elapsed, about {left:.0f} s left)")

    args = lambda e, b, n: (e, str(results), sweep.world(b), n, episodes, seed, sweep.difficulty, sweep.penalty,
                            device, batch_size, threads)
    if jobs <= 1:
        for k, (e, b, n) in enumerate(cells, 1):
            t0 = time.perf_counter()
            try:
                df = evaluate_cell(e, results, sweep.world(b), uavs=n, episodes=episodes, seed=seed,
                                   difficulty=sweep.difficulty, penalty=sweep.penalty, device=device,
                                   batch_size=batch_size, threads=threads, progress=progress)
                out[(e.name, b, n)] = (df, df.attrs.get("policy_info", {}))
                text = _cell_line(df)
            except _FAILURES as err:
                out[(e.name, b, n)], text = err, f"FAILED: {err}"
            done_line(k, e, b, n, time.perf_counter() - t0, text)
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    log(f"[fig-energy] {total} cells on {jobs} worker processes")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(_cell_task, *args(e, b, n)): (e, b, n) for e, b, n in cells}
        for k, future in enumerate(as_completed(futures), 1):
            e, b, n = futures[future]
            try:
                df, facts, wall = future.result()
                out[(e.name, b, n)] = (df, facts)
                text = _cell_line(df)
            except _FAILURES as err:
                out[(e.name, b, n)], text, wall = err, f"FAILED: {err}", float("nan")
            done_line(k, e, b, n, wall, text)
    return out


def run_sweep(results=DEFAULT_RESULTS, *, spec=None, budgets=None, uavs=None, episodes: int | None = None,
              seed: int | None = None, policies=None, entries=None, device: str = "auto", batch_size: int = 256,
              threads: int | None = DEFAULT_THREADS, jobs: int = 1, reuse: bool = False,
              progress: bool = False) -> dict:
    """Stage 1: evaluate the selected entries at every budget and UAV count, then write energy_sweep.csv.

    Returns {"evaluated", "reused", "missing", "failed": [entry names], "seconds": {entry or "total": s},
    "summary": path of energy_sweep.csv}. jobs > 1: the cells run in that many worker processes (the same
    tables as jobs=1)."""
    results = Path(results)
    sweep = load_sweep(spec, results)
    budgets = tuple(sorted(set(_positive_ints("--budgets", budgets, "energy-sweep")))) if budgets else sweep.budgets
    uavs = tuple(int(n) for n in (uavs or sweep.uavs))
    episodes = int(sweep.episodes if episodes is None else episodes)
    seed = int(sweep.seed if seed is None else seed)
    check_run_args(episodes=episodes, seed=seed, uavs=uavs, batch_size=batch_size, device=device, threads=threads)
    if int(jobs) < 1:
        raise RegistryError(f"--jobs={jobs} must be >= 1")
    names = [e.name for e in sweep.entries]
    if entries:
        unknown = sorted(set(entries) - set(names))
        if unknown:
            raise RegistryError(f"the energy sweep has no entries {', '.join(unknown)}; entries: {', '.join(names)}")
    chosen = [e for e in sweep.entries if (not policies or e.policy in policies) and (not entries or e.name in entries)]
    missing = read_missing(results, FOLDER)
    report = {"evaluated": [], "reused": [], "missing": [], "failed": [], "seconds": {}}
    t_all = time.perf_counter()
    todo = {}
    for entry in chosen:
        ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
        if entry.needs_checkpoint and not (ckpt and ckpt.is_file()):
            log(f"[fig-energy] SKIP {entry.name}: no checkpoint at {ckpt}; train it with {entry.train_hint()}")
            missing[entry.name] = {"entry": entry.name, "reason": NOT_TRAINED, "checkpoint": entry.checkpoint,
                                   "train": entry.train_hint()}
            report["missing"].append(entry.name)
            continue
        key = sweep_key(sweep, entry, results, budgets=budgets, uavs=uavs, episodes=episodes, seed=seed)
        if reuse and episodes_csv(results, entry.name).is_file() and _same_key(meta_path(results, entry.name), key):
            log(f"[fig-energy] up to date: {entry.name} ({episodes_csv(results, entry.name)}; without --reuse it is "
                "re-evaluated)")
            report["reused"].append(entry.name)
            report["seconds"][entry.name] = 0.0
            missing.pop(entry.name, None)
            continue
        problem = None
        if entry.needs_checkpoint:  # the checkpoint is this entry's agent: checked once, before any cell
            try:
                config = sweep.world(budgets[0])
                policy = make_entry_policy(entry, results, config, seed=seed, device=device, threads=threads)
                problem = check_agent(entry, policy.describe(), config)
            except _FAILURES as err:
                problem = str(err)
        if problem:
            log(f"[fig-energy] FAILED {entry.name}: {problem}")
            missing[entry.name] = {"entry": entry.name, "reason": WRONG, "error": problem,
                                   "checkpoint": entry.checkpoint, "train": entry.train_hint()}
            report["failed"].append(entry.name)
            continue
        todo[entry.name] = (entry, key)
    # The longest cells first (largest budget, learned policies, larger teams): the pool's tail stays short.
    cells = sorted(((e, b, n) for e, _ in todo.values() for b in budgets for n in uavs),
                   key=lambda c: (-c[1], not c[0].needs_checkpoint, -c[2]))
    if cells:
        log(f"[fig-energy] evaluating {len(todo)} entries x {len(budgets)} budgets x UAVs {list(uavs)}: "
            f"{len(cells)} cells of {episodes} episodes (seed {seed})")
    ran = _run_cells(cells, results, sweep, episodes=episodes, seed=seed, device=device, batch_size=batch_size,
                     threads=threads, jobs=int(jobs), progress=progress)
    import pandas as pd
    for name, (entry, key) in todo.items():
        parts = [ran[(name, b, n)] for b in budgets for n in uavs]
        bad = [p for p in parts if isinstance(p, Exception)]
        if bad:
            missing[name] = {"entry": name, "reason": WRONG, "error": str(bad[0]), "checkpoint": entry.checkpoint or "",
                             "train": entry.train_hint()}
            report["failed"].append(name)
            continue
        df = pd.concat([p[0] for p in parts], ignore_index=True)
        atomic_write_text(episodes_csv(results, name), df.to_csv(index=False))
        atomic_write_text(meta_path(results, name), dumps({"sweep": FOLDER, "entry": name, "key": key,
                                                           "checkpoint": entry.checkpoint or "",
                                                           "policy_info": parts[0][1]}))
        missing.pop(name, None)
        report["evaluated"].append(name)
    report["seconds"]["total"] = time.perf_counter() - t_all
    write_missing(results, FOLDER, missing, names)
    report["summary"] = write_summary(results, sweep, budgets=budgets, uavs=uavs, episodes=episodes, seed=seed)
    return report


# ------------------------------------------------------------------------------------------------
# The summary


def entry_status(sweep: Sweep, entry: Entry, results, missing: dict, key: dict) -> tuple[str, str]:
    """(status, detail) of an entry's saved table against the current key; numbers only for "ok"."""
    ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
    if entry.needs_checkpoint and not (ckpt and ckpt.is_file()):
        return NOT_TRAINED, f"no checkpoint at {entry.checkpoint}; train it with {entry.train_hint()}"
    m = missing.get(entry.name)
    if m and m.get("reason") == WRONG:
        return WRONG, str(m.get("error", WRONG))
    if not episodes_csv(results, entry.name).is_file():
        return NOT_EVALUATED, "run make fig-energy"
    if not _same_key(meta_path(results, entry.name), key):
        return STALE, "the saved table is of other settings or another checkpoint; run make fig-energy"
    return OK, ""


def write_summary(results, sweep: Sweep, *, budgets, uavs, episodes: int, seed: int) -> Path:
    """energy/energy_sweep.csv: one row per entry x budget x UAV count (SWEEP_COLUMNS), from the saved
    per-episode tables whose key matches these settings; the other entries' rows carry their status."""
    import pandas as pd
    from benchmark.evaluate import summarize
    missing = read_missing(results, FOLDER)
    command = sweep_command(budgets, uavs, episodes, seed, results)
    rows = []
    for entry in sweep.entries:
        key = sweep_key(sweep, entry, results, budgets=budgets, uavs=uavs, episodes=episodes, seed=seed)
        status, detail = entry_status(sweep, entry, results, missing, key)
        frame = None
        if status == OK:
            frame = pd.read_csv(episodes_csv(results, entry.name), keep_default_na=False,
                                dtype={"variant": str, "difficulty": str, "checkpoint_sha256": str,
                                       "action_selection": str})
        for b in budgets:
            lo, hi = sweep.world(b).energy_range
            for n in uavs:
                row = {"entry": entry.name, "label": entry.label, "policy": entry.policy,
                       "variant": entry.variant if entry.needs_checkpoint else "",
                       "trained_world": trained_world(entry),
                       "action_selection": entry.action_selection, "budget_lo": lo, "budget_hi": hi, "uavs": n,
                       "status": status, "detail": detail, "seed": seed, "checkpoint": entry.checkpoint or "",
                       "checkpoint_sha256": key["checkpoint_sha256"], "command": command}
                part = None if frame is None else frame[(frame["budget_lo"] == lo) & (frame["uavs"] == n)]
                if part is not None and len(part):
                    s = summarize(part).iloc[0]
                    row.update({"episodes": int(s["episodes"]), "exploration_pct": 100 * s["exploration"],
                                "exploration_lo_pct": 100 * s["exploration_lo"],
                                "exploration_hi_pct": 100 * s["exploration_hi"],
                                "return_pct": 100 * s["return_rate"], "return_lo_pct": 100 * s["return_lo"],
                                "return_hi_pct": 100 * s["return_hi"], "returned": int(s["returned"]),
                                "launched": int(s["launched"]), "crashed": int(s["crashed"]),
                                "mean_steps": float(s["steps"])})
                elif status == OK:
                    row["status"], row["detail"] = NOT_EVALUATED, "no episodes of this cell in the saved table"
                rows.append(row)
    df = pd.DataFrame(rows, columns=list(SWEEP_COLUMNS))
    for c in ("episodes", "returned", "launched", "crashed"):
        df[c] = df[c].astype("Int64")
    path = summary_path(results)
    atomic_write_text(path, df.to_csv(index=False))
    return path
