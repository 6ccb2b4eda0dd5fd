"""`python -m benchmark bench`: speed figures of the suite, one JSON object.

Each figure is the median of several timed repeats after a warm-up. This machine is shared and
noisy: compare two versions in one run, never across runs. `--save [SUFFIX]` also writes the object
to results/bench/bench-<date>-<commit>[-SUFFIX].json; `python -m benchmark bench table` writes
docs/speed.md's tables of those files (`--check`: compare only).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import functools
import importlib
import json
import os
import platform
import re
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

from benchmark.env import VectorEnv, WorldConfig

ROOT = Path(__file__).resolve().parents[1]
BENCH_DIR = ROOT / "results" / "bench"
SPEED_DOC = ROOT / "docs" / "speed.md"

# Sections implemented elsewhere, imported only when run: name -> "module:function"; the function
# takes the parsed arguments (it may read args.quick and args.repeats) and returns a dict of figures.
SECTIONS: dict[str, str] = {
    "train": "agents.bench:section",        # train_steps_per_s, collect_agent_transitions_per_s, replay_bytes_per_transition
}


def _load(ref: str):
    module, _, fn = ref.partition(":")
    return getattr(importlib.import_module(module), fn)


def bench_env(num_envs: int = 64, num_uavs: int = 4, steps: int = 2000, repeats: int = 5, seed: int = 0) -> dict:
    """The batched world under uniform random actions, with auto-reset (map generation included).

    `env_agent_steps_per_s` counts env steps x UAV slots (every UAV of every running episode, the usual
    multi-agent count); `env_active_agent_steps_per_s` counts only UAVs still airborne (transitions).
    """
    env = VectorEnv(num_envs, WorldConfig(), seed=seed, num_uavs=num_uavs)
    env.reset()
    actions = np.random.default_rng(seed).integers(0, 6, size=(512, num_envs, env.config.max_uavs))
    for i in range(300):  # warm-up: caches, and episodes out of lock-step
        env.step(actions[i % 512])
    rates, active_rates = [], []
    for _ in range(repeats):
        active = 0
        t0 = time.perf_counter()
        for i in range(steps):
            _, result, _ = env.step(actions[i % 512])
            active += int(result.was_active.sum())
        dt = time.perf_counter() - t0
        rates.append(steps * num_envs * num_uavs / dt)
        active_rates.append(active / dt)
    return {
        "env_agent_steps_per_s": statistics.median(rates),
        "env_active_agent_steps_per_s": statistics.median(active_rates),
        "env_config": {"num_envs": num_envs, "num_uavs": num_uavs, "steps": steps, "repeats": repeats,
                       "actions": "uniform random 0..5", "auto_reset": True},
    }


def bench_record(episodes: int = 16, num_uavs: int = 4, repeats: int = 5, seed: int = 0) -> dict:
    """Cost of MCAP recording in an evaluation: the `frontier` baseline on `episodes` batched episodes,
    with and without a `Recorder`. The network policy is slower than `frontier`, so its relative
    overhead is smaller than this one."""
    import tempfile
    from pathlib import Path

    from benchmark.env import sample_episodes
    from benchmark.evaluate import run_episodes
    from benchmark.recording import Recorder

    from .registry import make_policy

    config = WorldConfig()
    batch = sample_episodes(seed, np.arange(episodes), config, num_uavs=num_uavs)
    plain, recorded, sizes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats + 1):  # the first round warms up
            t0 = time.perf_counter()
            run_episodes(make_policy("frontier"), batch, config)
            t1 = time.perf_counter()
            path = Path(tmp) / f"r{r}.mcap"
            with Recorder(path, {"bench": "record"}) as rec:
                _, metrics = run_episodes(make_policy("frontier"), batch, config, recorder=rec)
            t2 = time.perf_counter()
            if r:
                plain.append(t1 - t0)
                recorded.append(t2 - t1)
                sizes.append(path.stat().st_size)
    p, q = statistics.median(plain), statistics.median(recorded)
    return {"record_overhead_percent": 100 * (q - p) / p,
            "record_bytes_per_episode": statistics.median(sizes) / episodes,
            "record_config": {"policy": "frontier", "episodes": episodes, "uavs": num_uavs,
                              "mean_steps": float(np.mean(metrics["steps"])), "repeats": repeats}}


def _episodes_per_min(policy, config: WorldConfig, episodes: int, uavs: int, repeats: int) -> float:
    """Median over `repeats` of episodes per minute: generate + run `episodes` batched episodes."""
    from benchmark.env import sample_episodes
    from benchmark.evaluate import run_episodes

    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        run_episodes(policy, sample_episodes(r, np.arange(episodes), config, num_uavs=uavs), config)
        rates.append(episodes * 60.0 / (time.perf_counter() - t0))
    return statistics.median(rates)


def _agent_steps_per_s(num_envs: int, uavs: int, iters: int, repeats: int, precision: str = "auto",
                       variant: str = "global_local+centering", shared_conv: bool = True) -> float:
    """Greedy `RTNPolicy.act` over every active UAV of `num_envs` envs (random weights: the speed does
    not depend on them) of a bf16-trained agent (the `cpu` preset's): agent-steps per second.
    precision: "auto" (what such a checkpoint runs in here: bf16 where native, else fp32), "bf16"
    (emulated where not native) or "fp32". shared_conv: RTNPolicy's (a network of one map branch runs
    its convolutions once per environment, or per UAV)."""
    from agents.network import QNetwork
    from agents.policy import RTNPolicy

    from benchmark.env import observe, reset, sample_episodes

    config = WorldConfig()
    state = reset(sample_episodes(0, np.arange(num_envs), config, num_uavs=uavs), config)
    policy = RTNPolicy(QNetwork(variant).eval(), {"variant": variant, "precision": "bf16", "channels_last": True},
                       device="cpu", precision=precision, shared_conv=shared_conv)
    obs = observe(state, config)
    policy.begin(state, np.arange(num_envs))
    agents_per_call = int(state.active.sum())
    policy.act(state, obs)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iters):
            policy.act(state, obs)
        rates.append(iters * agents_per_call / (time.perf_counter() - t0))
    return statistics.median(rates)


def bench_eval(quick: bool = False, repeats: int = 5) -> dict:
    """Speed of evaluation: baseline episodes per minute (4 UAVs, batched) and greedy RTN-Explorer
    agent-steps per second (64 envs x 4 UAVs in one batch): ``eval_agent_steps_per_s`` in the precision
    a bf16 checkpoint runs in on this machine (``eval_precision_chosen``), and both paths, bf16 and fp32."""
    import torch

    from agents.fast.kernels import resolve_precision

    from benchmark.env import world_preset

    from .registry import make_policy

    repeats = 1 if quick else max(1, repeats)
    episodes, uavs, num_envs, iters = (16 if quick else 64), 4, 64, (2 if quick else 10)
    config = world_preset("paper")
    return {
        "frontier_episodes_per_min": _episodes_per_min(make_policy("frontier", world_config=config), config,
                                                       episodes, uavs, repeats),
        "random_episodes_per_min": _episodes_per_min(make_policy("random"), config, episodes, uavs, repeats),
        "eval_agent_steps_per_s": _agent_steps_per_s(num_envs, uavs, iters, repeats, "auto"),
        "eval_precision_chosen": resolve_precision("auto"),
        "eval_agent_steps_per_s_bf16": _agent_steps_per_s(num_envs, uavs, iters, repeats, "bf16"),
        "eval_agent_steps_per_s_fp32": _agent_steps_per_s(num_envs, uavs, iters, repeats, "fp32"),
        # the centering-only network (12.5 M weights), fp32, its convolutions once per environment or per UAV
        "eval_agent_steps_per_s_centering_fp32": {
            mode: _agent_steps_per_s(num_envs, uavs, max(1, iters // 5), repeats, "fp32", "centering", mode == "shared")
            for mode in ("shared", "per_uav")},
        # the two uncentred networks, fp32: a team's views are the same, so the convolutions run once per environment
        **{f"eval_agent_steps_per_s_{variant}_fp32": {
            mode: _agent_steps_per_s(num_envs, uavs, max(1, iters // 2), repeats, "fp32", variant, mode == "shared")
            for mode in ("shared", "per_uav")} for variant in ("none", "global_local")},
        "eval_config": {"baseline_episodes": episodes, "uavs": uavs, "world": "paper", "repeats": repeats,
                        "agent_batch": f"{num_envs} envs x {uavs} UAVs",
                        "agent_timed": "agents.policy.RTNPolicy.act (greedy, global_local+centering, random weights, cpu)",
                        "torch_threads": torch.get_num_threads()},
    }


def _cpu_model() -> str:
    from agents.fast.kernels import cpu_model

    return cpu_model()


def machine() -> dict:
    """What the figures were measured on: CPU model, cores, torch's default thread count
    (`torch_threads`: what the env, eval and record sections run with; the train section sets its own,
    `train_config.threads`), the kernel probe's verdict (flags included) and the precision `auto`
    resolves to here (`precision`)."""
    out = {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
           "cpu": _cpu_model(), "cores": os.cpu_count()}
    try:
        import torch

        from agents.fast.kernels import kernels, resolve_precision
        out["torch_threads"] = torch.get_num_threads()
        out["kernels"] = kernels().to_dict()
        out["precision"] = resolve_precision("auto")
    except ImportError as err:  # torch not installed: the env section still runs
        out["kernels"] = f"unavailable: {err}"
    return out


def _git(args: list[str], cwd: str | Path) -> str | None:
    """stdout of `git ARGS` run in `cwd`; None where git is missing or fails."""
    try:
        r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


def provenance(root: Path = ROOT) -> dict:
    """When and from which code: {"date": UTC, ISO 8601, "git": {"commit": 40 hex or None, "dirty":
    whether tracked files differ from it, or None}}."""
    commit = _git(["rev-parse", "HEAD"], root)
    status = _git(["status", "--porcelain", "--untracked-files=no"], root)
    return {"date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "git": {"commit": commit.strip() if commit else None,
                    "dirty": None if status is None else bool(status.strip())}}


#: What a saved bench file must say about its machine (keys of its "machine" object).
SAVED_MACHINE_KEYS = ("cpu", "torch_threads", "kernels", "precision")
_SUFFIX = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*")


def bench_file_name(out: dict, suffix: str = "") -> str:
    """`bench-<YYYY-MM-DD>-<7-hex commit>[-<suffix>].json`, from the output's own `date` and `git.commit`."""
    commit = (out.get("git") or {}).get("commit")
    if not commit or not out.get("date"):
        raise ValueError("out needs 'date' and 'git.commit' (provenance()) to be named; got "
                         f"date={out.get('date')!r}, commit={commit!r} (is this a git repository?)")
    if suffix and not _SUFFIX.fullmatch(suffix):
        raise ValueError(f"suffix={suffix!r}; allowed values: lowercase letters and digits, words joined by '-'")
    return f"bench-{out['date'][:10]}-{commit[:7]}{'-' + suffix if suffix else ''}.json"


