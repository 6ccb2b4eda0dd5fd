"""The experiment registry (results/experiments.json) and stage 1: per-episode evaluation of every entry.

An experiment (table2, fig3, fig4, fig5) is a list of entries; an entry is one policy (an RTN
checkpoint, half-energy return around one, or a baseline) at one penalty and difficulty, evaluated for
every UAV count of the experiment on the same seeded episodes (`benchmark.evaluate.evaluate`).

Stage 1 writes, under the results folder (default ./results, `--results DIR`):

    <experiment>/episodes/<entry>.csv        per-episode table (benchmark.evaluate.COLUMNS)
    <experiment>/episodes/<entry>.meta.json  what was evaluated (policy, checkpoint + sha256, seed, ...)
    <experiment>/missing.json                entries that could not be evaluated (no checkpoint yet)
    <experiment>/recordings/<entry>_uavs<n>.mcap   with --record

An RTN entry whose checkpoint file does not exist is skipped and listed in missing.json ("not trained
yet"); one whose checkpoint holds another agent (variant, training penalty or difficulty differ from
the registry's) is listed as "wrong checkpoint". Neither is ever replaced by anything else.

An evaluation identical to one already on disk (`evaluation_key`: same policy, expected variant,
checkpoint bytes, penalty, difficulty, world, seed, episode count and UAV counts; e.g. the frontier
baseline of table2 and fig3, or table2's RTN-Explorer and fig3's) is copied instead of recomputed, and
an entry whose own table already has its key is kept -- with --reuse only (`make table2 REUSE=1`: re-render
the saved tables). By default every entry is evaluated afresh (the tables on disk may come from another
machine's kernels), and only an evaluation identical to one this process made is copied.

An experiment with a `sweep` (e.g. the headline: `make headline` trains and evaluates its agents with
`python -m benchmark sweep`) takes its learned entries' tables from that sweep's episodes.csv
(`sweep_table`): the rows the sweep evaluated for the entry's checkpoint (same bytes), action selection,
seed, episodes and UAV counts, so the sweep's evaluation is tabulated, reported and guarded by the
thresholds like every other stage-1 table instead of being evaluated a second time.
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from benchmark.env.config import DEFAULT_WORLD, WORLD_PRESETS, EpisodeSpec

REPO = Path(__file__).resolve().parents[1]
DEFAULT_RESULTS = Path("results")
REGISTRY_NAME = "experiments.json"
BASELINES = ("frontier", "random")
CHECKPOINT_POLICIES = ("rtn", "half_energy_return")
METRICS = ("exploration_rate", "return_rate")
"""Metric names of summary.csv / thresholds.csv (the names of results/paper/reported.csv)."""
METRIC_ALIASES = {"exploration": "exploration_rate", "return": "return_rate",
                  "exploration_rate": "exploration_rate", "return_rate": "return_rate"}


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# Paths


def resolve(path: str | os.PathLike, results: str | os.PathLike) -> Path:
    """A registry path: `results/...` is taken relative to the results folder, anything else as given."""
    text = str(path).replace("\\", "/")
    if text == "results" or text.startswith("results/"):
        return Path(results) / text[len("results/"):] if text != "results" else Path(results)
    return Path(path)


def registry_path(results=DEFAULT_RESULTS, explicit=None) -> Path:
    """--registry, else <results>/experiments.json, else the repository's results/experiments.json."""
    if explicit is not None:
        return Path(explicit)
    own = Path(results) / REGISTRY_NAME
    return own if own.is_file() else REPO / "results" / REGISTRY_NAME


def reported_path(results=DEFAULT_RESULTS) -> Path:
    """<results>/paper/reported.csv, else the repository's copy (the paper's numbers)."""
    own = Path(results) / "paper" / "reported.csv"
    return own if own.is_file() else REPO / "results" / "paper" / "reported.csv"


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    os.close(fd)
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def dumps(obj) -> str:
    """Canonical JSON text (sorted keys, 2-space indent, trailing newline)."""
    return json.dumps(obj, indent=2, sort_keys=True) + "\n"


# ------------------------------------------------------------------------------------------------
# Registry


