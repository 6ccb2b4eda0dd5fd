"""Fig. 3 baseline: "return on half energy along the original path".

Exact rule, per UAV (vectorised over environments and slots):

* Path memory: the cells the UAV has occupied since the episode began, starting with its start cell;
  a cell equal to the previous entry (hover, or a move the safety controller replaced) is not added.
  Consecutive entries are therefore 4-adjacent.
* Explore: until the turn, the UAV takes the inner policy's action.
* Turn: at the first `act` where energy - reserve <= initial_energy / 2 (i.e. 2 * (energy - reserve)
  <= b0; energy is what is left after the steps taken so far; reserve = 1 by default, the landing
  step), the UAV stops recording and starts retracing. The turn is sticky.
* Retrace: it moves to the previous entry of its path, one entry per step, back to its start cell
  (a landing cell), then lands there (with `land_on="start"`, the default). With
  `land_on="first_landing_cell"` it lands at the first landing cell it reaches on the reversed path.
* When the next cell of the reversed path is the current cell of another active UAV, it hovers and
  tries again next step (two retracing UAVs that want each other's cells wait until they run dry).

It does not shorten loops of the recorded path, and cannot explore on the way back (the paper's
point). The reserve is our reading [choice]: turning at exactly half (reserve=0) leaves b0/2 energy
for a retrace of up to b0/2 moves plus the landing step, so a UAV that moved on every step ran dry
on its landing cell; with reserve=1 it lands with >= 0 left unless it had to wait for another UAV.
"""
from __future__ import annotations

import numpy as np

from benchmark.env import Action, EnvState, Observation
from benchmark.policy import Policy

_HOVER, _LAND = int(Action.HOVER), int(Action.LAND)
LAND_ON = ("start", "first_landing_cell")


def _direction(here: np.ndarray, nxt: np.ndarray, size: int) -> np.ndarray:
    """Action 1..4 that moves from flat cell `here` to the 4-adjacent flat cell `nxt`."""
    hy, hx = np.divmod(here, size)
    ny, nx = np.divmod(nxt, size)
    dx, dy = nx - hx, ny - hy
    return np.select([dx == 1, dy == 1, dx == -1, dy == -1],
                     [int(Action.PLUS_X), int(Action.PLUS_Y), int(Action.MINUS_X), int(Action.MINUS_Y)], _HOVER)


class HalfEnergyReturn:
    """Wrap `inner`: explore with it until half energy, then retrace the recorded path and land."""

    name = "half_energy_return"

    def __init__(self, inner: Policy, land_on: str = "start", reserve: int = 1):
        if land_on not in LAND_ON:
            raise ValueError(f"land_on={land_on!r} is not valid; allowed values: {', '.join(LAND_ON)}")
        if int(reserve) < 0:
            raise ValueError(f"reserve={reserve} must be >= 0 (energy kept for the landing step)")
        self.inner = inner
        self.land_on = land_on
        self.reserve = int(reserve)
        self.path: np.ndarray | None = None
        """[E, U, L] int64 flat cells y*M+x of each UAV's recorded path."""
        self.length: np.ndarray | None = None
        """[E, U] int64 entries recorded."""
        self.index: np.ndarray | None = None
        """[E, U] int64 path entry of the UAV's cell while retracing."""
        self.retracing: np.ndarray | None = None
        """[E, U] bool: turned at half energy."""

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        """Start the path memory of `envs` at the UAVs' start cells; begin the inner policy."""
        e, u = state.active.shape
        need = int(state.initial_energy.max(initial=0)) + 2  # one entry per step, plus the start
        if self.path is None or self.path.shape[:2] != (e, u) or self.path.shape[2] < need:
            self.path = np.zeros((e, u, need), dtype=np.int64)
            self.length = np.zeros((e, u), dtype=np.int64)
            self.index = np.zeros((e, u), dtype=np.int64)
            self.retracing = np.zeros((e, u), dtype=bool)
        m = state.size
        here = state.position[envs, :, 1] * m + state.position[envs, :, 0]
        self.path[envs] = 0
        self.path[envs, :, 0] = here
        self.length[envs] = 1
        self.index[envs] = 0
        self.retracing[envs] = False
        self.inner.begin(state, envs)

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """The inner policy's actions, replaced for retracing UAVs. [E, U] int64."""
        if self.path is None or self.path.shape[:2] != state.active.shape:
            raise RuntimeError("HalfEnergyReturn.act called before begin() for this batch")
        actions = np.asarray(self.inner.act(state, obs), dtype=np.int64).copy()
        m = state.size
        active = state.active
        here = state.position[..., 1] * m + state.position[..., 0]               # [E, U]
        env, slot = np.nonzero(active & ~self.retracing)                         # record the path
        last = self.path[env, slot, self.length[env, slot] - 1]
        moved = here[env, slot] != last
        env, slot = env[moved], slot[moved]
        self.path[env, slot, self.length[env, slot]] = here[env, slot]
        self.length[env, slot] += 1

        env, slot = np.nonzero(active & self.retracing)                          # last retrace move done?
        prev = self.path[env, slot, np.maximum(self.index[env, slot] - 1, 0)]
        arrived = (self.index[env, slot] > 0) & (here[env, slot] == prev)
        self.index[env[arrived], slot[arrived]] -= 1

        turn = active & ~self.retracing & (2 * (state.energy - self.reserve) <= state.initial_energy)
        self.index[turn] = self.length[turn] - 1
        self.retracing |= turn

        env, slot = np.nonzero(active & self.retracing)
        if env.size:
            idx = self.index[env, slot]
            cur = here[env, slot]
            at_end = idx == 0
            if self.land_on == "first_landing_cell":
                at_end |= state.landing.reshape(state.num_envs, -1)[env, cur]
            nxt = self.path[env, slot, np.maximum(idx - 1, 0)]
            others = np.where(active, here, -1)[env]                                # [n, U]
            others[np.arange(env.size), slot] = -1
            occupied = (others == nxt[:, None]).any(axis=1)
            act = np.where(occupied, _HOVER, _direction(cur, nxt, m))
            actions[env, slot] = np.where(at_end, _LAND, act)
        return actions

    def describe(self) -> dict:
        inner = self.inner.describe()
        return {"name": self.name, "variant": inner.get("variant") or inner.get("name", ""),
                "checkpoint_sha256": inner.get("checkpoint_sha256", ""), "land_on": self.land_on,
                "action_selection": inner.get("action_selection", ""),
                "inner": inner}