def save_path(out: dict, suffix: str = "", bench_dir: str | Path = BENCH_DIR) -> Path:
    """Where `save` writes `out`: `bench_dir`/`bench_file_name(out, suffix)`. Raises ValueError unless
    out["machine"] holds every `SAVED_MACHINE_KEYS`, FileExistsError where the file exists."""
    missing = [k for k in SAVED_MACHINE_KEYS if k not in (out.get("machine") or {})]
    if missing:
        raise ValueError(f"out['machine'] lacks {missing}; a saved bench file records {', '.join(SAVED_MACHINE_KEYS)}")
    path = Path(bench_dir) / bench_file_name(out, suffix)
    if path.exists():
        raise FileExistsError(f"{path} exists; give another suffix")
    return path


def save(out: dict, suffix: str = "", bench_dir: str | Path = BENCH_DIR) -> Path:
    """Write `out` (one bench output, as `--json` prints it) to `save_path(out, suffix, bench_dir)`."""
    path = save_path(out, suffix, bench_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, sort_keys=True) + "\n")
    return path


# ----------------------------------------------------------------------------------------------
# docs/speed.md's tables of the committed bench files, generated from results/bench/*.json
# ----------------------------------------------------------------------------------------------

TABLE_BEGIN = "<!-- bench-table:begin"
"""The first line of the generated region starts with this (the line itself is kept)."""
TABLE_END = "<!-- bench-table:end -->"
_NAME = re.compile(r"(?:bench|ab)-(\d{4}-\d{2}-\d{2})-([0-9a-f]{7,40})(?=[-.])")
_DASH = "–"


