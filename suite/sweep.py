"""`python -m benchmark sweep`: train and evaluate a grid of configurations, on one machine or on Ray.

A sweep is the cartesian product variants x penalties x difficulties x seeds (each a *cell*), trained
with one preset (agents.run.train), each trained policy evaluated with the harness (benchmark.evaluate)
on the world, penalty and difficulty it was trained on, and everything gathered into one tidy CSV and
the markdown tables of the reproduction targets (mean and 95 % Student-t interval across seeds).

Layout of a sweep folder (``--out``)::

    sweep.json                 settings, cells, command, git commit (written by the driver)
    runs/<cell id>/            the trainer's run folder + evaluation.csv (per episode) + sweep.log
    cells/<cell id>.json       status record of the cell: running / done / failed (error, traceback)
    episodes.csv               every per-episode row of every done cell (the tidy table)
    per_seed.csv               one row per cell and UAV count (the per-seed means)
    summary.csv                one row per (variant, penalty, difficulty, UAV count): across-seed mean,
                               sd, t-interval, number of seeds
    summary.md                 the tables: one per (penalty, difficulty), variants x UAV counts

Resumability: a cell whose ``evaluation.csv`` exists is done and never touched again; a run folder
with ``policy.pt`` is trained; one with checkpoints but no ``policy.pt`` is resumed from its newest
checkpoint (exact for a given seed, see agents.run); anything else is trained from scratch. A cell
that raises is recorded as failed (error and traceback in its record) and the others go on; a rerun
of the same command retries it. Both backends call the same `run_cell`, so they write the same
files for the same seeds.

Wiring module (like suite.registry): agents, torch and ray are imported inside functions only,
so ``--help`` needs neither.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import itertools
import json
import math
import os
import shlex
import socket
import sys
import time
import traceback
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_DIR = ROOT / "results" / "bench"
BENCH_FILE = BENCH_DIR / "bench-2026-12-15-24485d7.json"  # the reference machine's full bench run
"""Measured speed figures (`python -m benchmark bench --json` on the 2-core CPU reference machine)."""
SWEEP_FORMAT = "rtn-explorer-sweep"
SWEEP_VERSION = 1

GRID_KEYS = ("variants", "penalties", "difficulties", "seeds")
"""The axes of the grid; a rerun may extend them."""
SETTING_KEYS = ("preset", "world", "steps", "set", "continue_from", "episodes", "uavs", "eval_seed",
                "action_selections")
"""What every cell of a sweep shares; a rerun into the same folder must agree on every one."""
RUN_KEYS = ("backend", "workers", "address", "cpus_per_run", "gpus_per_run", "retries", "rate")
"""How this invocation runs (may differ between reruns)."""
CONFIG_KEYS = GRID_KEYS + SETTING_KEYS + RUN_KEYS + ("out",)
"""Keys a --config JSON file may hold (the flag names with '_' for '-')."""
DIFFICULTIES = ((1, 1), (1, 2), (2, 1), (2, 2))
DEFAULT_SEEDS = (0, 1, 2)
DEFAULT_UAVS = (2, 3, 4, 5, 6)
DEFAULT_ACTION_SELECTIONS = ("greedy", "softmax:0.1")
"""Each trained policy is evaluated under each: argmax, and the paper's Eq. 28 soft-max (beta = 0.1)."""
LEGACY_ACTION_SELECTIONS = ("greedy",)
"""What a sweep folder recorded before its settings held action_selections was evaluated with."""
LEGACY_SETTINGS = {"continue_from": None, "action_selections": list(LEGACY_ACTION_SELECTIONS)}
"""The settings a sweep.json written before they existed stands for."""
BACKENDS = ("local", "ray")
RESERVED_FIELDS = {
    "preset": "--preset", "variant": "--variants", "penalty": "--penalties", "difficulty": "--difficulties",
    "seed": "--seeds", "world": "--world", "total_gradient_steps": "--steps", "threads": "--cpus-per-run",
    "device": "--gpus-per-run",
}
"""TrainConfig fields that --set may not change (their flag is given instead)."""

VARIANT_LABELS = {
    "none": "No processing",
    "global_local": "Global-Local",
    "centering": "Centering",
    "global_local+centering": "Global-Local + Centering (RTN-Explorer)",
}
"""Table 2's names of the map-processing variants (as in results/experiments.json)."""
PENALTY_LABELS = {"shortest_path": "Shortest path", "euclidean": "Euclidean", "manhattan": "Manhattan",
                  "constant": "Constant"}
"""Fig. 4's names of the landing-failure penalties."""
CELL_COLUMNS = ("cell", "preset", "variant", "penalty", "difficulty", "world", "train_seed", "gradient_steps")
"""Columns the sweep puts in front of benchmark.evaluate.COLUMNS (whose `seed` becomes `eval_seed`)."""
EXCLUDE_FROM_COMPARISON = ("checkpoint_sha256",)
"""Columns of episodes.csv that differ between identical runs (a file hash over wall-clock counters)."""
LOCK_WAIT_S = 120.0
"""How long a worker waits for the lock of a cell another (dying) process still holds."""


class SweepError(ValueError):
    """A bad grid, setting or sweep folder: the message names the flag and the allowed values."""


# ================================================================================================
# 1. The grid: flags + config file + the folder's sweep.json -> settings and cells
# ================================================================================================


def cell_id(variant: str, penalty: str, difficulty, seed: int) -> str:
    """Stable, file-name-safe id of a cell, e.g. ``global_local+centering__shortest_path__d1-1__s0``."""
    d = tuple(int(v) for v in difficulty)
    return f"{variant}__{penalty}__d{d[0]}-{d[1]}__s{int(seed)}"


def _names(flag: str, values, allowed) -> list[str]:
    values = values.replace(",", " ").split() if isinstance(values, str) else list(values)
    if not values:
        raise SweepError(f"{flag}: give at least one value; allowed values: {', '.join(allowed)}")
    for v in values:
        if v not in allowed:
            raise SweepError(f"{flag}={v!r} is not valid; allowed values: {', '.join(allowed)}")
    return list(dict.fromkeys(values))


def _difficulty(flag: str, value) -> tuple[int, int]:
    text = value if isinstance(value, str) else ",".join(str(v) for v in value)
    parts = [p for p in text.replace("-", ",").replace(" ", ",").split(",") if p]
    allowed = " ".join(f"{a},{b}" for a, b in DIFFICULTIES)
    try:
        d = tuple(int(p) for p in parts)
    except ValueError:
        d = ()
    if d not in DIFFICULTIES:
        raise SweepError(f"{flag}={value!r} is not valid; allowed values: {allowed} "
                         "(pairs D_M,D_T with entries in {1, 2})")
    return d


def _ints(flag: str, values, lo: int = 0, hi: int | None = None) -> list[int]:
    values = [values] if isinstance(values, (int, str)) else list(values)
    if not values:
        raise SweepError(f"{flag}: give at least one value")
    out = []
    for v in values:
        try:
            i = int(v)
            if isinstance(v, bool) or float(v) != i:
                raise ValueError
        except (TypeError, ValueError):
            raise SweepError(f"{flag}={v!r} is not an integer") from None
        if i < lo or (hi is not None and i > hi):
            raise SweepError(f"{flag}={i} is not valid; allowed values: {lo}..{hi if hi is not None else ''}")
        out.append(i)
    return list(dict.fromkeys(out))


def _overrides(items) -> dict:
    """--set KEY=VALUE items (or a config file's {"key": value}) -> validated TrainConfig overrides."""
    from agents.config import FIELD_NAMES, parse_field

    names = sorted(name for name in FIELD_NAMES if name not in RESERVED_FIELDS)
    pairs = []
    if isinstance(items, dict):
        pairs = list(items.items())
    else:
        for item in items or []:
            if "=" not in str(item):
                raise SweepError(f"--set {item!r}: expected KEY=VALUE")
            key, _, value = str(item).partition("=")
            pairs.append((key.strip(), value.strip()))
    out = {}
    for key, value in pairs:
        if key in RESERVED_FIELDS:
            raise SweepError(f"--set {key}: set it with {RESERVED_FIELDS[key]} instead")
        if key not in names:
            raise SweepError(f"--set {key!r} is not a TrainConfig field; allowed values: {', '.join(names)}")
        try:
            out[key] = parse_field(key, value)
        except ValueError as err:
            raise SweepError(str(err)) from None
    return dict(sorted(out.items()))


