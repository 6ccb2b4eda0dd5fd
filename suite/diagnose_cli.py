"""`python -m benchmark diagnose CHECKPOINT...`: would a trained agent land if it were home?

The landing probe. Play greedy episodes with the agent; at the chosen steps t, put UAV 0 (if still
airborne) on a free landing-zone cell, leave everything else as it is, and read the network's
Q-values there. It prints, per checkpoint and step, the mean over episodes of

* `land_gap` = Q(land) - max over the five other actions of Q (> 0: the greedy agent would land);
* `best_other` = that max (the value the agent expects from flying on).

Landing ends the UAV's episode with the reward of its last step (the energy penalty -0.2, nothing
explored), so late in an episode, once flying on is worth less than -0.2, an agent that has learned
what landing is worth shows land_gap > 0 there. The probe reads the network only; it does not change
the episode (the greedy episode continues from the unmodified state).
"""
from __future__ import annotations

import argparse
import json
import sys

from agents.diagnose import landing_probe
from benchmark.env import EpisodeSpec

__all__ = ["main_diagnose"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmark diagnose", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", help="agent checkpoints (training or exported)")
    p.add_argument("--episodes", type=int, default=16, help="greedy episodes (default 16)")
    p.add_argument("--uavs", type=int, default=3, help="UAVs per episode (default 3)")
    p.add_argument("--times", type=int, nargs="+", default=[0, 50, 150, 250, 350], help="probed steps")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed stream (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    return p


def main_diagnose(argv=None) -> int:
    """The landing probe; ``diagnose failures ...`` classifies crashes instead (`benchmark.failures`,
    `suite.failures_cli`); ``diagnose select RUN_DIR`` chooses a run's best checkpoint on a selection
    stream (`suite.select_cli`); ``diagnose gaps`` measures a greedy agent's action gaps in its loops
    and elsewhere (`suite.gaps_cli`); ``diagnose collate ROOT`` gathers their tables (`benchmark.failures.collate`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["failures"]:
        from .failures_cli import main_failures
        return main_failures(argv[1:])
    if argv[:1] == ["gaps"]:
        from .gaps_cli import main_gaps
        return main_gaps(argv[1:])
    if argv[:1] == ["select"]:
        from .select_cli import main_select
        return main_select(argv[1:])
    if argv[:1] == ["collate"] and len(argv) == 2:
        from benchmark.failures import collate
        print(f"wrote {collate(argv[1])}")
        return 0
    args = _parser().parse_args(argv)
    if args.episodes < 1 or not 1 <= args.uavs <= 6:
        print(f"error: --episodes must be >= 1 and --uavs in 1..6 (got {args.episodes}, {args.uavs})", file=sys.stderr)
        return 2
    import torch

    from agents.checkpoint import CheckpointError
    from agents.policy import RTNPolicy

    torch.set_num_threads(max(1, args.threads))
    for path in args.checkpoints:
        try:
            policy = RTNPolicy.from_checkpoint(path, device="cpu")
        except (CheckpointError, FileNotFoundError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        cfg = policy.config
        spec = EpisodeSpec(**{k: cfg[k] for k in ("world", "penalty", "difficulty") if k in cfg})  # as trained
        rows = landing_probe(policy, spec.world_config(), episodes=args.episodes, uavs=args.uavs, times=args.times,
                             seed=args.seed, difficulty=spec.difficulty)
        info = {"checkpoint": path, "gradient_steps": policy.meta.get("gradient_steps")}
        if args.json:
            for r in rows:
                print(json.dumps({**info, **r}))
            continue
        print(f"{path} ({info['gradient_steps']} gradient steps)")
        print("      t  probed  land_gap  best_other")
        for r in rows:
            print(f"  {r['t']:5d}  {r['probed']:6d}  {r['land_gap']:8.2f}  {r['best_other']:10.2f}")
    return 0
