"""Stage 2: summary.csv and the markdown table of an experiment, drawn only from files under results/.

Inputs (all under the results folder): <experiment>/episodes/<entry>.csv (stage 1), <experiment>/
missing.json, the run record next to each checkpoint (run.json), the checkpoint file itself (only its
sha256, to notice a checkpoint replaced after its evaluation) and paper/reported.csv (the paper's
numbers; the repository's copy when the results folder has none).

Numbers: every rate is in percent. Exploration: mean over episodes of the per-episode exploration
rate with a 95 % percentile-bootstrap interval (9,999 resamples, seed 0); return: returned / launched
pooled over the episodes of a cell with a 95 % Wilson interval; both are exactly
`benchmark.evaluate.summarize`. diff_points = ours - paper (percentage points). Text claims about a
difference of two cells use the MOVER interval (Zou & Donner 2008) built from the two cells' intervals.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import pandas as pd

from .experiments import (DEFAULT_RESULTS, METRICS, Entry, Experiment, atomic_write_text, episodes_csv, file_sha256,
                          meta_path, read_meta, read_missing, reported_path, run_record)

SUMMARY_COLUMNS = ("experiment", "entry", "label", "policy", "variant", "penalty", "difficulty", "uavs", "metric",
                   "value", "ci_lo", "ci_hi", "n", "sd", "successes", "trials", "paper_value", "diff_points",
                   "status", "preset", "budget", "gradient_steps", "train_wall_s", "checkpoint", "checkpoint_sha256",
                   "action_selection")
"""Columns of results/<experiment>/summary.csv (one row per entry x UAV count x metric)."""
METRIC_TITLES = {"exploration_rate": "Exploration rate", "return_rate": "Return rate"}
OK = "ok"
NOT_TRAINED = "not trained yet"
NOT_EVALUATED = "not evaluated yet"
STALE = "stale"
WRONG = "wrong checkpoint"


# ------------------------------------------------------------------------------------------------
# Inputs


def load_reported(results=DEFAULT_RESULTS) -> pd.DataFrame:
    return pd.read_csv(reported_path(results), dtype={"uavs": str, "variant": str})


def paper_cells(reported: pd.DataFrame, experiment: str, key: str | None) -> dict[tuple[int, str], float]:
    """{(uavs, metric): value} of the paper's exact numbers (relation '=') for one entry."""
    if not key:
        return {}
    rows = reported[(reported["experiment"] == experiment) & (reported["variant"] == key)
                    & (reported["relation"] == "=") & (reported["uavs"] != "all")]
    return {(int(r.uavs), str(r.metric)): float(r.value_percent) for r in rows.itertuples()}


def entry_state(entry: Entry, results, missing: dict) -> tuple[str, str, pd.DataFrame | None]:
    """(status, detail, per-episode frame or None). Values are shown only for status 'ok'."""
    csv_path = episodes_csv(results, entry.experiment, entry.name)
    ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
    if entry.name in missing:
        m = missing[entry.name]
        reason = str(m.get("reason", NOT_TRAINED))
        if reason.startswith(NOT_TRAINED):
            return NOT_TRAINED, f"no checkpoint at `{entry.checkpoint}`; train it with `{entry.train_hint()}`", None
        return WRONG, f"{m.get('error', reason)} (checkpoint `{entry.checkpoint}`; retrain it with " \
                      f"`{entry.train_hint()}`)", None
    if not csv_path.is_file():
        if entry.needs_checkpoint and not (ckpt and ckpt.is_file()):
            return NOT_TRAINED, f"no checkpoint at `{entry.checkpoint}`; train it with `{entry.train_hint()}`", None
        return NOT_EVALUATED, f"no `{csv_path.name}` yet; run `make {entry.experiment}`", None
    frame = pd.read_csv(csv_path, dtype={"variant": str, "difficulty": str, "checkpoint_sha256": str},
                        keep_default_na=False)
    if entry.needs_checkpoint:
        evaluated = sorted(set(frame["checkpoint_sha256"].astype(str)))
        if not (ckpt and ckpt.is_file()):
            return STALE, (f"evaluated checkpoint {', '.join(s[:12] for s in evaluated)} is gone from "
                           f"`{entry.checkpoint}`; train it with `{entry.train_hint()}`"), None
        current = file_sha256(ckpt)
        if evaluated != [current]:
            return STALE, (f"`{entry.checkpoint}` changed since its evaluation (sha256 {current[:12]}, evaluated "
                           f"{', '.join(s[:12] for s in evaluated)}); rerun `make {entry.experiment}`"), None
    return OK, "", frame


