"""Stage 2 figures: paper_figures/<experiment>.png and .pdf, drawn from the summary rows only.

Axes as in the paper: Fig. 3 exploration rate vs number of UAVs (bars per strategy); Fig. 4 return
rate vs UAVs (bars per penalty); Fig. 5 exploration and return rate per difficulty vector (one column
per [d_m, d_t], bars per policy vs UAVs); Table 2 as a figure: exploration and return per variant vs
UAVs. Our bars carry 95 % interval error bars; the paper's numbers are black diamonds; the paper's
text claims are dashed reference lines (a bound) or short red ticks (a gap: the level the first bar
must reach given the second one's value). Entries with no numbers yet appear in the legend as
"(not trained yet)". Same inputs give byte-identical files (fixed rcParams, no dates or software
strings in the metadata).
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

from .experiments import Experiment

FIGURES_DIR = Path(__file__).resolve().parent
RC = {
    "font.family": "DejaVu Sans", "font.size": 8, "axes.titlesize": 9, "axes.labelsize": 8, "legend.fontsize": 6.5,
    "xtick.labelsize": 7, "ytick.labelsize": 7, "figure.dpi": 100, "savefig.dpi": 150, "axes.grid": True,
    "axes.grid.axis": "y", "grid.alpha": 0.3, "axes.axisbelow": True, "path.simplify": False,
    "svg.hashsalt": "rtn-explorer", "pdf.fonttype": 42, "ps.fonttype": 42, "pdf.compression": 6,
    "savefig.bbox": "standard", "hatch.linewidth": 0.6,
}
PNG_METADATA = {"Software": None}
PDF_METADATA = {"CreationDate": None, "ModDate": None, "Creator": None, "Producer": None}
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf",
           "#bcbd22", "#6a3d9a", "#b15928", "#1b9e77")  # tab10 without its greys, then four more
BASELINE_COLORS = {"frontier": "#555555", "random": "#b0b0b0"}
CLAIM_COLOR = "#8b0000"
METRIC_LABELS = {"exploration_rate": "Exploration rate (%)", "return_rate": "Return rate (%)"}


def _wrap(text: str, width: int = 44) -> str:
    import textwrap
    return "\n".join(textwrap.wrap(text, width)) or text


def _claim_label(c: dict) -> str:
    if c["kind"] == "gap":
        return f"paper: {c['paper_text']} (tick: the level the first needs)"
    return f"paper: {c['paper_text']}"


def _isnum(v) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def _series(rows, entry: str, metric: str) -> dict[int, dict]:
    return {r["uavs"]: r for r in rows if r["entry"] == entry and r["metric"] == metric}


def _colors(entries) -> dict[str, str]:
    out, k = {}, 0
    for e in entries:
        if e.is_baseline:
            out[e.name] = BASELINE_COLORS[e.policy]
        else:
            out[e.name] = PALETTE[k % len(PALETTE)]
            k += 1
    return out


def _bars(ax, entries, rows, info, metric, uavs, colors, legend=True, claims=()):
    """Grouped bars (one group per UAV count, one bar per entry) with CIs and the paper's markers."""
    from matplotlib.patches import Patch
    import numpy as np
    k = len(entries)
    width = 0.8 / max(k, 1)
    xs = np.arange(len(uavs), dtype=float)
    handles, paper_drawn = [], False
    centers = {}
    for i, e in enumerate(entries):
        off = (i - (k - 1) / 2) * width
        s = _series(rows, e.name, metric)
        centers[e.name] = {n: xs[j] + off for j, n in enumerate(uavs)}
        vals = [s[n]["value"] if n in s and _isnum(s[n]["value"]) else None for n in uavs]
        have = [j for j, v in enumerate(vals) if v is not None]
        label = e.label
        if have:
            hv = [vals[j] for j in have]
            lo = [hv[t] - s[uavs[j]]["ci_lo"] for t, j in enumerate(have)]
            hi = [s[uavs[j]]["ci_hi"] - hv[t] for t, j in enumerate(have)]
            ax.bar(xs[have] + off, hv, width * 0.92, color=colors[e.name],
                   hatch="//" if e.policy == "random" else None, edgecolor="white" if e.policy != "random" else "#777777",
                   linewidth=0.3, yerr=[lo, hi], error_kw={"elinewidth": 0.7, "capsize": 1.5, "ecolor": "black"})
            handles.append(Patch(facecolor=colors[e.name], hatch="//" if e.policy == "random" else None,
                                 edgecolor="#777777" if e.policy == "random" else colors[e.name], label=label))
        else:
            status = info.get(e.name, {}).get("status", "not evaluated yet")
            handles.append(Patch(facecolor="none", edgecolor=colors[e.name], hatch="....", label=f"{label} ({status})"))
        pv = [(xs[j] + off, s[n]["paper_value"]) for j, n in enumerate(uavs) if n in s and _isnum(s[n]["paper_value"])]
        if pv:
            ax.plot([p[0] for p in pv], [p[1] for p in pv], linestyle="none", marker="D", markersize=3.2,
                    markerfacecolor="black", markeredgecolor="white", markeredgewidth=0.4, zorder=5)
            paper_drawn = True
    from matplotlib.lines import Line2D
    if paper_drawn:
        handles.append(Line2D([], [], linestyle="none", marker="D", markersize=3.2, markerfacecolor="black",
                              markeredgecolor="white", label="paper (reported value)"))
    handles += _claim_marks(ax, claims, rows, metric, centers, width, uavs, xs)
    ax.set_xticks(xs)
    ax.set_xticklabels([str(n) for n in uavs])
    ax.set_xlabel("Number of UAVs")
    ax.set_ylabel(METRIC_LABELS[metric])
    ax.set_ylim(0, 105)
    ax.set_xlim(-0.5, len(uavs) - 0.5)
    if legend:
        ax.legend(handles=handles, loc="lower right", ncol=2, framealpha=0.85)
    return handles


