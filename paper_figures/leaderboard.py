"""The leaderboard: one row per policy, exploration / return at 2-6 UAVs in the paper world and the tight world.

Stage 2: it reads only files under results/ and rewrites the region of README.md between
`<!-- leaderboard:begin -->` and `<!-- leaderboard:end -->` (`python -m paper_figures leaderboard`;
`--check` exits 1 when the region differs from what the files say now, and a test runs it).

Where the numbers come from. `results/leaderboard/rows.json` lists the rows: an id, a label, a kind
(bound, classical, learned, hybrid, added, reference: the order of the table) and the arguments of
`python -m benchmark evaluate` that make the row. A row's cells in a world are read from one
per-episode CSV, exactly what `python -m benchmark evaluate ... --out` writes:

* the file its `sources` names for that world, where the same episodes were already evaluated and
  committed (Table 2's and Fig. 3's `episodes/*.csv`, `results/tight/`), never copied;
* else `results/leaderboard/<world>/<id>.csv`.

A CSV in `results/leaderboard/<world>/` that no row names is a row of its own (kind `added`, labelled
with its file name), so one evaluate command adds a row. A (row, world) without a file shows "–" and
the command that fills it (`--commands` prints them; `make leaderboard` runs them, then this).

Every file is checked against the protocol of rows.json (world, seed, penalty, difficulty, episodes
0..N-1 at each UAV count), its policy and action selection against the row's, and the checkpoint hash it
recorded against the checkpoint file now; a file that fails is an error, never a silent cell.
Exploration: mean of the per-episode exploration rate; return: returned / launched pooled over the
episodes (as `benchmark.evaluate.summarize`), both in percent.
"""
from __future__ import annotations

import csv
import functools
import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path

from benchmark.env import WORLD_PRESETS

from .experiments import file_sha256
from .readme import markers

__all__ = ["BEGIN", "END", "KINDS", "Row", "load_rows", "cells", "render", "missing_commands", "update"]

BEGIN, END = markers("leaderboard")
MANIFEST = Path("leaderboard") / "rows.json"
FOLDER = Path("leaderboard")
#: kind -> what the table's "kind" column says; the table lists the kinds in this order.
KINDS = {
    "bound": "upper bound: knows the true map",
    "classical": "classical",
    "learned": "learned",
    "hybrid": "hybrid: learned explorer + return rule",
    "added": "added",
    "reference": "reference",
}


class LeaderboardError(ValueError):
    """A leaderboard input that cannot be read or does not hold what its row says."""


@dataclass(frozen=True)
class Row:
    id: str
    label: str
    kind: str
    evaluate: tuple[str, ...] = ()
    sources: dict = field(default_factory=dict)  # world -> path relative to the results folder

    def option(self, flag: str) -> str | None:
        args = list(self.evaluate)
        return args[args.index(flag) + 1] if flag in args and args.index(flag) + 1 < len(args) else None


@dataclass(frozen=True)
class Protocol:
    episodes: int
    seed: int
    uavs: tuple[int, ...]
    worlds: tuple[str, ...]
    penalty: str
    difficulty: str


def _manifest(results: Path) -> dict:
    path = results / MANIFEST
    try:
        return json.loads(path.read_text())
    except OSError as err:
        raise LeaderboardError(f"cannot read {path}: {err.strerror or err}") from None
    except ValueError as err:
        raise LeaderboardError(f"{path} is not JSON: {err}") from None


def protocol(results: str | Path) -> Protocol:
    m = _manifest(Path(results))
    try:
        p = Protocol(int(m["episodes"]), int(m["seed"]), tuple(int(u) for u in m["uavs"]), tuple(m["worlds"]),
                     str(m["penalty"]), str(m["difficulty"]))
    except (KeyError, TypeError, ValueError) as err:
        raise LeaderboardError(f"{Path(results) / MANIFEST}: episodes, seed, uavs, worlds, penalty and difficulty "
                               f"are needed ({type(err).__name__}: {err})") from None
    unknown = [w for w in p.worlds if w not in WORLD_PRESETS]
    if unknown:
        raise LeaderboardError(f"{Path(results) / MANIFEST}: unknown world(s) {', '.join(unknown)}")
    return p