@dataclass(frozen=True)
class Entry:
    experiment: str
    name: str
    label: str
    policy: str
    penalty: str
    difficulty: tuple[int, int]
    variant: str = ""
    inner: str | None = None
    checkpoint: str | None = None
    paper: str | None = None
    train: dict | None = None
    train_target: str | None = None
    note: str | None = None  # shown under the entry's line in the table (e.g. how its budget was chosen)
    trained_difficulty: tuple[int, int] | None = None  # the checkpoint's training difficulty, if not `difficulty`
    trained_world: str = DEFAULT_WORLD  # the world preset the checkpoint was trained in (evaluated in the experiment's)
    action_selection: str = ""  # a learned entry's (benchmark.policy.ActionSelection text); "" for a baseline
    agent_label: str = ""  # the label without the action selection (the paper's name of the agent)

    @property
    def is_baseline(self) -> bool:
        return self.policy in BASELINES

    @property
    def needs_checkpoint(self) -> bool:
        return self.policy == "rtn" or (self.policy == "half_energy_return" and (self.inner or "rtn") == "rtn")

    @property
    def difficulty_text(self) -> str:
        return f"{self.difficulty[0]},{self.difficulty[1]}"

    @property
    def training_difficulty(self) -> tuple[int, int]:
        """The difficulty the entry's checkpoint was trained at (evaluated at `difficulty`)."""
        return self.trained_difficulty or self.difficulty

    @property
    def is_transfer(self) -> bool:
        """An agent evaluated at another difficulty than it was trained at."""
        return self.training_difficulty != self.difficulty

    def episode(self, world: str) -> EpisodeSpec:
        """The entry's episodes in the experiment's `world`: its penalty and difficulty."""
        return EpisodeSpec(world, self.penalty, self.difficulty)

    def checkpoint_path(self, results) -> Path | None:
        return resolve(self.checkpoint, results) if self.checkpoint else None

    def train_hint(self) -> str:
        return f"make {self.train_target}" if self.train_target else "the trainer (python -m benchmark train)"


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    source: str
    metrics: tuple[str, ...]
    entries: tuple[Entry, ...]
    claims: tuple[dict, ...] = ()
    uavs: tuple[int, ...] = (2, 3, 4, 5, 6)
    world: str = DEFAULT_WORLD
    seed: int = 0
    episodes: int = 100
    figure: str = ""
    paper_episodes: int | None = None
    sweep: str = ""  # a sweep's episodes.csv (under results) holding the learned entries' evaluations
    paper_experiment: str = ""  # the experiment of paper/reported.csv the entries' `paper` keys name (default: this)
    like: str = ""  # the experiment whose entries, claims and figure style this one takes (in another world)

    def entry(self, name: str) -> Entry:
        for e in self.entries:
            if e.name == name:
                return e
        raise KeyError(f"experiment {self.name!r} has no entry {name!r}; entries: "
                       f"{', '.join(e.name for e in self.entries)}")

    def entry_names(self) -> list[str]:
        return [e.name for e in self.entries]


class RegistryError(ValueError):
    pass


def _entry(exp: str, raw: dict) -> Entry:
    from benchmark.env import PENALTIES
    from benchmark.env.config import check_difficulty
    from suite.registry import POLICY_NAMES
    where = f"experiment {exp!r} entry {raw.get('name')!r}"
    for key in ("name", "policy", "penalty", "difficulty"):
        if key not in raw:
            raise RegistryError(f"{where}: missing key {key!r}")
    name = str(raw["name"])
    if not name or any(c in name for c in "/\\ ") or name.startswith("."):
        raise RegistryError(f"{where}: the name must be usable as a file name")
    if raw["policy"] not in POLICY_NAMES:
        raise RegistryError(f"{where}: policy {raw['policy']!r}; allowed: {', '.join(POLICY_NAMES)}")
    if raw["penalty"] not in PENALTIES:
        raise RegistryError(f"{where}: penalty {raw['penalty']!r}; allowed: {', '.join(PENALTIES)}")
    try:
        difficulty = check_difficulty(raw["difficulty"])
        trained = check_difficulty(raw["trained_difficulty"]) if "trained_difficulty" in raw else None
    except ValueError as err:
        raise RegistryError(f"{where}: {err}") from None
    trained_world = str(raw.get("trained_world", DEFAULT_WORLD))
    if trained_world not in WORLD_PRESETS:
        raise RegistryError(f"{where}: trained_world {trained_world!r}; allowed: {', '.join(WORLD_PRESETS)}")
    entry = Entry(experiment=exp, name=name, label=str(raw.get("label", name)), policy=raw["policy"],
                  penalty=raw["penalty"], difficulty=difficulty, variant=str(raw.get("variant", "") or ""),
                  inner=raw.get("inner"), checkpoint=raw.get("checkpoint"), paper=raw.get("paper"),
                  train=raw.get("train"), train_target=raw.get("train_target"), note=raw.get("note"),
                  trained_difficulty=trained, trained_world=trained_world)
    if entry.needs_checkpoint and not entry.checkpoint:
        raise RegistryError(f"{where}: policy {entry.policy!r} needs a 'checkpoint' path")
    return entry


#: How each learned entry is evaluated unless the registry says otherwise: greedy (the first keeps
#: the entry's name) and the paper's Eq. 28 soft-max at beta = 0.1.
DEFAULT_ACTION_SELECTIONS = ("greedy", "softmax:0.1")


def selection_suffix(selection: str) -> str:
    """The entry-name suffix of a further action selection: "softmax:0.1" -> "@softmax0.1"."""
    return "@" + selection.replace(":", "")


