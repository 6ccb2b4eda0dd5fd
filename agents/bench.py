"""Section "train" of `python -m benchmark bench`: speed of the DDQN trainer on this machine.

Figures (each the median of `args.repeats` timed repeats after a warm-up, unless said otherwise):

* ``train_steps_per_s``: gradient steps per second of RTN-Explorer at batch 128 with the `cpu`
  preset's numerics (bf16 copies of fp32 master weights, eager, channels-last, fused Adam, the
  fused update, 1 thread), through the trainer's own code path: uniform sampling from the packed
  replay buffer, its rows read straight into bf16 channels-last (one C pass, `agents.fast.unpack`), both
  networks on s' in one fused pass, DDQN target, loss, backward (each branch flattened by a C
  transpose, `agents.fast.flatten`), Adam(amsgrad) + soft update + the next bf16 copies in one C pass
  (``train_config.fused_update`` says whether it ran: "on", or why not). The median of 5 rounds
  (or ``--repeats``) of 50 steps, interleaved with the rounds of ``bf16_eager_without_fused_update``
  (the same step with torch's fused Adam, lerp and casts) and ``fp32_eager``, so that the host's
  drift reaches all three alike (``train_steps_per_s_runs`` lists every round).
* ``train_steps_per_s_by_mode``: those three, fp32/bf16 compiled (torch.compile of the whole step)
  with ``compile_s_<precision>``, the first compiled call (compile time; inductor caches kernels on
  disk, so a first-ever compile takes longer), and the preset's mode with 2 threads instead of 1.
  ``--quick`` measures the preset's mode with and without the fused update only.
* ``train_steps_per_s_by_variant``: the cpu preset's mode for each of the four Table 2 networks
  (``none`` and ``centering`` are larger: 2.5 M and 12.5 M parameters), used to match the
  centering-only network's training budget by wall-clock and by ``sweep --dry-run``.
* ``collect_agent_transitions_per_s``: transitions per second of the `cpu` preset's collection step
  (32 environments: observation, processing into packed views, one batched bf16 forward for the
  soft-max actions of every active UAV, environment step, buffer insert), with a freshly initialised
  network; ``collect_agent_transitions_per_s_trained``: the same step with the committed
  RTN-Explorer checkpoint acting (more UAVs in flight per step, as during most of training), and
  (not with ``--quick``) the same with 2 threads instead of 1 (both cores on one collection):
  ``collect_agent_transitions_per_s_trained_2_threads``.
* ``replay_bytes_per_transition``: bytes per stored transition for RTN-Explorer (x 50,000 = buffer).
"""
from __future__ import annotations

import statistics
import time
from pathlib import Path

from agents.config import make_config
from agents.fast.kernels import kernels, resolve_precision
from agents.replay import bytes_per_transition

__all__ = ["section", "train_speed", "collect_speed", "ab_compare"]

ROOT = Path(__file__).resolve().parents[1]
RTN_CHECKPOINT = ROOT / "results" / "checkpoints" / "table2" / "global_local+centering" / "agent.pt"


def _trainer(cfg):
    from agents.trainer import Trainer

    t = Trainer(cfg, None, progress=False)
    while len(t.buffer) < t.prefill_target:
        t.collect_step(random_actions=True)
    return t


def _speed_trainer(**overrides):
    """A trainer of RTN-Explorer with the `cpu` preset's settings at batch 128 and `overrides`, its
    small (4,000-slot) buffer half filled, for timing gradient steps."""
    return _trainer(make_config("cpu", **{"batch_size": 128, "buffer_size": 4_000, "prefill_fraction": 0.5,
                                          **overrides}))