def _claim_marks(ax, claims, rows, metric, centers, width, uavs, xs):
    """Reference lines of the paper's text claims on this panel; returns legend handles."""
    from matplotlib.lines import Line2D
    handles = []
    for c in claims:
        if c["metric"] != metric or c["a"] not in centers:
            continue
        if c["kind"] == "cell":
            color = c.get("color", CLAIM_COLOR)
            ax.axhline(c["bound"], color=color, linestyle="--", linewidth=0.9, zorder=4)
            handles.append(Line2D([], [], color=color, linestyle="--", linewidth=0.9, label=_claim_label(c)))
        else:  # gap: a - b >= bound  ->  a must reach b + bound
            b = _series(rows, c["b"], metric)
            drawn = False
            for n in uavs:
                if n in b and _isnum(b[n]["value"]):
                    x = centers[c["a"]][n]
                    ax.plot([x - width / 2, x + width / 2], [b[n]["value"] + c["bound"]] * 2, color=CLAIM_COLOR,
                            linewidth=1.4, zorder=6, solid_capstyle="butt")
                    drawn = True
            label = _claim_label(c) if drawn else f"paper: {c['paper_text']} (not measured)"
            handles.append(Line2D([], [], color=CLAIM_COLOR, linewidth=1.4, label=label))
    return handles


def _with_colors(claims, colors):
    """Claims with the color of their reference marks: a bound in its entry's color, a gap tick dark red."""
    return [{**c, "color": colors.get(c["a"], CLAIM_COLOR) if c["kind"] == "cell" else CLAIM_COLOR} for c in claims]


def _legend_handles(entries, rows, info, colors, claims, metrics, names=None):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    handles = []
    for e in entries:
        has = any(_isnum(r["value"]) for r in rows if r["entry"] == e.name and r["metric"] in metrics)
        hatch = "//" if e.policy == "random" else None
        label = names(e) if names else e.label
        if has:
            handles.append(Patch(facecolor=colors[e.name], hatch=hatch, edgecolor="#777777" if hatch else colors[e.name],
                                 label=_wrap(label)))
        else:
            status = info.get(e.name, {}).get("status", "not evaluated yet")
            handles.append(Patch(facecolor="none", edgecolor=colors[e.name], hatch="....",
                                 label=_wrap(f"{label} ({status})")))
    if any(_isnum(r["paper_value"]) for r in rows if r["metric"] in metrics):
        handles.append(Line2D([], [], linestyle="none", marker="D", markersize=3.2, markerfacecolor="black",
                              markeredgecolor="white", label="paper (reported value)"))
    for c in claims:
        if c["metric"] in metrics:
            style = "--" if c["kind"] == "cell" else "-"
            handles.append(Line2D([], [], color=c["color"], linestyle=style, linewidth=1.2 if style == "-" else 0.9,
                                  label=_wrap(_claim_label(c))))
    return handles


def _figure_table2(plt, experiment, rows, info, claims):
    uavs = sorted(set(experiment.uavs))
    metrics = ("exploration_rate", "return_rate")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = _colors(experiment.entries)
    claims = _with_colors(claims, colors)
    for ax, metric in zip(axes, metrics):
        _bars(ax, experiment.entries, rows, info, metric, uavs, colors, legend=False, claims=claims)
        ax.set_title(METRIC_LABELS[metric].replace(" (%)", ""))
    handles = _legend_handles(experiment.entries, rows, info, colors, claims, metrics)
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(0.765, 0.5), frameon=False)
    fig.subplots_adjust(left=0.06, right=0.75, bottom=0.13, top=0.85, wspace=0.22)
    return fig


def _figure_single(plt, experiment, rows, info, claims, metric):
    uavs = sorted(set(experiment.uavs))
    fig, ax = plt.subplots(1, 1, figsize=(8.5, 4.2))
    colors = _colors(experiment.entries)
    claims = _with_colors(claims, colors)
    _bars(ax, experiment.entries, rows, info, metric, uavs, colors, legend=False, claims=claims)
    handles = _legend_handles(experiment.entries, rows, info, colors, claims, (metric,))
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(0.665, 0.5), frameon=False)
    fig.subplots_adjust(left=0.08, right=0.65, bottom=0.13, top=0.85)
    return fig


