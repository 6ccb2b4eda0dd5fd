"""Why UAVs fail to come home: every crashed UAV of seeded episodes, classified (any policy).

`Trajectories` is a recorder for `benchmark.evaluate.run_episodes`: it keeps every UAV's cell,
energy, shortest-path distance home and safety replacements at every step. `crash_records` turns
them into one row per crashed UAV:

* ``crash_x, crash_y``, ``distance_at_crash``: where it ran dry and how far from the landing zone;
* ``last_home_step``, ``energy_then``, ``distance_then``: the last step at which it could still get
  home and land (energy >= distance + 1: one unit per move and one for landing; docs/spec.md §4);
* ``loop_steps``, ``loop_cells``: its longest final stretch spent within at most `LOOP_CELLS`
  distinct cells (the steps before the crash), and how many cells that stretch covered;
* ``loop_period``: the smallest p <= `LOOP_CELLS` with which its last `LOOP_STEPS` cells repeat
  (2: back and forth between two cells), 0 if they do not repeat;
* ``loop_detour``: at that stretch's first cell, the shortest-path distance home minus the Manhattan
  distance to the nearest landing cell (0: obstacles did not lengthen its way home; -1: no stretch);
* ``safety_last``: safety-controller replacements of its actions in its last `LOOP_STEPS` steps;
* ``cause``: the first that applies of

  - ``blocked``: at least half of its last `LOOP_STEPS` actions were replaced by the safety controller;
  - ``loop``: it spent its last >= `LOOP_STEPS` steps within <= `LOOP_CELLS` cells and could still get
    home when that stretch began;
  - ``turned too late``: after its last chance it closed in on home on most steps (it was on its way);
  - ``other``.

`python -m benchmark diagnose failures` prints the table per action selection and UAV count and
draws one figure (what it found for the committed agent: docs/deviations.md §2).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["Trajectories", "crash_records", "classify", "detour", "analyse", "failure_table", "draw", "collate", "LOOP_STEPS",
           "LOOP_CELLS", "CAUSES"]

#: A loop: the last LOOP_STEPS or more steps of a crashed UAV within at most LOOP_CELLS distinct cells.
LOOP_STEPS = 30
LOOP_CELLS = 8
CAUSES = ("blocked", "loop", "turned too late", "other")


@dataclass
class Trajectories:
    """Recorder hooks for `run_episodes`: per (env, UAV) the lists of cells, energies, distances home and
    safety replacements, one entry per step the UAV was active (before the step), plus its end state."""

    cells: dict = field(default_factory=dict)       # (env, uav) -> [(x, y), ...]
    energy: dict = field(default_factory=dict)      # (env, uav) -> [energy, ...]
    distance: dict = field(default_factory=dict)    # (env, uav) -> [cells to the landing zone, ...]
    replaced: dict = field(default_factory=dict)    # (env, uav) -> [0/1 per step, ...]
    final: list = field(default_factory=list)       # (episode id, team size, crashed [U], position [U, 2], distance [M, M])

    def begin(self, state, envs):
        pass

    def step(self, prev, new, result, running):
        for e in running:
            for u in np.flatnonzero(prev.active[e]):
                x, y = (int(v) for v in prev.position[e, u])
                key = (int(prev.episode_id[e]), int(u))
                self.cells.setdefault(key, []).append((x, y))
                self.energy.setdefault(key, []).append(int(prev.energy[e, u]))
                self.distance.setdefault(key, []).append(int(prev.distance[e, y, x]))
                self.replaced.setdefault(key, []).append(int(result.replaced[e, u]))

    def end(self, final, envs, metrics):
        for e in envs:
            self.final.append((int(final.episode_id[e]), int(final.present[e].sum()), final.crashed[e].copy(),
                               final.position[e].copy(), final.distance[e]))

    def close(self):
        pass


def _final_stretch(cells: list[tuple[int, int]], max_cells: int) -> tuple[int, int]:
    """(length, distinct cells) of the longest final run of `cells` within at most max_cells cells."""
    seen: set = set()
    n = 0
    for c in reversed(cells):
        if c not in seen and len(seen) == max_cells:
            break
        seen.add(c)
        n += 1
    return n, len(seen)


def _period(cells: list[tuple[int, int]], window: int, max_period: int) -> int:
    """Smallest p in 1..max_period with cells[-k] == cells[-k - p] over the last `window` cells, else 0."""
    if len(cells) < window:
        return 0
    for p in range(1, min(max_period, window - 1) + 1):
        if all(cells[-k] == cells[-k - p] for k in range(1, window - p + 1)):
            return p
    return 0


def classify(cells, energy, distance, replaced) -> dict:
    """The failure record of one crashed UAV from its per-step lists (see the module docstring)."""
    margin = np.asarray(energy) - np.asarray(distance) - 1  # >= 0: it could still get home and land
    ok = np.flatnonzero((margin >= 0) & (np.asarray(distance) >= 0))
    last = int(ok[-1]) if ok.size else -1
    loop_steps, loop_cells = _final_stretch(cells, LOOP_CELLS)
    start = len(cells) - loop_steps
    recent = replaced[-LOOP_STEPS:]
    after = np.diff(np.asarray(distance[last:], dtype=np.int64)) if last >= 0 else np.array([])
    if len(recent) and sum(recent) >= len(recent) / 2:
        cause = "blocked"
    elif loop_steps >= LOOP_STEPS and 0 <= start < len(margin) and margin[start] >= 0:
        cause = "loop"
    elif after.size and (after < 0).mean() > 0.5:
        cause = "turned too late"
    else:
        cause = "other"
    return {"steps_flown": len(cells), "last_home_step": last,
            "energy_then": int(energy[last]) if last >= 0 else -1,
            "distance_then": int(distance[last]) if last >= 0 else -1,
            "loop_steps": int(loop_steps), "loop_cells": int(loop_cells),
            "loop_period": _period(list(cells), LOOP_STEPS, LOOP_CELLS),
            "loop_start_margin": int(margin[start]) if 0 <= start < len(margin) else -1,
            "safety_total": int(sum(replaced)), "safety_last": int(sum(recent)), "cause": cause}


def detour(cell: tuple[int, int], distance: np.ndarray) -> int:
    """Shortest-path cells home from `cell` (x, y) minus the Manhattan distance to the nearest landing
    cell (`distance` == 0), on the [M, M] distance field: how far obstacles lengthen the way; -1 unreachable."""
    x, y = cell
    if distance[y, x] < 0:
        return -1
    ly, lx = np.nonzero(distance == 0)
    return int(distance[y, x] - np.min(np.abs(lx - x) + np.abs(ly - y)))


def crash_records(traj: Trajectories) -> pd.DataFrame:
    """One row per crashed UAV of the recorded episodes (episode, uav, crash cell, `classify`'s fields,
    ``loop_detour``)."""
    rows = []
    for episode, uavs, crashed, position, dist in traj.final:
        for u in np.flatnonzero(crashed):
            key = (episode, int(u))
            x, y = (int(v) for v in position[u])
            rec = classify(traj.cells[key], traj.energy[key], traj.distance[key], traj.replaced[key])
            start = rec["steps_flown"] - rec["loop_steps"]
            rec["loop_detour"] = detour(traj.cells[key][start], dist) if rec["loop_steps"] else -1
            rows.append({"episode": episode, "uav": int(u), "uavs": uavs, "crash_x": x, "crash_y": y,
                         "distance_at_crash": int(dist[y, x]), **rec})
    cols = ["episode", "uav", "uavs", "crash_x", "crash_y", "distance_at_crash", "steps_flown", "last_home_step",
            "energy_then", "distance_then", "loop_steps", "loop_cells", "loop_period", "loop_start_margin",
            "loop_detour", "safety_total", "safety_last", "cause"]
    return pd.DataFrame(rows, columns=cols)


def analyse(policy, *, uavs, episodes: int, seed: int, spec=None, difficulty=None, world: str | None = None,
            penalty: str | None = None, batch_size: int = 256) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per-episode results of `benchmark.evaluate.evaluate`, crash records with their UAV count);
    spec, difficulty, world, penalty: the episodes, as `evaluate` takes them."""
    from .evaluate import evaluate

    frames = []
    results = []
    for n in uavs:
        traj = Trajectories()
        results.append(evaluate(policy, spec=spec, uavs=(n,), episodes=episodes, seed=seed, difficulty=difficulty,
                                world=world, penalty=penalty, batch_size=batch_size, recorder=traj, progress=False))
        frames.append(crash_records(traj))
    return pd.concat(results, ignore_index=True), pd.concat(frames, ignore_index=True)


