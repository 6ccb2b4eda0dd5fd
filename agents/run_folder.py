"""The run folder and its record (everything in it but the checkpoints the trainer writes).

A run folder holds config.json, command.txt, git.json, metrics.csv, eval.csv,
checkpoints/ (ckpt_<grad step>.pt + the newest replay_<grad step>.pt) and, at the end, policy.pt
(an inference-only export). `RunFolder` writes the record: config.json (the config, the world, the
network, the machine, and one "resumes" entry per resume or continuation, with the machine the steps
before it ran on), command.txt (every command line that trained into it), git.json (the commit it
started from) and the two CSV logs, whose rows the trainer hands it (`RunFolder.log_metrics`,
`RunFolder.log_eval`). The trainer (`agents.trainer`) writes checkpoints/, policy.pt and recordings/;
the entry points that create, resume and continue a run are in `agents.run`.
"""
from __future__ import annotations

import csv
import datetime as _dt
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from agents.checkpoint import checkpoint_paths, network_info
from agents.config import TrainConfig
from agents.fast.kernels import kernels
from agents.network import count_parameters

__all__ = ["RunFolder", "METRICS_COLUMNS", "EVAL_COLUMNS", "TIMING_COLUMNS", "git_info", "refuse_existing_run",
           "default_run_dir", "snapshot_run"]

METRICS_COLUMNS = ("grad_step", "env_steps", "transitions", "episodes", "loss", "mean_q", "exploration_rate",
                   "return_rate", "episode_return", "buffer_size", "transitions_per_s", "grad_steps_per_s", "wall_s")
"""metrics.csv: loss and mean_q are means over the gradient steps since the previous row; the three
episode columns are pooled over the latest `stats_window` finished episodes (return rate = returned /
launched UAVs, episode_return = mean undiscounted return per UAV); the rates are since the previous row."""
EVAL_COLUMNS = ("grad_step", "episodes", "exploration_rate", "return_rate", "returned", "launched", "loops",
                "mean_steps", "wall_s", "action_selection")
"""eval.csv, one row per in-training evaluation and action selection (`benchmark.evaluate.evaluate_pooled`):
loops = the launched UAVs that crashed in a loop (empty in rows written before the column existed)."""
TIMING_COLUMNS = ("transitions_per_s", "grad_steps_per_s", "wall_s")


class RunFolder:
    """The self-describing run folder: config.json, command.txt, git.json, metrics.csv, eval.csv, checkpoints/.

    `trainer` arguments are the run's `agents.trainer.Trainer` (its world, networks, buffer and device
    go into config.json)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # --- the run's description -----------------------------------------------------------------
    def create(self, cfg: TrainConfig, trainer, argv=None, keep=()) -> None:
        refuse_existing_run(self.path, keep)
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "checkpoints").mkdir(exist_ok=True)
        self.write_config(cfg, trainer)
        with open(self.path / "command.txt", "w") as f:
            f.write(_command_line(argv) + "\n")
        with open(self.path / "git.json", "w") as f:
            json.dump(git_info(), f, indent=2)

    def write_config(self, cfg: TrainConfig, trainer, resumes: list | None = None) -> None:
        info = {
            "train": cfg.to_dict(),
            "world": asdict(trainer.world),
            "network": {**network_info(trainer.online), "trainable_parameters": count_parameters(trainer.online)},
            "replay_bytes_per_transition": trainer.buffer.bytes_per_transition,
            "energy_scale": trainer.energy_scale,
            "environment": {"python": platform.python_version(), "torch": str(torch.__version__), "numpy": str(np.__version__),
                            "device": str(trainer.device), "torch_threads": torch.get_num_threads(),
                            "precision": trainer.precision, "fused_update": trainer.fused_update_note,
                            "kernels": kernels().to_dict(),
                            "platform": platform.platform(), "processor": platform.processor()},
            "step_definitions": {
                "env_step": "one synchronous step of one environment (all its active UAVs act)",
                "transition": "one (s, a, r, s', done) of one active UAV",
                "grad_step": "one Adam update on batch_size transitions + one soft target update",
            },
            "resumes": resumes or [],
        }
        tmp = self.path / ".config.json.tmp"
        with open(tmp, "w") as f:
            json.dump(info, f, indent=2, default=list)
        os.replace(tmp, self.path / "config.json")

    def resumes(self) -> list:
        """config.json's "resumes" ([] when there is no readable config.json)."""
        cfg_file = self.path / "config.json"
        if not cfg_file.is_file():
            return []
        try:
            return json.loads(cfg_file.read_text()).get("resumes", [])
        except (OSError, ValueError):
            return []

    def environment(self) -> dict:
        """config.json's "environment": the machine and kernels the run last trained on ({} when unreadable)."""
        try:
            return json.loads((self.path / "config.json").read_text()).get("environment", {})
        except (OSError, ValueError):
            return {}

    def add_command(self, comment: str, argv=None) -> None:
        """Append ``# comment:`` and this process's command line to command.txt."""
        with open(self.path / "command.txt", "a") as f:
            f.write(f"# {comment}:\n{_command_line(argv)}\n")

    def start_from(self, src: str | Path, step: int) -> None:
        """Begin the record of a run continued from the published run in `src`: its metrics.csv and
        eval.csv up to gradient step `step`, its git.json (the commit the run started from) and its
        command.txt."""
        src = Path(src)
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "checkpoints").mkdir(exist_ok=True)
        for name in ("metrics.csv", "eval.csv"):
            if (src / name).is_file():
                shutil.copyfile(src / name, self.path / name)
                _truncate_csv(self.path / name, step)
        for name in ("git.json", "command.txt"):
            if (src / name).is_file():
                shutil.copyfile(src / name, self.path / name)

    # --- the CSV logs --------------------------------------------------------------------------
    def log_metrics(self, row: dict) -> None:
        _append_csv(self.path / "metrics.csv", METRICS_COLUMNS, row)

    def log_eval(self, row: dict) -> None:
        _append_csv(self.path / "eval.csv", EVAL_COLUMNS, row)

    def truncate_logs(self, step: int) -> None:
        """Drop the metrics.csv and eval.csv rows after gradient step `step` (those a killed process
        wrote after its last checkpoint)."""
        _truncate_csv(self.path / "metrics.csv", step)
        _truncate_csv(self.path / "eval.csv", step)

    def metrics_rows(self) -> list[dict]:
        return _read_rows(self.path / "metrics.csv")


