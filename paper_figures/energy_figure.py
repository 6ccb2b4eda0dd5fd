"""Stage 2 of the energy-budget sweep: paper_figures/fig_energy.png and .pdf from energy/energy_sweep.csv alone.

One row of panels per metric (exploration rate, return rate), one column per UAV count; x is the
budget b of the initial-energy range [b, b + 50] (the paper's is 400-450), one line per entry with
its 95 % intervals (bootstrap for exploration, Wilson for return) as error bars, the lines shifted a
little apart so that the bars stay readable. An agent has one colour; greedy is a solid line, the
Eq. 28 soft-max a dashed one; the baselines are grey or black. Entries without numbers (no checkpoint
yet, not evaluated) are listed in the legend with their status. Same CSV, byte-identical files
(`paper_figures.figures`' rcParams and metadata).
"""
from __future__ import annotations

import math
from pathlib import Path

from .figures import FIGURES_DIR, PALETTE, RC, _wrap, save_png_pdf

FIGURE = "fig_energy"
METRICS = (("exploration", "Exploration rate (%)"), ("return", "Return rate (%)"))
BASELINE_STYLE = {"map_aware": ("#000000", "^"), "frontier": ("#666666", "s"), "random": ("#aaaaaa", "x")}
SHIFT = 3.0
"""Energy units between neighbouring lines at one budget."""


def _num(v) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def _read(csv_path: Path):
    import pandas as pd
    df = pd.read_csv(csv_path, keep_default_na=False, na_values=[""],
                     dtype={"entry": str, "label": str, "policy": str, "variant": str, "trained_world": str,
                            "action_selection": str, "status": str, "detail": str, "checkpoint": str,
                            "checkpoint_sha256": str, "command": str})
    for c in ("entry", "label", "policy", "action_selection", "status", "trained_world"):
        df[c] = df[c].fillna("")
    return df


def _styles(entries, df) -> dict:
    """entry -> (colour, marker, linestyle): one colour per agent (the entry name before '@')."""
    out, agents = {}, []
    for name in entries:
        row = df[df["entry"] == name].iloc[0]
        if row["policy"] in BASELINE_STYLE:
            color, marker = BASELINE_STYLE[row["policy"]]
            out[name] = (color, marker, "-")
            continue
        agent = name.split("@")[0]
        if agent not in agents:
            agents.append(agent)
        sel = str(row["action_selection"])
        out[name] = (PALETTE[agents.index(agent) % len(PALETTE)], "o" if row["policy"] == "rtn" else "D",
                     "-" if sel in ("", "greedy") else "--")
    return out


def draw(csv_path, figures_dir=None) -> list[Path]:
    """Write <figures_dir>/fig_energy.png and .pdf from the sweep's summary CSV; returns their paths."""
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    df = _read(Path(csv_path))
    if df.empty:
        raise ValueError(f"{csv_path} has no rows; run python -m paper_figures energy-sweep first")
    entries = list(dict.fromkeys(df["entry"]))
    uavs = sorted(int(n) for n in set(df["uavs"]))
    ranges = sorted({(int(lo), int(hi)) for lo, hi in zip(df["budget_lo"], df["budget_hi"])})
    budgets = [lo for lo, _ in ranges]
    styles = _styles(entries, df)
    have = [e for e in entries if (df[df["entry"] == e]["status"] == "ok").any()]
    out_dir = Path(figures_dir) if figures_dir is not None else FIGURES_DIR
    with matplotlib.rc_context():
        matplotlib.rcdefaults()
        matplotlib.rcParams.update(RC)
        matplotlib.rcParams.update({"axes.grid.axis": "both"})
        fig, axes = plt.subplots(len(METRICS), len(uavs), figsize=(4.3 * len(uavs), 7.4), squeeze=False,
                                 sharex=True, sharey=True)
        for col, n in enumerate(uavs):
            for row, (metric, ylabel) in enumerate(METRICS):
                ax = axes[row][col]
                for i, name in enumerate(have):
                    part = df[(df["entry"] == name) & (df["uavs"] == n) & (df["status"] == "ok")]
                    part = part.sort_values("budget_lo")
                    if part.empty:
                        continue
                    color, marker, ls = styles[name]
                    x = part["budget_lo"].to_numpy(float) + (i - (len(have) - 1) / 2) * SHIFT
                    y = part[f"{metric}_pct"].to_numpy(float)
                    err = [y - part[f"{metric}_lo_pct"].to_numpy(float), part[f"{metric}_hi_pct"].to_numpy(float) - y]
                    ax.errorbar(x, y, yerr=err, color=color, marker=marker, markersize=3.2, linestyle=ls,
                                linewidth=1.0, elinewidth=0.7, capsize=1.8, markerfacecolor=color,
                                markeredgewidth=0.6, zorder=3)
                ax.set_title(f"{n} UAVs: {ylabel.replace(' (%)', '').lower()}")
                ax.set_ylim(0, 104)
                ax.set_xticks(budgets)
                ax.set_xticklabels([f"{lo}-{hi}" + ("\n(paper)" if (lo, hi) == (400, 450) else "")
                                    for lo, hi in ranges], rotation=0)
                if col == 0:
                    ax.set_ylabel(ylabel)
                if row == len(METRICS) - 1:
                    ax.set_xlabel("Initial energy per UAV (steps)")
        pad = max(SHIFT * len(have), 15.0)
        axes[0][0].set_xlim(budgets[0] - pad, budgets[-1] + pad)
        handles = []
        for name in entries:
            row = df[df["entry"] == name].iloc[0]
            color, marker, ls = styles[name]
            if name in have:
                handles.append(Line2D([], [], color=color, marker=marker, markersize=3.5, linestyle=ls, linewidth=1.0,
                                      label=_wrap(row["label"], 70)))
            else:
                handles.append(Line2D([], [], color=color, marker=marker, markersize=3.5, linestyle=ls, linewidth=1.0,
                                      alpha=0.35, label=_wrap(f"{row['label']} ({row['status']})", 70)))
        fig.legend(handles=handles, loc="lower center", ncol=2, frameon=False, bbox_to_anchor=(0.5, 0.0))
        ok = df[df["status"] == "ok"]
        eps = sorted({int(v) for v in ok["episodes"]}) if len(ok) else []
        seeds = sorted({int(v) for v in df["seed"]})
        fig.suptitle(f"Energy-budget sweep: exploration and return rate against the initial energy\n"
                     f"({'/'.join(map(str, eps)) or 'no'} episodes per cell of seed stream "
                     f"{', '.join(f'{s:,}' for s in seeds)}; 95 % intervals)", fontsize=9)
        rows_legend = math.ceil(len(handles) / 2)
        bottom = 0.1 + 0.032 * rows_legend
        fig.subplots_adjust(left=0.08, right=0.98, bottom=bottom, top=0.9, hspace=0.28, wspace=0.08)
        paths = save_png_pdf(plt, fig, out_dir, FIGURE)
    return paths