@functools.lru_cache(maxsize=None)
def git_history(path: str | Path) -> bool:
    """Whether `path` lies in a git repository whose whole history is here (not a shallow clone)."""
    out = _git(["rev-parse", "--is-shallow-repository"], path)
    return out is not None and out.strip() == "false"


def added_in(path: str | Path) -> tuple[str, int] | None:
    """(7-hex commit, committer time in s since the epoch) of the commit that added `path`, renames
    followed; None where git, the full history or a commit of the file is missing."""
    path = Path(path).resolve()
    if not git_history(path.parent):
        return None
    out = _git(["log", "--follow", "--diff-filter=A", "--format=%H %ct", "--", path.name], path.parent)
    lines = (out or "").split()
    return (lines[-2][:7], int(lines[-1])) if len(lines) >= 2 else None  # the oldest addition


def _epoch(date: str) -> int:
    """Seconds since the epoch of an ISO 8601 date or UTC date-time ("2026-12-17", "...T08:34:12Z")."""
    when = _dt.datetime.fromisoformat(date.replace("Z", "+00:00"))
    return int((when if when.tzinfo else when.replace(tzinfo=_dt.timezone.utc)).timestamp())


def committed_in(path: Path, d: dict) -> tuple[str, int]:
    """(the table's "committed in", the rows' sort time in s): the commit the file records it measured
    (`git.commit`, ", dirty" for its working tree) and its `date`; else the commit that added it
    (git); else the commit and date in its name; else a dash."""
    own = d.get("git") or {}
    if own.get("commit") and d.get("date"):
        return own["commit"][:7] + (", dirty" if own.get("dirty") else ""), _epoch(d["date"])
    added = added_in(path)
    if added:
        return added
    m = _NAME.match(path.name)
    return (m.group(2)[:7], _epoch(m.group(1))) if m else (_DASH, 0)


