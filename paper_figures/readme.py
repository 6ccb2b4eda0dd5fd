"""Generated regions of README.md: text between `<!-- NAME:begin -->` and `<!-- NAME:end -->` lines,
rewritten from results/ by the command that owns it (the leaderboard, Table 2's summary), so the
README's numbers cannot drift from the committed results. Stage 2: reads only results/."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from .tables import read_summary

__all__ = ["ReadmeError", "update_region", "has_region", "table2_region", "update_table2", "headline_region",
           "headline_pages", "update_headline", "HEADLINE", "HEADLINES", "README_HEADLINE"]


class ReadmeError(ValueError):
    """A README without the region's markers, or a summary that cannot be read."""


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def default_readme(results: str | Path) -> Path:
    """The README.md beside the results folder."""
    return Path(results).resolve().parent / "README.md"


def has_region(readme: str | Path, name: str) -> bool:
    """Whether `readme` holds the region's begin marker (an unreadable file holds none)."""
    try:
        return markers(name)[0] in Path(readme).read_text()
    except OSError:
        return False


def update_region(readme: str | Path, name: str, body: str, check: bool = False) -> tuple[Path, bool]:
    """Put `body` between the region's markers in `readme` (or, with `check`, only compare).
    Returns (path, whether it was current)."""
    path = Path(readme)
    begin, end = markers(name)
    try:
        text = path.read_text()
    except OSError as err:
        raise ReadmeError(f"cannot read {path}: {err.strerror or err}") from None
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ReadmeError(f"{path} needs one {begin} line and one {end} line after it")
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    new = f"{head}{begin}\n{body}{end}{tail}"
    current = new == text
    if not check and not current:
        path.write_text(new)
    return path, current


#: Table 2's rows in the README: (entry, label); a learned entry's Eq. 28 twin is `<entry>@softmax0.1`.
TABLE2_ROWS = (("none", "`none`"), ("global_local", "`global_local`"), ("centering", "`centering`"),
               ("no_action_mask", "without the Eq. 5 mask (ours"), ("frontier", "`frontier` baseline"),
               ("random", "`random` baseline"))
RTN = "global_local+centering"
UAVS = (2, 3, 4, 5, 6)


def _summary(results: Path) -> pd.DataFrame:
    path = Path(results) / "table2" / "summary.csv"
    try:
        return read_summary(path)
    except OSError as err:
        raise ReadmeError(f"cannot read {path}: {err.strerror or err}; run `make table2`") from None


def _values(df: pd.DataFrame, entry: str, metric: str, column: str = "value") -> dict[int, float]:
    part = df[(df.entry == entry) & (df.metric == metric)]
    return {int(r.uavs): float(getattr(r, column)) for r in part.itertuples()}


def _preset(df: pd.DataFrame, entry: str) -> str:
    """The entry's training preset as `name`, or "" where the summary does not say."""
    presets = df.loc[df.entry == entry, "preset"].dropna() if "preset" in df else ()
    return f"`{presets.iloc[0]}`" if len(presets) else ""


def _steps(df: pd.DataFrame, entry: str) -> str:
    """The entry's preset and gradient steps, e.g. "`cpu_anneal`, 220k steps"."""
    steps = df.loc[df.entry == entry, "gradient_steps"].dropna()
    parts = [_preset(df, entry)] + ([f"{int(steps.iloc[0]) // 1000}k steps"] if len(steps) else [])
    return ", ".join(p for p in parts if p)


