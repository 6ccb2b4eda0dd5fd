"""`python -m benchmark curves RUN_DIR [--out PNG]`: the learning curve of a training run;
`python -m benchmark curves RUN_DIR RUN_DIR ... --out PNG [--labels ...]`: several runs compared.

Drawn only from the run folders' metrics.csv and eval.csv (written by the trainer). One run: TD loss,
mean Q, the behaviour policy's exploration and return rates over its latest finished episodes, and
the in-training evaluations. Several runs: their evaluations (validation episodes) side by side, one
panel per metric and action selection, return and exploration rate against the gradient step, so
that two recipes can be compared at equal training; where a run's evaluations counted loops (the
failure analysis's definition), a third row shows them as % of the launched UAVs. Identical inputs give a byte-identical PNG.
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
    evals = _evals(run_dir) if (run_dir / "eval.csv").is_file() else None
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
        for i, (selection, part) in enumerate(evals.groupby("action_selection", sort=False)):
            dash = "-" if i == 0 else "--"
            axes[3].plot(part["grad_step"], 100 * part["exploration_rate"], "o" + dash, label=f"exploration, {selection}")
            axes[3].plot(part["grad_step"], 100 * part["return_rate"], "s" + dash, label=f"return, {selection}")
            if part["loops"].notna().any():
                axes[3].plot(part["grad_step"], _loop_pct(part), "^" + dash, label=f"loops, {selection}")
        axes[3].legend(fontsize=7)
    axes[3].set_title("evaluation (validation episodes), %")
    for ax in axes:
        ax.set_xlabel("gradient step")
        ax.grid(alpha=0.3)
    return _save(fig, out)


def _save(fig, out: Path) -> Path:
    """Write `fig` to `out` (byte-identical for identical inputs) and close it."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return out


def _evals(run_dir: Path):
    """A run's eval.csv (grad_step, exploration_rate, return_rate, episodes, launched, loops, action_selection);
    loops is NaN in rows written before they were counted."""
    import pandas as pd
    path = run_dir / "eval.csv"
    if not path.is_file():
        raise FileNotFoundError(f"run_dir={str(run_dir)!r} has no eval.csv (a training run folder that has "
                                "evaluated at least once)")
    evals = pd.read_csv(path)
    if "action_selection" not in evals.columns:  # written before the column existed: greedy
        evals = evals.assign(action_selection="greedy")
    if "loops" not in evals.columns:  # written before loops were counted: not known
        evals = evals.assign(loops=float("nan"))
    return evals


def _loop_pct(part):
    """Loops as % of the launched UAVs of each evaluation row (NaN where not counted)."""
    return 100 * part["loops"].astype(float) / part["launched"]


def plot_runs(run_dirs, out: str | Path, labels=None) -> Path:
    """Compare the in-training evaluations of several runs: a 2 x S grid (return and exploration rate,
    %, against the gradient step; one column per action selection any run evaluated), and a third row,
    loops as % of the launched UAVs, where any run counted them. Returns out."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dirs = [Path(r) for r in run_dirs]
    labels = list(labels) if labels else [r.name for r in run_dirs]
    if len(labels) != len(run_dirs):
        raise ValueError(f"labels: {len(labels)} given for {len(run_dirs)} run folders")
    evals = [_evals(r) for r in run_dirs]
    selections = list(dict.fromkeys(s for e in evals for s in e["action_selection"]))
    rows = 3 if any(e["loops"].notna().any() for e in evals) else 2
    plt.rcParams.update({"font.size": 9, "svg.hashsalt": "0"})
    fig, axes = plt.subplots(rows, len(selections), figsize=(5 * len(selections), 3.2 * rows), squeeze=False)
    for i, (label, e) in enumerate(zip(labels, evals)):
        color = f"C{i % 10}"  # one colour per run in every panel, also where an earlier run has no loops
        for j, selection in enumerate(selections):
            part = e[e["action_selection"] == selection]
            if not len(part):
                continue
            n = sorted(set(int(v) for v in part["episodes"]))
            tag = f"{label} ({'/'.join(map(str, n))} episodes)"
            axes[0][j].plot(part["grad_step"], 100 * part["return_rate"], "o-", color=color, label=tag)
            axes[1][j].plot(part["grad_step"], 100 * part["exploration_rate"], "o-", color=color, label=tag)
            if part["loops"].notna().any():
                axes[2][j].plot(part["grad_step"], _loop_pct(part), "o-", color=color, label=tag)
    for j, selection in enumerate(selections):
        axes[0][j].set_title(f"return rate, {selection}, %")
        axes[1][j].set_title(f"exploration rate, {selection}, %")
        if rows == 3:
            axes[2][j].set_title(f"loops, {selection}, % of launched UAVs")
            axes[2][j].legend(fontsize=7)
        axes[0][j].legend(fontsize=7)
    for ax in axes.flat:
        ax.set_xlabel("gradient step")
        ax.grid(alpha=0.3)
    return _save(fig, Path(out))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmark curves", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", nargs="+", help="a training run folder (holds metrics.csv); several: compared")
    parser.add_argument("--out", default=None, help="PNG path (default with one run: RUN_DIR/learning_curve.png; "
                                                    "required with several)")
    parser.add_argument("--labels", nargs="+", default=None, help="one legend label per run (default: folder names)")
    args = parser.parse_args(argv)
    if len(args.run_dir) > 1 and args.out is None:
        parser.error("--out is required when several run folders are compared")
    try:
        if len(args.run_dir) == 1 and not args.labels:
            print(plot_run(args.run_dir[0], args.out))
        else:
            print(plot_runs(args.run_dir, args.out, args.labels))
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    return 0
