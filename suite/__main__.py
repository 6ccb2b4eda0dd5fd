"""`python -m benchmark <command>` (and `python -m suite <command>`): the command table of the suite.

Each command names the module that runs it; modules are imported only when their command runs.
"""
from __future__ import annotations

import importlib
import sys

# command -> (module, help)
COMMANDS = {
    "bench": ("suite.bench", "speed figures as one JSON object; 'bench table': docs/speed.md's tables of "
                             "results/bench"),
    "params": ("suite.train_cli", "trainable-parameter counts of the four map-processing variants"),
    "train": ("suite.train_cli", "train an RTN-Explorer (DDQN) agent"),
    "curves": ("agents.curves", "draw a training run's learning curve, or compare several runs' (PNG)"),
    "evaluate": ("suite.evaluate_cli", "evaluate a policy on seeded episodes"),
    "replay": ("benchmark.recording", "convert an MCAP recording to Rerun"),
    "recover": ("benchmark.recording", "salvage a truncated MCAP recording"),
    "diagnose": ("suite.diagnose_cli", "landing probe (would a trained agent land if it were home?); "
                                       "'diagnose failures': why UAVs crash (loops, blocked, turned too late); "
                                       "'diagnose select': a run's best checkpoint on a selection stream"),
    "sweep": ("suite.sweep", "train and evaluate a grid of configurations"),
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m benchmark <command> [options]\n\ncommands:")
        for name, (_, text) in COMMANDS.items():
            print(f"  {name:<10} {text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"unknown command {name!r}; allowed values: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    entry = getattr(module, f"main_{name}", None) or module.main
    return int(entry(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