def _figure_fig5(plt, experiment, rows, info, claims):
    uavs = sorted(set(experiment.uavs))
    diffs = []
    for e in experiment.entries:
        if e.difficulty not in diffs:
            diffs.append(e.difficulty)
    fig, axes = plt.subplots(2, len(diffs), figsize=(3.0 * len(diffs), 5.8), squeeze=False, sharey=True)
    policy_colors = {"rtn": PALETTE[0], **BASELINE_COLORS}
    colors = {e.name: PALETTE[2] if e.is_transfer else policy_colors.get(e.policy, PALETTE[1])
              for e in experiment.entries}
    claims = _with_colors(claims, {})  # one RTN color: bounds in dark red
    for col, d in enumerate(diffs):
        group = [e for e in experiment.entries if e.difficulty == d]
        names = {e.name for e in group}
        for row, metric in enumerate(("exploration_rate", "return_rate")):
            ax = axes[row][col]
            _bars(ax, group, rows, info, metric, uavs, colors, legend=False,
                  claims=[c for c in claims if c["a"] in names])
            ax.set_title(f"[{d[0]},{d[1]}]: {METRIC_LABELS[metric].replace(' (%)', '').lower()}")
            if col:
                ax.set_ylabel("")
    # one legend: one patch per policy (colors do not depend on the difficulty), then what has no numbers yet
    from matplotlib.patches import Patch
    def kind(e):  # one legend patch per kind of bar
        return (e.policy, e.training_difficulty) if e.is_transfer else (e.policy, None)

    firsts, seen = [], set()
    for e in experiment.entries:
        if kind(e) not in seen:
            seen.add(kind(e))
            firsts.append(e)
    base = {"rtn": "RTN-Explorer", "frontier": "Frontier", "random": "Random"}
    handles = []
    for e in firsts:
        hatch = "//" if e.policy == "random" else None
        name = base.get(e.policy, e.policy)
        if e.is_transfer:
            label = f"{name} trained at [{e.training_difficulty[0]},{e.training_difficulty[1]}] (ours)"
        elif e.policy == "rtn":
            label = f"{name} (trained at each difficulty)"
        else:
            label = f"{name} (baseline)" if e.is_baseline else name
        handles.append(Patch(facecolor=colors[e.name], hatch=hatch, edgecolor="#777777" if hatch else colors[e.name],
                             label=label))
    untrained = [f"{e.label} ({info.get(e.name, {}).get('status', 'not evaluated yet')})" for e in experiment.entries
                 if not any(_isnum(r["value"]) for r in rows if r["entry"] == e.name)]
    if untrained:
        handles.append(Patch(facecolor="none", edgecolor="#777777", hatch="....",
                             label=_wrap("no numbers yet: " + ", ".join(untrained), 90)))
    handles += _legend_handles([], rows, info, colors, claims, ("exploration_rate", "return_rate"))
    fig.legend(handles=handles, loc="lower center", ncol=3, frameon=False, bbox_to_anchor=(0.5, 0.0))
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.2, top=0.88, hspace=0.45, wspace=0.1)
    return fig


def save_png_pdf(plt, fig, out_dir: Path, stem: str) -> list[Path]:
    """Write `fig` to out_dir/stem.png and out_dir/stem.pdf (atomically, fixed metadata) and close it."""
    paths = [out_dir / f"{stem}.png", out_dir / f"{stem}.pdf"]
    try:
        _save(fig, paths[0], "png")
        _save(fig, paths[1], "pdf")
    finally:
        plt.close(fig)
    return paths


def _save(fig, path: Path, fmt: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, format=fmt, metadata=PNG_METADATA if fmt == "png" else PDF_METADATA)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def draw(experiment: Experiment, rows, info, claims, figures_dir=None) -> list[Path]:
    """Write <figures_dir>/<experiment.figure>.png and .pdf; returns their paths."""
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    out_dir = Path(figures_dir) if figures_dir is not None else FIGURES_DIR
    with matplotlib.rc_context():
        matplotlib.rcdefaults()
        matplotlib.rcParams.update(RC)
        name = experiment.figure or experiment.name
        kind = experiment.like or name  # the drawing: a derived experiment's is its base's
        if kind == "fig5":
            fig = _figure_fig5(plt, experiment, rows, info, claims)
        elif kind == "fig3":
            fig = _figure_single(plt, experiment, rows, info, claims, "exploration_rate")
        elif kind == "fig4":
            fig = _figure_single(plt, experiment, rows, info, claims, "return_rate")
        else:
            fig = _figure_table2(plt, experiment, rows, info, claims)
        fig.suptitle(experiment.title, fontsize=9)
        paths = save_png_pdf(plt, fig, out_dir, name)
    return paths