# ------------------------------------------------------------------------------------------------
# summary.csv


def _cells(frame: pd.DataFrame) -> dict[tuple[int, str], dict]:
    """{(uavs, metric): {value, ci_lo, ci_hi, n, sd, successes, trials}} of one entry, in percent."""
    from benchmark.evaluate import summarize
    out = {}
    summary = summarize(frame)
    for row in summary.itertuples():
        n = int(row.uavs)
        part = frame[frame["uavs"] == n]
        sd = float(part["exploration_rate"].std(ddof=1)) if len(part) > 1 else 0.0
        out[(n, "exploration_rate")] = {"value": 100 * row.exploration, "ci_lo": 100 * row.exploration_lo,
                                        "ci_hi": 100 * row.exploration_hi, "n": int(row.episodes), "sd": 100 * sd,
                                        "successes": None, "trials": None}
        p = row.return_rate
        out[(n, "return_rate")] = {"value": 100 * p, "ci_lo": 100 * row.return_lo, "ci_hi": 100 * row.return_hi,
                                   "n": int(row.episodes),
                                   "sd": 100 * math.sqrt(p * (1 - p)) if p == p else None,
                                   "successes": int(row.returned), "trials": int(row.launched)}
    return out


def build_summary(experiment: Experiment, results=DEFAULT_RESULTS, reported: pd.DataFrame | None = None):
    """(summary rows as a list of dicts with SUMMARY_COLUMNS, per-entry info dict)."""
    reported = load_reported(results) if reported is None else reported
    missing = read_missing(results, experiment.name)
    rows, info = [], {}
    for entry in experiment.entries:
        status, detail, frame = entry_state(entry, results, missing)
        cells = _cells(frame) if frame is not None else {}
        paper = paper_cells(reported, experiment.paper_experiment or experiment.name, entry.paper)
        record = {}
        if entry.needs_checkpoint and frame is not None:
            facts = read_meta(meta_path(results, experiment.name, entry.name)).get("policy_info", {})
            record = run_record(entry.checkpoint_path(results), gradient_steps=facts.get("gradient_steps"))
            for ours, theirs in (("preset", "preset"), ("gradient_steps", "gradient_steps")):
                if record.get(ours) is None and facts.get(theirs) is not None:
                    record[ours] = facts[theirs]
                    record.setdefault("from_checkpoint", []).append(ours)
        sha = ""
        if frame is not None and entry.needs_checkpoint:
            sha = str(frame["checkpoint_sha256"].iloc[0])
        ns = sorted({n for n, _ in cells}) if cells else []
        info[entry.name] = {"status": status, "detail": detail, "record": record, "sha256": sha,
                            "episodes": sorted({c["n"] for c in cells.values()}), "uavs": ns}
        uavs = sorted(set(experiment.uavs) | set(ns))
        for metric in METRICS:
            for n in uavs:
                c = cells.get((n, metric), {})
                pv = paper.get((n, metric))
                value = c.get("value")
                rows.append({
                    "experiment": experiment.name, "entry": entry.name, "label": entry.label, "policy": entry.policy,
                    "action_selection": entry.action_selection,
                    "variant": entry.variant, "penalty": entry.penalty, "difficulty": entry.difficulty_text,
                    "uavs": n, "metric": metric, "value": value, "ci_lo": c.get("ci_lo"), "ci_hi": c.get("ci_hi"),
                    "n": c.get("n"), "sd": c.get("sd"), "successes": c.get("successes"), "trials": c.get("trials"),
                    "paper_value": pv,
                    "diff_points": (value - pv) if value is not None and pv is not None else None,
                    "status": status if (c or status != OK) else NOT_EVALUATED,
                    "preset": record.get("preset") if entry.needs_checkpoint else "baseline",
                    "budget": record.get("budget"), "gradient_steps": record.get("gradient_steps"),
                    "train_wall_s": record.get("wall_s"),
                    "checkpoint": entry.checkpoint or "", "checkpoint_sha256": sha})
    return rows, info


