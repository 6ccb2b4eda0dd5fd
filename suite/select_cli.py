"""`python -m benchmark diagnose select RUN_DIR`: best-on-validation weights of a training run.

Every checkpoint the run kept (`checkpoints/ckpt_<step>.pt`, at or after --from-step) is played on
the same episodes of a **selection stream** (default seed 3,000,000: neither the tables' test stream,
seed 0, nor the validation stream, 2,000,000, on which `diagnose failures` and `results/recipe/`
report) under one action selection (default greedy), and scored by its return rate pooled over the
UAV counts; ties go to fewer loops, then to the later step. A training checkpoint of a run that
averages its weights is played with the averaged weights (`agents.checkpoint.load_policy_weights`).

It prints one row per checkpoint (exploration %, return %, loops as % of UAVs: `benchmark.failures`)
and the chosen step; `--out DIR` writes them to selection.csv; `--publish DIR` publishes the run with
the chosen checkpoint as agent.pt (`agents.checkpoint.publish_run`) and selection.csv beside it.
Keep enough checkpoints to choose from: `--set checkpoint_interval=5000 --set keep_checkpoints=10`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from agents.checkpoint import checkpoint_paths, publish_run
from agents.config import config_from_dict
from benchmark.failures import analyse

from .registry import make_policy

__all__ = ["main_select", "score_checkpoints", "choose"]

SELECTION_SEED = 3_000_000
"""Episode stream of checkpoint selection, apart from the test (0) and validation (2,000,000) streams."""


def score_checkpoints(run_dir: Path, *, from_step: int = 0, uavs=(2, 4, 6), episodes: int = 40,
                      seed: int = SELECTION_SEED, action_selection: str = "greedy") -> pd.DataFrame:
    """One row per kept checkpoint at or after from_step: step, checkpoint, exploration %, return %,
    loop % of UAVs (pooled over `uavs`, `episodes` each of stream `seed`), return % per UAV count."""
    spec = config_from_dict(json.loads((run_dir / "config.json").read_text())["train"]).episode
    rows = []
    for step, path in checkpoint_paths(run_dir):
        if step < from_step:
            continue
        policy = make_policy("rtn", checkpoint=str(path), world_config=spec.world_config(), seed=seed, device="cpu",
                             action_selection=action_selection)
        ep, cr = analyse(policy, uavs=uavs, episodes=episodes, seed=seed, spec=spec)
        launched = int(ep["launched"].sum())
        row = {"step": step, "checkpoint": path.name, "action_selection": action_selection,
               "exploration %": 100 * float(ep["exploration_rate"].mean()),
               "return %": 100 * int(ep["returned"].sum()) / launched,
               "loop % of UAVs": 100 * int((cr["cause"] == "loop").sum()) / launched}
        for n, part in ep.groupby("uavs"):
            row[f"return % at {int(n)}"] = 100 * int(part["returned"].sum()) / int(part["launched"].sum())
        rows.append(row)
    if not rows:
        raise ValueError(f"run_dir={str(run_dir)!r} keeps no checkpoint at or after --from-step {from_step}")
    return pd.DataFrame(rows)


def choose(table: pd.DataFrame) -> int:
    """The chosen step: highest return %, then fewest loops, then the latest step."""
    best = table.sort_values(["return %", "loop % of UAVs", "step"], ascending=[False, True, False]).iloc[0]
    return int(best["step"])


def main_select(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmark diagnose select", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", help="a training run folder (its config.json and checkpoints/)")
    p.add_argument("--from-step", type=int, default=0, help="ignore checkpoints before this gradient step")
    p.add_argument("--uavs", type=int, nargs="+", default=[2, 4, 6])
    p.add_argument("--episodes", type=int, default=40, help="episodes per UAV count (default 40)")
    p.add_argument("--seed", type=int, default=SELECTION_SEED,
                   help=f"selection stream (default {SELECTION_SEED:,}; never the tables' seed 0)")
    p.add_argument("--action-selection", default="greedy", help="greedy, softmax:BETA or epsilon:EPS (default greedy)")
    p.add_argument("--out", default=None, help="folder for selection.csv")
    p.add_argument("--publish", default=None, help="publish the run with the chosen checkpoint as DIR/agent.pt")
    p.add_argument("--force", action="store_true", help="overwrite selection.csv or a published agent")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    run = Path(args.run_dir)
    if not (run / "config.json").is_file():
        p.error(f"run_dir={str(run)!r} has no config.json (is it a training run folder?)")
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    if args.seed == 0:
        p.error("--seed 0 is the tables' test stream; choose checkpoints on another stream")
    targets = [Path(d) / n for d, n in ((args.out, "selection.csv"), (args.publish, "agent.pt")) if d]
    if not args.force and any(t.exists() for t in targets):
        p.error(f"{', '.join(str(t) for t in targets if t.exists())} exists; pass --force to overwrite")
    import torch

    torch.set_num_threads(max(1, args.threads))
    try:
        table = score_checkpoints(run, from_step=args.from_step, uavs=args.uavs, episodes=args.episodes,
                                  seed=args.seed, action_selection=args.action_selection)
    except ValueError as err:
        p.error(str(err))
    step = choose(table)
    table["chosen"] = table["step"] == step
    print(table.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    print(f"chosen: step {step} (seed {args.seed}, {args.episodes} episodes per count at {args.uavs} UAVs, "
          f"{args.action_selection})")
    for folder in (args.out, args.publish):
        if folder:
            Path(folder).mkdir(parents=True, exist_ok=True)
            table.to_csv(Path(folder) / "selection.csv", index=False)
    if args.publish:
        path = dict(checkpoint_paths(run))[step]
        print(f"published {publish_run(run, args.publish, checkpoint=path)}")
    return 0