def selection_label(selection: str) -> str:
    from benchmark.policy import ActionSelection
    a = ActionSelection.parse(selection)
    if a.kind == "greedy":
        return "greedy"
    return f"Eq. 28 soft-max, beta = {a.parameter:g}" if a.kind == "softmax" else f"epsilon-greedy, epsilon = {a.parameter:g}"


def with_action_selections(entries: tuple[Entry, ...], selections) -> tuple[Entry, ...]:
    """Each learned entry once per action selection, in order: the first keeps the entry's name,
    each further one is named `name@<selection>` and labelled with it; baselines once, unchanged."""
    from benchmark.policy import ActionSelection
    out = []
    for e in entries:
        if not e.needs_checkpoint:
            out.append(e)
            continue
        for i, sel in enumerate(selections):
            sel = str(ActionSelection.parse(sel))
            out.append(replace(e, action_selection=sel, name=e.name if i == 0 else e.name + selection_suffix(sel),
                               label=f"{e.label} [{selection_label(sel)}]", agent_label=e.label,
                               note=e.note if i == 0 else None))
    return tuple(out)


def read_spec_json(path, what: str) -> dict:
    """The JSON object of `path`; a RegistryError naming `what` (e.g. "experiment registry") when it is
    missing or not valid JSON."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RegistryError(f"no {what} at {path}") from None
    except ValueError as err:
        raise RegistryError(f"{what} {path} is not valid JSON: {err}") from None


def load_registry(path=None, results=DEFAULT_RESULTS) -> dict[str, Experiment]:
    """Experiments of the registry file (see registry_path), in file order."""
    path = registry_path(results, path)
    raw = read_spec_json(path, "experiment registry")
    defaults = raw.get("defaults", {})
    out = {}
    for name, spec in raw.get("experiments", {}).items():
        spec = _derived_spec(raw.get("experiments", {}), name, spec)
        selections = spec.get("action_selections", defaults.get("action_selections", DEFAULT_ACTION_SELECTIONS))
        try:
            entries = with_action_selections(tuple(_entry(name, e) for e in spec.get("entries", [])), selections)
        except ValueError as err:
            raise RegistryError(f"experiment {name!r}: action_selections {selections!r}: {err}") from None
        names = [e.name for e in entries]
        if len(set(names)) != len(names):
            raise RegistryError(f"experiment {name!r}: entry names must be unique; got {names}")
        policies = {e.policy for e in entries}
        if not set(BASELINES) <= policies:
            raise RegistryError(f"experiment {name!r} must evaluate the baselines {', '.join(BASELINES)}")
        metrics = tuple(METRIC_ALIASES[m] for m in spec.get("metrics", ["exploration", "return"]))
        claims = tuple(spec.get("claims", []))
        for c in claims:
            for key in ("a", "b") if c.get("kind") == "gap" else ("a",):
                if c.get(key) not in names:
                    raise RegistryError(f"experiment {name!r} claim {c.get('id')!r}: {key}={c.get(key)!r} "
                                        "is not an entry")
        out[name] = Experiment(name=name, title=str(spec.get("title", name)), source=str(spec.get("source", name)),
                               metrics=metrics, entries=entries, claims=claims,
                               uavs=tuple(int(n) for n in spec.get("uavs", defaults.get("uavs", (2, 3, 4, 5, 6)))),
                               world=str(spec.get("world", defaults.get("world", DEFAULT_WORLD))),
                               seed=int(spec.get("seed", defaults.get("seed", 0))),
                               episodes=int(spec.get("episodes", defaults.get("episodes", 100))),
                               figure=str(spec.get("figure", name)),
                               paper_episodes=spec.get("paper_episodes"), sweep=str(spec.get("sweep", "")),
                               paper_experiment=str(spec.get("paper_experiment", "")), like=str(spec.get("like", "")))
    return out


#: What an experiment with "like" takes from the one it names; its own keys (e.g. "world", "title") win.
LIKE_KEYS = ("source", "metrics", "entries", "claims", "uavs", "seed", "episodes", "action_selections")


def _derived_spec(experiments: dict, name: str, spec: dict) -> dict:
    """`spec`, or for {"like": BASE, ...} BASE's entries, claims and protocol with `spec`'s keys over
    them (e.g. Fig. 3 in the tight world), with the entries of its own "more_entries" (e.g. an agent
    trained in that world) before the baselines. The entries lose their `paper` keys (the paper reports its own world
    only); the claims stay, to be tested where the world differs."""
    base_name = spec.get("like")
    if base_name is None:
        return spec
    base = experiments.get(base_name)
    if base is None or "like" in base:
        raise RegistryError(f"experiment {name!r}: like={base_name!r} must name an experiment that is not itself "
                            f"derived; experiments: {', '.join(k for k, v in experiments.items() if 'like' not in v)}")
    if "entries" in spec:
        raise RegistryError(f"experiment {name!r}: an experiment with 'like' takes {base_name!r}'s entries; "
                            "it cannot list its own")
    entries = [{k: v for k, v in e.items() if k != "paper"} for e in base.get("entries", [])]
    more = spec.get("more_entries", [])
    if not isinstance(more, list):
        raise RegistryError(f"experiment {name!r}: more_entries must be a list of entries")
    own = {k: v for k, v in spec.items() if k != "more_entries"}
    at = next((i for i, e in enumerate(entries) if e.get("policy") in BASELINES), len(entries))  # before the baselines
    return {**{k: base[k] for k in LIKE_KEYS if k in base}, **own, "entries": entries[:at] + more + entries[at:]}


def select_experiments(registry: dict[str, Experiment], names) -> list[Experiment]:
    names = list(names) if names else ["all"]
    if "all" in names:
        return list(registry.values())
    bad = [n for n in names if n not in registry]
    if bad:
        raise RegistryError(f"unknown experiment(s) {', '.join(bad)}; allowed values: all, {', '.join(registry)}")
    return [registry[n] for n in names]


# ------------------------------------------------------------------------------------------------
# Files of an experiment


def episodes_dir(results, experiment: str) -> Path:
    return Path(results) / experiment / "episodes"


def episodes_csv(results, experiment: str, entry: str) -> Path:
    return episodes_dir(results, experiment) / f"{entry}.csv"


def kernel_path_csvs(results, experiment: str, entry: str) -> list[Path]:
    """The same entry's per-episode tables from evaluations on other kernel paths, kept beside the
    current one as ``<results>/kernel_paths/<path>/<experiment>/<entry>.csv`` (e.g. ``bf16-native``)."""
    return sorted((Path(results) / "kernel_paths").glob(f"*/{experiment}/{entry}.csv"))


def meta_path(results, experiment: str, entry: str) -> Path:
    return episodes_dir(results, experiment) / f"{entry}.meta.json"


def missing_path(results, experiment: str) -> Path:
    return Path(results) / experiment / "missing.json"


def read_missing(results, experiment: str) -> dict[str, dict]:
    path = missing_path(results, experiment)
    if not path.is_file():
        return {}
    try:
        return {m["entry"]: m for m in json.loads(path.read_text()).get("missing", [])}
    except (ValueError, KeyError, TypeError):
        return {}


def write_missing(results, experiment: str, missing: dict[str, dict], order: list[str]) -> Path:
    rank = {n: i for i, n in enumerate(order)}
    rows = sorted(missing.values(), key=lambda m: (rank.get(m["entry"], len(rank)), m["entry"]))
    path = missing_path(results, experiment)
    atomic_write_text(path, dumps({"experiment": experiment, "missing": rows}))
    return path


def training_wall_s(metrics: Path, gradient_steps) -> float | None:
    """Training wall-clock seconds (all processes of the run) at its last metrics.csv row up to
    gradient_steps (every row when unknown), or None without a readable metrics.csv."""
    if not metrics.is_file():
        return None
    last = None
    try:
        with open(metrics, newline="") as f:
            for row in csv.DictReader(f):
                if gradient_steps is None or int(row["grad_step"]) <= int(gradient_steps):
                    last = float(row["wall_s"])
    except (KeyError, ValueError, TypeError):
        return None
    return last


def run_record(checkpoint: Path | None, gradient_steps=None) -> dict:
    """Training facts of a checkpoint from the run record next to it (run.json, else config.json):
    preset, budget (total gradient steps), gradient steps done, training wall-clock (wall_s, from
    metrics.csv, up to the record's gradient steps, else up to `gradient_steps` when given, e.g. as the
    checkpoint states them), where it came from. {} if none."""
    if checkpoint is None:
        return {}
    for name in ("run.json", "config.json"):
        path = checkpoint.parent / name
        if not path.is_file():
            continue
        try:
            raw = json.loads(path.read_text())
        except ValueError:
            return {"record": str(path), "error": "not valid JSON"}
        scopes = [raw] + [raw[k] for k in ("train", "config", "run") if isinstance(raw.get(k), dict)]

        def find(*keys):
            for scope in scopes:
                for k in keys:
                    if scope.get(k) not in (None, ""):
                        return scope[k]
            return None

        out = {"record": path.name, "preset": find("preset"),
               "budget": find("total_gradient_steps", "budget", "gradient_step_budget"),
               "gradient_steps": find("gradient_steps", "grad_steps", "gradient_steps_done")}
        counters = raw.get("counters")
        if out["gradient_steps"] is None and isinstance(counters, dict):
            out["gradient_steps"] = counters.get("grad_steps")
        steps = out["gradient_steps"] if out["gradient_steps"] is not None else gradient_steps
        out["wall_s"] = training_wall_s(checkpoint.parent / "metrics.csv", steps)
        return {k: v for k, v in out.items() if v is not None}
    return {}


# ------------------------------------------------------------------------------------------------
# Stage 1


def evaluation_key(entry: Entry, results, *, world: str, seed: int, episodes: int, uavs) -> dict:
    """What determines an entry's per-episode table (two equal keys give equal tables)."""
    ckpt = entry.checkpoint_path(results)
    # variant: the agent the registry expects (a copy must have passed the same checkpoint check)
    return {"policy": entry.policy, "inner": entry.inner if entry.policy == "half_energy_return" else None,
            "variant": entry.variant if entry.needs_checkpoint else "",
            "checkpoint_sha256": file_sha256(ckpt) if entry.needs_checkpoint and ckpt and ckpt.is_file() else "",
            "penalty": entry.penalty, "difficulty": list(entry.difficulty), "world": world, "seed": int(seed),
            "episodes": int(episodes), "uavs": [int(n) for n in uavs], "action_selection": entry.action_selection}


