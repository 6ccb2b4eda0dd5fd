"""Checkpoint files: atomic writes, validated loads, inference-only export.

File format (both kinds). A plain `torch.save` zip file (readable with
``torch.load(path, weights_only=True)``: only tensors, dicts, lists, tuples, strings, numbers) of

    {"format": <kind>, "version": 1, "sha256": <digest of body>, "body": {...}}

where the digest is a SHA-256 over a canonical walk of ``body`` (keys, types, shapes, dtypes and the
raw bytes of every tensor). A truncated file fails in ``torch.load``; a file whose bytes were
damaged inside a tensor or a string fails the digest. Either way `load_checkpoint` raises
`CheckpointError` naming the file, and nothing is loaded into any model.

Kinds:

* ``rtn-explorer-train`` (`TRAIN_FORMAT`): a training checkpoint (``RUN_DIR/checkpoints/
  ckpt_<gradient step>.pt``): config, counters, online and target networks, optimizer, every RNG
  state, the environments' state, episode statistics, and the name of the replay file saved with it
  (``replay_<gradient step>.pt``, kind ``rtn-explorer-replay``). About 24 MB for RTN-Explorer.
* ``rtn-explorer-policy`` (`POLICY_FORMAT`): an inference-only export (`export_policy`): the evaluation
  weights (the online network's, or their Polyak average where the run keeps one) in fp32 (4.7 MB) or bf16 (2.4 MB), the training config, the gradient step and
  the sha256 of the training checkpoint it came from. Small enough to commit under ``results/``.

Every write goes to a temporary file in the destination folder, is fsync'ed and then
``os.replace``'d over the destination (and the folder is fsync'ed), so a reader (or a resumed run)
sees the old file or the new one, never half of one.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError", "TRAIN_FORMAT", "REPLAY_FORMAT", "POLICY_FORMAT", "atomic_write", "save_checkpoint",
    "load_checkpoint", "checkpoint_paths", "latest_checkpoint", "file_sha256", "export_policy", "publish_run",
    "load_policy_weights", "check_same_network", "network_info",
]

TRAIN_FORMAT = "rtn-explorer-train"
REPLAY_FORMAT = "rtn-explorer-replay"
POLICY_FORMAT = "rtn-explorer-policy"
VERSION = 1
_CKPT_RE = re.compile(r"^ckpt_(\d+)\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, truncated, corrupt, of another kind or network."""


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def atomic_write(path: str | os.PathLike, write) -> None:
    """Write a file atomically: ``write(fileobj)`` into a temp file beside `path`, fsync, os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _digest(obj: Any) -> str:
    """SHA-256 over a canonical walk of a checkpoint body."""
    h = hashlib.sha256()

    def walk(o):
        if isinstance(o, torch.Tensor):
            t = o.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            if t.numel():
                h.update(t.reshape(-1).view(torch.uint8).numpy())
        elif isinstance(o, dict):
            h.update(f"D{len(o)}".encode())
            for k in sorted(o, key=lambda k: (type(k).__name__, str(k))):
                h.update(f"K{type(k).__name__}:{k}".encode())
                walk(o[k])
        elif isinstance(o, (list, tuple)):
            h.update(f"L{type(o).__name__}{len(o)}".encode())
            for v in o:
                walk(v)
        elif o is None or type(o) in (bool, int, float, str):
            h.update(f"P{type(o).__name__}:{o!r}".encode())
        else:
            raise TypeError(f"checkpoint bodies may hold tensors, dicts, lists and primitives; got {type(o)}")

    walk(obj)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, body: dict, kind: str = TRAIN_FORMAT) -> None:
    """Atomically write `body` as a checkpoint file of `kind` (see the module docstring)."""
    wrapped = {"format": kind, "version": VERSION, "sha256": _digest(body), "body": body}
    atomic_write(path, lambda f: torch.save(wrapped, f))


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


def load_checkpoint(path: str | os.PathLike, kind: str | tuple[str, ...] = TRAIN_FORMAT) -> dict:
    """The validated body of a checkpoint file of `kind` (one kind or a tuple); CheckpointError if not."""
    path = Path(path)
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        wrapped = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, bad bytes, not a torch file
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt and was not loaded "
                              f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from err
    if not isinstance(wrapped, dict) or "format" not in wrapped or "body" not in wrapped:
        raise CheckpointError(f"{path} is not an RTN-Explorer checkpoint (no format header)")
    if wrapped["format"] not in kinds:
        raise CheckpointError(f"{path} is a {wrapped['format']!r} file; expected {' or '.join(map(repr, kinds))}")
    if wrapped.get("version") != VERSION:
        raise CheckpointError(f"{path} has format version {wrapped.get('version')!r}; this code reads {VERSION}")
    try:
        digest = _digest(wrapped["body"])
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} is corrupt ({err})") from err
    if digest != wrapped.get("sha256"):
        raise CheckpointError(f"checkpoint {path} is corrupt: content digest {digest[:12]}... does not match "
                              f"the recorded {str(wrapped.get('sha256'))[:12]}...; nothing was loaded")
    return wrapped["body"]


def checkpoint_paths(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """(gradient step, path) of every training checkpoint of a run folder, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    out = []
    for p in folder.iterdir():
        m = _CKPT_RE.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def latest_checkpoint(run_dir: str | os.PathLike) -> Path:
    """The newest training checkpoint of a run folder; CheckpointError if there is none."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"run folder {run_dir} does not exist")
    paths = checkpoint_paths(run_dir)
    if not paths:
        raise CheckpointError(f"run folder {run_dir} holds no checkpoint (checkpoints/ckpt_<step>.pt); "
                              "nothing to resume (a run writes its first one after checkpoint_interval "
                              "gradient steps)")
    return paths[-1][1]


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------


def check_same_network(expected: dict, found: dict, path: str | os.PathLike | None = None) -> None:
    """Raise CheckpointError unless two network descriptions (variant, branch shapes, ...) agree."""
    keys = ("variant", "map_size", "channels", "branch_shapes")
    diff = [k for k in keys if k in expected and k in found and _norm(expected[k]) != _norm(found[k])]
    if diff:
        where = f" {path}" if path else ""
        raise CheckpointError(
            f"checkpoint{where} holds a network of variant {found.get('variant')!r} (branch shapes "
            f"{_norm(found.get('branch_shapes'))}), but variant {expected.get('variant')!r} (branch shapes "
            f"{_norm(expected.get('branch_shapes'))}) was expected; differing: {', '.join(diff)}")


def _norm(v):
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    return v


def network_info(net) -> dict:
    """What identifies a QNetwork's shape (stored with every checkpoint)."""
    return {"variant": net.variant, "map_size": net.map_size, "channels": net.channels,
            "branch_shapes": [list(s) for s in net.branch_shapes]}


