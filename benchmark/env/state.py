"""The batched world state: E environments x U UAV slots. Positions are (x, y); maps are [y, x]."""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from enum import IntEnum

import numpy as np


class Action(IntEnum):
    """The six actions in the paper's order (Eq. 4)."""

    HOVER = 0
    PLUS_X = 1
    PLUS_Y = 2
    MINUS_X = 3
    MINUS_Y = 4
    LAND = 5


NUM_ACTIONS = len(Action)
# Cell displacement (dx, dy) of each action; LAND keeps the cell (it changes the altitude).
ACTION_DELTAS = np.array([(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1), (0, 0)], dtype=np.int64)  # [6, 2]


@dataclass(frozen=True)
class EnvState:
    """Everything about E episodes in flight. UAV slots >= an episode's team size are `present=False`."""

    obstacles: np.ndarray             # [E, M, M] bool   true obstacle map
    landing: np.ndarray               # [E, M, M] bool   landing zone
    distance: np.ndarray              # [E, M, M] int32  shortest-path cells to the landing zone, -1 unreachable
    explorable: np.ndarray            # [E, M, M] bool   docs/spec.md §6 explorable cells
    walls: np.ndarray                 # [E, M*M+1] bool  obstacles by flat cell y*M+x; last entry = off the map
    landing_center: np.ndarray        # [E, 2]    float64 (x, y) mean of the landing cells
    explored: np.ndarray              # [E, M, M] bool   joint explored map
    position: np.ndarray              # [E, U, 2] int64  (x, y) cell
    energy: np.ndarray                # [E, U]    int64  remaining energy (steps)
    initial_energy: np.ndarray        # [E, U]    int64  b0 (0 for absent slots)
    present: np.ndarray               # [E, U]    bool   slot holds a launched UAV
    active: np.ndarray                # [E, U]    bool   airborne and operating
    returned: np.ndarray              # [E, U]    bool   landed in the landing zone
    crashed: np.ndarray               # [E, U]    bool   ran dry in the air
    t: np.ndarray                     # [E]       int64  steps taken in this episode
    safety_interventions: np.ndarray  # [E, U]    int64  actions replaced by the safety controller
    penalty_paid: np.ndarray          # [E, U]    float64 landing-failure penalty received (<= 0)
    episode_return: np.ndarray        # [E, U]    float64 undiscounted sum of rewards
    episode_id: np.ndarray            # [E]       int64  index of the episode in its seeded stream

    @property
    def num_envs(self) -> int:
        return self.obstacles.shape[0]

    @property
    def size(self) -> int:
        return self.obstacles.shape[-1]

    @property
    def done(self) -> np.ndarray:
        """[E] bool: every UAV has landed or crashed."""
        return ~self.active.any(axis=1)

    @property
    def known_obstacles(self) -> np.ndarray:
        """[E, M, M] bool: obstacle cells seen so far (explored obstacle cells)."""
        return self.explored & self.obstacles

    def take(self, envs) -> "EnvState":
        """The sub-batch of the environments `envs` (index array or mask), as copies."""
        return EnvState(**{f.name: getattr(self, f.name)[envs].copy() for f in fields(self)})

    def replace(self, **changes) -> "EnvState":
        return replace(self, **changes)


def concat_states(states: list[EnvState]) -> EnvState:
    """Stack several batches along the environment axis."""
    return EnvState(**{f.name: np.concatenate([getattr(s, f.name) for s in states]) for f in fields(EnvState)})


# Fields that `step` writes as new arrays each step; the rest are shared with the previous state.
STEP_FIELDS = frozenset({"explored", "position", "energy", "active", "returned", "crashed", "t",
                         "safety_interventions", "penalty_paid", "episode_return"})


def put_states(state: EnvState, envs: np.ndarray, new: EnvState, in_place=frozenset()) -> EnvState:
    """A state whose environments `envs` (index array) hold the rows of `new`.

    Fields named in `in_place` are written into `state`'s own arrays (only for arrays nobody else
    holds, e.g. STEP_FIELDS of a state fresh from `step`); the others are copied first.
    """
    out = {}
    for f in fields(EnvState):
        arr = getattr(state, f.name)
        if f.name not in in_place:
            arr = arr.copy()
        arr[envs] = getattr(new, f.name)
        out[f.name] = arr
    return EnvState(**out)