def _steps_per_s(t, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        t.gradient_step()
    return steps / (time.perf_counter() - t0)


def train_speed(precision: str, compile: bool, steps: int = 100, repeats: int = 3, batch_size: int = 128,
                warmup: int = 10, **overrides) -> dict:
    """Gradient steps per second of RTN-Explorer (the trainer's gradient_step) in one numeric mode,
    otherwise with the `cpu` preset's settings (channels-last, fused Adam, its thread count); timed
    after one first call (the compile, if any) and `warmup` untimed steps."""
    import torch

    if compile:
        torch._dynamo.reset()  # one compiled trainer at a time (a second instance would recompile)
    t = _speed_trainer(precision=precision, compile=compile, batch_size=batch_size, **overrides)
    first = 1 / _steps_per_s(t, 1)  # the compile happens here
    _steps_per_s(t, warmup)
    rates = [_steps_per_s(t, steps) for _ in range(repeats)]
    return {"steps_per_s": statistics.median(rates), "best_steps_per_s": max(rates), "first_call_s": first}


def interleaved_train_speeds(modes: dict[str, dict], steps: int = 50, rounds: int = 5,
                             warmup: int = 10) -> dict[str, dict]:
    """`train_speed` for several eager modes at once: one trainer per mode (`modes`: name ->
    `TrainConfig` overrides of the cpu preset), then `rounds` rounds that time `steps` gradient
    steps of each in turn, so that the host's drift (this machine is shared) reaches every mode
    alike. Returns name -> {"steps_per_s": median over rounds, "runs": [...], "fused_update": ...}."""
    trainers = {}
    for name, overrides in modes.items():
        trainers[name] = _speed_trainer(**{"compile": False, **overrides})
        _steps_per_s(trainers[name], warmup)
    runs: dict[str, list[float]] = {name: [] for name in modes}
    for _ in range(rounds):
        for name, t in trainers.items():
            runs[name].append(_steps_per_s(t, steps))
    return {name: {"steps_per_s": statistics.median(r), "runs": r, "fused_update": trainers[name].fused_update_note}
            for name, r in runs.items()}


def collect_speed(steps: int = 200, repeats: int = 3, weights: str | None = None, threads: int | None = None) -> dict:
    """Transitions per second of the cpu preset's behaviour-policy collection step.

    weights: a checkpoint (training or export) of RTN-Explorer whose online network acts instead of
    a freshly initialised one. The cost of a step is mostly fixed (one batched forward, the
    environment step), so the rate grows with the number of UAVs still flying: a fresh network lands
    or crashes most of its UAVs early, a trained one keeps them exploring as during training.
    threads: torch threads (default: the preset's). Also returns active_uavs_per_env (mean transitions
    per environment step) and ms_per_step."""
    cfg = make_config("cpu", buffer_size=20_000, compile=False, threads=threads)
    t = _trainer(cfg)
    if weights is not None:
        from agents.checkpoint import load_policy_weights

        t.online.load_state_dict(load_policy_weights(weights)["online"])
    for _ in range(20):
        t.collect_step()
    rates, per_env, ms = [], [], []
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        for _ in range(steps):
            n += t.collect_step()
        dt = time.perf_counter() - t0
        rates.append(n / dt)
        per_env.append(n / steps / cfg.num_envs)
        ms.append(1000 * dt / steps)
    return {"transitions_per_s": statistics.median(rates), "best_transitions_per_s": max(rates),
            "active_uavs_per_env": statistics.median(per_env), "ms_per_step": statistics.median(ms),
            "num_envs": cfg.num_envs, "precision": t.precision}


def section(args) -> dict:
    quick = bool(getattr(args, "quick", False))
    repeats = int(getattr(args, "repeats", 3) or 3)
    import torch

    cpu = make_config("cpu")
    torch.set_num_threads(cpu.speed.threads)
    out = {"replay_bytes_per_transition": bytes_per_transition("global_local+centering", land_ok=cpu.action_mask)}
    out["replay_mb_for_50k"] = out["replay_bytes_per_transition"] * 50_000 / 1e6
    precision = resolve_precision(cpu.speed.precision)  # what the cpu preset runs on this machine
    main = f"{precision}_{'compiled' if cpu.speed.compile else 'eager'}"  # the cpu preset's mode here
    out["kernels"] = kernels().to_dict()
    out["precision_chosen"] = precision
    # the eager modes interleaved (their figures compare within the run): the preset's, the preset's
    # without the fused update, and the other precision (bf16 where it is not native runs emulated);
    # then the compiled modes and 2 threads, one after another
    eager = {main: {"compile": cpu.speed.compile, "precision": precision}}
    if cpu.speed.fused_update and precision == "bf16":
        eager[f"{main}_without_fused_update"] = {"fused_update": False, "precision": precision}
    steps = 20 if quick else 100
    if not quick:
        other = "fp32" if precision == "bf16" else "bf16"
        eager[f"{other}_eager"] = {"precision": other}
    rounds = 2 if quick else max(5, repeats)
    warmup = 1 if quick else 10  # quick tests the plumbing; its figures are not speeds to quote
    inter = interleaved_train_speeds(eager, steps=10 if quick else 50, rounds=rounds, warmup=warmup)
    by_mode = {name: r["steps_per_s"] for name, r in inter.items()}
    out["train_steps_per_s_runs"] = {name: r["runs"] for name, r in inter.items()}
    if not quick:
        for p in ("fp32", "bf16"):  # not `precision`: the 2-thread and per-network figures below use the preset's
            r = train_speed(p, True, steps=steps, repeats=repeats)
            by_mode[f"{p}_compiled"] = r["steps_per_s"]
            out[f"compile_s_{p}"] = r["first_call_s"]
        other = 2 if cpu.speed.threads == 1 else 1  # the preset's mode with the other thread count
        r = train_speed(precision, cpu.speed.compile, steps=steps, repeats=repeats, threads=other)
        by_mode[f"{main}_{other}_threads"] = r["steps_per_s"]
        torch.set_num_threads(cpu.speed.threads)
    out["train_steps_per_s"] = by_mode[main]
    out["train_steps_per_s_by_mode"] = by_mode
    by_variant = {"global_local+centering": by_mode[main]}
    for variant, fewer in (("none", 2), ("global_local", 1), ("centering", 10)):  # fewer steps for large nets
        n = 3 if quick else max(5, steps // fewer)
        by_variant[variant] = train_speed(precision, cpu.speed.compile, steps=n, repeats=repeats, warmup=warmup,
                                          variant=variant)["steps_per_s"]
    out["train_steps_per_s_by_variant"] = by_variant
    out["train_config"] = {"variant": "global_local+centering", "batch_size": 128, "mode": main,
                           "channels_last": cpu.speed.channels_last, "fused_adam": cpu.speed.fused_adam,
                           "threads": torch.get_num_threads(), "master_weights": "fp32",
                           "fused_update": inter[main].get("fused_update", "off")}
    c = collect_speed(steps=30 if quick else 200, repeats=repeats)
    out["collect_agent_transitions_per_s"] = c["transitions_per_s"]
    out["collect_config"] = {"num_envs": c["num_envs"], "precision": c["precision"],
                             "policy": "soft-max over Q/0.1, one batched forward",
                             "network": "freshly initialised (seed of the cpu preset)",
                             "active_uavs_per_env": c["active_uavs_per_env"], "ms_per_step": c["ms_per_step"]}
    if RTN_CHECKPOINT.is_file():  # the same step with the committed RTN-Explorer acting, as in training
        c = collect_speed(steps=30 if quick else 200, repeats=repeats, weights=str(RTN_CHECKPOINT))
        out["collect_agent_transitions_per_s_trained"] = c["transitions_per_s"]
        out["collect_config_trained"] = {"network": str(RTN_CHECKPOINT.relative_to(ROOT)),
                                         "active_uavs_per_env": c["active_uavs_per_env"],
                                         "ms_per_step": c["ms_per_step"]}
        if not quick:  # both cores on one collection (training runs use 1 thread each, two at a time)
            other = 2 if cpu.speed.threads == 1 else 1
            c = collect_speed(steps=200, repeats=repeats, weights=str(RTN_CHECKPOINT), threads=other)
            out[f"collect_agent_transitions_per_s_trained_{other}_threads"] = c["transitions_per_s"]
            torch.set_num_threads(cpu.speed.threads)
    return out


# ----------------------------------------------------------------------------------------------
# bf16 vs fp32: the same short run in both precisions (results/bf16_check/)
# ----------------------------------------------------------------------------------------------


def bf16_learning_check(out_dir: str = "results/bf16_check", steps: int = 6_000, seed: int = 0,
                        work_dir: str | None = None) -> dict:
    """Train the `cpu` preset for `steps` gradient steps in fp32 and in bf16 (same seed, so the same
    prefill, maps and initial network), and save both metrics CSVs, both greedy-evaluation CSVs, a
    PNG of the curves and summary.json under `out_dir`."""
    import json
    import shutil
    import tempfile
    from pathlib import Path

    import pandas as pd

    from agents.run import train

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(work_dir or tempfile.mkdtemp(prefix="bf16_check_"))
    summary = {"preset": "cpu", "steps": steps, "seed": seed, "runs": {}}
    for precision in ("fp32", "bf16"):
        cfg = make_config("cpu", precision=precision, total_gradient_steps=steps, seed=seed, log_interval=250,
                          eval_episodes=32, eval_interval=max(steps // 4, 1), checkpoint_interval=steps,
                          save_replay=False)
        run = work / precision
        if run.exists():
            shutil.rmtree(run)
        t0 = time.perf_counter()
        train(cfg, run, progress=False)
        wall = time.perf_counter() - t0
        shutil.copy(run / "metrics.csv", out / f"{precision}_metrics.csv")
        shutil.copy(run / "eval.csv", out / f"{precision}_eval.csv")
        m = pd.read_csv(run / "metrics.csv")
        e = pd.read_csv(run / "eval.csv")
        summary["runs"][precision] = {
            "config": cfg.to_dict(), "wall_s": wall, "grad_steps_per_s_median": float(m["grad_steps_per_s"].iloc[1:].median()),
            "final_loss": float(m["loss"].iloc[-1]), "final_mean_q": float(m["mean_q"].iloc[-1]),
            "final_behaviour_exploration": float(m["exploration_rate"].iloc[-1]),
            "final_behaviour_return_rate": float(m["return_rate"].iloc[-1]),
            "eval": e[["grad_step", "exploration_rate", "return_rate"]].to_dict(orient="list"),
        }
    a, b = (pd.read_csv(out / f"{p}_metrics.csv") for p in ("fp32", "bf16"))
    summary["max_abs_diff"] = {c: float((a[c] - b[c]).abs().max()) for c in ("loss", "mean_q", "exploration_rate",
                                                                             "return_rate")}
    _plot_check(out, steps)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot_check(out, steps):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    panels = [("loss", "TD loss (Eq. 27)"), ("mean_q", "mean Q(s, a)"),
              ("exploration_rate", "behaviour policy: exploration rate\n(last 100 episodes)"),
              ("return_rate", "behaviour policy: return rate\n(last 100 episodes)"),
              ("episode_return", "behaviour policy: return per UAV")]
    for precision, style in (("fp32", "-"), ("bf16", "--")):
        m = pd.read_csv(out / f"{precision}_metrics.csv")
        e = pd.read_csv(out / f"{precision}_eval.csv")
        for ax, (col, title) in zip(axes.flat, panels):
            ax.plot(m["grad_step"], m[col], style, label=precision)
            ax.set_title(title)
        ax = axes.flat[5]
        ax.plot(e["grad_step"], e["exploration_rate"], style + "o", label=f"{precision} exploration")
        ax.plot(e["grad_step"], e["return_rate"], style + "s", label=f"{precision} return")
        ax.set_title("greedy evaluation (32 episodes)")
    for ax in axes.flat:
        ax.set_xlabel("gradient step")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle(f"bf16 autocast vs fp32, preset cpu, {steps} gradient steps, same seed")
    fig.tight_layout()
    fig.savefig(out / "bf16_vs_fp32.png", dpi=90)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# Two versions in one run: the working tree against a git revision, alternating
# ----------------------------------------------------------------------------------------------

_AB_CODE = """
import json, sys, torch
from agents.bench import collect_speed, train_speed
what, threads, quick, precision = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "quick", sys.argv[4]
torch.set_num_threads(threads)
if what == "train":
    r = train_speed(precision, False, steps=5 if quick else 100, repeats=1 if quick else 3, threads=threads)
    r = r["steps_per_s"]
else:
    r = collect_speed(steps=5 if quick else 200, repeats=1 if quick else 3, threads=threads)["transitions_per_s"]
print(json.dumps(r))
"""


def ab_compare(rev: str, rounds: int = 3, threads: int = 1, what: tuple[str, ...] = ("train", "collect"),
               quick: bool = False) -> dict:
    """`train_speed` (steps/s, the cpu preset's eager step in the precision it runs here: bf16 where
    that is native, else fp32) and `collect_speed` (transitions/s,
    fresh network) of the working tree and of git revision `rev` (checked out in a temporary
    worktree), each measured in a fresh process, the two versions alternating for `rounds` rounds
    so that both see the same machine (quick: a few steps each, to test the plumbing). Returns
    per-round figures, medians and the median of the per-round ratios (working tree / rev)."""
    import os
    import shutil
    import subprocess
    import sys
    import tempfile

    if threads < 1 or rounds < 1:
        raise ValueError(f"threads and rounds must be >= 1; got threads={threads}, rounds={rounds}")
    bad = [w for w in what if w not in ("train", "collect")]
    if bad:
        raise ValueError(f"what={bad}; allowed values: 'train', 'collect'")
    sha = subprocess.run(["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT, capture_output=True,
                         text=True)
    if sha.returncode:
        raise ValueError(f"rev={rev!r} is not a git revision of {ROOT}")
    sha = sha.stdout.strip()
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                capture_output=True, text=True).stdout.strip())
    tmp = Path(tempfile.mkdtemp(prefix="bench_ab_")) / "rev"
    subprocess.run(["git", "worktree", "add", "--detach", "-f", str(tmp), sha], cwd=ROOT, check=True,
                   capture_output=True)
    trees = {"working_tree": ROOT, "rev": tmp}
    import torch

    from agents.fast.kernels import cpu_model

    out: dict = {"rev": rev, "rev_commit": sha, "working_tree_commit": head, "working_tree_dirty": dirty,
                 "threads": threads, "rounds": rounds,
                 "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "torch": str(torch.__version__),
                             "kernels": kernels().to_dict(), "precision": resolve_precision("auto")}}
    try:
        for w in what:
            runs: dict[str, list[float]] = {k: [] for k in trees}
            for _ in range(rounds):
                for k, path in trees.items():
                    res = subprocess.run([sys.executable, "-c", _AB_CODE, w, str(threads),
                                          "quick" if quick else "full", out["machine"]["precision"]], cwd=path,
                                         env={**os.environ, "PYTHONPATH": str(path)},
                                         capture_output=True, text=True)
                    if res.returncode:
                        raise RuntimeError(f"{w} bench of {k} ({path}) failed:\n{res.stderr[-2000:]}")
                    runs[k].append(float(res.stdout.strip().splitlines()[-1]))
            out[w] = {"unit": "gradient steps/s" if w == "train" else "agent transitions/s",
                      **{k: {"runs": v, "median": statistics.median(v)} for k, v in runs.items()},
                      "median_ratio": statistics.median(a / b for a, b in zip(runs["working_tree"], runs["rev"]))}
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tmp)], cwd=ROOT, capture_output=True)
        shutil.rmtree(tmp.parent, ignore_errors=True)
    return out