def failure_table(episodes: pd.DataFrame, crashes: pd.DataFrame) -> pd.DataFrame:
    """Per (action selection, UAV count): exploration % and return % with 95 % intervals (bootstrap,
    Wilson), launched, crashed, each cause's count, loops as % of launched UAVs, how many loops went
    back and forth between two cells (`loop_period` 2), how many began where obstacles did not
    lengthen the way home (`loop_detour` 0), and the medians of a loop's length and of the
    energy margin home when it began."""
    from .evaluate import summarize

    rows = []
    for (sel, n), part in episodes.groupby(["action_selection", "uavs"], sort=False):
        c = crashes[(crashes["action_selection"] == sel) & (crashes["uavs"] == n)]
        loops = c[c["cause"] == "loop"]
        cell = summarize(part)  # the tables' intervals: bootstrap (exploration), Wilson (return)
        if len(cell) != 1:
            raise ValueError(f"episodes of {sel!r} at {n} UAVs mix policies or worlds: {len(cell)} table cells")
        cell = cell.iloc[0]
        launched = int(cell["launched"])
        rows.append({"action_selection": sel, "uavs": int(n), "episodes": len(part),
                     "exploration %": 100 * cell["exploration"], "exploration lo": 100 * cell["exploration_lo"],
                     "exploration hi": 100 * cell["exploration_hi"], "return %": 100 * cell["return_rate"],
                     "return lo": 100 * cell["return_lo"], "return hi": 100 * cell["return_hi"],
                     "launched": launched, "crashed": len(c),
                     **{cause: int((c["cause"] == cause).sum()) for cause in CAUSES},
                     "loop % of UAVs": 100 * len(loops) / max(launched, 1),
                     "loops between 2 cells": int((loops["loop_period"] == 2).sum()),
                     "loops with no detour home": int((loops["loop_detour"] == 0).sum()),
                     "median loop steps": float(loops["loop_steps"].median()) if len(loops) else float("nan"),
                     "median margin at loop start": float(loops["loop_start_margin"].median()) if len(loops)
                     else float("nan")})
    return pd.DataFrame(rows)