def table2_region(results: str | Path = "results") -> str:
    """README's Table 2 (markdown) from results/table2/summary.csv: RTN-Explorer's exploration and
    return with 95 % intervals under both action selections beside the paper's, then every other
    entry as exploration / return."""
    df = _summary(Path(results))

    def ci_row(label, entry, metric):
        v, lo, hi = (_values(df, entry, metric, c) for c in ("value", "ci_lo", "ci_hi"))
        return f"| {label} | " + " | ".join(f"{v[n]:.2f} [{lo[n]:.2f}, {hi[n]:.2f}]" if n in v else "–"
                                            for n in UAVS) + " |"

    def pair_row(label, entry, column="value"):
        e, r = _values(df, entry, "exploration_rate", column), _values(df, entry, "return_rate", column)
        return f"| {label} | " + " | ".join(f"{e[n]:.2f} / {r[n]:.2f}" if n in e and n in r else "–"
                                            for n in UAVS) + " |"

    def paper_row(label, entry, metric):
        p = _values(df, entry, metric, "paper_value")
        return f"| {label} | " + " | ".join(f"{p[n]:.2f}" if p.get(n) == p.get(n) and n in p else "–"
                                            for n in UAVS) + " |"

    lines = ["| UAVs | " + " | ".join(map(str, UAVS)) + " |", "|---" * (len(UAVS) + 1) + "|"]
    preset = _preset(df, RTN)
    rtn = f"RTN-Explorer ({preset})" if preset else "RTN-Explorer"
    for metric, word in (("exploration_rate", "exploration"), ("return_rate", "return")):
        lines.append(ci_row(f"{rtn} {word}, greedy", RTN, metric))
        lines.append(ci_row(f"{rtn} {word}, Eq. 28 (β = 0.1)", f"{RTN}@softmax0.1", metric))
        lines.append(paper_row(f"RTN-Explorer {word}, paper", RTN, metric))
    for entry, label in TABLE2_ROWS:
        if not (df.entry == entry).any():
            continue
        if df.loc[df.entry == entry, "policy"].iloc[0] != "rtn":
            lines.append(pair_row(f"{label}: exploration / return", entry))
            continue
        steps = _steps(df, entry)
        budget = f"{steps}, wall-clock matched" if entry == "centering" else steps
        label = f"{label}, {budget})" if label.endswith("(ours") else f"{label} ({budget})"
        lines.append(pair_row(f"{label}, greedy: exploration / return", entry))
        lines.append(pair_row(f"{label}, Eq. 28: exploration / return", f"{entry}@softmax0.1"))
        if df.loc[df.entry == entry, "paper_value"].notna().any():
            lines.append(pair_row(f"{label.split(' (')[0]}, paper", entry, "paper_value"))
    return "\n".join(lines) + "\n"


def update_table2(results: str | Path = "results", readme: str | Path | None = None,
                  check: bool = False) -> tuple[Path, bool]:
    """Rewrite (or check) README.md's `table2` region from results/table2/summary.csv."""
    return update_region(readme if readme is not None else default_readme(results), "table2",
                         table2_region(results), check)


HEADLINE = "cpu_anneal"
"""results/<HEADLINE>/: the headline agents' sweep (`make headline`): summary.csv and per_seed.csv of
`python -m benchmark sweep`, and failures/s<seed>/table.csv of `python -m benchmark diagnose failures`."""
HEADLINES = {"headline": HEADLINE, "headline_scratch": f"{HEADLINE}_scratch", "headline_cpu_al": "cpu_al_scratch"}
"""README region -> its results folder: the seeds that continue the Table 2 agent (`make headline`),
those trained from the first gradient step (`make headline HEADLINE_FROM=scratch`), and the `cpu_al`
preset's, trained from the first step (`make headline HEADLINE_PRESET=cpu_al HEADLINE_FROM=scratch`)."""
README_HEADLINE = "headline_cpu_al"
"""The headline region README.md must hold: the recipe chosen on the validation stream (results/recipe/),
`cpu_al`; the others are shown where their markers are (`headline_pages`), the `cpu_anneal` headline
of Table 2's RTN-Explorer on results/cpu_anneal/README.md."""


def make_command(folder: str) -> str:
    """The make command that fills results/<folder>/ (a HEADLINES value)."""
    scratch = folder.endswith("_scratch")
    preset = folder[:-len("_scratch")] if scratch else folder
    return ("make headline" + (f" HEADLINE_PRESET={preset}" if preset != HEADLINE else "")
            + (" HEADLINE_FROM=scratch" if scratch else ""))


