"""Run management: train a run into a new run folder, resume a killed one, continue a published one.

A run folder (`agents.run_folder.RunFolder`) holds config.json, command.txt, git.json, metrics.csv,
eval.csv, checkpoints/ (ckpt_<grad step>.pt + the newest replay_<grad step>.pt) and, at the end,
policy.pt (an inference-only export). The DDQN loop itself is `agents.trainer.Trainer`.

Train (`train`): a new or empty folder only; a run that fails before its first checkpoint leaves no
folder behind that `resume` could not start from.

Resume (`resume`): the newest checkpoint restores the networks, the optimizer, every counter, every
RNG (the behaviour policy's and the replay sampler's numpy Generators, torch's global generator),
the environments mid-episode (their states and episode counters) and, when `save_replay` is on (the
default), the replay buffer: the resumed run then continues exactly as the uninterrupted one would
have (same minibatches, same actions, bit-identical parameters; tests/test_trainer.py checks it with a
real SIGKILL). Exactness assumes the same machine type, torch build, device and thread count (the
kernels' summation order depends on them). What differs: the wall-clock and rate columns of metrics.csv, and the metrics/eval rows written after
the checkpoint by the killed process (they are dropped and re-written). Without the replay file the
buffer restarts empty and is refilled by the behaviour policy (no gradient steps meanwhile) to the
prefill level; from then on the run differs from an uninterrupted one.

Continue (`continue_from_policy`): a published run whose training checkpoint is gone goes on from its
policy export into a new run folder, inexactly (see the function).

Train a cell (`train_cell`): the one way the sweep (`suite.sweep`) and the reproduction targets
(`mk/reproduce.mk`, through `python -m benchmark train --resume-if-started`) make a run: a finished run
is left as it is, a started one resumed (after checking it was started with the same config), a new
one trained.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
import shutil
from pathlib import Path

import numpy as np
import torch

from agents.checkpoint import (POLICY_FORMAT, TRAIN_FORMAT, CheckpointError, check_same_network, checkpoint_paths,
                               file_sha256, latest_checkpoint, load_checkpoint, network_info)
from agents.config import TrainConfig, config_from_dict, with_overrides
from agents.run_folder import RUN_CHANGES, clear_unstarted_run, default_run_dir, git_info, refuse_existing_run
from agents.trainer import Trainer

__all__ = ["train", "resume", "train_cell", "continue_from_policy", "continued_config", "CONTINUE_EPISODE_OFFSET",
           "CONTINUE_FIXED", "RUN_CHANGES"]


def train(cfg: TrainConfig, run_dir: str | Path | None = None, progress: bool | None = None, argv=None,
          keep=()) -> Path:
    """Train from scratch into `run_dir` (default runs/<timestamp>_<variant>_<penalty>); returns the folder.
    keep: names of files the caller already put in run_dir (they neither block nor get removed)."""
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg)
    refuse_existing_run(run_dir, keep)
    with _removed_unless_checkpointed(run_dir, keep):
        trainer = Trainer(cfg, run_dir, progress)
        trainer.folder.create(cfg, trainer, argv, keep)
        trainer.run()
    return run_dir


@contextlib.contextmanager
def _removed_unless_checkpointed(run_dir: Path, keep=()):
    """A run that fails (or is interrupted) before its first checkpoint leaves no folder that
    `--resume` could not start from: the new `run_dir` is removed again, an existing one emptied
    (but for the files named in `keep`)."""
    existed = run_dir.exists()
    try:
        yield
    except BaseException:
        if run_dir.is_dir() and not checkpoint_paths(run_dir):
            if not existed:
                shutil.rmtree(run_dir)
            else:
                for p in run_dir.iterdir():
                    if p.name not in keep:
                        shutil.rmtree(p) if p.is_dir() else p.unlink()
        raise


def resume(run_dir: str | Path, total_gradient_steps: int | None = None, progress: bool | None = None,
           device: str | None = None, threads: int | None = None, argv=None) -> Path:
    """Continue a (killed) run from its newest checkpoint; `total_gradient_steps` may extend it."""
    run_dir = Path(run_dir)
    path = latest_checkpoint(run_dir)
    body = load_checkpoint(path, TRAIN_FORMAT)
    cfg = config_from_dict(body["config"])
    changes = _run_changes(total_gradient_steps, device, threads)
    cfg = with_overrides(cfg, **changes)
    for stale in (run_dir / "checkpoints").glob(".*.tmp"):  # a write the killed process did not finish
        stale.unlink(missing_ok=True)
    trainer = Trainer(cfg, run_dir, progress)
    trainer.load_body(body, path, load_replay=cfg.save_replay)
    step = trainer.grad_steps
    folder = trainer.folder
    folder.truncate_logs(step)
    prev = folder.resumes()
    # config.json's "environment" becomes this machine's: keep the one the steps up to here ran on
    prev.append({"from_checkpoint": path.name, "grad_step": step, "at": _dt.datetime.now().isoformat(timespec="seconds"),
                 "changes": changes, "git": git_info(), "replay_restored": bool(getattr(trainer, "replay_restored", False)),
                 "environment_before": folder.environment()})
    folder.write_config(cfg, trainer, prev)
    folder.add_command(f"resumed at gradient step {step} from {path.name}", argv)
    trainer.run()
    return run_dir


def train_cell(cfg: TrainConfig, run_dir: str | Path, progress: bool | None = None, argv=None, keep=(),
               continue_from: str | Path | None = None) -> tuple[str, int]:
    """Make `run_dir`'s run of `cfg`, whatever state it is in; returns (what was done, gradient steps of
    its newest checkpoint, or of its policy.pt where it keeps none).

    finished (policy.pt exists): nothing is done. Started (a checkpoint exists): resumed, after checking
    that it was started with `cfg` (a ValueError names the fields that differ; only RUN_CHANGES may).
    New: trained from scratch, or with `continue_from` (a published run) continued from it
    (`continue_from_policy`, whose config `continued_config(continue_from, cfg)` must be `cfg`). A run
    stopped before its first checkpoint holds nothing to resume: its own files (`RUN_FOLDER_FILES`) are
    removed and it starts again; a folder that holds anything else but `keep` is refused (FileExistsError)."""
    run_dir = Path(run_dir)
    if continue_from is not None and continued_config(continue_from, cfg) != cfg:
        raise ValueError(f"cfg is not a continuation of {continue_from}: pass continued_config({continue_from!s}, cfg)")
    if (run_dir / "policy.pt").is_file():
        action = "training skipped (policy.pt exists)"
    elif run_dir.is_dir() and checkpoint_paths(run_dir):
        step, path = checkpoint_paths(run_dir)[-1]
        recorded = config_from_dict(load_checkpoint(path, TRAIN_FORMAT)["config"]).to_dict()
        wanted = cfg.to_dict()
        differ = [f"{k} (started with {recorded.get(k)!r}, now {v!r})" for k, v in wanted.items()
                  if k not in RUN_CHANGES and recorded.get(k) != v]
        if differ:
            raise ValueError(f"the run in {run_dir} was started with another config: {'; '.join(differ)}; "
                             "use another folder, or --resume to continue it as it was started")
        resume(run_dir, total_gradient_steps=cfg.total_gradient_steps, progress=progress, device=cfg.device,
               threads=cfg.speed.threads, argv=argv)
        action = f"resumed from gradient step {step}"
    else:
        clear_unstarted_run(run_dir, keep)
        if continue_from is None:
            train(cfg, run_dir, progress=progress, argv=argv, keep=keep)
            action = "trained"
        else:
            start = _continue_recipe(continue_from, cfg)
            continue_from_policy(continue_from, run_dir, total_gradient_steps=cfg.total_gradient_steps,
                                 progress=progress, device=cfg.device, threads=cfg.speed.threads, argv=argv,
                                 overrides=start, keep=keep)
            action = f"continued from {continue_from}"
    paths = checkpoint_paths(run_dir)
    if paths:
        return action, paths[-1][0]
    # a finished run kept without its checkpoints (a sweep snapshot's): its policy.pt says
    return action, int(load_checkpoint(run_dir / "policy.pt", POLICY_FORMAT)["counters"]["grad_steps"])


CONTINUE_EPISODE_OFFSET = 4_000_000
"""How far a continued run's training episode range starts beyond its source's (`env_first_episode`):
4 million episodes is about 1.7 billion environment steps, beyond any run's reach, and keeps the
episode ids inside what the MCAP recorder can encode (benchmark.recording.MAX_EPISODE_ID). The two
runs continued before the offset was lowered to this value (see git log) used 2**40."""


#: TrainConfig fields (and the episode spec's entries, by their flat names) a continued run cannot
#: change: the problem and the network.
CONTINUE_FIXED = ("variant", "episode", "penalty", "difficulty", "world", "global_cell", "local_size",
                  "own_cell_mark", "env_first_episode")


def _published_config(published_dir: str | Path) -> tuple[TrainConfig, dict]:
    agent = Path(published_dir) / "agent.pt"
    if not agent.is_file():
        raise CheckpointError(f"continue_from={str(published_dir)!r} has no agent.pt (a folder written by publish_run)")
    body = load_checkpoint(agent, POLICY_FORMAT)
    return config_from_dict(body["config"]), body


def continued_config(published_dir: str | Path, cfg: TrainConfig) -> TrainConfig:
    """The config of a run that continues the published run in `published_dir` with `cfg`'s recipe:
    `cfg`, whose problem and network (`CONTINUE_FIXED`) must be the published run's (a ValueError names
    those that differ), with the continued episode range (env_first_episode + CONTINUE_EPISODE_OFFSET)."""
    src, _ = _published_config(published_dir)
    have, want = src.to_dict(), cfg.to_dict()
    differ = [f"{k} (published {have.get(k)!r}, asked {want.get(k)!r})" for k in CONTINUE_FIXED
              if k != "env_first_episode" and have.get(k) != want.get(k)]
    if differ:
        raise ValueError(f"a continuation of {published_dir} keeps its problem and network; these differ: "
                         f"{'; '.join(differ)}")
    return with_overrides(cfg, env_first_episode=src.env_first_episode + CONTINUE_EPISODE_OFFSET)


def continuation_config(published_dir: str | Path, recipe: TrainConfig | None = None, overrides: dict | None = None,
                        seed: int | None = None) -> TrainConfig:
    """The config of a run that continues the published run in `published_dir` (as `continued_config`):
    its own recipe, or another preset's `recipe` (e.g. `cpu_anneal`'s schedules on a `cpu` agent), then
    `overrides`; the published run's problem and network (`CONTINUE_FIXED`), its action set (`action_mask`,
    unless `overrides` change it: a recipe's default must not turn an unmasked agent into a masked one) and
    its seed (or `seed`)."""
    src, _ = _published_config(published_dir)
    refused = sorted(set(overrides or {}) & set(CONTINUE_FIXED))
    if refused:
        raise ValueError(f"a continued run keeps its problem and network: {', '.join(refused)} cannot be changed "
                         f"(fixed: {', '.join(CONTINUE_FIXED)})")
    cfg = src if recipe is None else with_overrides(
        recipe, variant=src.variant, episode=src.episode, global_cell=src.global_cell, local_size=src.local_size,
        own_cell_mark=src.own_cell_mark, action_mask=src.action_mask, seed=src.seed)
    changes = {**(overrides or {}), **({} if seed is None else {"seed": seed})}
    return continued_config(published_dir, with_overrides(cfg, **changes))


def _continue_recipe(published_dir: str | Path, cfg: TrainConfig) -> dict:
    """The overrides that turn the published run's config into `cfg` (a `continued_config`), for
    `continue_from_policy`: every field but the fixed ones and the run changes."""
    src, _ = _published_config(published_dir)
    have = src.to_dict()
    return {k: tuple(v) if isinstance(v, list) else v for k, v in cfg.to_dict().items()
            if k not in CONTINUE_FIXED and k not in RUN_CHANGES and have.get(k) != v}


def continue_from_policy(published_dir: str | Path, run_dir: str | Path, total_gradient_steps: int | None = None,
                         progress: bool | None = None, device: str | None = None, threads: int | None = None,
                         argv=None, overrides: dict | None = None, keep=()) -> Path:
    """Continue a published run (`publish_run`'s folder: agent.pt + its run record) into a new run folder,
    when its training checkpoint and replay buffer are gone. Inexact by construction:

    restored: the online weights (from the export's dtype, e.g. bf16, to fp32), the counters
    (gradient steps, env steps, transitions, episodes), the wall-clock, metrics.csv / eval.csv up to
    the export's gradient step, the config. Not restored: the Adam moments (restart at zero), the
    target network (set equal to the online one), the replay buffer (refilled by the behaviour policy
    to the prefill level, no gradient steps meanwhile), the RNG states and the episodes under way
    (the environments start fresh episodes from an episode range no run reaches: env_first_episode +=
    CONTINUE_EPISODE_OFFSET, so no map of the earlier training is replayed). config.json's "resumes" records all of this.
    The new folder is an ordinary run folder: `--resume` and `publish` work on it.

    overrides: recipe fields to change for the continuation (e.g. a temperature schedule); the fields
    that define the problem or the network (`CONTINUE_FIXED`) cannot change. keep: files the caller
    already put in run_dir (as in `train`).
    """
    src, run_dir = Path(published_dir), Path(run_dir)
    agent = src / "agent.pt"
    cfg, body = _published_config(src)
    refuse_existing_run(run_dir, keep)
    fixed = sorted(set(overrides or {}) & set(CONTINUE_FIXED))
    if fixed:
        raise ValueError(f"a continued run keeps its problem and network: {', '.join(fixed)} cannot be changed "
                         f"(fixed: {', '.join(CONTINUE_FIXED)})")
    changes = {**(overrides or {}), **_run_changes(total_gradient_steps, device, threads)}
    changes["env_first_episode"] = cfg.env_first_episode + CONTINUE_EPISODE_OFFSET
    cfg = with_overrides(cfg, **changes)
    c = body["counters"]
    step = int(c["grad_steps"])
    if step >= cfg.total_gradient_steps:
        raise ValueError(f"the export is at gradient step {step}, already at total_gradient_steps="
                         f"{cfg.total_gradient_steps}; pass a larger --steps")

    with _removed_unless_checkpointed(run_dir, keep):
        trainer = Trainer(cfg, run_dir, progress)
        check_same_network(network_info(trainer.online), body["network"], agent)
        weights = {k: v.to(torch.float32) for k, v in body["online"].items()}
        trainer.online.load_state_dict(weights)
        trainer.target.load_state_dict(trainer.online.state_dict())
        if trainer.averaged is not None:
            trainer.averaged.load_state_dict(trainer.online.state_dict())
        trainer.grad_steps, trainer.env_steps = step, int(c["env_steps"])
        trainer.transitions, trainer.episodes = int(c["transitions"]), int(c["episodes"])
        trainer.last_log = trainer.last_ckpt = trainer.last_eval = step
        # fresh, distinct random streams (the recorded ones are not in an export); the environments
        # already start at cfg.env_first_episode
        trainer.policy_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 1, step]))
        trainer.buffer.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 2, step]))
        torch.manual_seed(cfg.seed + step)

        folder = trainer.folder
        folder.start_from(src, step)  # metrics.csv / eval.csv up to `step`, git.json, command.txt
        rows = folder.metrics_rows()
        trainer.elapsed = float(rows[-1]["wall_s"]) if rows else 0.0
        prev = []
        if (src / "run.json").is_file():
            prev = json.loads((src / "run.json").read_text()).get("resumes", [])
        prev.append({"from_policy_export": str(agent), "export_sha256": file_sha256(agent), "grad_step": step,
                     "weights_dtype": body.get("weights_dtype"), "source_checkpoint": body.get("source_checkpoint"),
                     "at": _dt.datetime.now().isoformat(timespec="seconds"), "changes": changes, "git": git_info(),
                     "replay_restored": False, "optimizer_restored": False, "target_restored": False,
                     "rng_restored": False, "environments": f"fresh episodes from env_first_episode {cfg.env_first_episode}"})
        folder.write_config(cfg, trainer, prev)
        folder.add_command(f"continued at gradient step {step} from the policy export {agent} (optimizer, target, "
                           "replay and RNG states not restored)", argv)
        trainer.run()
    return run_dir


def _run_changes(total_gradient_steps: int | None, device: str | None, threads: int | None) -> dict:
    """The TrainConfig fields a resumed or continued run may change (those given)."""
    changes = {}
    if total_gradient_steps is not None:
        changes["total_gradient_steps"] = int(total_gradient_steps)
    if device is not None:
        changes["device"] = device
    if threads is not None:
        changes["threads"] = int(threads)
    return changes
