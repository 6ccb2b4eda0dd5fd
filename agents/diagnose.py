"""Probes of a trained agent's Q-values (`python -m benchmark diagnose`, `diagnose gaps`).

- `landing_probe`: would a trained agent land if it were home? At chosen steps t of greedy episodes,
  UAV 0 (if still airborne) is put on a free landing-zone cell, everything else left as it is, and the
  network's Q-values there are read: `land_gap` = Q(land) - max over the five other actions (> 0: the
  greedy agent would land) and `best_other` = that max. The episode continues from the unmodified state.
- `action_gaps`: how far apart are the best and the second-best action when a greedy UAV loops? Every
  step of every active UAV of greedy episodes: its action gap (the best available action's Q minus
  the second best's), labelled by what became of it (`benchmark.failures.classify`): a step of the
  final loop of a UAV that crashed in a loop, a step before that loop, or a step of any other UAV.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import torch

from agents.policy import landing_available, mask_unavailable
from benchmark.env.config import DEFAULT_DIFFICULTY
from benchmark.env.core import reset, step
from benchmark.env.maps import sample_episodes
from benchmark.env.observation import observe
from benchmark.evaluate import run_episodes
from benchmark.failures import Trajectories, crash_records

__all__ = ["landing_probe", "action_gaps", "gap_table", "GAP_LABELS"]

GAP_LABELS = ("in the final loop", "before the final loop", "every other UAV")
"""Step labels of `action_gaps`: steps of the final loop of a UAV that crashed in a loop (cause "loop"),
that UAV's earlier steps, and the steps of every UAV that returned or crashed otherwise."""


def landing_probe(policy, config, *, episodes: int = 16, uavs: int = 3, times=(0, 50, 150, 250, 350), seed: int = 0,
                  difficulty=DEFAULT_DIFFICULTY) -> list[dict]:
    """Rows {t, probed, land_gap, best_other} (means over the probed episodes; NaN when none probed)."""
    times = sorted(int(t) for t in times)
    if not times or times[0] < 0:
        raise ValueError(f"times={times}: give steps >= 0")
    state = reset(sample_episodes(seed, np.arange(int(episodes)), config, difficulty, num_uavs=int(uavs)), config)
    rows = []
    for t in range(times[-1] + 1):
        if t in times:
            rows.append({"t": t, **_probe(policy, state, config, observe)})
        if state.done.all():
            continue
        state, _ = step(state, policy.act(state, observe(state, config)), config)
    return rows


def _probe(policy, state, config, observe) -> dict:
    from agents.policy import LAND

    position = state.position.copy()
    probed = []
    for e in range(state.num_envs):
        if not state.active[e, 0]:
            continue
        occupied = {tuple(p) for p in state.position[e, 1:][state.active[e, 1:]]}
        ys, xs = np.nonzero(state.landing[e])
        free = [(int(x), int(y)) for x, y in zip(xs, ys) if (x, y) not in occupied]
        if free:
            position[e, 0] = free[0]
            probed.append(e)
    if not probed:
        return {"probed": 0, "land_gap": float("nan"), "best_other": float("nan")}
    envs, uavs, q = policy.q_values(observe(replace(state, position=position), config))
    q = q.float().numpy()
    probed = set(probed)
    keep = [k for k in range(len(envs)) if uavs[k] == 0 and envs[k] in probed]
    other = np.delete(q[keep], LAND, axis=1).max(axis=1)
    return {"probed": len(keep), "land_gap": float(np.mean(q[keep, LAND] - other)),
            "best_other": float(np.mean(other))}


class _GreedyGaps:
    """A greedy RTN policy (argmax over the available actions, as `RTNPolicy.act` does greedily) that
    keeps each active UAV's action gap per step: gaps[(episode id, uav)] = [gap, ...]."""

    def __init__(self, policy):
        self.policy, self.name, self.gaps = policy, policy.name, {}

    def begin(self, state, envs):
        self.policy.begin(state, envs)

    def act(self, state, obs) -> np.ndarray:
        actions = np.zeros(obs.active.shape, dtype=np.int64)
        envs, uavs, q = self.policy.q_values(obs)
        if not len(envs):
            return actions
        if self.policy.config.get("action_mask", False):
            q = mask_unavailable(q, torch.from_numpy(landing_available(obs, envs, uavs)))
        top = q.topk(2, dim=1).values
        for e, u, g in zip(envs, uavs, (top[:, 0] - top[:, 1]).numpy()):
            self.gaps.setdefault((int(state.episode_id[e]), int(u)), []).append(float(g))
        actions[envs, uavs] = q.argmax(dim=1).numpy()
        return actions


def action_gaps(policy, config, *, uavs=(2, 4, 6), episodes: int = 40, seed: int = 2_000_000,
                difficulty=DEFAULT_DIFFICULTY) -> pd.DataFrame:
    """One row per step of every active UAV of greedy episodes 0..episodes-1 of stream `seed` at each
    team size: uavs, episode, uav, step, gap (Q units, >= 0), label (one of GAP_LABELS)."""
    frames = []
    for n in uavs:
        greedy, traj = _GreedyGaps(policy), Trajectories()
        run_episodes(greedy, sample_episodes(seed, np.arange(int(episodes)), config, difficulty, num_uavs=int(n)),
                     config, recorder=traj)
        crashes = crash_records(traj)
        loops = {(r.episode, r.uav): r.loop_steps for r in crashes.itertuples() if r.cause == "loop"}
        for (episode, u), gaps in greedy.gaps.items():
            label = np.full(len(gaps), GAP_LABELS[2], dtype=object)
            if (episode, u) in loops:
                start = len(gaps) - loops[(episode, u)]
                label[:start], label[start:] = GAP_LABELS[1], GAP_LABELS[0]
            frames.append(pd.DataFrame({"uavs": n, "episode": episode, "uav": u, "step": np.arange(len(gaps)),
                                        "gap": gaps, "label": label}))
    return pd.concat(frames, ignore_index=True)


def gap_table(gaps: pd.DataFrame, small: float = 0.1) -> pd.DataFrame:
    """Per label (GAP_LABELS order): UAV-steps, the median and 10th percentile of the gap, and the % of
    steps whose gap is below `small` (Q units)."""
    rows = []
    for label in GAP_LABELS:
        g = gaps.loc[gaps["label"] == label, "gap"].to_numpy()
        rows.append({"steps": label, "UAV-steps": len(g),
                     "median gap": float(np.median(g)) if len(g) else float("nan"),
                     "10th percentile": float(np.percentile(g, 10)) if len(g) else float("nan"),
                     f"% below {small:g}": 100.0 * float((g < small).mean()) if len(g) else float("nan")})
    return pd.DataFrame(rows)