def main(argv=None) -> int:
    """``python -m agents.bench [--quick]`` (the section as JSON), ``bf16-check [--steps N] [--out DIR]``,
    or ``ab --rev REV [--rounds K] [--threads T]`` (the working tree against git revision REV)."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m agents.bench", description=main.__doc__)
    p.add_argument("what", nargs="?", default="section", choices=("section", "bf16-check", "ab"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--steps", type=int, default=6_000)
    p.add_argument("--out", default="results/bf16_check")
    p.add_argument("--work", default=None, help="folder for the two run folders (default: a temp folder)")
    p.add_argument("--rev", default="HEAD", help="ab: the git revision to compare the working tree with")
    p.add_argument("--rounds", type=int, default=3, help="ab: alternating rounds")
    p.add_argument("--threads", type=int, default=1, help="ab: torch threads")
    p.add_argument("--json-out", default=None, help="ab: also write the result to this file")
    args = p.parse_args(argv)
    if args.what == "bf16-check":
        print(json.dumps(bf16_learning_check(args.out, args.steps, work_dir=args.work), indent=2))
    elif args.what == "ab":
        try:
            res = ab_compare(args.rev, rounds=args.rounds, threads=args.threads)
        except ValueError as err:
            p.error(str(err))
        text = json.dumps(res, indent=2)
        if args.json_out:
            Path(args.json_out).write_text(text + "\n")
        print(text)
    else:
        print(json.dumps(section(args), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