def _count(v) -> str:
    return _DASH if v is None else f"{v:,.0f}"


def _rate(v) -> str:
    """Steps per second: 3 significant digits below 10, one decimal above."""
    return _DASH if v is None else f"{v:.2f}" if v < 10 else f"{v:.1f}"


def _kernels(d: dict) -> str:
    """"<fused kernels>; <precision auto resolves to>" where the file records the probe, else a dash."""
    k = d.get("kernels") or (d.get("machine") or {}).get("kernels")
    if not isinstance(k, dict):
        return _DASH
    fused = [p for p in ("fp32", "bf16") if k.get(f"fused_{p}")]
    path = "portable" if k.get("portable") else ("fused " + " + ".join(fused)) if fused else "plain torch"
    precision = d.get("precision_chosen") or d.get("eval_precision_chosen") or (d.get("machine") or {}).get("precision")
    return f"{path}; {precision or _DASH}"


def _cpu(d: dict) -> str:
    m = d.get("machine") or {}
    if not m.get("cpu"):
        return _DASH
    flags = (m.get("kernels") if isinstance(m.get("kernels"), dict) else {}).get("cpu_flags")
    return f"{m['cpu']} ({', '.join(flags)})" if flags else m["cpu"]


BENCH_HEADER = ("file", "committed in", "CPU (flags)", "kernels; precision", "env agent-steps/s",
                "train steps/s, the `cpu` step: 1 thread; 2 threads", "bf16 step without the fused update; fp32",
                "by network (1 thread): `none` / `global_local` / `centering`",
                "collection transitions/s: fresh; trained; trained 2 threads", "eval agent-steps/s: bf16; fp32",
                "record overhead", "frontier; random episodes/min")
