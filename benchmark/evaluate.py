"""Run a policy on seeded episodes and tabulate the docs/spec.md §6 metrics (the evaluation harness).

Episode i of stream `seed` is the same map, starts and energies for every policy (and, for a fixed
index, for every UAV count: `sample_episodes` with a fixed `num_uavs`). Episodes run in batches
(small UAV counts share them unless a recorder is given) through the vectorised core with no auto-reset:
reset a batch, `policy.begin(state, all envs)`, then observe -> act -> step until every episode of
the batch is done.

This module takes a Policy object and never imports agents/ or baselines/; `suite.registry` builds
policies from names and `suite.evaluate_cli` is `python -m benchmark evaluate`. Its speed is timed by
`python -m benchmark bench`'s "eval" section.
"""
from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from .env import Episodes, EpisodeSpec, WorldConfig, episode_metrics, observe, reset, sample_episodes, step
from .failures import Trajectories, crash_records
from .flags import check_uavs
from .policy import Policy
from .stats import bootstrap_mean_ci, wilson_ci

METRIC_COLUMNS = ("exploration_rate", "coverage_all", "returned", "launched", "crashed", "steps",
                  "safety_interventions", "energy_left_at_landing", "penalty_paid")
COLUMNS = ("policy", "variant", "penalty", "difficulty", "world", "uavs", "seed", "episode",
           *METRIC_COLUMNS, "checkpoint_sha256", "action_selection")
"""Columns of the per-episode table, in order."""
GROUP_COLUMNS = ("policy", "variant", "action_selection", "world", "penalty", "difficulty", "uavs")
"""A summary row per distinct value of these columns (one table cell)."""


class _NullBar:
    def update(self, n=1):
        pass

    def set_postfix_str(self, text, refresh=True):
        pass

    def close(self):
        pass