def load_rows(results: str | Path) -> list[Row]:
    """The rows of rows.json, then one `added` row per CSV of leaderboard/<world>/ that no row names; in
    table order (kind, then rows.json's order, added rows by id)."""
    results = Path(results)
    m = _manifest(results)
    rows = []
    for r in m.get("rows", []):
        if not isinstance(r, dict) or not r.get("id") or r.get("kind") not in KINDS:
            raise LeaderboardError(f"{results / MANIFEST}: row {r!r} needs an id and a kind, one of {', '.join(KINDS)}")
        rows.append(Row(str(r["id"]), str(r.get("label") or r["id"]), r["kind"], tuple(map(str, r.get("evaluate", ()))),
                        dict(r.get("sources", {}))))
    ids = [r.id for r in rows]
    if len(set(ids)) != len(ids):
        raise LeaderboardError(f"{results / MANIFEST}: a row id appears twice")
    added = sorted({f.stem for w in protocol(results).worlds for f in (results / FOLDER / w).glob("*.csv")
                    if not f.stem.endswith("_summary")} - set(ids))
    rows += [Row(a, f"`{a}`", "added") for a in added]
    order = list(KINDS)
    return sorted(rows, key=lambda r: (order.index(r.kind), r.id if r.kind == "added" else "",
                                       ids.index(r.id) if r.id in ids else 0))


def source(results: Path, row: Row, world: str) -> Path:
    """The per-episode CSV that holds (row, world), whether or not it exists."""
    own = results / FOLDER / world / f"{row.id}.csv"
    named = row.sources.get(world)
    if named is None:
        return own
    if own.is_file():
        raise LeaderboardError(f"{own} and {results / named} both evaluate row {row.id!r} in the {world} world: "
                               f"keep one (rows.json names the second)")
    return results / named


def _checkpoint_file(results: Path, text: str) -> Path:
    p = Path(text)
    return results.joinpath(*p.parts[1:]) if p.parts and p.parts[0] == "results" else p