def _read_config_file(path: str) -> dict:
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as err:
        raise SweepError(f"--config {path}: cannot read it ({err.strerror or err})") from None
    except ValueError as err:
        raise SweepError(f"--config {path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise SweepError(f"--config {path}: expected a JSON object with keys {', '.join(CONFIG_KEYS)}")
    data = {k.replace("-", "_"): v for k, v in data.items()}
    unknown = sorted(set(data) - set(CONFIG_KEYS))
    if unknown:
        raise SweepError(f"--config {path}: unknown key(s) {', '.join(unknown)}; allowed values: "
                         f"{', '.join(CONFIG_KEYS)}")
    return data


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, default=str)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def resolve(args: argparse.Namespace) -> dict:
    """Settings, grid and cells of this invocation from (in this order of precedence) the flags, the
    --config file, the folder's sweep.json and the defaults. Raises SweepError naming the flag."""
    from agents.config import PRESETS, make_config
    from agents.processing import VARIANTS
    from benchmark.env.config import DEFAULT_WORLD, PENALTIES, WORLD_PRESETS, EpisodeSpec

    given = {k: getattr(args, k) for k in CONFIG_KEYS if getattr(args, k, None) is not None}
    given.pop("config", None)
    file = _read_config_file(args.config) if args.config else {}
    picked = {**file, **given}
    out = Path(picked.get("out") or "runs/sweep")
    stored = _read_json(out / "sweep.json") if (out / "sweep.json").is_file() else None
    if (out / "sweep.json").exists() and not stored:
        raise SweepError(f"--out {out}: sweep.json is unreadable; repair or remove it")
    if stored and stored.get("format") != SWEEP_FORMAT:
        raise SweepError(f"--out {out}: sweep.json is not a sweep record (format {stored.get('format')!r})")
    old = (stored or {}).get("settings", {})
    old_grid = (stored or {}).get("grid", {})

    def pick(key, default):
        if key in picked:
            return picked[key], True
        if key in old:
            return old[key], False
        return default, False

    # --- settings (shared by every cell) ------------------------------------------------------
    preset = pick("preset", "cpu")[0]
    if preset not in PRESETS:
        raise SweepError(f"--preset={preset!r} is not valid; allowed values: {', '.join(PRESETS)}")
    world = pick("world", DEFAULT_WORLD)[0]
    if world not in WORLD_PRESETS:
        raise SweepError(f"--world={world!r} is not valid; allowed values: {', '.join(WORLD_PRESETS)}")
    steps = pick("steps", None)[0]
    steps = PRESETS[preset].total_gradient_steps if steps is None else _ints("--steps", [steps], lo=1)[0]
    if "set" in picked:  # the file's overrides, then the flags' (per key)
        overrides = {**_overrides(file.get("set") or {}), **_overrides(given.get("set") or [])}
        overrides = dict(sorted(overrides.items()))
    else:
        overrides = _overrides(old.get("set") or {})
    continue_from = pick("continue_from", None)[0]
    if continue_from is not None and not (Path(continue_from) / "agent.pt").is_file():
        raise SweepError(f"--continue-from={continue_from!r} holds no agent.pt (a published run folder, e.g. "
                         "results/checkpoints/table2/global_local+centering)")
    start_step = 0
    if continue_from is not None:
        from agents.checkpoint import POLICY_FORMAT, load_checkpoint

        start_step = int(load_checkpoint(Path(continue_from) / "agent.pt", POLICY_FORMAT)["counters"]["grad_steps"])
        if start_step >= steps:
            raise SweepError(f"--steps={steps}: the run in --continue-from {continue_from} is already at gradient "
                             f"step {start_step}")
    selections = pick("action_selections", list(LEGACY_ACTION_SELECTIONS if stored else DEFAULT_ACTION_SELECTIONS))[0]
    selections = list(dict.fromkeys(_as_list(selections)))
    try:
        from benchmark.policy import ActionSelection

        selections = [str(ActionSelection.parse(a)) for a in selections]
    except ValueError as err:
        raise SweepError(f"--action-selections: {err}") from None
    episodes = _ints("--episodes", [pick("episodes", 100)[0]], lo=1)[0]
    uavs = sorted(_ints("--uavs", pick("uavs", list(DEFAULT_UAVS))[0], lo=1, hi=6))
    eval_seed = _ints("--eval-seed", [pick("eval_seed", 0)[0]], lo=0)[0]
    settings = {"preset": preset, "world": world, "steps": steps, "set": overrides, "continue_from": continue_from,
                "episodes": episodes, "uavs": uavs, "eval_seed": eval_seed, "action_selections": selections}
    if stored:
        for key in SETTING_KEYS:
            recorded = old.get(key, LEGACY_SETTINGS.get(key))
            if (key in old or key in LEGACY_SETTINGS) and recorded != settings[key]:
                flag = "--set" if key == "set" else "--" + key.replace("_", "-")
                raise SweepError(f"{flag}={settings[key]!r} differs from the sweep in {out} ({recorded!r}); every "
                                 "cell of a sweep shares its settings: use another --out")

    # --- the grid ------------------------------------------------------------------------------
    def axis(key, default):
        return picked[key] if key in picked else old_grid.get(key, default)

    variants = _names("--variants", axis("variants", list(VARIANTS)), VARIANTS)
    penalties = _names("--penalties", axis("penalties", list(PENALTIES)), PENALTIES)
    difficulties = list(dict.fromkeys(_difficulty("--difficulties", d)
                                      for d in _as_list(axis("difficulties", [list(d) for d in DIFFICULTIES]))))
    seeds = _ints("--seeds", axis("seeds", list(DEFAULT_SEEDS)), lo=0)
    grid_given = any(k in picked for k in GRID_KEYS)

    # --- run options ---------------------------------------------------------------------------
    backend = picked.get("backend", "local")
    if backend not in BACKENDS:
        raise SweepError(f"--backend={backend!r} is not valid; allowed values: {', '.join(BACKENDS)}")
    cpus = picked.get("cpus_per_run")
    cpus = max(1, PRESETS[preset].speed.threads) if cpus is None else _ints("--cpus-per-run", [cpus], lo=1)[0]
    gpus = picked.get("gpus_per_run", 0)
    try:
        gpus = float(gpus)
    except (TypeError, ValueError):
        raise SweepError(f"--gpus-per-run={gpus!r} is not a number") from None
    if gpus < 0:
        raise SweepError(f"--gpus-per-run={gpus} must be >= 0")
    workers = picked.get("workers")
    if workers is not None:
        workers = _ints("--workers", [workers], lo=1)[0]
    retries = _ints("--retries", [picked.get("retries", 2)], lo=0)[0]
    rate = picked.get("rate")
    if rate is not None:
        try:
            rate = float(rate)
        except (TypeError, ValueError):
            raise SweepError(f"--rate={rate!r} is not a number") from None
        if not rate > 0:
            raise SweepError(f"--rate={rate} must be > 0 (gradient steps per second of one run)")
    device = "cuda" if gpus > 0 else "cpu"

    # --- cells: validate one full TrainConfig per cell now (fail fast, before any work) ------------
    def make_cell(v, p, d, s):
        try:
            cfg = make_config(preset, variant=v, episode=EpisodeSpec(world, p, tuple(d)), seed=int(s),
                              total_gradient_steps=steps, threads=cpus, device=device, **overrides)
        except (TypeError, ValueError) as err:
            raise SweepError(f"--set: {err}") from None
        if continue_from is not None:
            from agents.run import continued_config

            try:
                cfg = continued_config(continue_from, cfg)
            except ValueError as err:
                raise SweepError(f"--continue-from: {err}") from None
        return {"id": cell_id(v, p, d, s), "variant": v, "penalty": p, "difficulty": [int(d[0]), int(d[1])],
                "seed": int(s), "config": cfg.to_dict(),
                "continue_from": continue_from, "start_step": start_step,
                "evaluation": {"episodes": episodes, "uavs": uavs, "seed": eval_seed, "world": world,
                               "action_selections": selections},
                "threads": cpus, "device": device}

    selected = [make_cell(v, p, d, s) for v, p, d, s in itertools.product(variants, penalties, difficulties, seeds)]
    known = {c["id"]: c for c in (stored or {}).get("cells", [])}
    if stored and not grid_given:  # a plain rerun: every cell the sweep holds, in its order
        selected = [make_cell(c["variant"], c["penalty"], c["difficulty"], c["seed"]) for c in known.values()] or selected
    ids = {c["id"] for c in selected}
    all_cells = [{k: c[k] for k in ("id", "variant", "penalty", "difficulty", "seed")} for c in known.values()]
    all_cells += [{k: c[k] for k in ("id", "variant", "penalty", "difficulty", "seed")} for c in selected
                  if c["id"] not in known]
    union = {
        "variants": _ordered(variants + old_grid.get("variants", []), VARIANTS),
        "penalties": _ordered(penalties + old_grid.get("penalties", []), PENALTIES),
        "difficulties": [list(d) for d in _ordered([tuple(d) for d in difficulties]
                                                    + [tuple(d) for d in old_grid.get("difficulties", [])],
                                                    DIFFICULTIES)],
        "seeds": sorted(set(seeds) | set(old_grid.get("seeds", []))),
    }
    return {"out": out, "stored": stored, "settings": settings, "grid": union,
            "selected_grid": {"variants": variants, "penalties": penalties,
                              "difficulties": [list(d) for d in difficulties], "seeds": seeds},
            "cells": selected, "all_cells": all_cells, "new_cells": [c for c in all_cells if c["id"] not in known],
            "selected_ids": ids, "backend": backend, "cpus_per_run": cpus, "gpus_per_run": gpus,
            "workers": workers, "address": picked.get("address"), "retries": retries, "rate": rate,
            "device": device}