def export_policy(checkpoint: str | os.PathLike, out: str | os.PathLike, dtype: str = "fp32") -> Path:
    """Write an inference-only checkpoint (weights in fp32 or bf16 + config) from a training one: the
    Polyak-averaged weights where the run averages them (TrainConfig.weight_average), else the online
    network's; stored under "online" either way, "weights_source" says which."""
    tdtype = _weights_dtype(dtype)
    body = load_checkpoint(checkpoint, TRAIN_FORMAT)
    source = "averaged" if "averaged" in body else "online"
    weights = {k: v.to(tdtype) for k, v in body[source].items()}
    export = {
        "config": body["config"],
        "network": body["network"],
        "counters": {"grad_steps": body["counters"]["grad_steps"], "env_steps": body["counters"]["env_steps"],
                     "transitions": body["counters"]["transitions"], "episodes": body["counters"]["episodes"]},
        "weights_dtype": dtype,
        "weights_source": source,
        "online": weights,
        "source_checkpoint": Path(checkpoint).name,
        "source_sha256": file_sha256(checkpoint),
    }
    save_checkpoint(out, export, POLICY_FORMAT)
    return Path(out)


def _weights_dtype(dtype: str) -> torch.dtype:
    """The torch dtype of an export's weights: "fp32" or "bf16"; any other value is refused."""
    if dtype not in ("fp32", "bf16"):
        raise ValueError(f"dtype={dtype!r}; allowed values: 'fp32', 'bf16'")
    return torch.float32 if dtype == "fp32" else torch.bfloat16


def _convert_policy(policy: str | os.PathLike, out: str | os.PathLike, dtype: str) -> Path:
    """A policy export in `dtype`: the file itself where it has that dtype already, else its weights
    converted (fp32 -> bf16 rounds; bf16 -> fp32 widens exactly)."""
    tdtype = _weights_dtype(dtype)
    body = load_checkpoint(policy, (POLICY_FORMAT,))
    if body["weights_dtype"] == dtype:
        shutil.copyfile(policy, out)
        return Path(out)
    save_checkpoint(out, {**body, "weights_dtype": dtype, "online": {k: v.to(tdtype) for k, v in body["online"].items()}},
                    POLICY_FORMAT)
    return Path(out)


RUN_RECORD_FILES = ("metrics.csv", "eval.csv", "command.txt", "git.json")
"""Files of a run folder copied beside its published checkpoint (those present), plus config.json as run.json."""


