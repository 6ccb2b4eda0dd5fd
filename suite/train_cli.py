"""`python -m benchmark train ...` and `python -m benchmark params`.

train: ``--preset paper|cpu|smoke`` picks the recipe (agents/config.py); ``--variant``, ``--penalty``,
``--difficulty D_M D_T`` and ``--world`` are orthogonal to it. ``--resume RUN_DIR`` continues a killed
run from its newest checkpoint (then only ``--steps``, ``--device``, ``--threads`` and ``--no-progress``
may be given; a changed thread count or device may change the numerics, so the run is then no longer
bit-identical to an uninterrupted one). ``--continue-from PUBLISHED_DIR --out RUN_DIR`` continues a
published run whose training checkpoint is gone, from its policy export, inexactly
(`agents.run.continue_from_policy`), with its own recipe or ``--preset``'s (its problem and network
stay); with ``--resume-if-started`` a started continuation is resumed.
"""
from __future__ import annotations

import argparse
import sys

from agents.config import PRESETS, make_config, with_overrides
from agents.processing import VARIANTS
from benchmark.env.config import DEFAULT_DIFFICULTY, DEFAULT_PENALTY, DEFAULT_WORLD, PENALTIES, WORLD_PRESETS

__all__ = ["main_train", "main_params", "build_train_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # exit code 2 with the usage, as argparse does
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _choice(name: str, allowed):
    def parse(value: str) -> str:
        if value not in allowed:
            raise argparse.ArgumentTypeError(f"unknown {name} {value!r}; valid names: {', '.join(allowed)}")
        return value

    parse.__name__ = name
    return parse


def build_train_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m benchmark train", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", type=_choice("preset", tuple(PRESETS)), default=None,
                   help=f"training recipe: {', '.join(PRESETS)} (default paper)")
    p.add_argument("--variant", type=_choice("variant", VARIANTS), default=None,
                   help=f"map processing: {', '.join(VARIANTS)} (default global_local+centering = RTN-Explorer)")
    p.add_argument("--penalty", type=_choice("penalty", PENALTIES), default=None,
                   help=f"landing-failure penalty: {', '.join(PENALTIES)} (default {DEFAULT_PENALTY})")
    p.add_argument("--difficulty", type=int, nargs=2, metavar=("D_M", "D_T"), default=None,
                   help="map-generator difficulty, entries in {1, 2} (default %s %s)" % DEFAULT_DIFFICULTY)
    p.add_argument("--world", type=_choice("world", tuple(WORLD_PRESETS)), default=None,
                   help=f"world preset: {', '.join(WORLD_PRESETS)} (default {DEFAULT_WORLD})")
    p.add_argument("--seed", type=int, default=None, help="run seed (default 0)")
    p.add_argument("--device", default=None, help="auto (CUDA when available), cpu, cuda, cuda:N (default auto)")
    p.add_argument("--out", default=None, help="run folder (default runs/<timestamp>_<variant>_<penalty>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument("--continue-from", default=None, metavar="PUBLISHED_DIR", dest="continue_from",
                   help="continue a published run (agent.pt + run record, e.g. results/checkpoints/table2/none) "
                        "into --out when its training checkpoint is gone; inexact: optimizer, target network, "
                        "replay buffer and RNG states restart (see agents.run.continue_from_policy)")
    p.add_argument("--resume-if-started", action="store_true", dest="resume_if_started",
                   help="with --out: resume the run there if it has a checkpoint (it must have been started with "
                        "the same config), do nothing if it is finished (policy.pt), else train it (a run stopped before "
                        "its first checkpoint starts again) (agents.run.train_cell: what the sweep and the make "
                        "targets use)")
    p.add_argument("--steps", type=int, default=None, help="total gradient steps (overrides the preset)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (overrides the preset; 1 is more robust on a busy shared machine)")
    p.add_argument("--record-every", type=int, default=None, metavar="K",
                   help="record every K-th training episode to <run>/recordings/*.mcap (default 0: none)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override any TrainConfig field of the preset, e.g. --set temperature=1.0 (repeatable; "
                        "the run folder's config.json records the result)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (it is off anyway when not a TTY)")
    return p


def parse_overrides(items) -> dict:
    """["temperature=1.0", "compile=true", ...] -> typed {field: value} for `make_config`
    (`agents.config.parse_field`: bool true/false/1/0, ints, floats, tuples comma-separated)."""
    from agents.config import parse_field

    out = {}
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        out[name.strip()] = parse_field(name.strip(), raw)
    return out


def _check_train_args(parser: argparse.ArgumentParser, args) -> None:
    """Fail before any work on a flag whose value can never run, naming the flag."""
    from agents.policy import resolve_device
    from benchmark.flags import check_at_least, check_device

    try:
        check_at_least(("--steps", args.steps, 1), ("--threads", args.threads, 0),
                       ("--record-every", args.record_every, 0), ("--seed", args.seed, 0))
        if args.device is not None:
            check_device(args.device)
    except ValueError as err:
        parser.error(str(err))
    if args.device is not None:
        try:
            resolve_device(args.device)  # e.g. cuda on a machine without CUDA
        except (ValueError, RuntimeError) as err:
            parser.error(f"--device={args.device!r}: {err}")