class _LogLines:
    """A file for tqdm that turns its carriage-return redraws into one line each (readable in a log)."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").rstrip()
        if text:
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def _progress_bar(total: int, desc: str, enabled: bool):
    """A tqdm bar on stderr when enabled (unit: episode steps, see `run_episodes`): redrawn on a
    terminal, else a line every 10 s; a no-op when disabled."""
    if not enabled:
        return _NullBar()
    from tqdm import tqdm
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit="step", unit_scale=True, leave=False)
    return tqdm(total=total, desc=desc, unit="step", unit_scale=True, file=_LogLines(sys.stderr), mininterval=10,
                ascii=True, ncols=100)


def run_episodes(policy: Policy, episodes, config: WorldConfig, recorder=None, bar=None):
    """Play every episode of `episodes` (an `Episodes` batch or a list of `Scenario`s) to its end.

    Returns (final EnvState [E], metrics: name -> [E] array of `episode_metrics`). `recorder`, if given,
    gets begin(state, envs), step(prev, new, result, envs running during the step) and
    end(final, envs, metrics). `bar` (tqdm-like) counts episode steps: one per running episode per
    step, and an ended episode's unused steps up to the world's longest episode (`max_steps`), so each
    episode adds exactly `max_steps`.
    """
    horizon = max_steps(config)
    state = reset(episodes, config)
    envs = np.arange(state.num_envs)
    policy.begin(state, envs)
    if recorder is not None:
        recorder.begin(state, envs)
    done = state.done
    while not done.all():
        actions = policy.act(state, observe(state, config))
        running = np.flatnonzero(~done)
        new_state, result = step(state, actions, config)
        if recorder is not None:
            recorder.step(state, new_state, result, running)
            ended = running[result.done[running]]
            if ended.size:  # summarise (and flush) every episode as soon as it ends
                recorder.end(new_state, ended, {k: v[ended] for k, v in episode_metrics(new_state).items()})
        if bar is not None:
            ended = running[result.done[running]]
            bar.update(len(running) + int(np.maximum(horizon - new_state.t[ended], 0).sum()))
        state, done = new_state, result.done
    return state, episode_metrics(state)


def evaluate_pooled(policy: Policy, config: WorldConfig, difficulty, episodes: int, seed: int,
                    num_uavs: int | None = None, max_envs: int = 100) -> dict:
    """Run episodes 0..episodes-1 of seed stream `seed` with `policy` (`run_episodes`, in batches of at
    most `max_envs`); metrics pooled over all of them: mean exploration rate, return rate = returned /
    launched UAVs, mean steps, and loops: the crashed UAVs that `benchmark.failures` calls a loop (their
    last >= 30 steps within <= 8 cells, begun with the energy to get home). num_uavs None: each
    episode's team size from the stream (the trainer's validation evaluation)."""
    expl, returned, launched, steps, loops = [], 0, 0, [], 0
    for start in range(0, episodes, max_envs):
        ids = np.arange(start, min(start + max_envs, episodes))
        traj = Trajectories()
        _, m = run_episodes(policy, sample_episodes(seed, ids, config, difficulty, num_uavs=num_uavs), config,
                            recorder=traj)
        expl.extend(m["exploration_rate"].tolist())
        returned += int(m["returned"].sum())
        launched += int(m["launched"].sum())
        steps.extend(m["steps"].tolist())
        loops += int((crash_records(traj)["cause"] == "loop").sum())
    return {"episodes": episodes, "exploration_rate": float(np.mean(expl)) if expl else float("nan"),
            "return_rate": returned / launched if launched else float("nan"), "returned": returned,
            "launched": launched, "loops": loops, "mean_steps": float(np.mean(steps)) if steps else float("nan")}


def max_steps(config: WorldConfig) -> int:
    """The longest an episode of `config` can last: its largest initial energy, one unit a step."""
    return int(config.energy_range[1])


def _episode_world(spec: EpisodeSpec | None, world, penalty, difficulty) -> tuple[EpisodeSpec, str, WorldConfig]:
    """(the spec, the world's name in the results, its WorldConfig): `spec` (default EpisodeSpec())
    with the loose arguments given replacing its entries; a WorldConfig `world` is a custom world
    ("custom") with the spec's penalty."""
    spec = (spec or EpisodeSpec()).override(world=None if isinstance(world, WorldConfig) else world,
                                            penalty=penalty, difficulty=difficulty)
    if isinstance(world, WorldConfig):
        return spec, "custom", world.with_penalty(spec.penalty)
    return spec, spec.world, spec.world_config()


def _check_uavs(uavs, max_uavs: int) -> tuple[int, ...]:
    try:
        counts = tuple(int(n) for n in uavs)
    except (TypeError, ValueError):
        raise ValueError(f"uavs={uavs!r} must be a sequence of UAV counts in 1..{max_uavs}") from None
    if not counts:
        raise ValueError(f"uavs={uavs!r}: give at least one UAV count in 1..{max_uavs}")
    check_uavs(counts, max_uavs, flag="uavs")
    return counts


POOL_EPISODES = 64
"""UAV counts share batches of up to this many episodes when each count has fewer: 50 episodes of
the shipped agent (10 per count) ran 1.9x faster in one batch than in five, while 2 x 100 episodes
of the centering agent ran 1.2x slower in one batch than in two (2-core AMD EPYC Zen 1)."""


def _pooled_batches(counts, episodes: int, batch_size: int) -> list[list[tuple[int, np.ndarray]]]:
    """Episodes 0..episodes-1 at every UAV count of `counts`, in order, cut into batches: each batch a
    list of (UAV count, episode ids). With fewer than POOL_EPISODES episodes per count the counts
    share batches of at most min(batch_size, POOL_EPISODES); else each count runs alone in batches
    of at most batch_size."""
    if episodes >= POOL_EPISODES:
        return [[(n, np.arange(lo, min(lo + batch_size, episodes)))] for n in counts
                for lo in range(0, episodes, batch_size)]
    pairs = [(n, i) for n in counts for i in range(episodes)]
    batches, batch_size = [], min(batch_size, POOL_EPISODES)
    for lo in range(0, len(pairs), batch_size):
        chunk = pairs[lo:lo + batch_size]
        batches.append([(n, np.array([i for m, i in chunk if m == n], dtype=np.int64))
                        for n in dict.fromkeys(m for m, _ in chunk)])
    return batches


def _run_batch(policy: Policy, seed: int, batch, config: WorldConfig, difficulty, recorder, bar) -> pd.DataFrame:
    """Per-episode metrics (episode, uavs, METRIC_COLUMNS) of one batch [(UAV count, episode ids), ...] run together."""
    episodes = Episodes.concat(sample_episodes(seed, ids, config, difficulty, num_uavs=n) for n, ids in batch)
    _, metrics = run_episodes(policy, episodes, config, recorder=recorder, bar=bar)
    frame = pd.DataFrame({"episode": episodes.ids, **{k: metrics[k] for k in METRIC_COLUMNS}})
    frame["uavs"] = np.concatenate([np.full(len(ids), n, dtype=np.int64) for n, ids in batch])
    return frame


def evaluate(policy: Policy, *, spec: EpisodeSpec | None = None, uavs=(2, 3, 4, 5, 6), episodes: int = 100,
             seed: int = 0, difficulty=None, world=None, penalty: str | None = None, batch_size: int = 256,
             recorder=None, progress: bool = True) -> pd.DataFrame:
    """Per-episode results (COLUMNS) of `policy` on episodes 0..episodes-1 of stream `seed`, per UAV count.

    spec: the world, penalty and difficulty (default `EpisodeSpec()`); world, penalty and difficulty,
    when given, replace its entries, and world may be a WorldConfig (a custom world). recorder: None,
    an object with the begin/step/end hooks (used for every UAV count; the caller closes it), or a
    factory `recorder(uavs, metadata) -> object` called per UAV count (its object is closed here).
    batch_size: most episodes run together; without a recorder, fewer than POOL_EPISODES episodes
    per count mix UAV counts (a policy's episodes do not depend on which others ran beside them, so
    the rows are those of one count at a time).
    """
    spec, world_name, config = _episode_world(spec, world, penalty, difficulty)
    counts = _check_uavs(uavs, config.max_uavs)
    d, penalty = spec.difficulty, spec.penalty
    if int(episodes) <= 0:
        raise ValueError(f"episodes={episodes} must be > 0")
    if int(batch_size) <= 0:
        raise ValueError(f"batch_size={batch_size} must be > 0")
    info = policy.describe()
    name = str(info.get("name", getattr(policy, "name", "")))
    meta = {"policy": name, "variant": str(info.get("variant", "") or ""), "penalty": penalty,
            "difficulty": f"{d[0]},{d[1]}", "world": world_name, "seed": int(seed),
            "checkpoint_sha256": str(info.get("checkpoint_sha256", "") or ""),
            "action_selection": str(info.get("action_selection", "") or "")}  # "" for a rule-based policy
    frames = []
    bar = _progress_bar(len(counts) * int(episodes) * max_steps(config), f"evaluate {name}", progress)
    try:
        if recorder is None:  # small counts share batches: fewer, wider policy calls, the same episodes
            for batch in _pooled_batches(counts, int(episodes), int(batch_size)):
                frames.append(_run_batch(policy, seed, batch, config, d, None, bar))
        else:
            for n in counts:
                rec, own = recorder, False
                if not hasattr(recorder, "begin"):
                    rec = recorder(n, {**meta, "policy": info, "uavs": n, "episodes": int(episodes), "config": config})
                    own = True
                try:
                    for lo in range(0, int(episodes), int(batch_size)):
                        ids = np.arange(lo, min(lo + int(batch_size), int(episodes)))
                        frames.append(_run_batch(policy, seed, [(n, ids)], config, d, rec, bar))
                finally:
                    if own:
                        rec.close()
    finally:
        bar.close()
    df = pd.concat(frames, ignore_index=True)
    for key, value in meta.items():
        df[key] = value
    return df[list(COLUMNS)]


def summarize(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 9999, seed: int = 0) -> pd.DataFrame:
    """One row per table cell (GROUP_COLUMNS present in df): episodes N, mean exploration rate with a
    bootstrap interval, pooled return rate (sum returned / sum launched) with a Wilson interval."""
    keys = [c for c in GROUP_COLUMNS if c in df.columns]
    rows = []
    for group, part in df.groupby(keys, sort=True, dropna=False):  # empty variants read back as NaN
        group = group if isinstance(group, tuple) else (group,)
        mean, lo, hi = bootstrap_mean_ci(part["exploration_rate"].to_numpy(), confidence, n_resamples, seed)
        returned, launched = int(part["returned"].sum()), int(part["launched"].sum())
        rate, rlo, rhi = wilson_ci(returned, launched, confidence)
        rows.append({**dict(zip(keys, group)), "episodes": len(part),
                     "exploration": mean, "exploration_lo": lo, "exploration_hi": hi,
                     "return_rate": rate, "return_lo": rlo, "return_hi": rhi,
                     "returned": returned, "launched": launched, "crashed": int(part["crashed"].sum()),
                     "steps": float(part["steps"].mean())})
    return pd.DataFrame(rows)


def format_summary(summary: pd.DataFrame) -> str:
    """The summary as a text table with percentages and intervals."""
    shown = [c for c in GROUP_COLUMNS if c in summary.columns
             and not (c in ("variant", "action_selection") and not summary[c].fillna("").astype(str).str.len().any())]
    out = summary[shown + ["episodes"]].copy()
    out["exploration %"] = [f"{100 * m:.2f} [{100 * lo:.2f}, {100 * hi:.2f}]"
                            for m, lo, hi in summary[["exploration", "exploration_lo", "exploration_hi"]].to_numpy()]
    out["return %"] = [f"{100 * m:.2f} [{100 * lo:.2f}, {100 * hi:.2f}]"
                       for m, lo, hi in summary[["return_rate", "return_lo", "return_hi"]].to_numpy()]
    out["crashed"] = summary["crashed"]
    return out.to_string(index=False)