def publish_run(run_dir: str | os.PathLike, out_dir: str | os.PathLike, dtype: str = "fp32",
                checkpoint: str | os.PathLike | None = None) -> Path:
    """Publish a training run: out_dir/agent.pt (export of `checkpoint`, default its newest), its run
    record (config.json as run.json, metrics.csv, eval.csv, command.txt, git.json),
    checkpoints_at_stop.txt (the files of its checkpoints/ folder at export time), published.json
    (which checkpoint, its gradient step and dtype: the run record may go on past it) and
    learning_curve.png. A finished run without checkpoints (a sweep snapshot's) is published from its
    policy.pt. Returns agent.pt."""
    from agents.curves import plot_run

    run, out = Path(run_dir), Path(out_dir)
    if not (run / "config.json").is_file():
        raise CheckpointError(f"run_dir={str(run)!r} has no config.json (is it a training run folder?)")
    finished = run / "policy.pt"
    if checkpoint is None and not checkpoint_paths(run) and finished.is_file():
        src = finished  # a finished run kept without its checkpoints (`python -m benchmark sweep --snapshot`)
    else:
        src = latest_checkpoint(run) if checkpoint is None else Path(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    agent = (_convert_policy if src == finished else export_policy)(src, out / "agent.pt", dtype)
    shutil.copyfile(run / "config.json", out / "run.json")
    for name in RUN_RECORD_FILES:
        if (run / name).is_file():
            shutil.copyfile(run / name, out / name)
    names = sorted(f.name for f in (run / "checkpoints").iterdir()) if (run / "checkpoints").is_dir() else []
    (out / "checkpoints_at_stop.txt").write_text("".join(f"{n}\n" for n in names))
    body = load_checkpoint(agent, (POLICY_FORMAT,))
    source = body["source_checkpoint"] if src == finished else src.name
    (out / "published.json").write_text(json.dumps(
        {"checkpoint": source, "grad_step": int(body["counters"]["grad_steps"]), "dtype": dtype}, indent=1) + "\n")
    if (run / "metrics.csv").is_file():
        plot_run(run, out / "learning_curve.png")
    return agent


def load_policy_weights(path: str | os.PathLike) -> dict:
    """Body of a training checkpoint or a policy export, for inference: keys config, network, counters,
    online (state_dict, fp32: a training checkpoint's Polyak-averaged weights where the run averages
    them, as `export_policy` and the in-training evaluation use, else its online ones), kind, and
    sha256 (of the file)."""
    body = load_checkpoint(path, (TRAIN_FORMAT, POLICY_FORMAT))
    kind = POLICY_FORMAT if "weights_dtype" in body else TRAIN_FORMAT
    source = "averaged" if kind == TRAIN_FORMAT and "averaged" in body else "online"
    return {
        "kind": kind,
        "config": body["config"],
        "network": body["network"],
        "counters": body["counters"],
        "online": {k: v.float() for k, v in body[source].items()},
        "sha256": file_sha256(path),
    }


def main(argv=None) -> int:
    """``python -m agents.checkpoint export CKPT OUT [--dtype fp32|bf16]``;
    ``... publish RUN_DIR OUT_DIR [--dtype fp32|bf16] [--checkpoint CKPT]``; ``... snapshot RUN_DIR OUT_DIR``;
    ``... check FILE``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m agents.checkpoint", description=main.__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="inference-only checkpoint from a training checkpoint or run folder")
    ex.add_argument("checkpoint", help="a ckpt_<step>.pt file, or a run folder (its newest checkpoint)")
    ex.add_argument("out")
    ex.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"))
    pub = sub.add_parser("publish", help="export a run's newest checkpoint with its run record and learning curve")
    pub.add_argument("run_dir", help="a training run folder")
    pub.add_argument("out_dir", help="folder for agent.pt, run.json, metrics.csv, ..., learning_curve.png")
    pub.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"))
    pub.add_argument("--checkpoint", default=None, help="a ckpt_<step>.pt of the run (default: its newest)")
    sn = sub.add_parser("snapshot", help="an unfinished run's newest checkpoint (no replay buffer) and record, "
                                         "to commit and continue elsewhere")
    sn.add_argument("run_dir", help="a training run folder")
    sn.add_argument("out_dir", help="a new folder, or an earlier snapshot of the same run (replaced)")
    ck = sub.add_parser("check", help="validate a checkpoint file")
    ck.add_argument("path")
    args = parser.parse_args(argv)
    try:
        if args.cmd == "export":
            src = Path(args.checkpoint)
            if src.is_dir():
                src = latest_checkpoint(src)
            out = export_policy(src, args.out, args.dtype)
            print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) from {src}")
        elif args.cmd == "snapshot":
            from agents.run_folder import snapshot_run
            try:
                out, step = snapshot_run(args.run_dir, args.out_dir)
            except (FileNotFoundError, FileExistsError) as err:
                print(f"error: {err}")
                return 1
            print(f"wrote {out}: the state of {args.run_dir} at gradient step {step:,} (resume: {out}/README.md)")
        elif args.cmd == "publish":
            out = publish_run(args.run_dir, args.out_dir, args.dtype, args.checkpoint)
            print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and the run record of {args.run_dir}")
        else:
            body = load_checkpoint(args.path, (TRAIN_FORMAT, POLICY_FORMAT, REPLAY_FORMAT))
            print(f"{args.path}: valid; keys {sorted(body)}")
    except CheckpointError as err:
        print(f"error: {err}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