def _as_list(value):
    if isinstance(value, str):
        return value.split()
    return list(value)


def _ordered(values, order):
    seen = set(values)
    return [v for v in order if v in seen]


# ================================================================================================
# 2. One cell: train (or resume, or skip), evaluate, record. Runs in a worker (local or Ray).
# ================================================================================================


def cell_paths(out_dir, cid: str) -> dict:
    out = Path(out_dir)
    run = out / "runs" / cid
    return {"run": run, "evaluation": run / "evaluation.csv", "policy": run / "policy.pt",
            "record": out / "cells" / f"{cid}.json", "lock": out / "cells" / f".{cid}.lock", "log": run / "sweep.log"}


def cell_state(out_dir, cid: str) -> str:
    """'done' (evaluation.csv), 'trained' (policy.pt), 'resume from step N', 'partial' or 'new'."""
    p = cell_paths(out_dir, cid)
    if p["evaluation"].is_file():
        return "done"
    if p["policy"].is_file():
        return "trained, not evaluated"
    ckpt = p["run"] / "checkpoints"
    steps = sorted(int(f.name[5:-3]) for f in ckpt.glob("ckpt_*.pt")) if ckpt.is_dir() else []
    if steps:
        return f"resume from step {steps[-1]}"
    return "new"


@contextlib.contextmanager
def _cell_lock(path: Path, wait_s: float = LOCK_WAIT_S):
    """An exclusive flock on the cell's lock file, waited for up to wait_s (a killed sweep's worker
    may still be dying); a TimeoutError after that."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"cell lock {path} is held by another process for more than {wait_s:.0f} s "
                                       "(another sweep working on this folder?)") from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)  # releases the lock


def _train_cell(cell: dict, run_dir: Path) -> tuple[str, int]:
    """Train, resume or skip (`agents.run.train_cell`); returns (what was done, gradient steps of the final
    policy). A run killed before its first checkpoint holds nothing to resume: it starts again (the
    cell's own log stays)."""
    import torch

    from agents.config import config_from_dict
    from agents.run import train_cell

    cfg = config_from_dict(cell["config"])
    torch.set_num_threads(max(1, int(cell["threads"])))
    return train_cell(cfg, run_dir, progress=False, keep=("sweep.log",),
                      continue_from=cell.get("continue_from"))


def _evaluate_cell(cell: dict, run_dir: Path, gradient_steps: int):
    """Per-episode results of the cell's policy.pt on its world, penalty and difficulty, under each of
    its action selections (seeded by the evaluation seed, as `python -m benchmark evaluate --seed`)."""
    import pandas as pd

    from benchmark.env import EpisodeSpec
    from benchmark.evaluate import evaluate
    from suite.registry import make_policy

    ev = cell["evaluation"]
    spec = EpisodeSpec(ev["world"], cell["penalty"], tuple(cell["difficulty"]))
    frames = []
    for selection in ev.get("action_selections", LEGACY_ACTION_SELECTIONS):
        policy = make_policy("rtn", checkpoint=str(run_dir / "policy.pt"), device=cell["device"], seed=ev["seed"],
                             action_selection=selection)
        frames.append(evaluate(policy, spec=spec, uavs=ev["uavs"], episodes=ev["episodes"], seed=ev["seed"],
                               progress=False))
    df = pd.concat(frames, ignore_index=True).rename(columns={"seed": "eval_seed"})
    front = {"cell": cell["id"], "preset": cell["config"]["preset"], "variant": cell["variant"],
             "penalty": cell["penalty"], "difficulty": f"{cell['difficulty'][0]},{cell['difficulty'][1]}",
             "world": ev["world"], "train_seed": cell["seed"], "gradient_steps": int(gradient_steps)}
    for key, value in front.items():
        df[key] = value
    return df[list(CELL_COLUMNS) + [c for c in df.columns if c not in CELL_COLUMNS]]


def _commit() -> str | None:
    try:
        from agents.run_folder import git_info
        return git_info(ROOT).get("commit")
    except Exception:  # git missing on a worker node
        return None


def run_cell(cell: dict, out_dir: str) -> dict:
    """Train (or resume, or skip) and evaluate one cell into `out_dir`; returns its status record.

    Idempotent: a cell whose evaluation.csv exists is returned as it is (``skipped``: True). Never
    raises for a failing cell (the record says ``failed`` with the error and traceback); the
    evaluation.csv, written last and atomically, is what marks a cell done.
    """
    p = cell_paths(out_dir, cell["id"])
    base = {"id": cell["id"], "variant": cell["variant"], "penalty": cell["penalty"],
            "difficulty": list(cell["difficulty"]), "seed": cell["seed"],
            "run_dir": str(Path("runs") / cell["id"]), "host": socket.gethostname(), "pid": os.getpid(),
            "invocation": cell.get("invocation"), "threads": cell["threads"], "device": cell["device"]}
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(_cell_lock(p["lock"]))
        except Exception as err:  # the record belongs to whoever holds the lock: do not write it
            return {**base, "status": "failed", "stage": "lock", "error": f"{type(err).__name__}: {err}",
                    "traceback": traceback.format_exc(), "wall_s": 0.0, "written": False}
        if p["evaluation"].is_file():
            rec = _read_json(p["record"]) or {}
            if rec.get("status") != "done":
                rec = {**base, **{k: v for k, v in rec.items() if k in ("action", "gradient_steps", "train_s")},
                       "status": "done", "finished": _now(), "note": "record rebuilt from evaluation.csv"}
                _write_json(p["record"], rec)
            return {**rec, "skipped": True}
        p["run"].mkdir(parents=True, exist_ok=True)
        _write_json(p["record"], {**base, "status": "running", "started": _now()})
        stage = "train"
        started = _now()
        try:
            with open(p["log"], "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                print(f"# {_now()} sweep cell {cell['id']} on {socket.gethostname()} pid {os.getpid()}", flush=True)
                action, steps = _train_cell(cell, p["run"])
                t_train = time.perf_counter() - t0
                stage = "evaluate"
                df = _evaluate_cell(cell, p["run"], steps)
            tmp = p["evaluation"].with_name(f".evaluation.csv.{os.getpid()}.tmp")
            df.to_csv(tmp, index=False)
            os.replace(tmp, p["evaluation"])
            wall = time.perf_counter() - t0
            rec = {**base, "status": "done", "action": action, "gradient_steps": steps, "episodes": len(df),
                   "train_s": round(t_train, 3), "eval_s": round(wall - t_train, 3), "wall_s": round(wall, 3),
                   "started": started, "finished": _now(), "git_commit": _commit()}
        except Exception as err:
            rec = {**base, "status": "failed", "stage": stage, "error": f"{type(err).__name__}: {err}",
                   "traceback": traceback.format_exc(), "wall_s": round(time.perf_counter() - t0, 3),
                   "started": started, "finished": _now()}
        _write_json(p["record"], rec)
        return rec


def _driver_failure(cell: dict, out_dir, error: str) -> dict:
    """Record a cell whose worker died (no record of its own could be written)."""
    p = cell_paths(out_dir, cell["id"])
    old = _read_json(p["record"]) or {}
    rec = {**{k: cell[k] for k in ("id", "variant", "penalty", "difficulty", "seed")},
           **{k: old[k] for k in ("host", "pid", "started") if k in old},
           "status": "failed", "stage": "worker", "error": error, "traceback": "", "finished": _now(),
           "run_dir": str(Path("runs") / cell["id"])}
    if not p["evaluation"].is_file():
        _write_json(p["record"], rec)
    return rec


# ================================================================================================
# 3. Backends
# ================================================================================================


def gpu_for_worker(index: int, visible: str | None, count: int) -> str:
    """The CUDA_VISIBLE_DEVICES of local worker `index`: the workers take the visible GPUs in turn."""
    devices = [d.strip() for d in visible.split(",") if d.strip()] if visible else [str(i) for i in range(count)]
    return devices[index % len(devices)] if devices else ""


def _worker_init(parent_pid: int, threads: int, counter=None, gpus: int = 0) -> None:
    """Initializer of a local-pool worker: thread counts (and its GPU) before torch loads, and die with
    the driver (a SIGKILLed sweep must not leave orphans training into the folder a restarted one resumes)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    if counter is not None and gpus > 0:
        with counter.get_lock():
            index = counter.value
            counter.value += 1
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu_for_worker(index, os.environ.get("CUDA_VISIBLE_DEVICES"), gpus)
    try:  # Linux: SIGKILL this worker when the driver dies
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except Exception:
        pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watchdog():  # elsewhere (and as a fallback): poll the parent
        while True:
            time.sleep(0.2)
            if os.getppid() != parent_pid:
                os._exit(1)

    import threading
    threading.Thread(target=watchdog, name="sweep-watchdog", daemon=True).start()


def _run_local(cells: list[dict], out: Path, workers: int, threads: int, report, gpus: int = 0) -> None:
    """Every cell in a process pool (spawn) of `workers` processes (with `gpus` visible GPUs, worker i
    sees only GPU i mod gpus); a pool broken by a dying worker is replaced, the cells that were running
    in it recorded as failed."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    counter = ctx.Value("i", 0)
    pending = list(cells)
    while pending:
        progress = False
        retry = []
        pool = ProcessPoolExecutor(max_workers=max(1, min(workers, len(pending))), mp_context=ctx,
                                   initializer=_worker_init, initargs=(os.getpid(), threads, counter, gpus))
        try:
            futures = {pool.submit(run_cell, c, str(out)): c for c in pending}
            for fut in as_completed(futures):
                c = futures[fut]
                try:
                    rec = fut.result()
                except BrokenProcessPool:
                    old = _read_json(cell_paths(out, c["id"])["record"]) or {}
                    if old.get("status") == "running" and old.get("invocation") == c.get("invocation"):
                        rec = _driver_failure(c, out, "worker process died (killed, out of memory or crashed) "
                                                      "while running this cell; see its sweep.log")
                    elif cell_paths(out, c["id"])["evaluation"].is_file():
                        rec = run_cell(c, str(out))  # finished just before the pool broke: skipped, read back
                    else:
                        retry.append(c)
                        continue
                except Exception as err:
                    rec = _driver_failure(c, out, f"{type(err).__name__}: {err}")
                progress = True
                report(rec)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        if retry and not progress:
            for c in retry:
                report(_driver_failure(c, out, "worker pool broke before this cell started (twice)"))
            retry = []
        pending = retry


def ray_init(address: str | None = None, num_cpus: int | None = None, num_gpus: float | None = None):
    """Connect to a Ray cluster (`address` 'auto', 'HOST:PORT' or 'ray://HOST:PORT'), or with address
    None start a local one for the sweep: bound to 127.0.0.1, no dashboard, no usage statistics.
    Returns (ray module, connected here: bool, the context ray.init returned or None). A Ray already
    initialised in this process (e.g. by a test) is used as it is and left running."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # read by Ray when it starts a cluster and in its workers
    import logging

    try:
        import ray
    except ImportError as err:
        raise SweepError(f"--backend ray needs Ray: pip install '.[ray]' ({err})") from None
    if ray.is_initialized():
        return ray, False, None
    common = {"configure_logging": True, "logging_level": logging.WARNING, "log_to_driver": False}
    if address and "://" in address:  # Ray client (pip install "ray[client]"): the server's defaults
        return ray, True, ray.init(address=address)
    if address not in (None, "", "local"):
        return ray, True, ray.init(address=address, **common)
    # On Linux, Ray 2.61 turns the node address 127.0.0.1 into the machine's reachable IP (and then
    # listens on every interface) unless its cluster mode is off: RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
    # (read at import into ray_constants.ENABLE_RAY_CLUSTER) keeps a single-machine instance on the
    # loopback interface. Set for the processes this call starts, restored afterwards.
    from ray._private import ray_constants

    saved_env = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
    saved_flag = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    pythonpath = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    try:
        context = ray.init(address="local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
                           _node_ip_address="127.0.0.1", object_store_memory=256 * 1024 * 1024,
                           runtime_env={"env_vars": {"PYTHONPATH": pythonpath, "RAY_USAGE_STATS_ENABLED": "0"}},
                           **common)
    finally:
        if saved_env is None:
            os.environ.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
        else:
            os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = saved_env
        if saved_flag is not None:
            ray_constants.ENABLE_RAY_CLUSTER = saved_flag
    return ray, True, context


def _run_ray(cells: list[dict], out: Path, plan: dict, report) -> None:
    """Every cell a Ray task declaring its CPUs and GPUs; results collected as they finish."""
    cpus, gpus = plan["cpus_per_run"], plan["gpus_per_run"]
    local = plan["address"] in (None, "", "local")
    num_cpus = None
    if local:
        avail = _cpu_count()
        num_cpus = max(cpus, (plan["workers"] * cpus) if plan["workers"] else avail)
    ray, started, _ = ray_init(plan["address"], num_cpus=num_cpus if local else None)
    try:
        total = ray.cluster_resources()
        have_cpu, have_gpu = float(total.get("CPU", 0)), float(total.get("GPU", 0))
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        where = (f"local cluster on {nodes[0].get('NodeManagerAddress', '?')}" if local and started and nodes
                 else f"cluster {plan['address'] or '(already connected)'}, {len(nodes)} node(s)")
        print(f"ray {ray.__version__}: {where}, {have_cpu:g} CPUs, {have_gpu:g} GPUs; each run: {cpus} CPU, "
              f"{gpus:g} GPU", flush=True)
        if have_cpu < cpus or have_gpu < gpus:
            msg = (f"the cluster has {have_cpu:g} CPUs and {have_gpu:g} GPUs, but one run asks for {cpus} CPUs and "
                   f"{gpus:g} GPUs")
            if local:
                raise SweepError(msg)
            print(f"warning: {msg} (waiting for an autoscaler to add nodes)", file=sys.stderr, flush=True)
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=plan["retries"])(run_cell)
        refs = {task.options(name=f"sweep:{c['id']}").remote(c, str(out)): c for c in cells}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    c = refs[ref]
                    try:
                        rec = ray.get(ref)
                    except Exception as err:  # worker or node died (after max_retries)
                        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
                        rec = _driver_failure(c, out, f"{type(err).__name__}: {first}")
                    report(rec)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# ================================================================================================
# 4. Cost estimate
# ================================================================================================


def default_bench_file() -> Path:
    """The bench file a cost estimate reads: the newest `results/bench/bench-<date>-*.json` with a train
    section measured on this machine's CPU (its `machine.cpu`, and its `machine.kernels.cpu_flags` where the
    file records them: one model name, "AMD EPYC" say, covers CPUs with and without AVX-512), else BENCH_FILE."""
    from agents.fast.kernels import cpu_flags
    from suite.bench import _cpu_model

    here, flags, found = _cpu_model(), cpu_flags(), None
    for path in sorted(BENCH_DIR.glob("bench-*.json")):  # by name: by date
        data = _read_json(path) or {}
        there = data.get("machine") or {}
        recorded = (there.get("kernels") or {}).get("cpu_flags")
        if "train_steps_per_s" in data and there.get("cpu") == here and recorded in (None, flags):
            found = path
    return found or BENCH_FILE


def measured_rate(cfg: dict, bench_file: Path | None = None) -> tuple[float | None, str]:
    """(gradient steps per second of one run, where the number comes from) for a config dict, from
    the bench file (default `default_bench_file()`): for a network other than RTN-Explorer's in the
    mode the file measured per variant, that variant's figure; else the figure of the config's mode
    (precision, compiled or eager, threads) when measured, else the file's headline train_steps_per_s."""
    bench_file = default_bench_file() if bench_file is None else Path(bench_file)
    data = _read_json(bench_file)
    if not data or "train_steps_per_s" not in data:
        return None, f"no measured rate ({bench_file} missing); pass --rate"
    threads = max(1, int(cfg.get("threads") or 1))
    from agents.fast.kernels import resolve_precision  # "auto": what this machine would run

    precision = resolve_precision(cfg.get("precision", "fp32"))
    mode = f"{precision}_{'compiled' if cfg.get('compile') else 'eager'}"
    key = mode if threads == 1 else f"{mode}_{threads}_threads"
    try:
        rel = bench_file.resolve().relative_to(ROOT)
    except ValueError:
        rel = bench_file
    variant = cfg.get("variant", "global_local+centering")
    by_variant = data.get("train_steps_per_s_by_variant", {})
    head = data.get("train_config", {}).get("mode", "?")
    if variant != "global_local+centering":
        if key == head and variant in by_variant:
            return float(by_variant[variant]), f"{rel}: train_steps_per_s_by_variant.{variant}"
        note = f"; the {variant} network's own rate not measured in mode {key}"
    else:
        note = ""
    by_mode = data.get("train_steps_per_s_by_mode", {})
    if key in by_mode:
        return float(by_mode[key]), f"{rel}: train_steps_per_s_by_mode.{key}{note}"
    return float(data["train_steps_per_s"]), (f"{rel}: train_steps_per_s (mode {head}; mode {key} of this "
                                              f"config not measured{note})")


def cost_lines(plan: dict, todo_ids, parallel: int | None) -> list[str]:
    """Cost of plan's cells; todo_ids: ids of the cells still to run."""
    cells = plan["cells"]
    if not cells:
        return ["cost: no cells"]
    n, todo_ids = len(cells), set(todo_ids)
    todo = sum(c["id"] in todo_ids for c in cells)
    steps_of = [int(c["config"]["total_gradient_steps"]) - int(c.get("start_step", 0)) for c in cells]
    all_steps = sum(steps_of)
    lines = ["cost (gradient steps only; collection, the trainer's own evaluations and the sweep's evaluation "
             "come on top):"]
    uniform = len(set(steps_of)) == 1
    each = f"{steps_of[0]:,} gradient steps each" if uniform else "gradient steps per cell vary"
    lines.append(f"  runs: {n} ({todo} to run), {each}, {all_steps:,} in all"
                 + (f" ({todo * steps_of[0]:,} to run)" if uniform else ""))
    # one rate per network (variant): the networks differ in cost per step
    variants = [c["config"].get("variant", "global_local+centering") for c in cells]
    rates: dict[str, tuple[float | None, str]] = {}
    for v, c in zip(variants, cells):
        if v in rates:
            continue
        if plan["rate"] is not None:
            rates[v] = (plan["rate"], "--rate")
        elif plan["gpus_per_run"] > 0:
            rates[v] = (None, "no GPU rate has been measured in this project; pass --rate <gradient steps/s>")
        else:
            rates[v] = measured_rate(c["config"])
    missing = [src for r, src in rates.values() if r is None]
    if missing:
        lines.append(f"  rate: {missing[0]}")
        lines.append("  hours = runs x gradient steps / rate / 3600; GPU-hours = hours x --gpus-per-run")
        return lines
    seconds = [s / rates[v][0] for s, v in zip(steps_of, variants)]
    hours = sum(seconds) / 3600
    left = sum(t for t, c in zip(seconds, cells) if c["id"] in todo_ids) / 3600
    for v, (r, src) in rates.items():
        lines.append(f"  rate: {r:.2f} gradient steps/s per run" + (f" for {v}" if len(rates) > 1 else "")
                     + f" ({src})")
    res = f"{plan['cpus_per_run']} CPU{'s' * (plan['cpus_per_run'] != 1)}" + \
        (f" + {plan['gpus_per_run']:g} GPU" if plan["gpus_per_run"] else "")
    lines.append(f"  time: {hours:,.1f} run-hours ({left:,.1f} to run); each run holds {res}: "
                 f"{hours * plan['cpus_per_run']:,.1f} CPU core-hours"
                 + (f", {hours * plan['gpus_per_run']:,.1f} GPU-hours" if plan["gpus_per_run"] else ""))
    if parallel:
        lines.append(f"  wall clock: {left / min(parallel, max(todo, 1)):,.1f} h with {parallel} "
                     f"run{'s' * (parallel != 1)} in parallel")
    if plan["gpus_per_run"] == 0 and plan["rate"] is None:
        lines.append("  GPU-hours: no GPU rate measured in this project; GPU-hours = runs x gradient steps / "
                     "(your measured rate, --rate) / 3600 x --gpus-per-run")
    return lines


# ================================================================================================
# 5. Gather: episodes.csv, per_seed.csv, summary.csv, summary.md
# ================================================================================================


def _write_csv(df, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    df.to_csv(tmp, index=False)
    os.replace(tmp, path)


def gather(out: Path) -> dict:
    """Rebuild episodes.csv, per_seed.csv, summary.csv and summary.md of a sweep folder from its cells."""
    import pandas as pd

    from benchmark.evaluate import COLUMNS

    out = Path(out)
    sweep = _read_json(out / "sweep.json")
    if not sweep:
        raise SweepError(f"--out {out}: no sweep.json (not a sweep folder)")
    settings = sweep["settings"]
    frames, status = [], {}
    for c in sweep["cells"]:
        p = cell_paths(out, c["id"])
        rec = _read_json(p["record"]) or {}
        if p["evaluation"].is_file():
            try:
                frames.append(pd.read_csv(p["evaluation"], dtype={"difficulty": str}, keep_default_na=False,
                                          na_values=[""]))
                status[c["id"]] = ("done", rec)
                continue
            except (OSError, ValueError, pd.errors.ParserError) as err:
                rec = {**rec, "status": "failed", "error": f"evaluation.csv unreadable: {err}"}
        st = rec.get("status")
        status[c["id"]] = ("failed" if st == "failed" else "running" if st == "running" else "not started", rec)
    eval_columns = [c if c != "seed" else "eval_seed" for c in COLUMNS]
    columns = list(CELL_COLUMNS) + [c for c in eval_columns if c not in CELL_COLUMNS]
    episodes = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)
    episodes = episodes[columns + [c for c in episodes.columns if c not in columns]]
    per_seed, summary = _summaries(episodes, sweep)
    _write_csv(episodes, out / "episodes.csv")
    _write_csv(per_seed, out / "per_seed.csv")
    _write_csv(summary, out / "summary.csv")
    md = _markdown(summary, sweep, status)
    tmp = out / f".summary.md.{os.getpid()}.tmp"
    tmp.write_text(md)
    os.replace(tmp, out / "summary.md")
    counts = {}
    for s, _ in status.values():
        counts[s] = counts.get(s, 0) + 1
    return {"episodes": len(episodes), "cells": len(sweep["cells"]), "status": counts,
            "failed": {k: r.get("error", "") for k, (s, r) in status.items() if s == "failed"},
            "settings": settings}


def _summaries(episodes, sweep: dict):
    import pandas as pd

    from benchmark.stats import t_interval

    keys = ["variant", "action_selection", "penalty", "difficulty", "uavs"]
    order = _canonical_order(sweep)
    if not episodes.empty:
        episodes = episodes.assign(action_selection=episodes["action_selection"].fillna("greedy").astype(str))
    seed_cols = ["preset", "world", "gradient_steps", "cell", "train_seed"]
    per_seed_columns = keys + ["train_seed", "cell", "preset", "world", "gradient_steps", "episodes",
                               "exploration_rate", "return_rate", "returned", "launched", "crashed"]
    if episodes.empty:
        per_seed = pd.DataFrame(columns=per_seed_columns)
    else:
        g = episodes.groupby(keys + seed_cols, sort=False)
        per_seed = g.agg(episodes=("episode", "size"), exploration_rate=("exploration_rate", "mean"),
                         returned=("returned", "sum"), launched=("launched", "sum"),
                         crashed=("crashed", "sum")).reset_index()
        per_seed["return_rate"] = [r / l if l else math.nan for r, l in zip(per_seed["returned"], per_seed["launched"])]
        per_seed = per_seed[per_seed_columns]
        rank = per_seed.assign(**{f"_{k}": per_seed[k].map(order[k]) for k in order})
        rank = rank.sort_values(by=["_variant", "action_selection", "_penalty", "_difficulty", "uavs", "train_seed"],
                                kind="stable")
        per_seed = per_seed.loc[rank.index].reset_index(drop=True)
    rows = []
    for group, part in (per_seed.groupby(keys, sort=False) if not per_seed.empty else []):
        row = dict(zip(keys, group))
        row.update({"preset": part["preset"].iloc[0], "world": part["world"].iloc[0],
                    "gradient_steps": int(part["gradient_steps"].iloc[0]), "seeds": int(len(part)),
                    "train_seeds": " ".join(str(s) for s in sorted(part["train_seed"])),
                    "episodes_per_seed": int(part["episodes"].min())})
        for metric in ("exploration_rate", "return_rate"):
            mean, sd, half, n = t_interval(part[metric].to_numpy())
            row.update({metric: mean, f"{metric}_sd": sd, f"{metric}_ci_half_width": half,
                        f"{metric}_ci_lo": mean - half, f"{metric}_ci_hi": mean + half})
        rows.append(row)
    cols = keys + ["preset", "world", "gradient_steps", "seeds", "train_seeds", "episodes_per_seed"]
    for metric in ("exploration_rate", "return_rate"):
        cols += [metric, f"{metric}_sd", f"{metric}_ci_half_width", f"{metric}_ci_lo", f"{metric}_ci_hi"]
    summary = pd.DataFrame(rows, columns=cols)
    return per_seed, summary


def _canonical_order(sweep: dict) -> dict:
    from agents.processing import VARIANTS
    from benchmark.env.config import PENALTIES

    return {"variant": {v: i for i, v in enumerate(VARIANTS)},
            "penalty": {p: i for i, p in enumerate(PENALTIES)},
            "difficulty": {f"{a},{b}": i for i, (a, b) in enumerate(DIFFICULTIES)}}


def _fmt_cell(mean: float, half: float, n: int) -> str:
    if mean != mean:  # NaN
        return "–"
    h = "n/a" if half != half else f"{100 * half:.1f}"
    return f"{100 * mean:.1f} ± {h} (n={n})"


def _markdown(summary, sweep: dict, status: dict) -> str:
    s = sweep["settings"]
    done = sum(1 for st, _ in status.values() if st == "done")
    failed = [(k, r) for k, (st, r) in status.items() if st == "failed"]
    waiting = [k for k, (st, _) in status.items() if st not in ("done", "failed")]
    overrides = ", ".join(f"{k}={v}" for k, v in s.get("set", {}).items())
    lines = [
        "# Sweep results",
        "",
        f"Preset `{s['preset']}` ({s['steps']:,} gradient steps per run{'; ' + overrides if overrides else ''}), "
        f"world `{s['world']}`; each trained policy evaluated on {s['episodes']} episodes per UAV count "
        f"(evaluation seed stream {s['eval_seed']}) with the penalty and difficulty it was trained with, under "
        f"each action selection ({', '.join(s.get('action_selections', LEGACY_ACTION_SELECTIONS))})"
        + (f"; every run continues the published run `{s['continue_from']}`, so the seeds differ only after its "
           "gradient steps" if s.get("continue_from") else "") + ". "
        f"Cells: {done} done, {len(failed)} failed, {len(waiting)} not finished, of {len(status)}.",
        "",
        "Each entry: **mean over training seeds ± half-width of the 95 % Student-t interval** of the per-seed "
        "means (t(0.975, n-1) · sd / √n), and n, the number of training seeds; with n = 1 the interval is "
        "undefined (n/a). Exploration rate: mean fraction of the map explored per episode; return rate: "
        "UAVs returned to the landing zone / UAVs launched, pooled over the episodes of a seed. Both in %.",
        "",
    ]
    if summary.empty:
        lines += ["No cell has finished yet.", ""]
    order = _canonical_order(sweep)
    groups = sorted({(p, d) for p, d in zip(summary["penalty"], summary["difficulty"])},
                    key=lambda t: (order["penalty"].get(t[0], 99), order["difficulty"].get(t[1], 99)))
    for penalty, diff in groups:
        part = summary[(summary["penalty"] == penalty) & (summary["difficulty"] == diff)]
        uavs = sorted(int(u) for u in part["uavs"].unique())
        rows = sorted({(v, a) for v, a in zip(part["variant"], part["action_selection"])},
                      key=lambda t: (order["variant"].get(t[0], 99), t[1]))
        several = len({a for _, a in rows}) > 1
        dm, dt = diff.split(",")
        lines.append(f"## Penalty: {PENALTY_LABELS.get(penalty, penalty)}, difficulty [d_m, d_t] = [{dm}, {dt}]")
        lines.append("")
        for metric, title in (("exploration_rate", "Exploration rate (%)"), ("return_rate", "Return rate (%)")):
            lines.append(f"### {title}, mean ± 95 % t-interval half-width across seeds (n = seeds; n/a when n = 1)")
            lines.append("")
            lines.append("| Map processing (Table 2) | " + " | ".join(f"{u} UAVs" for u in uavs) + " |")
            lines.append("|---|" + "---|" * len(uavs))
            for v, a in rows:
                cells = []
                for u in uavs:
                    r = part[(part["variant"] == v) & (part["action_selection"] == a) & (part["uavs"] == u)]
                    cells.append("–" if r.empty else _fmt_cell(float(r[metric].iloc[0]),
                                                               float(r[f"{metric}_ci_half_width"].iloc[0]),
                                                               int(r["seeds"].iloc[0])))
                label = VARIANT_LABELS.get(v, v) + (f", {a}" if several else "")
                lines.append(f"| {label} | " + " | ".join(cells) + " |")
            lines.append("")
    if failed or waiting:
        lines += ["## Cells not in the tables", ""]
        for k, r in failed:
            err = str(r.get("error", "")).splitlines()[0] if r.get("error") else ""
            lines.append(f"- `{k}`: failed: {err}")
        for k in waiting:
            lines.append(f"- `{k}`: not finished")
        lines.append("")
    return "\n".join(lines)


SNAPSHOT_RUN_FILES = ("config.json", "command.txt", "git.json", "metrics.csv", "eval.csv", "sweep.log",
                      "evaluation.csv", "policy.pt")
"""What `snapshot_sweep` keeps of a finished cell's run folder (no training checkpoint, no replay buffer)."""


def snapshot_sweep(out_dir, snapshot_dir) -> dict:
    """The state of a sweep folder, small enough to commit, so that it can be continued elsewhere:
    sweep.json, the tables of its last gather (summary.md, summary.csv, per_seed.csv), the cells'
    records and, per cell, a finished run as `SNAPSHOT_RUN_FILES` (policy.pt, the
    fp32 export `python -m agents.checkpoint publish` republishes; about 5 MB), an unfinished one as
    `agents.run_folder.snapshot_run` keeps it (its newest training checkpoint and its record up to it),
    a new one not at all; and README.md (how to continue). Safe while the sweep runs (it reads files the
    trainer writes atomically). A snapshot_dir holding an earlier snapshot of the same sweep (the same
    settings) is replaced; anything else there is refused. Returns {cell id: what was kept}."""
    import shutil

    from agents.run_folder import snapshot_run

    out, snap = Path(out_dir), Path(snapshot_dir)
    sweep = _read_json(out / "sweep.json")
    if not sweep:
        raise SweepError(f"--out {out}: no sweep.json (not a sweep folder)")
    if snap.exists():
        old = _read_json(snap / "sweep.json") if snap.is_dir() else None
        if not old or old.get("settings") != sweep["settings"]:
            raise SweepError(f"--snapshot {snap}: exists and is not a snapshot of this sweep; give a new folder")
        shutil.rmtree(snap)
    (snap / "cells").mkdir(parents=True)
    for name in ("sweep.json", "summary.md", "summary.csv", "per_seed.csv"):  # episodes.csv: the cells' own
        if (out / name).is_file():
            shutil.copyfile(out / name, snap / name)
    kept = {}
    for c in sweep["cells"]:
        p = cell_paths(out, c["id"])
        if p["record"].is_file():
            shutil.copyfile(p["record"], snap / "cells" / p["record"].name)
        run = snap / "runs" / c["id"]
        state = cell_state(out, c["id"])
        if state in ("done", "trained, not evaluated"):
            run.mkdir(parents=True)
            for name in SNAPSHOT_RUN_FILES:
                if (p["run"] / name).is_file():
                    shutil.copyfile(p["run"] / name, run / name)
            kept[c["id"]] = state
        elif state.startswith("resume from step"):
            _, step = snapshot_run(p["run"], run)
            (run / "README.md").unlink()  # its restore line is the run's; the sweep's README.md says how
            if (p["run"] / "sweep.log").is_file():
                shutil.copyfile(p["run"] / "sweep.log", run / "sweep.log")
            kept[c["id"]] = f"unfinished, checkpoint at gradient step {step:,}"
        else:
            kept[c["id"]] = "not started"
    command = (sweep.get("history") or [{}])[-1].get("command") or sweep.get("command", "")
    args = shlex.split(command)[4:] if command else []  # after PYTHON -m benchmark sweep
    rerun = shlex.join(["python", "-m", "benchmark", "sweep", *_with_out(args, str(out))])
    (snap / "README.md").write_text(
        f"A snapshot of the sweep `{out}`, written by `python -m benchmark sweep --out {out} --snapshot {snap}`.\n"
        f"Per cell (`runs/<cell>/`): a finished run's policy.pt, evaluation.csv and record; an unfinished one's\n"
        f"newest training checkpoint and its record up to it (no replay buffer: the resumed run refills it with\n"
        f"the behaviour policy, so from there on it differs from an uninterrupted run).\n\n"
        + "".join(f"- `{cid}`: {what}\n" for cid, what in kept.items())
        + f"\nTo continue it:\n\n    mkdir -p {out.parent} && cp -r {snap} {out} && {rerun}\n")
    return kept


def _with_out(args: list[str], out: str) -> list[str]:
    """A sweep's command-line arguments with --out OUT (replacing any --snapshot or --out)."""
    res, skip = [], False
    for a in args:
        if skip:
            skip = False
            continue
        if a in ("--out", "--snapshot"):
            skip = True
            continue
        if a.startswith(("--out=", "--snapshot=")):
            continue
        res.append(a)
    return res + ["--out", out]


# ================================================================================================
# 6. CLI
# ================================================================================================


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmark sweep",
        description="Train and evaluate a grid of configurations (variants x penalties x difficulties x seeds) "
                    "on this machine (--backend local) or on Ray (--backend ray); resumable. "
                    "See docs/sweeps.md.",
        epilog="Flags override the --config file; a rerun into the same --out takes the settings and cells of "
               "its sweep.json. Exit status: 0 all selected cells done, 1 a cell failed, 2 a usage error.")
    g = p.add_argument_group("grid (default: the whole grid, seeds 0 1 2)")
    g.add_argument("--variants", nargs="+", default=None, metavar="V",
                   help="map-processing variants: none global_local centering global_local+centering")
    g.add_argument("--penalties", nargs="+", default=None, metavar="P",
                   help="landing-failure penalties: shortest_path euclidean manhattan constant")
    g.add_argument("--difficulties", nargs="+", default=None, metavar="DM,DT",
                   help="difficulty vectors, e.g. 1,1 1,2 2,1 2,2")
    g.add_argument("--seeds", nargs="+", default=None, metavar="S", help="training seeds (>= 0), e.g. 0 1 2")
    s = p.add_argument_group("settings shared by every cell")
    s.add_argument("--preset", default=None, help="training preset (default cpu; an unknown name lists them)")
    s.add_argument("--world", default=None, help="world preset (default paper)")
    s.add_argument("--steps", type=int, default=None, help="total gradient steps per run (default: the preset's)")
    s.add_argument("--set", nargs="+", action="extend", default=None, metavar="KEY=VALUE",
                   help="other TrainConfig overrides, e.g. --set eval_episodes=0 checkpoint_interval=5000")
    s.add_argument("--continue-from", default=None, metavar="PUBLISHED_DIR", dest="continue_from",
                   help="every cell continues this published run (agent.pt + run record) with the preset's recipe "
                        "instead of training from scratch (agents.run.continue_from_policy); its variant, penalty "
                        "and difficulty must be the grid's")
    s.add_argument("--episodes", type=int, default=None, help="evaluation episodes per UAV count (default 100)")
    s.add_argument("--uavs", type=int, nargs="+", default=None, help="evaluation UAV counts (default 2 3 4 5 6)")
    s.add_argument("--eval-seed", type=int, default=None, help="evaluation episode stream (default 0)")
    s.add_argument("--action-selections", nargs="+", default=None, metavar="SEL", dest="action_selections",
                   help="evaluate each policy under each: greedy, softmax:BETA (Eq. 28), epsilon:EPS "
                        f"(default {' '.join(DEFAULT_ACTION_SELECTIONS)})")
    r = p.add_argument_group("running")
    r.add_argument("--out", default=None, help="the sweep folder (default runs/sweep)")
    r.add_argument("--config", default=None, metavar="FILE", help="JSON file with any of these keys (see docs)")
    r.add_argument("--backend", default=None, help="local (process pool, default) or ray")
    r.add_argument("--workers", type=int, default=None,
                   help="local: runs in parallel (default: CPUs // --cpus-per-run); ray: size of the local "
                        "cluster in runs")
    r.add_argument("--address", default=None,
                   help="ray: 'auto' or HOST:PORT of a running cluster, ray://HOST:PORT (Ray client); "
                        "default: start a local cluster on 127.0.0.1 for the sweep")
    r.add_argument("--cpus-per-run", type=int, default=None,
                   help="CPUs (torch threads) of one run (default: the preset's threads, at least 1)")
    r.add_argument("--gpus-per-run", type=float, default=None,
                   help="GPUs of one run (default 0: train on CPU; > 0: device cuda, fractions share a GPU)")
    r.add_argument("--retries", type=int, default=None,
                   help="ray: re-runs of a task whose worker or node died (default 2; it resumes from its "
                        "checkpoint)")
    r.add_argument("--rate", type=float, default=None, metavar="STEPS_PER_S",
                   help="gradient steps per second of one run, for the cost estimate (default: the measured "
                        "CPU figure of the newest results/bench/ file measured on this CPU model, else of "
                        "results/bench/bench-2026-12-15-24485d7.json)")
    r.add_argument("--dry-run", action="store_true", help="print the cells and the cost estimate; run nothing")
    r.add_argument("--gather-only", action="store_true",
                   help="rebuild episodes.csv, summary.csv and summary.md from the cell files; train nothing")
    r.add_argument("--snapshot", default=None, metavar="DIR",
                   help="copy the sweep folder's state, small enough to commit, into DIR (finished cells' "
                        "policy.pt and evaluations, unfinished cells' newest checkpoint; DIR/README.md says how "
                        "to continue); train nothing; safe while the sweep runs")
    return p


