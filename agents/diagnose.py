"""The landing probe: would a trained agent land if it were home? (`python -m benchmark diagnose`)

At chosen steps t of greedy episodes, UAV 0 (if still airborne) is put on a free landing-zone cell,
everything else left as it is, and the network's Q-values there are read: `land_gap` = Q(land) - max
over the five other actions (> 0: the greedy agent would land) and `best_other` = that max. The
probe reads the network only; the episode continues from the unmodified state.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from benchmark.env.config import DEFAULT_DIFFICULTY
from benchmark.env.core import reset, step
from benchmark.env.maps import sample_episodes
from benchmark.env.observation import observe

__all__ = ["landing_probe"]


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