def headline_region(results: str | Path = "results", folder: str = HEADLINE) -> str:
    """README's headline table from results/<folder>/: RTN-Explorer's exploration and return at 2-6
    UAVs as the sweep's summary.csv gives them (the mean over its training seeds ± the 95 % t
    half-width), greedy and under Eq. 28, beside the paper's (from results/table2/summary.csv), and the
    greedy loops (% of UAVs, pooled over seeds, from each seed's failure analysis)."""
    folder = Path(results) / folder
    make = make_command(folder.name)
    try:
        summary = pd.read_csv(folder / "summary.csv")
    except OSError as err:
        raise ReadmeError(f"cannot read {folder / 'summary.csv'}: {err.strerror or err}; run `{make}`") from None
    paper = _summary(Path(results))
    seeds = sorted({int(s) for t in summary["train_seeds"] for s in str(t).split()})
    uavs = [n for n in UAVS if (summary["uavs"] == n).any()]

    def stat_row(label, selection, metric):
        cells = []
        for n in uavs:
            r = summary[(summary["action_selection"] == selection) & (summary["uavs"] == n)]
            if r.empty:
                cells.append("–")
                continue
            mean, half = 100 * float(r[metric].iloc[0]), 100 * float(r[f"{metric}_ci_half_width"].iloc[0])
            cells.append(f"{mean:.1f} ± {half:.1f}" if half == half else f"{mean:.1f}")
        return f"| {label} | " + " | ".join(cells) + " |"

    def paper_row(label, metric):
        p = _values(paper, RTN, metric, "paper_value")
        return f"| {label} | " + " | ".join(f"{p[n]:.1f}" if n in p and p[n] == p[n] else "–" for n in uavs) + " |"

    loops = []
    for s in seeds:
        path = folder / "failures" / f"s{s}" / "table.csv"
        if path.is_file():
            t = pd.read_csv(path)
            loops.append(t[t["action_selection"] == "greedy"])
    lines = ["| UAVs | " + " | ".join(map(str, uavs)) + " |", "|---" * (len(uavs) + 1) + "|"]
    for metric, word in (("exploration_rate", "exploration"), ("return_rate", "return")):
        lines.append(stat_row(f"{word} %, greedy", "greedy", metric))
        lines.append(stat_row(f"{word} %, Eq. 28 (β = 0.1)", "softmax:0.1", metric))
        lines.append(paper_row(f"{word} %, paper", metric))
    if len(loops) == len(seeds):
        t = pd.concat(loops)
        cells = []
        for n in uavs:
            r = t[t["uavs"] == n]
            cells.append(f"{100 * r['loop'].sum() / r['launched'].sum():.1f}" if len(r) == len(seeds) else "–")
        lines.append("| greedy loops, % of UAVs | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def headline_pages(results: str | Path, readme: str | Path) -> dict[str, list[Path]]:
    """Where each headline region is shown besides README.md's own (README_HEADLINE, which README.md
    must hold): README.md and the region's results folder's README.md (results/<folder>/README.md),
    those of the two that hold its markers."""
    pages = {}
    for name, folder in HEADLINES.items():
        candidates = ([] if name == README_HEADLINE else [Path(readme)]) + [Path(results) / folder / "README.md"]
        found = [p for p in candidates if has_region(p, name)]
        if found:
            pages[name] = found
    return pages


def update_headline(results: str | Path = "results", readme: str | Path | None = None,
                    check: bool = False, name: str = README_HEADLINE) -> tuple[Path, bool]:
    """Rewrite (or check) README.md's region `name` (a key of HEADLINES) from its results folder."""
    if name not in HEADLINES:
        raise ReadmeError(f"name={name!r} is not a headline region; allowed values: {', '.join(HEADLINES)}")
    return update_region(readme if readme is not None else default_readme(results), name,
                         headline_region(results, HEADLINES[name]), check)