@contextlib.contextmanager
def _sweep_lock(out: Path):
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    path = out / ".sweep.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = path.read_text().strip() or "?"
            raise SweepError(f"--out {out}: another sweep is running on this folder ({holder}); "
                             "wait for it or use another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"host {socket.gethostname()} pid {os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)


def _write_sweep_json(plan: dict, argv, invocation: str) -> None:
    from agents.run_folder import git_info

    out = plan["out"]
    command = shlex.join([sys.executable, "-m", "benchmark", "sweep", *argv])
    git = git_info(ROOT)
    entry = {"at": _now(), "command": command, "git_commit": git.get("commit"), "git_dirty": git.get("dirty"),
             "backend": plan["backend"], "cells_selected": len(plan["cells"]), "cells_added": len(plan["new_cells"]),
             "invocation": invocation}
    if plan["stored"]:
        data = dict(plan["stored"])
        data["grid"] = plan["grid"]
        data["cells"] = plan["all_cells"]
        data["history"] = list(data.get("history", [])) + [entry]
    else:
        data = {"format": SWEEP_FORMAT, "version": SWEEP_VERSION, "created": _now(), "command": command,
                "git": git, "settings": plan["settings"], "grid": plan["grid"], "cells": plan["all_cells"],
                "history": [entry]}
    _write_json(out / "sweep.json", data)


def _describe_grid(grid: dict) -> str:
    parts = [f"{len(grid['variants'])} variant{'s' * (len(grid['variants']) != 1)}",
             f"{len(grid['penalties'])} penalt{'ies' if len(grid['penalties']) != 1 else 'y'}",
             f"{len(grid['difficulties'])} difficult{'ies' if len(grid['difficulties']) != 1 else 'y'}",
             f"{len(grid['seeds'])} seed{'s' * (len(grid['seeds']) != 1)}"]
    return " x ".join(parts)


def main_sweep(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        if args.snapshot:
            out = Path(args.out or (_read_config_file(args.config).get("out") if args.config else None)
                       or "runs/sweep")
            kept = snapshot_sweep(out, args.snapshot)
            print(f"snapshot of {out} in {args.snapshot}:")
            for cid, what in kept.items():
                print(f"  {cid:<50} {what}")
            return 0
        if args.gather_only:
            out = Path(args.out or (_read_config_file(args.config).get("out") if args.config else None)
                       or "runs/sweep")
            res = gather(out)
            print(f"gathered {res['episodes']} episodes of {res['cells']} cells ({_counts(res['status'])}) into "
                  f"{out}/episodes.csv, summary.csv, summary.md")
            return 0
        plan = resolve(args)
    except SweepError as err:
        parser.error(str(err))
    out = plan["out"]
    cells = plan["cells"]
    states = {c["id"]: cell_state(out, c["id"]) for c in cells}
    todo = [c for c in cells if states[c["id"]] != "done"]
    s = plan["settings"]
    gpus = 0
    if plan["gpus_per_run"] > 0 and plan["backend"] == "local" and not args.dry_run:
        import torch

        gpus = torch.cuda.device_count()
        if gpus == 0:
            parser.error(f"--gpus-per-run={plan['gpus_per_run']:g}, but no CUDA device is visible here")
    workers = plan["workers"] or max(1, _cpu_count() // plan["cpus_per_run"])
    if gpus:
        workers = plan["workers"] or max(1, int(gpus / plan["gpus_per_run"]))
    parallel = workers if plan["backend"] == "local" or plan["address"] in (None, "", "local") else None
    print(f"sweep {out}: {len(cells)} cells ({_describe_grid(plan['selected_grid'])}), preset {s['preset']}, "
          f"world {s['world']}, {s['steps']:,} gradient steps each; evaluation {s['episodes']} episodes x UAVs "
          f"{' '.join(map(str, s['uavs']))} on seed stream {s['eval_seed']}; {len(cells) - len(todo)} done, "
          f"{len(todo)} to run ({plan['backend']} backend)", flush=True)
    if plan["new_cells"] and plan["stored"]:
        print(f"  adding {len(plan['new_cells'])} new cells to the sweep", flush=True)
    for line in cost_lines(plan, [c["id"] for c in todo], parallel):
        print(line, flush=True)
    if args.dry_run:
        print("cells:")
        for c in cells:
            print(f"  {c['id']:<50} {states[c['id']]}")
        return 0
    invocation = uuid.uuid4().hex
    for c in todo:
        c["invocation"] = invocation
    failed: list[dict] = []
    finished = [0]
    t0 = time.perf_counter()

    def report(rec: dict) -> None:
        finished[0] += 1
        st = rec.get("status", "?")
        what = rec.get("action", "") if st == "done" else rec.get("error", "")
        if rec.get("skipped"):
            what = "already done"
        if st != "done":
            failed.append(rec)
        wall = rec.get("wall_s")
        print(f"[{finished[0]}/{len(todo)}] {st:<6} {rec['id']}  {what}"
              + (f"  {wall:.1f} s" if isinstance(wall, (int, float)) and not rec.get("skipped") else ""), flush=True)

    try:
        with _sweep_lock(out):
            _write_sweep_json(plan, argv, invocation)
            if todo:
                if plan["backend"] == "local":
                    _run_local(todo, out.resolve(), workers, plan["cpus_per_run"], report, gpus)
                else:
                    _run_ray(todo, out.resolve(), plan, report)
            res = gather(out)
    except SweepError as err:
        parser.error(str(err))
    except KeyboardInterrupt:
        print(f"\ninterrupted; finished cells are kept, running ones resume from their checkpoints: rerun "
              f"`python -m benchmark sweep --out {out}`", file=sys.stderr, flush=True)
        return 130
    print(f"sweep {out}: {len(todo) - len(failed)} of {len(todo)} cells done in {time.perf_counter() - t0:.1f} s; "
          f"folder: {res['cells']} cells ({_counts(res['status'])}); wrote episodes.csv ({res['episodes']} rows), "
          f"per_seed.csv, summary.csv, summary.md", flush=True)
    if failed:
        print(f"{len(failed)} cell(s) failed (records in {out}/cells/, logs in runs/<cell>/sweep.log); rerun the "
              "same command to retry them:", flush=True)
        for rec in failed:
            err = str(rec.get("error", "")).splitlines()[0] if rec.get("error") else ""
            print(f"  {rec['id']}: {err}", flush=True)
        return 1
    return 0


def _counts(status: dict) -> str:
    return ", ".join(f"{v} {k}" for k, v in sorted(status.items())) or "none"


main = main_sweep

if __name__ == "__main__":
    raise SystemExit(main_sweep())