AB_HEADER = ("file", "working tree (commit, dirty)", "against `--rev`", "threads", "runs",
             "gradient steps/s: working tree vs rev (median ratio)",
             "collection transitions/s: working tree vs rev (median ratio)")


def bench_row(d: dict) -> list[str]:
    """The cells after "file" and "committed in" of one `python -m benchmark bench` output."""
    by_mode = d.get("train_steps_per_s_by_mode") or {}
    mode = (d.get("train_config") or {}).get("mode", "bf16_eager")
    unfused = by_mode.get("bf16_eager_without_fused_update", by_mode.get("bf16_eager_unfused"))  # older name
    by_variant = d.get("train_steps_per_s_by_variant") or {}
    bf16 = d.get("eval_agent_steps_per_s_bf16", d.get("eval_agent_steps_per_s"))
    record = d.get("record_overhead_percent")
    return [
        _cpu(d), _kernels(d), _count(d.get("env_agent_steps_per_s")),
        f"{_rate(d['train_steps_per_s'])}; {_rate(by_mode.get(f'{mode}_2_threads'))}"
        if "train_steps_per_s" in d else _DASH,
        f"{_rate(unfused)}; {_rate(by_mode.get('fp32_eager'))}" if by_mode else _DASH,
        " / ".join(_rate(by_variant.get(v)) for v in ("none", "global_local", "centering")) if by_variant else _DASH,
        "; ".join(_count(d.get(f"collect_agent_transitions_per_s{k}")) for k in ("", "_trained", "_trained_2_threads"))
        if "collect_agent_transitions_per_s" in d else _DASH,
        f"{_count(bf16)}; {_count(d.get('eval_agent_steps_per_s_fp32'))}" if bf16 is not None else _DASH,
        _DASH if record is None else f"{record:.1f} %",
        f"{_count(d['frontier_episodes_per_min'])}; {_count(d.get('random_episodes_per_min'))}"
        if "frontier_episodes_per_min" in d else _DASH,
    ]


def ab_row(d: dict) -> list[str]:
    """The cells after "file" of one `python -m agents.bench ab` output."""
    def side(what: str, fmt) -> str:
        r = d.get(what)
        if not r:
            return _DASH
        return f"{fmt(r['working_tree']['median'])} vs {fmt(r['rev']['median'])} ({r['median_ratio']:.2f})"

    tree = d["working_tree_commit"][:7] + (", dirty" if d.get("working_tree_dirty") else "")
    return [tree, d["rev_commit"][:7], str(d["threads"]), str(d["rounds"]), side("train", _rate),
            side("collect", _count)]


def _table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def render_tables(bench_dir: str | Path = BENCH_DIR) -> str:
    """The markdown of docs/speed.md's generated region: one table of the bench outputs and one of
    the `ab` outputs under `bench_dir`, each in the order the files were committed (then by name)."""
    bench, ab = [], []
    for path in sorted(Path(bench_dir).glob("*.json")):
        d = json.loads(path.read_text())
        if not isinstance(d, dict):
            raise ValueError(f"{path}: a bench file holds one JSON object; got {type(d).__name__}")
        commit, when = committed_in(path, d)
        cell = f"`results/bench/{path.name}`"
        if "rev_commit" in d:
            ab.append(((when, path.name), [cell, *ab_row(d)]))
        else:
            bench.append(((when, path.name), [cell, commit, *bench_row(d)]))
    lines = ["`python -m benchmark bench --json` (in the order they were committed):", ""]
    lines += _table(BENCH_HEADER, [r for _, r in sorted(bench)])
    lines += ["", "`python -m agents.bench ab` (the working tree of the commit named, against `--rev`):", ""]
    lines += _table(AB_HEADER, [r for _, r in sorted(ab)])
    return "\n".join(lines)


