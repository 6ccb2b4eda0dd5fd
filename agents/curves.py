"""`python -m benchmark curves RUN_DIR [--out PNG]`: the learning curve of a training run.

Drawn only from the run folder's metrics.csv and eval.csv (written by the trainer): TD loss, mean Q,
the behaviour policy's exploration and return rates over its latest finished episodes, and the
greedy evaluations. Identical inputs give a byte-identical PNG.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def plot_run(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the learning curve of `run_dir` (default: <run_dir>/learning_curve.png); returns its path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    run_dir = Path(run_dir)
    metrics_file = run_dir / "metrics.csv"
    if not metrics_file.is_file():
        raise FileNotFoundError(f"run_dir={str(run_dir)!r} has no metrics.csv (is it a training run folder?)")
    metrics = pd.read_csv(metrics_file)
    evals = pd.read_csv(run_dir / "eval.csv") if (run_dir / "eval.csv").is_file() else None
    out = Path(out) if out is not None else run_dir / "learning_curve.png"
    plt.rcParams.update({"font.size": 9, "svg.hashsalt": "0"})
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    x = metrics["grad_step"]
    axes[0].plot(x, metrics["loss"])
    axes[0].set_title("TD loss (Eq. 27)")
    axes[1].plot(x, metrics["mean_q"])
    axes[1].set_title("mean Q(s, a)")
    axes[2].plot(x, 100 * metrics["exploration_rate"], label="exploration")
    axes[2].plot(x, 100 * metrics["return_rate"], label="return")
    axes[2].set_title("behaviour policy (latest episodes), %")
    axes[2].legend()
    if evals is not None and len(evals):
        if "action_selection" not in evals.columns:  # written before the column existed: greedy
            evals = evals.assign(action_selection="greedy")
        for i, (selection, part) in enumerate(evals.groupby("action_selection", sort=False)):
            dash = "-" if i == 0 else "--"
            axes[3].plot(part["grad_step"], 100 * part["exploration_rate"], "o" + dash, label=f"exploration, {selection}")
            axes[3].plot(part["grad_step"], 100 * part["return_rate"], "s" + dash, label=f"return, {selection}")
        axes[3].legend(fontsize=7)
    axes[3].set_title("evaluation (validation episodes), %")
    for ax in axes:
        ax.set_xlabel("gradient step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmark curves", description=__doc__)
    parser.add_argument("run_dir", help="a training run folder (holds metrics.csv)")
    parser.add_argument("--out", default=None, help="PNG path (default: RUN_DIR/learning_curve.png)")
    args = parser.parse_args(argv)
    try:
        print(plot_run(args.run_dir, args.out))
    except FileNotFoundError as err:
        parser.error(str(err))
    return 0