def _sha256(path: Path) -> str:
    stat = path.stat()
    return _sha256_of(str(path.resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=32)
def _sha256_of(path: str, size: int, mtime_ns: int) -> str:  # size and mtime: a replaced file is hashed again
    return file_sha256(path)


def cells(results: str | Path, row: Row, world: str, proto: Protocol | None = None) -> dict[int, tuple[float, float]]:
    """{uavs: (exploration %, return %)} of one row in one world ({} when its CSV does not exist).
    Raises LeaderboardError when the CSV is not an evaluation of the protocol's episodes by the row's policy."""
    results = Path(results)
    proto = proto or protocol(results)
    path = source(results, row, world)
    if not path.is_file():
        if world in row.sources:
            raise LeaderboardError(f"row {row.id!r}: {path} (its {world} source in rows.json) does not exist")
        return {}
    with path.open(newline="") as f:
        episodes = list(csv.DictReader(f))
    expect = {"world": world, "seed": str(proto.seed), "penalty": proto.penalty, "difficulty": proto.difficulty}
    policy, selection, ckpt = row.option("--policy"), row.option("--action-selection"), row.option("--checkpoint")
    if policy:
        expect["policy"] = policy
    if selection:
        expect["action_selection"] = selection
    if ckpt and _checkpoint_file(results, ckpt).is_file():
        expect["checkpoint_sha256"] = _sha256(_checkpoint_file(results, ckpt))
    by_uavs: dict[int, list[dict]] = {}
    for e in episodes:
        for column, value in expect.items():
            if e.get(column) != value:
                what = "the checkpoint file's hash" if column == "checkpoint_sha256" else repr(value)
                raise LeaderboardError(f"{path}: {column} is {e.get(column)!r}, the leaderboard's row {row.id!r} "
                                       f"needs {what}; evaluate it again (`make leaderboard` for results/leaderboard/, "
                                       f"the experiment's make target for another source)")
        by_uavs.setdefault(int(e["uavs"]), []).append(e)
    out = {}
    for n, part in sorted(by_uavs.items()):
        if sorted(int(e["episode"]) for e in part) != list(range(proto.episodes)):
            raise LeaderboardError(f"{path}: {len(part)} episodes at {n} UAVs; the leaderboard takes episodes "
                                   f"0..{proto.episodes - 1} of seed {proto.seed} (--episodes {proto.episodes})")
        if n in proto.uavs:
            explored = sum(float(e["exploration_rate"]) for e in part) / len(part)
            launched = sum(int(e["launched"]) for e in part)
            returned = sum(int(e["returned"]) for e in part)
            out[n] = (100 * explored, 100 * returned / launched if launched else float("nan"))
    return out


def command(row: Row, world: str, proto: Protocol, results: str | Path = "results", python: str = "python",
            force: bool = False) -> str:
    """The `python -m benchmark evaluate` command that writes leaderboard/<world>/<id>.csv."""
    args = [python, "-m", "benchmark", "evaluate", *row.evaluate, "--world", world,
            "--uavs", *map(str, proto.uavs), "--episodes", str(proto.episodes), "--seed", str(proto.seed)]
    if proto.penalty != "shortest_path":
        args += ["--penalty", proto.penalty]
    if proto.difficulty != "1,1":
        args += ["--difficulty", *proto.difficulty.split(",")]
    args += ["--out", str(Path(results) / FOLDER / world / f"{row.id}.csv")] + (["--force"] if force else [])
    return shlex.join(args)


def _table(results: Path) -> tuple[list[Row], Protocol, dict, list[tuple[Row, str, list[int]]]]:
    proto = protocol(results)
    rows = load_rows(results)
    values, gaps = {}, []
    for row in rows:
        for world in proto.worlds:
            got = cells(results, row, world, proto)
            values[row.id, world] = got
            lacking = [n for n in proto.uavs if n not in got]
            if lacking:
                gaps.append((row, world, lacking))
    return rows, proto, values, gaps


def missing_commands(results: str | Path = "results", python: str = "python") -> list[str]:
    """One evaluate command per (row, world) with a missing cell: what `make leaderboard` runs."""
    results = Path(results)
    _, proto, values, gaps = _table(results)
    return [command(row, world, proto, results, python, force=bool(values[row.id, world]))
            for row, world, _ in gaps if row.evaluate]


def _energy(world: str) -> str:
    lo, hi = WORLD_PRESETS[world].energy_range
    return f"{lo}–{hi}"


def _cell(v: tuple[float, float] | None) -> str:
    return "–" if v is None else f"{v[0]:.1f} / {v[1]:.1f}"


def _notes(rows: list[Row]) -> str:
    """What the rows need said: the checkpoints they act with, the bound, the hybrids."""
    out = []
    checkpoints = sorted({c for r in rows if (c := r.option("--checkpoint"))})
    if checkpoints:
        out.append(f"The learned rows and the hybrids act with {', '.join(f'`{c}`' for c in checkpoints)}, greedily "
                   "or with the action selection their label names (Eq. 28: the soft-max at β = 0.1)")
    if any(r.kind == "bound" for r in rows):
        out.append("an upper bound reads the true map from the start: not a competitor, it shows how much of a gap "
                   "is due to not knowing the map")
    if any(r.kind == "hybrid" for r in rows):
        out.append("a hybrid runs a learned explorer with a hand-written return rule and is not RTN-Explorer")
    return f" {'; '.join(out)}." if out else ""


def render(results: str | Path = "results") -> str:
    """The text between the README's markers (without them) for the files now under `results`."""
    results = Path(results)
    rows, proto, values, gaps = _table(results)
    uavs = proto.uavs
    head = ["policy", "kind"] + [f"{w} {n}" for w in proto.worlds for n in uavs]
    lines = ["<!-- generated by `python -m paper_figures leaderboard` from results/ "
             "(rows: results/leaderboard/rows.json); edit those, not this table -->", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        kind = KINDS[row.kind]
        lines.append("| " + " | ".join([row.label, kind] + [_cell(values[row.id, w].get(n))
                                                          for w in proto.worlds for n in uavs]) + " |")
    size = WORLD_PRESETS[proto.worlds[0]].size
    worlds = "; ".join(
        f"**{w}** (`--world {w}`): " + (f"the paper's world, {size}×{size} cells, initial energy {_energy(w)} steps"
                                        if w == "paper" else f"the same with initial energy {_energy(w)}"
                                        + (", where the budget binds" if w == "tight" else ""))
        for w in proto.worlds)
    lines += ["", f"Each cell: exploration % / return % (the mean exploration rate and the pooled return rate) "
                  f"at {uavs[0]}–{uavs[-1]} UAVs, over {proto.episodes} episodes per UAV count of seed {proto.seed} "
                  f"(the test stream), difficulty [{proto.difficulty}], penalty `{proto.penalty}`, the same "
                  f"episodes for every row. {worlds}; energies are read on the same scale (÷ "
                  f"{WORLD_PRESETS[proto.worlds[0]].energy_norm:g}) in both." + _notes(rows)]
    if gaps:
        lines += ["", "– : not evaluated yet. `make leaderboard` evaluates every missing cell and rewrites this "
                      "table; the command of each (`python -m paper_figures leaderboard --commands` prints them):", ""]
        for row, world, lacking in gaps:
            have = values[row.id, world]
            what = "" if not have else f", UAVs {' '.join(map(str, lacking))}"
            if row.evaluate:
                fill = command(row, world, proto, "results", force=bool(have))
            else:  # an added row: its flags are its author's
                fill = command(Row(row.id, row.label, row.kind, ("FLAGS",)), world, proto, "results",
                               force=bool(have)).replace("FLAGS", "<its --policy ...>")
            lines.append(f"- {row.label} ({world}{what}): `{fill}`")
    return "\n".join(lines) + "\n"


def update(results: str | Path = "results", readme: str | Path | None = None,
           check: bool = False) -> tuple[Path, bool]:
    """Rewrite the leaderboard region of `readme` (default: the README.md beside the results folder), or with
    `check` only compare. Returns (path, whether it was current)."""
    from .readme import ReadmeError, default_readme, update_region
    path = Path(readme) if readme is not None else default_readme(results)
    try:
        return update_region(path, "leaderboard", render(results), check)
    except ReadmeError as err:
        raise LeaderboardError(str(err)) from None