def write_table(doc: str | Path = SPEED_DOC, bench_dir: str | Path = BENCH_DIR, check: bool = False
                ) -> tuple[Path, bool]:
    """Replace the region of `doc` between the `TABLE_BEGIN` line and the `TABLE_END` line with
    `render_tables(bench_dir)` (with check, only compare). Returns (doc, whether it was current)."""
    doc = Path(doc)
    text = doc.read_text()
    lines = text.split("\n")
    begin = [i for i, line in enumerate(lines) if line.startswith(TABLE_BEGIN)]
    end = [i for i, line in enumerate(lines) if line.startswith(TABLE_END)]
    if len(begin) != 1 or len(end) != 1 or end[0] < begin[0]:
        raise ValueError(f"doc={str(doc)!r} needs one line starting {TABLE_BEGIN!r} and, after it, one line "
                         f"{TABLE_END!r}; found {len(begin)} and {len(end)}")
    new = "\n".join(lines[: begin[0] + 1] + ["", render_tables(bench_dir), ""] + lines[end[0]:])
    current = new == text
    if not check and not current:
        doc.write_text(new)
    return doc, current


def main_table(argv=None) -> int:
    """``python -m benchmark bench table [--check]``: docs/speed.md's tables from results/bench/*.json."""
    parser = argparse.ArgumentParser(prog="python -m benchmark bench table", description=main_table.__doc__)
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 when the tables are stale")
    parser.add_argument("--doc", default=str(SPEED_DOC), help="the markdown file (default docs/speed.md)")
    parser.add_argument("--bench-dir", default=str(BENCH_DIR), help="the bench files (default results/bench)")
    args = parser.parse_args(argv)
    try:
        path, current = write_table(args.doc, args.bench_dir, check=args.check)
    except ValueError as err:
        parser.error(str(err))
    print(f"{path}: bench tables {'current' if current else 'stale' if args.check else 'written'}")
    return 1 if args.check and not current else 0


def main(argv=None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["table"]:
        return main_table(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m benchmark bench", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print one JSON object (default: also one)")
    parser.add_argument("--only", nargs="*", default=None,
                        help="sections to run (default all): " + " ".join(["env", "eval", "record", *SECTIONS]))
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per figure (median reported)")
    parser.add_argument("--quick", action="store_true", help="short runs (smoke test of the benchmark itself)")
    parser.add_argument("--save", nargs="?", const="", default=None, metavar="SUFFIX",
                        help="also write results/bench/bench-<date>-<commit>[-SUFFIX].json")
    args = parser.parse_args(argv)
    if args.save is not None and args.quick:
        parser.error("--save: not with --quick (a smoke test measures nothing worth keeping)")
    sections = {"env": lambda a: bench_env(steps=200 if a.quick else 2000, repeats=a.repeats),
                "eval": lambda a: bench_eval(quick=a.quick, repeats=a.repeats),
                "record": lambda a: bench_record(episodes=4 if a.quick else 16, repeats=1 if a.quick else a.repeats)}
    sections.update({name: (lambda a, ref=ref: _load(ref)(a)) for name, ref in SECTIONS.items()})
    wanted = args.only if args.only else list(sections)
    unknown = [w for w in wanted if w not in sections]
    if unknown:
        parser.error(f"--only: unknown section(s) {unknown}; allowed values: {', '.join(sections)}")
    out = {"machine": machine(), **provenance()}
    if args.save is not None:
        try:
            save_path(out, args.save)  # refused before the run, not after it
        except (ValueError, FileExistsError) as err:
            parser.error(f"--save: {err}")
    for name in wanted:
        try:
            out.update(sections[name](args))
        except ImportError as err:  # a section whose implementation is not installed / not written yet
            out.setdefault("skipped", {})[name] = str(err)
    print(json.dumps(out, indent=None if args.json else 2, sort_keys=True))
    if args.save is not None:
        print(f"wrote {save(out, args.save)}", file=sys.stderr)
    return 0
