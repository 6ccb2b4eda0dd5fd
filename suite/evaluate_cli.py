"""`python -m benchmark evaluate`: run a policy on seeded episodes and tabulate the docs/spec.md §6 metrics.

The command line of the harness `benchmark.evaluate`: a policy name (built by `suite.registry`), the
episodes to run, where the per-episode CSV, its summary and MCAP recordings go.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from benchmark.env import DEFAULT_DIFFICULTY, DEFAULT_PENALTY, DEFAULT_WORLD, PENALTIES, WORLD_PRESETS
from benchmark.evaluate import evaluate, format_summary, summarize
from benchmark.flags import DEVICES, check_at_least, check_device, check_uavs, episode_spec

from .registry import INNER_NAMES, POLICY_NAMES, WRAPPERS, make_policy


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmark evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help=f"policy name: {', '.join(POLICY_NAMES)}")
    p.add_argument("--checkpoint", default=None, nargs="+", metavar="PATH",
                   help="checkpoint file (rtn; half_energy_return and return_shield with inner rtn); "
                        "rtn_ensemble: 2 or more")
    p.add_argument("--inner", default=None,
                   help=f"inner policy of {' and '.join(WRAPPERS)} (default rtn): {', '.join(INNER_NAMES)}")
    p.add_argument("--action-selection", default=None, metavar="SEL",
                   help="how a learned policy picks actions from Q: greedy (default), softmax:BETA (Eq. 28; "
                        "softmax = softmax:0.1) or epsilon:EPS (epsilon = epsilon:0.05); seeded by --seed")
    p.add_argument("--uavs", type=int, nargs="+", default=[2, 3, 4, 5, 6], help="UAV counts (1..6)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per UAV count (> 0)")
    p.add_argument("--seed", type=int, default=0, help="episode stream seed (>= 0)")
    p.add_argument("--difficulty", type=int, nargs=2, default=None, metavar=("D_M", "D_T"),
                   help="difficulty vector, entries in {1, 2} (default %s %s)" % DEFAULT_DIFFICULTY)
    p.add_argument("--penalty", default=None,
                   help=f"landing-failure penalty: {', '.join(PENALTIES)} (default {DEFAULT_PENALTY})")
    p.add_argument("--world", default=None, help=f"world preset: {', '.join(WORLD_PRESETS)} (default {DEFAULT_WORLD})")
    p.add_argument("--device", default="auto", help=f"torch device for learned policies: {', '.join(DEVICES)}")
    p.add_argument("--batch-size", type=int, default=256, help="episodes run together (> 0)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads of a learned policy (default 1: beside other processes on a small machine "
                        "more threads wait for each other; 0 = torch's default)")
    p.add_argument("--out", default=None, help="per-episode CSV path (a <stem>_summary.csv is written beside it)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file and its summary")
    p.add_argument("--record", default=None, metavar="DIR", help="write MCAP recordings <policy>_uavs<n>.mcap here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _check_choice(parser, flag: str, value, allowed) -> None:
    if value not in allowed:
        parser.error(f"{flag}={value!r} is not valid; allowed values: {', '.join(map(str, allowed))}")


def _writable_dir(parser, flag: str, path: Path) -> None:
    """Create `path` (a directory) and its parents; exit with an error naming `flag` if that fails."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        parser.error(f"{flag}: cannot create directory {str(path)!r}: {err.strerror or err}")
    if not os.access(path, os.W_OK | os.X_OK):
        parser.error(f"{flag}: directory {str(path)!r} is not writable")


def main_evaluate(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    # Validate everything before any work.
    _check_choice(parser, "--policy", args.policy, POLICY_NAMES)
    if args.inner is not None:
        if args.policy not in WRAPPERS:
            parser.error(f"--inner is an option of --policy {' and '.join(WRAPPERS)}, not of {args.policy}")
        _check_choice(parser, "--inner", args.inner, INNER_NAMES)
    inner = args.inner or "rtn"
    try:
        spec = episode_spec(args.world, args.penalty, args.difficulty)
    except ValueError as err:
        parser.error(str(err))
    config = spec.world_config()
    try:
        check_device(args.device)
        check_at_least(("--episodes", args.episodes, 1), ("--batch-size", args.batch_size, 1), ("--seed", args.seed, 0),
                       ("--threads", args.threads, 0))
        check_uavs(args.uavs, config.max_uavs)
    except ValueError as err:
        parser.error(str(err))
    out = summary_out = None
    if args.out is not None:
        out = Path(args.out)
        if out.is_dir():
            parser.error(f"--out={args.out!r} is a directory; give a CSV file path")
        _writable_dir(parser, "--out", out.parent if str(out.parent) else Path("."))
        summary_out = out.with_name(f"{out.stem}_summary.csv")
        existing = [str(f) for f in (out, summary_out) if f.exists()]
        if existing and not args.force:
            parser.error(f"--out: {', '.join(existing)} already exist(s); pass --force to overwrite")
    recorder = None
    if args.record is not None:
        try:
            from benchmark.recording import Recorder
        except ImportError as err:
            parser.error(f"--record needs benchmark.recording (MCAP recorder), which cannot be imported: {err}")
        record_dir = Path(args.record)
        _writable_dir(parser, "--record", record_dir)

        def recorder(n, metadata, _name=args.policy):
            return Recorder(record_dir / f"{_name}_uavs{n}.mcap", metadata)
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    try:
        policy = make_policy(args.policy, checkpoint=args.checkpoint, device=args.device, world_config=config,
                             seed=args.seed, inner=inner, action_selection=args.action_selection)
    except (ValueError, ImportError, OSError, RuntimeError) as err:  # RuntimeError: e.g. a bad checkpoint
        parser.error(f"--policy {args.policy}: {err}")

    df = evaluate(policy, spec=spec, uavs=args.uavs, episodes=args.episodes, seed=args.seed,
                  batch_size=args.batch_size, recorder=recorder, progress=not args.no_progress)
    summary = summarize(df)
    if out is not None:
        df.to_csv(out, index=False)
        summary.to_csv(summary_out, index=False)
    print(format_summary(summary))
    if out is not None:
        print(f"wrote {out} and {summary_out}")
    return 0


main = main_evaluate