def refuse_existing_run(run_dir: str | Path, keep=()) -> None:
    """FileExistsError if `run_dir` already holds a run (a checkpoint or metrics.csv), or anything else
    but the files named in `keep` (a caller's own, e.g. the sweep's log): a new run goes into a new or
    empty folder."""
    run_dir = Path(run_dir)
    if checkpoint_paths(run_dir) or (run_dir / "metrics.csv").exists():
        raise FileExistsError(f"run folder {run_dir} already holds a run; use --resume {run_dir} or another --out")
    if run_dir.exists() and (not run_dir.is_dir() or any(p.name not in keep for p in run_dir.iterdir())):
        raise FileExistsError(f"--out {run_dir} is not an empty folder and holds no run; give a new or empty folder")


RUN_FOLDER_FILES = ("config.json", ".config.json.tmp", "command.txt", "git.json", "metrics.csv", "eval.csv",
                    "checkpoints")
"""What `RunFolder` writes before a run's first checkpoint."""


def clear_unstarted_run(run_dir: str | Path, keep=()) -> None:
    """Remove what a run stopped before its first checkpoint left in `run_dir` (`RUN_FOLDER_FILES`, with
    checkpoints/ empty), so that it can start again; a folder holding anything else but `keep` is left
    as it is (`refuse_existing_run` then names it)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or checkpoint_paths(run_dir):
        return
    entries = [p for p in run_dir.iterdir() if p.name not in keep]
    ckpts = run_dir / "checkpoints"
    if any(p.name not in RUN_FOLDER_FILES for p in entries) or (ckpts.is_dir() and any(ckpts.iterdir())):
        return
    for p in entries:
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def default_run_dir(cfg: TrainConfig, root: str | Path = "runs") -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{stamp}_{cfg.variant}_{cfg.episode.penalty}"


def git_info(root: Path | None = None) -> dict:
    """Commit and dirty flag of the source tree (None when git or the repository is unavailable)."""
    root = root or Path(__file__).resolve().parents[1]
    out = {"commit": None, "dirty": None, "status": []}
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            out["commit"] = commit.stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True,
                                timeout=20)
        if status.returncode == 0:
            lines = [ln for ln in status.stdout.splitlines() if ln.strip()]
            out["dirty"] = bool(lines)
            out["status"] = lines[:200]
    except (OSError, subprocess.SubprocessError) as err:
        out["error"] = str(err)
    return out


def _command_line(argv=None) -> str:
    line = shlex.join([sys.executable, *sys.argv])
    if argv is not None:
        line += "\n# argv of main_train: " + shlex.join(list(argv))
    return line


# ----------------------------------------------------------------------------------------------
# CSV files
# ----------------------------------------------------------------------------------------------


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if np.isnan(v) else repr(v)
    return str(v)


RUN_CHANGES = ("total_gradient_steps", "device", "threads")
"""TrainConfig fields a resumed run may change (`agents.run.resume`'s arguments): how long and where it
runs. A run folder whose config differs from another's only in these holds the same run."""


def same_run(train_a: dict, train_b: dict) -> bool:
    """Whether two config.json "train" sections describe the same run (equal but for RUN_CHANGES)."""
    strip = lambda t: {k: v for k, v in t.items() if k not in RUN_CHANGES}  # noqa: E731
    return strip(train_a) == strip(train_b)


SNAPSHOT_FILES = ("config.json", "command.txt", "git.json", "metrics.csv", "eval.csv")
"""What `snapshot_run` copies beside the newest training checkpoint."""


def snapshot_run(run_dir: str | Path, out_dir: str | Path) -> tuple[Path, int]:
    """The state of an unfinished run, small enough to commit, so that it can be continued elsewhere:
    out_dir/checkpoints/ckpt_<step>.pt (the run's newest training checkpoint, without its replay buffer),
    its record (`SNAPSHOT_FILES`, the CSV logs up to that step) and README.md (how to continue it: copy
    the folder back and `--resume`; the replay buffer is refilled by the behaviour policy, so the run
    goes on inexactly from there). An out_dir holding an earlier snapshot of the same run (the same
    config.json "train" section, but for `RUN_CHANGES`: a run resumed with another thread count is the
    same run) is replaced; anything else there is refused. Returns (out_dir, step)."""
    run, out = Path(run_dir), Path(out_dir)
    found = checkpoint_paths(run)
    if not (run / "config.json").is_file() or not found:
        raise FileNotFoundError(f"run_dir={str(run)!r} holds no run with a checkpoint to snapshot")
    step, ckpt = found[-1]
    train = json.loads((run / "config.json").read_text())["train"]
    if out.exists():
        old = out / "config.json"
        same = old.is_file() and same_run(json.loads(old.read_text()).get("train") or {}, train)
        if not same:
            raise FileExistsError(f"out_dir={str(out)!r} exists and is not a snapshot of {run}; give a new folder")
        shutil.rmtree(out)
    (out / "checkpoints").mkdir(parents=True)
    shutil.copyfile(ckpt, out / "checkpoints" / ckpt.name)
    for name in SNAPSHOT_FILES:
        if (run / name).is_file():
            shutil.copyfile(run / name, out / name)
    for name in ("metrics.csv", "eval.csv"):
        _truncate_csv(out / name, step)
    total = int(train["total_gradient_steps"])
    (out / "README.md").write_text(
        f"A snapshot of the training run `{run}`, not finished: its newest training checkpoint, at gradient\n"
        f"step {step:,} of {total:,} (`checkpoints/`), and its record up to that step (`metrics.csv`, `eval.csv`:\n"
        f"the in-training validation evaluations; `command.txt`: how it was started). To continue it:\n\n"
        f"    mkdir -p {run.parent} && cp -r {out} {run} && python -m benchmark train --resume {run}\n\n"
        f"(or the command in `command.txt`, whose `--resume-if-started` resumes it). The replay buffer is not\n"
        f"kept: the resumed run refills it with the behaviour policy before its next gradient step, so from\n"
        f"there on it differs from an uninterrupted run. Written by `python -m agents.checkpoint snapshot`.\n")
    return out, step


def _truncate_csv(path: Path, max_step: int) -> None:
    """Keep the header and the rows with grad_step <= max_step (rows a killed process wrote late)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    keep = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= max_step]
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(keep)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _append_csv(path: Path, columns, row: dict) -> None:
    new = not path.is_file() or path.stat().st_size == 0
    if not new:
        _add_missing_columns(path, columns)
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(columns)
        w.writerow([_fmt(row[c]) for c in columns])
        f.flush()


#: What a column added to a run's CSV later held before it existed (evaluations were greedy then).
_EARLIER_VALUE = {"action_selection": "greedy"}


def _add_missing_columns(path: Path, columns) -> None:
    """Rewrite a CSV written before some of `columns` existed with them (earlier rows: `_EARLIER_VALUE`)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    if header == list(columns):
        return
    missing = [c for c in columns if c not in header]
    if not missing or any(c not in columns for c in header):
        return
    out = [list(columns)] + [[dict(zip(header, r)).get(c, _EARLIER_VALUE.get(c, "")) for c in columns]
                             for r in rows[1:] if r]
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(out)
    os.replace(tmp, path)


def _read_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
