"""`results/README.md`, generated from the files under `results/` so that it cannot drift.

For every published agent (a folder holding `agent.pt` and its run record `run.json`): the preset,
variant, penalty and difficulty it was trained with, the gradient steps of the published checkpoint
and the training wall-clock to it (`published.json`'s step, else the last row of `metrics.csv`), the
commits that trained it (`git.json` and each resume's), the numeric path and the CPU flags where the
run recorded them. Then the bench files with the machine each describes. `python -m paper_figures
results-index` writes it; `--check` exits 1 when the committed file differs from what the files say
now (a test runs it).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

__all__ = ["published_agents", "bench_files", "render", "write", "FOLDERS"]

#: The folders of results/ and what each holds, in the order the index lists them.
FOLDERS = {
    "paper": "`reported.csv`: every number the paper reports (the tables' \"paper\" columns read it).",
    "table2": "Table 2: per-episode CSVs of every entry, `summary.csv`, `table2.md` (`make table2`).",
    "fig3": "Fig. 3: per-episode CSVs, `summary.csv`, `fig3.md` (`make fig3`).",
    "fig4": "Fig. 4: the four landing-failure penalties (`make fig4`).",
    "fig5": "Fig. 5: training and evaluation difficulties (`make fig5`).",
    "energy": "The energy-budget sweep (`make fig-energy`, spec `sweep.json`): per-episode CSVs, `energy_sweep.csv`.",
    "tight": "The baselines in the `tight` world (energy 150-200): `python -m benchmark evaluate --world tight`.",
    "leaderboard": "The README's leaderboard: `rows.json` (its rows and the committed evaluations they read) and "
                   "`<world>/<row>.csv`, what `python -m benchmark evaluate --out` writes (`make leaderboard`).",
    "checkpoints": "The published agents the tables evaluate (listed below), each with its run record.",
    "runs": "Training state kept to continue a run (`python -m benchmark train --resume`).",
    "cpu_anneal": "The headline: RTN-Explorer with the `cpu_anneal` recipe, three training seeds through the sweep "
                  "(`make headline`): the sweep's tables, per-episode CSV and the greedy failure analysis per seed.",
    "headline": "The headline agents as an experiment of the registry (`make headline`): the sweep's evaluations as "
                "per-episode CSVs beside the baselines, `summary.csv`, `headline.md`; the CI thresholds guard them.",
    "cpu_anneal_scratch": "The same recipe with every training seed trained from the first gradient step "
                          "(`make headline HEADLINE_FROM=scratch`): the sweep's tables, per-episode CSV and the "
                          "greedy failure analysis per seed.",
    "headline_scratch": "The seeds trained from scratch as an experiment of the registry (`make headline "
                        "HEADLINE_FROM=scratch`), beside the baselines.",
    "cpu_al_scratch": "The `cpu_al` preset trained from scratch, three training seeds through the sweep (`make "
                      "headline HEADLINE_PRESET=cpu_al HEADLINE_FROM=scratch`): the sweep's tables, per-episode CSV "
                      "and the greedy failure analysis per seed.",
    "headline_cpu_al": "The `cpu_al` seeds as an experiment of the registry (`make headline HEADLINE_PRESET=cpu_al "
                       "HEADLINE_FROM=scratch`), beside the baselines; the CI thresholds guard them.",
    "recipe": "The recipe experiments on the greedy policy's loops (`recipe.md`, `README.md`).",
    "recipe_probe": "Older probes of the behaviour temperature and gamma (`README.md`).",
    "kernel_paths": "The learned entries evaluated on the other kernel path (bf16 native, or the portable fp32 "
                    "path), for comparison and for the CI thresholds.",
    "bf16_check": "bf16 against fp32 training of the same recipe (`README.md`).",
    "bench": "Speed measurements (`python -m benchmark bench --json`), named bench-<date>-<commit>.",
    "thresholds.csv": "CI thresholds (`make check-thresholds`), derived from the tables above.",
    "experiments.json": "The registry of the paper's experiments: entries, checkpoints, training arguments.",
}


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _last_metrics_row(path: Path, up_to: int | None = None) -> dict:
    """The last row of a metrics.csv, or the last one at gradient step <= up_to; {} if none."""
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if up_to is None or int(float(r["grad_step"])) <= up_to]
    return rows[-1] if rows else {}


def _commits(run: Path, record: dict) -> list[str]:
    out = []
    first = _read_json(run / "git.json").get("commit")
    for c in [first] + [r.get("git", {}).get("commit") for r in record.get("resumes", [])]:
        if c and c[:7] not in out:
            out.append(c[:7])
    return out


def published_agents(results: Path) -> list[dict]:
    """One dict per folder under `results` that holds agent.pt and run.json, sorted by path."""
    rows = []
    for agent in sorted(results.rglob("agent.pt")):
        run = agent.parent
        record = _read_json(run / "run.json")
        if not record:
            continue
        train, env = record.get("train", {}), record.get("environment", {})
        published = _read_json(run / "published.json").get("grad_step")  # the run may go on past it
        last = _last_metrics_row(run / "metrics.csv", None if published is None else int(published))
        # one (precision, flags) per training segment: a resume records the machine of the steps before it
        segments = [r["environment_before"] for r in record.get("resumes", []) if r.get("environment_before")] + [env]
        seen = []
        for e in segments:
            flags = (e.get("kernels") or {}).get("cpu_flags")
            item = (e.get("precision") or train.get("precision", "?"), ", ".join(flags) if flags else "not recorded")
            if not seen or seen[-1] != item:  # consecutive segments on one machine are one
                seen.append(item)
        rows.append({
            "path": str(run.relative_to(results)),
            "preset": train.get("preset", "?"),
            "variant": train.get("variant", "?"),
            "penalty": train.get("penalty", "?"),
            "difficulty": train.get("difficulty", "?"),
            "seed": train.get("seed", "?"),
            "grad_steps": int(float(last["grad_step"])) if last.get("grad_step") else None,
            "wall_h": float(last["wall_s"]) / 3600 if last.get("wall_s") else None,
            "commits": _commits(run, record),
            "precision": " then ".join(p for p, _ in seen),
            "cpu": " then ".join(f for _, f in seen),
        })
    return rows


def bench_files(results: Path) -> list[dict]:
    """The bench JSON files under results/bench with the machine each names (where it does)."""
    out = []
    for f in sorted((results / "bench").glob("*.json")):
        d = _read_json(f)
        machine = d.get("machine") or {}
        cpu = machine.get("cpu") or d.get("cpu") or "not recorded"
        if isinstance(cpu, dict):
            cpu = cpu.get("model") or cpu.get("name") or json.dumps(cpu, sort_keys=True)
        out.append({"file": f.name, "cpu": str(cpu)})
    return out


def _fmt(v, spec: str = "") -> str:
    if v is None:
        return "–"
    return format(v, spec) if spec else str(v)


def render(results: str | Path = "results") -> str:
    """The text of results/README.md for the files now under `results`."""
    results = Path(results)
    lines = ["# results/", "",
             "Generated by `python -m paper_figures results-index` from the files below; do not edit by hand.", "",
             "## Folders", ""]
    for name, text in FOLDERS.items():
        if (results / name).exists():
            lines.append(f"- `{name}`: {text}")
    lines += ["", "## Published agents", "",
              "Each folder holds `agent.pt` (the policy export the tables evaluate) and its run record "
              "(`run.json`, `command.txt`, `metrics.csv`, `eval.csv`). Steps and wall-clock: the published "
              "checkpoint's row of `metrics.csv` (`published.json`, else its last row); commits: the trainer's, "
              "first run and every resume.", "",
              "| folder | preset | variant | penalty | difficulty | seed | gradient steps | wall-clock (h) "
              "| precision | CPU flags | commits |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in published_agents(results):
        steps = f"{r['grad_steps']:,}" if r["grad_steps"] is not None else "–"
        diff = r["difficulty"] if not isinstance(r["difficulty"], list) else f"[{r['difficulty'][0]},{r['difficulty'][1]}]"
        lines.append(f"| `{r['path']}` | {r['preset']} | {r['variant']} | {r['penalty']} | {diff} | {r['seed']} "
                     f"| {steps} | {_fmt(r['wall_h'], '.2f')} | {r['precision']} | {r['cpu']} "
                     f"| {' '.join(r['commits']) or '–'} |")
    benches = bench_files(results)
    if benches:
        lines += ["", "## Bench files", "", "| file | CPU |", "|---|---|"]
        lines += [f"| `{b['file']}` | {b['cpu']} |" for b in benches]
    return "\n".join(lines) + "\n"


def write(results: str | Path = "results", check: bool = False) -> tuple[Path, bool]:
    """Write results/README.md (or, with check, only compare). Returns (path, whether it was current)."""
    path = Path(results) / "README.md"
    text = render(results)
    current = path.is_file() and path.read_text() == text
    if not check and not current:
        path.write_text(text)
    return path, current