def read_meta(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def _same_key(meta: Path, key: dict) -> bool:
    return read_meta(meta).get("key") == key


def _find_reusable(results, key: dict, skip: Path) -> Path | None:
    root = Path(results)
    if not root.is_dir():
        return None
    for meta in sorted(root.glob("*/episodes/*.meta.json")):
        if meta == skip:
            continue
        if _same_key(meta, key):
            csv = meta.with_name(meta.name[:-len(".meta.json")] + ".csv")
            if csv.is_file():
                return csv
    return None


_SWEEP_TABLES: dict[tuple[str, int, int], object] = {}


def sweep_table(experiment: Experiment, entry: Entry, results, key: dict):
    """The per-episode table (benchmark.evaluate.COLUMNS) of a learned entry taken from its experiment's
    sweep (`Experiment.sweep`, a sweep's episodes.csv): the rows of the entry's checkpoint (its sha256),
    action selection, variant, penalty, difficulty, world and seed (`key`), episodes 0..episodes-1 at each
    UAV count of `key`. None when the experiment has no sweep, the file is missing, or the sweep lacks
    any of those episodes (then the entry is evaluated as any other). The table's attrs["policy_info"]
    holds the facts the sweep recorded (preset, gradient steps)."""
    if not (experiment.sweep and entry.needs_checkpoint and key["checkpoint_sha256"]):
        return None
    path = resolve(experiment.sweep, results)
    if not path.is_file():
        return None
    import pandas as pd

    from benchmark.evaluate import COLUMNS
    stat = path.stat()
    cache = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    if cache not in _SWEEP_TABLES:
        _SWEEP_TABLES.clear()
        _SWEEP_TABLES[cache] = pd.read_csv(path, dtype={"variant": str, "difficulty": str, "checkpoint_sha256": str},
                                           keep_default_na=False)
    df = _SWEEP_TABLES[cache]
    difficulty = ",".join(str(v) for v in key["difficulty"])
    rows = df[(df["checkpoint_sha256"] == key["checkpoint_sha256"]) & (df["action_selection"] == key["action_selection"])
              & (df["policy"] == key["policy"]) & (df["variant"] == key["variant"]) & (df["penalty"] == key["penalty"])
              & (df["difficulty"] == difficulty) & (df["world"] == key["world"]) & (df["eval_seed"] == key["seed"])
              & (df["episode"] < key["episodes"]) & (df["uavs"].isin(key["uavs"]))]
    counts = rows.groupby("uavs")["episode"].nunique()
    if len(rows) != key["episodes"] * len(key["uavs"]) or any(counts.get(n, 0) != key["episodes"] for n in key["uavs"]):
        return None
    rows = rows.sort_values(["uavs", "episode"], kind="stable")
    table = rows.rename(columns={"eval_seed": "seed"})[list(COLUMNS)].reset_index(drop=True)
    table.attrs["policy_info"] = {"name": key["policy"], "variant": key["variant"], "penalty": key["penalty"],
                                  "difficulty": list(key["difficulty"]), "world": key["world"],
                                  "preset": str(rows["preset"].iloc[0]),
                                  "gradient_steps": int(rows["gradient_steps"].iloc[0]),
                                  "checkpoint_sha256": key["checkpoint_sha256"],
                                  "action_selection": key["action_selection"], "evaluated_by": "sweep"}
    return table


def _check_trained_for(entry: Entry, info: dict) -> str | None:
    """A reason why a loaded checkpoint is not the entry's agent (variant, penalty, difficulty), or None."""
    if entry.policy == "half_energy_return":
        info = info.get("inner", {}) or {}
    problems = []
    if entry.variant and info.get("variant") and info["variant"] != entry.variant:
        problems.append(f"variant {info['variant']!r} (registry: {entry.variant!r})")
    if info.get("penalty") and info["penalty"] != entry.penalty:
        problems.append(f"trained with penalty {info['penalty']!r} (registry: {entry.penalty!r})")
    d = info.get("difficulty")
    if d and tuple(int(v) for v in d) != entry.training_difficulty:
        problems.append(f"trained at difficulty {list(d)} (registry: {list(entry.training_difficulty)})")
    if info.get("world") and info["world"] != entry.trained_world:
        problems.append(f"trained in world {info['world']!r} (registry: {entry.trained_world!r})")
    return "; ".join(problems) or None


DEFAULT_THREADS = 1
"""torch intra-op threads of the RTN during evaluation. 1 is the fastest on the shared 2-core machine:
with another process busy on both cores, `evaluate` ran 8,100 agent-steps/s with 1 thread against
3,500 with 2 (and one small-batch act() took 3.5 ms against 340 ms). 0 keeps torch's default."""


def set_torch_threads(threads: int | None) -> None:
    if threads:
        import torch
        torch.set_num_threads(int(threads))


def evaluate_entry(entry: Entry, results, *, world: str, seed: int, episodes: int, uavs, record: bool = False,
                   device: str = "auto", batch_size: int = 256, progress: bool = False,
                   threads: int | None = DEFAULT_THREADS):
    """Per-episode DataFrame of one entry (checkpoint must exist); raises ValueError on a wrong checkpoint."""
    if entry.needs_checkpoint:
        set_torch_threads(threads)
    from benchmark.evaluate import evaluate
    from suite.registry import make_policy
    spec = entry.episode(world)
    config = spec.world_config()
    ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
    policy = make_policy(entry.policy, checkpoint=str(ckpt) if ckpt else None, device=device, world_config=config,
                         seed=seed, inner=entry.inner or "rtn", action_selection=entry.action_selection or None)
    problem = _check_trained_for(entry, policy.describe()) if entry.needs_checkpoint else None
    if problem:
        raise ValueError(f"checkpoint {ckpt} is not this entry's agent: {problem}")
    recorder = None
    if record:
        from benchmark.recording import Recorder
        rec_dir = Path(results) / entry.experiment / "recordings"
        rec_dir.mkdir(parents=True, exist_ok=True)

        def recorder(n, metadata, _name=entry.name):
            return Recorder(rec_dir / f"{_name}_uavs{n}.mcap", {**metadata, "experiment": entry.experiment,
                                                                 "entry": _name})
    df = evaluate(policy, spec=spec, uavs=uavs, episodes=episodes, seed=seed, batch_size=batch_size,
                  recorder=recorder, progress=progress)
    df.attrs["policy_info"] = policy_facts(policy.describe())
    return df


def policy_facts(info: dict) -> dict:
    """The training facts a policy reports about itself (RTN: preset, gradient steps, ...), JSON-safe."""
    if info.get("name") == "half_energy_return" and isinstance(info.get("inner"), dict):
        info = info["inner"]
    keep = ("name", "variant", "penalty", "difficulty", "world", "preset", "gradient_steps", "checkpoint_sha256",
            "action_selection", "precision", "kernels")
    out = {}
    for k in keep:
        v = info.get(k)
        if v in (None, "", []):
            continue
        out[k] = list(v) if isinstance(v, tuple) else v
    return json.loads(json.dumps(out, default=str))


def check_run_args(*, episodes: int | None = None, seed: int | None = None, uavs=(), batch_size: int | None = None,
                   device: str | None = None, threads: int | None = None) -> None:
    """RegistryError naming the flag for a value that no evaluation can run with, so that a typo fails
    before any entry is touched (and is never recorded as a wrong checkpoint)."""
    from benchmark.env.config import WorldConfig
    from benchmark.flags import check_at_least, check_device, check_uavs

    try:
        check_at_least(("--episodes", episodes, 1), ("--seed", seed, 0), ("--batch-size", batch_size, 1),
                       ("--threads", threads, 0))
        check_uavs(uavs, WorldConfig().max_uavs)
        if device is not None:
            check_device(device)
    except ValueError as err:
        raise RegistryError(str(err)) from None


#: Evaluations made by this process, per results folder: their key -> the CSV written.
_MADE: dict[tuple[str, str], Path] = {}  # (results folder, evaluation key as JSON) -> CSV


def _made_key(results, key: dict) -> tuple[str, str]:
    return str(Path(results).resolve()), dumps(key)


_FAILURES = (ValueError, RuntimeError, OSError, ImportError)  # an entry that cannot be evaluated (wrong checkpoint, ...)


def _to_evaluate(experiment: Experiment, chosen, results, *, reuse: bool, seed: int, episodes: int, uavs) -> list:
    """The entries of `chosen` that `run_stage1` will evaluate (not missing, not kept, not a copy), one per
    distinct evaluation key."""
    todo, keys = [], set()
    for entry in chosen:
        ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
        if entry.needs_checkpoint and not (ckpt and ckpt.is_file()):
            continue
        key = evaluation_key(entry, results, world=experiment.world, seed=seed, episodes=episodes, uavs=uavs)
        meta_file = meta_path(results, experiment.name, entry.name)
        csv_path = episodes_csv(results, experiment.name, entry.name)
        if reuse and ((csv_path.is_file() and _same_key(meta_file, key)) or _find_reusable(results, key, meta_file)):
            continue
        made = _MADE.get(_made_key(results, key))
        if (made and made.is_file()) or dumps(key) in keys:
            continue
        if sweep_table(experiment, entry, results, key) is not None:
            continue
        keys.add(dumps(key))
        todo.append(entry)
    return todo


def _shard(entry: Entry, results: str, world: str, seed: int, episodes: int, counts: tuple, device: str,
           batch_size: int, threads):
    """Some UAV counts of one entry, in a worker process: (per-episode rows, policy facts, wall s)."""
    t0 = time.perf_counter()
    df = evaluate_entry(entry, results, world=world, seed=seed, episodes=episodes, uavs=counts, device=device,
                        batch_size=batch_size, progress=False, threads=threads)
    return df, df.attrs.get("policy_info", {}), time.perf_counter() - t0


def _task_cost(entry: Entry, results, counts) -> float:
    """A learned entry's relative evaluation cost: its checkpoint's size (which grows with the network's
    weights, and so with its forward pass) times the UAVs it moves; a baseline's, 0 (far cheaper)."""
    if not entry.needs_checkpoint:
        return 0.0
    return float(entry.checkpoint_path(results).stat().st_size) * sum(counts)


def worker_tasks(todo, results, uavs) -> list[tuple[Entry, tuple[int, ...]]]:
    """The (entry, UAV counts) tasks of `_evaluate_in_workers`, in the order they are handed out. No
    policy's episodes depend on what ran before or beside them (deterministic, or draws keyed by
    episode and step): a learned entry gets one task per UAV count; a baseline, cheap, one task for
    all its counts. The longest tasks go first (`_task_cost`), so that no worker is left with a long
    one at the end while the others idle."""
    tasks = [(e, (n,)) for e in todo if e.needs_checkpoint for n in sorted(uavs, reverse=True)]
    tasks += [(e, tuple(uavs)) for e in todo if not e.needs_checkpoint]
    return sorted(tasks, key=lambda t: -_task_cost(t[0], results, t[1]))


def _evaluate_in_workers(experiment: Experiment, todo, results, *, seed: int, episodes: int, uavs, device: str,
                         batch_size: int, threads, jobs: int) -> dict:
    """{entry name: its per-episode table (UAV counts in order; attrs["worker_s"]: the seconds its tasks
    took in the workers, summed), or the exception it raised}."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    import pandas as pd

    parts, out = {e.name: {} for e in todo}, {}
    tasks = worker_tasks(todo, results, uavs)
    if not tasks:
        return out
    log(f"[{experiment.name}] evaluating {len(todo)} entries in {len(tasks)} tasks on {jobs} worker processes")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(_shard, e, str(results), experiment.world, seed, episodes, counts, device, batch_size,
                               threads): (e, counts) for e, counts in tasks}
        for done, future in enumerate(as_completed(futures), 1):
            e, counts = futures[future]
            try:
                parts[e.name][counts] = future.result()
            except _FAILURES as err:
                out[e.name] = err
            log(f"[{experiment.name}] {done}/{len(tasks)} done: {e.name}, UAVs {list(counts)} "
                f"({time.perf_counter() - t0:.0f} s)")
    for e in todo:
        if e.name in out:
            continue
        pieces = sorted(parts[e.name].items())  # by UAV counts, as a sequential evaluation writes them
        df = pd.concat([df for _, (df, _, _) in pieces], ignore_index=True)
        df.attrs["policy_info"] = pieces[0][1][1]
        df.attrs["worker_s"] = sum(seconds for _, (_, _, seconds) in pieces)
        out[e.name] = df
    return out


def run_stage1(experiment: Experiment, results=DEFAULT_RESULTS, *, episodes: int | None = None,
               seed: int | None = None, uavs=None, record: bool = False, policies=None, entries=None,
               device: str = "auto", batch_size: int = 256, reuse: bool = False, progress: bool = False,
               threads: int | None = DEFAULT_THREADS, jobs: int = 1) -> dict:
    """Evaluate the selected entries of `experiment`; returns {"evaluated": [...], "reused": [...],
    "missing": [...], "failed": [...], "seconds": {entry: wall s}}. jobs > 1: the (entry, UAV count)
    evaluations run in that many worker processes first (the same tables: every UAV count's episodes
    are independent of the others'), then are written in order."""
    results = Path(results)
    episodes = int(experiment.episodes if episodes is None else episodes)
    seed = int(experiment.seed if seed is None else seed)
    uavs = tuple(int(n) for n in (experiment.uavs if uavs is None else uavs))
    check_run_args(episodes=episodes, seed=seed, uavs=uavs, batch_size=batch_size, device=device, threads=threads)
    chosen = [e for e in experiment.entries
              if (not policies or e.policy in policies) and (not entries or e.name in entries)]
    if entries:
        unknown = sorted(set(entries) - set(experiment.entry_names()))
        if unknown:
            raise RegistryError(f"experiment {experiment.name!r} has no entries {', '.join(unknown)}")
    missing = read_missing(results, experiment.name)
    report = {"evaluated": [], "reused": [], "missing": [], "failed": [], "seconds": {}}
    out_dir = episodes_dir(results, experiment.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    if int(jobs) < 1:
        raise RegistryError(f"--jobs={jobs} must be >= 1")
    ready = {}
    if int(jobs) > 1 and not record:
        todo = _to_evaluate(experiment, chosen, results, reuse=reuse, seed=seed, episodes=episodes, uavs=uavs)
        ready = _evaluate_in_workers(experiment, todo, results, seed=seed, episodes=episodes, uavs=uavs, device=device,
                                     batch_size=batch_size, threads=threads, jobs=int(jobs))
    for entry in chosen:
        csv_path = episodes_csv(results, experiment.name, entry.name)
        meta_file = meta_path(results, experiment.name, entry.name)
        ckpt = entry.checkpoint_path(results) if entry.needs_checkpoint else None
        if entry.needs_checkpoint and not (ckpt and ckpt.is_file()):
            log(f"[{experiment.name}] SKIP {entry.name}: no checkpoint at {ckpt}; train it with {entry.train_hint()}")
            missing[entry.name] = {"entry": entry.name, "reason": "not trained yet", "checkpoint": entry.checkpoint,
                                   "train": entry.train_hint()}
            report["missing"].append(entry.name)
            continue
        key = evaluation_key(entry, results, world=experiment.world, seed=seed, episodes=episodes, uavs=uavs)
        t0 = time.perf_counter()
        source, in_workers = None, False
        if reuse and not record and csv_path.is_file() and _same_key(meta_file, key):
            report["reused"].append(entry.name)
            report["seconds"][entry.name] = 0.0
            missing.pop(entry.name, None)
            log(f"[{experiment.name}] up to date: {entry.name} ({csv_path}; without --reuse it is re-evaluated)")
            continue
        if not record:
            made = _MADE.get(_made_key(results, key))
            source = _find_reusable(results, key, meta_file) if reuse else made if made and made.is_file() else None
        swept = sweep_table(experiment, entry, results, key) if source is None and not record else None
        if source is not None:
            atomic_copy(source, csv_path)
            how = f"copied (identical evaluation {source})"
            report["reused"].append(entry.name)
        elif swept is not None:
            df = swept
            atomic_write_text(csv_path, df.to_csv(index=False))
            how = f"taken from the sweep's evaluation {experiment.sweep}"
            report["reused"].append(entry.name)
        else:
            log(f"[{experiment.name}] evaluate {entry.name} ({entry.policy}, penalty {entry.penalty}, difficulty "
                f"[{entry.difficulty_text}], {episodes} episodes x UAVs {list(uavs)}, seed {seed})")
            try:
                df = ready.pop(entry.name, None)
                if isinstance(df, Exception):
                    raise df
                how, in_workers = "evaluated", df is not None
                if in_workers:  # by the worker processes: the time is theirs, summed over its tasks
                    how = f"evaluated in {df.attrs.get('worker_s', 0.0):.1f} s of worker time"
                else:
                    df = evaluate_entry(entry, results, world=experiment.world, seed=seed, episodes=episodes,
                                        uavs=uavs, record=record, device=device, batch_size=batch_size,
                                        progress=progress, threads=threads)
            except _FAILURES as err:
                log(f"[{experiment.name}] FAILED {entry.name}: {err}")
                missing[entry.name] = {"entry": entry.name, "reason": "wrong checkpoint", "error": str(err),
                                       "checkpoint": entry.checkpoint, "train": entry.train_hint()}
                report["failed"].append(entry.name)
                continue
            atomic_write_text(csv_path, df.to_csv(index=False))
            _MADE[_made_key(results, key)] = csv_path
            report["evaluated"].append(entry.name)
        wall = time.perf_counter() - t0
        report["seconds"][entry.name] = wall
        if source is not None:
            facts = read_meta(source.with_name(source.name[:-len(".csv")] + ".meta.json")).get("policy_info", {})
        else:
            facts = df.attrs.get("policy_info", {})
        atomic_write_text(meta_file, dumps({"experiment": experiment.name, "entry": entry.name, "key": key,
                                            "checkpoint": entry.checkpoint or "", "policy_info": facts,
                                            "reused_from": source.relative_to(results).as_posix()
                                            if source is not None else experiment.sweep if swept is not None
                                            else ""}))
        missing.pop(entry.name, None)
        log(f"[{experiment.name}] {entry.name}: {how} -> {csv_path}" + ("" if in_workers else f" ({wall:.1f} s)"))
    write_missing(results, experiment.name, missing, experiment.entry_names())
    report["seconds"]["total"] = time.perf_counter() - t_all
    return report