def _fixed_flags_given(args, names) -> list[str]:
    """The flags among `names` (argparse dests) given on the command line, plus --set if any."""
    given = [f"--{k.replace('_', '-')}" for k in names if getattr(args, k) is not None]
    return given + (["--set"] if args.overrides else [])


def _continue(args, argv, progress) -> str:
    """--continue-from: the published run continued with its own recipe, or with --preset's
    (`agents.run.continuation_config`), and --set's changes; under --resume-if-started a started
    continuation is resumed and a finished one left alone (`agents.run.train_cell`)."""
    from agents.run import continuation_config, refuse_existing_run, train_cell

    recipe = None if args.preset is None else make_config(args.preset)
    cfg = continuation_config(args.continue_from, recipe, overrides=parse_overrides(args.overrides), seed=args.seed)
    run_changes = dict(total_gradient_steps=args.steps, device=args.device, threads=args.threads)
    cfg = with_overrides(cfg, **{k: v for k, v in run_changes.items() if v is not None})
    if not args.resume_if_started:
        refuse_existing_run(args.out)
    action, step = train_cell(cfg, args.out, progress=progress, argv=argv, continue_from=args.continue_from)
    return f"{args.out} ({action}; gradient step {step})" if args.resume_if_started else args.out


def main_train(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_train_parser()
    args = parser.parse_args(argv)
    _check_train_args(parser, args)
    progress = False if args.no_progress else None
    from agents.checkpoint import CheckpointError
    from agents.run import resume, train, train_cell

    if args.resume_if_started and (args.out is None or args.resume is not None):
        print("error: --resume-if-started needs --out (the run folder) and goes without --resume", file=sys.stderr)
        return 2
    if args.continue_from is not None:
        given = [g for g in _fixed_flags_given(args, ("variant", "penalty", "difficulty", "world", "record_every",
                                                      "resume")) if g != "--set"]
        if args.seed is not None and args.preset is None:
            given.append("--seed")
        if given:
            print(f"error: --continue-from continues the run's problem and network; {', '.join(given)} cannot "
                  "be given (only --out, --preset with --seed (another recipe), --steps, --set of recipe fields, "
                  "--device, --threads, --resume-if-started, --no-progress)", file=sys.stderr)
            return 2
        if args.out is None:
            print("error: --continue-from needs --out (the new run folder)", file=sys.stderr)
            return 2
        try:
            out = _continue(args, argv, progress)
        except (CheckpointError, FileExistsError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(f"run folder: {out}")
        return 0
    if args.resume is not None:
        given = _fixed_flags_given(args, ("preset", "variant", "penalty", "difficulty", "world", "seed", "out",
                                          "record_every"))
        if given:
            print(f"error: --resume continues the run with its recorded config; {', '.join(given)} cannot be "
                  "changed (only --steps, --device, --threads, --no-progress)", file=sys.stderr)
            return 2
        try:
            out = resume(args.resume, total_gradient_steps=args.steps, progress=progress, device=args.device,
                         threads=args.threads, argv=argv)
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(f"run folder: {out}")
        return 0
    try:
        from benchmark.flags import episode_spec

        cfg = make_config(args.preset or "paper", **parse_overrides(args.overrides))
        # one EpisodeSpec: the preset's with --set's entries, then the named flags' (they win over --set)
        episode = episode_spec(args.world, args.penalty, args.difficulty, base=cfg.episode)
        flags = dict(variant=args.variant, seed=args.seed, device=args.device, total_gradient_steps=args.steps,
                     threads=args.threads, record_every=args.record_every)
        cfg = with_overrides(cfg, episode=episode, **{k: v for k, v in flags.items() if v is not None})
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.resume_if_started:
        try:
            action, step = train_cell(cfg, args.out, progress=progress, argv=argv)
        except (FileExistsError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(f"run folder: {args.out} ({action}; gradient step {step})")
        return 0
    try:
        out = train(cfg, args.out, progress=progress, argv=argv)
    except FileExistsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"run folder: {out}")
    return 0


def main_params(argv=None) -> int:
    """Print the trainable-parameter counts of the four map-processing variants (M = 32)."""
    p = _Parser(prog="python -m benchmark params", description=main_params.__doc__)
    p.add_argument("--map-size", type=int, default=32)
    p.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    from agents.network import RTN_EXPLORER_PARAMETERS, parameter_counts
    from agents.processing import branch_shapes

    try:
        counts = parameter_counts(map_size=args.map_size)
    except ValueError as err:
        p.error(f"--map-size={args.map_size}: {err}")
    if args.json:
        import json

        print(json.dumps(counts))
        return 0
    print(f"{'variant':<26}{'branches (C,H,W)':<30}{'trainable parameters':>22}")
    for v, c in counts.items():
        shapes = " + ".join("x".join(map(str, s)) for s in branch_shapes(v, args.map_size))
        print(f"{v:<26}{shapes:<30}{c:>22,d}")
    if args.map_size == 32:
        ok = counts["global_local+centering"] == RTN_EXPLORER_PARAMETERS
        print(f"\nRTN-Explorer (global_local+centering): paper states {RTN_EXPLORER_PARAMETERS:,d} "
              f"({'matches' if ok else 'MISMATCH'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main_train())