def draw(table: pd.DataFrame, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [f"{r['action_selection']}\n{r['uavs']} UAVs" for _, r in table.iterrows()]
    bottom = np.zeros(len(table))
    for cause, colour in zip(CAUSES, ("tab:orange", "tab:red", "tab:blue", "tab:gray")):
        share = 100 * table[cause].to_numpy() / np.maximum(table["launched"].to_numpy(), 1)
        ax.bar(labels, share, bottom=bottom, label=cause, color=colour)
        bottom += share
    ax.set_ylabel("crashed UAVs, % of launched")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def collate(root) -> Path:
    """`root/recipe.md` from every `root/<candidate>/failures/table.csv` (and `change.txt`, and the run
    record's `metrics.csv`: `<candidate>/run/`, or the folder `run_record.txt` names, relative to the
    working directory): a summary (return, exploration and loops per candidate and action selection),
    then one row per candidate and action selection with its change and intervals. Steps and
    wall-clock are the published checkpoint's (`published.json`, else the last metrics row); the
    wall-clock is the run's whole training (a continued run includes its source's)."""
    root = Path(root)
    lines = [f"# Recipe candidates: validation episodes, greedy and Eq. 28", "",
             f"Generated by `python -m benchmark diagnose collate {root}` from `<candidate>/failures/table.csv` "
             "(each written by `python -m benchmark diagnose failures`, its command in `table.md`). Cells: "
             "exploration % / return % [95 % interval of the return]; loops: UAVs that crashed circling (>= "
             f"{LOOP_STEPS} steps within <= {LOOP_CELLS} cells with the energy to get home), % of launched.", ""]
    header, summary = None, []
    for table in sorted(root.glob("*/failures/table.csv")):
        cand = table.parent.parent
        t = pd.read_csv(table, keep_default_na=False)
        change = (cand / "change.txt").read_text().strip() if (cand / "change.txt").is_file() else ""
        steps = wall = ""
        run = cand / "run"  # its run record, or the published folder that `run_record.txt` names
        if (cand / "run_record.txt").is_file():
            run = Path((cand / "run_record.txt").read_text().strip())
        if (run / "metrics.csv").is_file():
            m = pd.read_csv(run / "metrics.csv")
            if (run / "published.json").is_file():  # the run record may go on past the published checkpoint
                m = m[m["grad_step"] <= json.loads((run / "published.json").read_text())["grad_step"]]
            steps, wall = f"{int(m['grad_step'].iloc[-1]):,}", f"{float(m['wall_s'].iloc[-1]) / 3600:.2f} h"
        counts = sorted(set(t["uavs"]))
        if header is None:
            header = counts
            lines += ["| candidate | change | gradient steps | training wall-clock | action selection | "
                      + " | ".join(f"{n} UAVs" for n in counts) + " | loops |",
                      "|---|---|---|---|---|" + "---|" * len(counts) + "---|"]
        for sel, part in t.groupby("action_selection", sort=False):
            by_n = {int(r["uavs"]): r for _, r in part.iterrows()}
            cells = [f"{by_n[n]['exploration %']:.1f} / {by_n[n]['return %']:.1f} [{by_n[n]['return lo']:.1f}, "
                     f"{by_n[n]['return hi']:.1f}]" if n in by_n else "-" for n in header]
            loops = 100 * part["loop"].sum() / max(part["launched"].sum(), 1)
            lines.append(f"| {cand.name} | {change} | {steps} | {wall} | {sel or '-'} | " + " | ".join(cells)
                         + f" | {loops:.1f} % |")
            summary.append(f"| {cand.name} | {steps} | {sel or '-'} | "
                           + " / ".join(f"{by_n[n]['return %']:.1f}" if n in by_n else "-" for n in header) + " | "
                           + " / ".join(f"{by_n[n]['exploration %']:.1f}" if n in by_n else "-" for n in header)
                           + f" | {loops:.1f} % |")
    if header is not None:
        counts = " / ".join(str(n) for n in header)
        lines[4:4] = ["## Summary", "",
                      f"| candidate | gradient steps | action selection | return % at {counts} UAVs | "
                      f"exploration % at {counts} UAVs | loops |", "|---|---|---|---|---|---|", *summary,
                      "", "## Every row, with its change and the return's 95 % interval", ""]
    out = root / "recipe.md"
    out.write_text("\n".join(lines) + "\n")
    return out