def _fmt_csv(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.6f}"
    return str(v)


def summary_csv_text(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for r in rows:
        w.writerow([_fmt_csv(r[c]) for c in SUMMARY_COLUMNS])
    return buf.getvalue()


def read_summary(path) -> pd.DataFrame:
    return pd.read_csv(path, dtype={"difficulty": str, "variant": str, "checkpoint_sha256": str, "preset": str,
                                    "action_selection": str},
                       keep_default_na=False, na_values={c: [""] for c in ("value", "ci_lo", "ci_hi", "n", "sd",
                                                                            "successes", "trials", "paper_value",
                                                                            "diff_points", "budget", "train_wall_s",
                                                                            "gradient_steps")})


# ------------------------------------------------------------------------------------------------
# Text claims


def _lookup(rows, entry: str, metric: str) -> dict[int, tuple[float, float, float]]:
    return {r["uavs"]: (r["value"], r["ci_lo"], r["ci_hi"]) for r in rows
            if r["entry"] == entry and r["metric"] == metric and r["value"] is not None
            and not (isinstance(r["value"], float) and math.isnan(r["value"]))}


def _verdict(rel: str, bound: float, lo: float, hi: float) -> str:
    if rel in (">", ">="):
        return "holds" if (lo > bound if rel == ">" else lo >= bound) else (
            "does not hold" if (hi <= bound if rel == ">" else hi < bound) else "inconclusive")
    return "holds" if (hi < bound if rel == "<" else hi <= bound) else (
        "does not hold" if (lo >= bound if rel == "<" else lo > bound) else "inconclusive")


def claim_results(experiment: Experiment, rows, reported: pd.DataFrame) -> list[dict]:
    """Each text claim of the paper for this experiment, checked per UAV count on our numbers.

    verdict: 'holds' when the 95 % interval of every UAV count lies on the claimed side of the bound,
    'does not hold' when the interval of some UAV count lies entirely on the other side, 'inconclusive'
    otherwise, 'not measured' when a cell it needs has no numbers (e.g. not trained yet)."""
    out = []
    labels = {e.name: e.agent_label or e.label for e in experiment.entries}  # the paper's claims name the agent
    for claim in experiment.claims:
        rep_exp, rep_key, rep_metric = claim["reported"]
        rep = reported[(reported["experiment"] == rep_exp) & (reported["variant"] == rep_key)
                       & (reported["metric"] == rep_metric) & (reported["uavs"] == "all")]
        if len(rep) != 1:
            raise ValueError(f"claim {claim.get('id')!r}: reported.csv has {len(rep)} rows for {claim['reported']}")
        rel, bound = str(rep["relation"].iloc[0]), float(rep["value_percent"].iloc[0])
        metric = {"exploration": "exploration_rate", "return": "return_rate"}.get(claim["metric"], claim["metric"])
        a = _lookup(rows, claim["a"], metric)
        if claim["kind"] == "gap":
            b = _lookup(rows, claim["b"], metric)
            per = {}
            for n in sorted(set(a) & set(b)):
                (va, la, ua), (vb, lb, ub) = a[n], b[n]
                d = va - vb
                per[n] = (d, d - math.hypot(va - la, ub - vb), d + math.hypot(ua - va, vb - lb), vb)
            unit = "points"
            paper_text = f"{labels[claim['a']]} - {labels[claim['b']]} {rel} {bound:g} points"
            needed = [claim["a"], claim["b"]]
        else:
            per = {n: (v, lo, hi, None) for n, (v, lo, hi) in sorted(a.items())}
            unit = "%"
            paper_text = f"{labels[claim['a']]} {rel} {bound:g} %"
            needed = [claim["a"]]
        expected = sorted(experiment.uavs)
        measured = sorted(per)
        if not per or measured != expected:
            verdict, worst = "not measured", None
            if per:
                needed = [f"every UAV count {expected}; measured only {measured}"]
        else:
            verdicts = [_verdict(rel, bound, lo, hi) for (_, lo, hi, _) in per.values()]
            verdict = ("does not hold" if "does not hold" in verdicts else
                       "inconclusive" if "inconclusive" in verdicts else "holds")
            pick = max if rel in ("<", "<=") else min
            wn = pick(per, key=lambda n: (per[n][0], -n if pick is max else n))
            worst = (wn, *per[wn][:3])
        out.append({"id": claim.get("id", ""), "text": claim.get("text", ""), "kind": claim["kind"],
                    "metric": metric, "a": claim["a"], "b": claim.get("b"), "relation": rel, "bound": bound,
                    "unit": unit, "paper_text": paper_text, "per_uavs": per, "worst": worst, "verdict": verdict,
                    "needs": needed})
    return out


# ------------------------------------------------------------------------------------------------
# Markdown


def _p(v) -> str:
    return f"{v:.2f}"


def _signed(v) -> str:
    return f"{v:+.2f}"


def _budget_text(record: dict) -> str:
    parts = []
    if record.get("preset"):
        parts.append(f"preset `{record['preset']}`")
    if record.get("budget") is not None:
        try:
            parts.append(f"budget {int(record['budget']):,d} gradient steps")
        except (TypeError, ValueError):
            parts.append(f"budget {record['budget']}")
    else:
        parts.append("budget unknown (no run.json next to the checkpoint)")
    if record.get("gradient_steps") is not None:
        try:
            parts.append(f"{int(record['gradient_steps']):,d} gradient steps done")
        except (TypeError, ValueError):
            pass
    if record.get("wall_s") is not None:
        parts.append(f"{float(record['wall_s']):,.0f} s of training wall-clock")
    if not record.get("preset"):
        parts.insert(0, "preset unknown")
    text = ", ".join(parts)
    if record.get("from_checkpoint"):
        text += f" ({' and '.join(record['from_checkpoint'])} as the checkpoint states)"
    return text


def _entry_line(entry: Entry, info: dict) -> str:
    what = f"`{entry.policy}`"
    if entry.variant:
        what += f", variant `{entry.variant}`"
    what += f", penalty `{entry.penalty}`, difficulty [{entry.difficulty_text}]"
    if entry.is_transfer:
        what += f", trained at [{entry.training_difficulty[0]},{entry.training_difficulty[1]}]"
    head = f"- **{entry.label}** ({what}): "
    status = info["status"]
    n_text = ""
    if info["episodes"]:
        n_text = f"; N = {', '.join(map(str, info['episodes']))} episodes per UAV count"
    note = f". {entry.note}" if entry.note else ""
    if status != OK:
        return head + f"**{status}**: {info['detail']}" + note
    if entry.is_baseline:
        return head + "baseline (no training)" + n_text
    sha = info["sha256"]
    return (head + f"checkpoint `{entry.checkpoint}` (sha256 `{sha[:12]}`), {_budget_text(info['record'])}"
            + n_text + note)


def _metric_table(experiment: Experiment, rows, info, metric: str) -> list[str]:
    uavs = sorted({r["uavs"] for r in rows})
    lines = [f"| {METRIC_TITLES[metric]} (%) | N | " + " | ".join(f"{n} UAVs" for n in uavs) + " |",
             "|---|---|" + "---|" * len(uavs)]
    for entry in experiment.entries:
        cells = {r["uavs"]: r for r in rows if r["entry"] == entry.name and r["metric"] == metric}
        st = info[entry.name]["status"]
        ns = sorted({int(c["n"]) for c in cells.values() if c["n"] is not None})
        ours = []
        for n in uavs:
            c = cells.get(n)
            if c is None or c["value"] is None:
                ours.append(st if st != OK else NOT_EVALUATED)
            else:
                ours.append(f"{_p(c['value'])} [{_p(c['ci_lo'])}, {_p(c['ci_hi'])}]")
        lines.append(f"| {entry.label} | {', '.join(map(str, ns)) or '-'} | " + " | ".join(ours) + " |")
        if any(c["paper_value"] is not None for c in cells.values()):
            paper, diff = [], []
            for n in uavs:
                c = cells.get(n)
                pv = c["paper_value"] if c else None
                paper.append(_p(pv) if pv is not None else "-")
                diff.append(_signed(c["diff_points"]) if c and c["diff_points"] is not None else "-")
            n_paper = str(experiment.paper_episodes) if experiment.paper_episodes else "-"
            lines.append(f"| &nbsp;&nbsp;paper | {n_paper} | " + " | ".join(paper) + " |")
            lines.append("| &nbsp;&nbsp;ours - paper (points) | | " + " | ".join(diff) + " |")
    return lines


def _claim_lines(claims: list[dict]) -> list[str]:
    if not claims:
        return []
    lines = ["## The paper's text claims", ""]
    for c in claims:
        unit = " points" if c["unit"] == "points" else " %"
        if c["worst"] is None:
            ours = "not measured (needs numbers for " + ", ".join(c["needs"]) + ")"
        else:
            n, v, lo, hi = c["worst"]
            which = "max" if c["relation"] in ("<", "<=") else "min"
            ours = f"{_p(v)}{unit} [{_p(lo)}, {_p(hi)}] ({which} over UAV counts, at {n} UAVs)"
        lines.append(f"- paper: {c['paper_text']} ({c['text']}); ours: {ours} -> **{c['verdict']}**")
        if c["per_uavs"]:
            per = "; ".join(f"{n}: {_p(v)} [{_p(lo)}, {_p(hi)}]" for n, (v, lo, hi, _) in c["per_uavs"].items())
            lines.append(f"  - per UAV count ({'difference, points' if c['unit'] == 'points' else '%'}): {per}")
    lines += ["", "Verdicts: *holds* = the 95 % interval of every UAV count is on the claimed side of the bound; "
                  "*does not hold* = the interval of some UAV count is entirely on the other side; *inconclusive* "
                  "otherwise. Intervals of differences: MOVER from the two cells' intervals (ignores that both "
                  "cells use the same episodes, so it is conservative).", ""]
    return lines


def markdown(experiment: Experiment, rows, info, claims) -> str:
    lines = [f"# {experiment.title}", "",
             f"Regenerated by `python -m paper_figures report {experiment.name}` from "
             f"`results/{experiment.name}/episodes/*.csv` (paper: {experiment.source}). Rates in percent; ours = "
             "value [95 % interval]: exploration = mean over episodes (percentile bootstrap), return = returned / "
             "launched pooled over the episodes (Wilson). N = episodes per UAV count. "
             "Episode i of the seed is the same map, team and energies for every row. ours - paper is in "
             "percentage points.", "",
             "**Cells** (training preset and budget per checkpoint):", ""]
    lines += [_entry_line(e, info[e.name]) for e in experiment.entries]
    lines.append("")
    for metric in experiment.metrics:
        lines += [f"## {METRIC_TITLES[metric]}", ""]
        lines += _metric_table(experiment, rows, info, metric)
        lines.append("")
    lines += _claim_lines(claims)
    return "\n".join(lines).rstrip("\n") + "\n"


# ------------------------------------------------------------------------------------------------
# Stage 2 entry point


def report(experiment: Experiment, results=DEFAULT_RESULTS, figures_dir=None, figures: bool = True) -> list[Path]:
    """Write summary.csv, <experiment>.md (and the figures) of one experiment; returns the paths written."""
    results = Path(results)
    reported = load_reported(results)
    rows, info = build_summary(experiment, results, reported)
    claims = claim_results(experiment, rows, reported)
    out_dir = results / experiment.name
    written = []
    summary_path = out_dir / "summary.csv"
    atomic_write_text(summary_path, summary_csv_text(rows))
    written.append(summary_path)
    md_path = out_dir / f"{experiment.name}.md"
    atomic_write_text(md_path, markdown(experiment, rows, info, claims))
    written.append(md_path)
    if figures:
        from .figures import draw
        written += draw(experiment, rows, info, claims, figures_dir)
    return written
