"""A stateful batch of environments with seeded episode streams and auto-reset.

Auto-reset rule: after a step in which an environment's episode ends, the state held (and returned)
already contains that environment's next episode, freshly reset; the step's `StepResult` still
describes the finished episode's last step (its rewards, `done=True`), and `Finished` carries the
finished episodes' metrics, computed before the reset. No transition is lost for DQN-style learners
because a UAV's last step never bootstraps.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .config import DEFAULT_DIFFICULTY, WorldConfig, check_difficulty
from .core import StepResult, reset, step
from .maps import sample_episodes
from .metrics import episode_metrics
from .state import STEP_FIELDS, EnvState, put_states

ALL_FIELDS = frozenset(f.name for f in fields(EnvState))


@dataclass(frozen=True)
class Finished:
    """Episodes that ended in the last step."""

    envs: np.ndarray          # [F] int  environment slots
    episode_ids: np.ndarray   # [F] int  index of each episode in the seeded stream
    metrics: dict             # name -> [F] episode metrics (metrics.METRICS)
    state: EnvState           # the F final states (for recording / inspection)


class VectorEnv:
    """E environments; env e plays episodes first_episode + e + k*stride (k = 0, 1, ...) of stream `seed`.

    stride defaults to num_envs, so a batch equals its environments run alone with matching
    first_episode/stride. num_uavs=None draws each episode's team size from config.uav_range.
    """

    def __init__(self, num_envs: int, config: WorldConfig | None = None, seed: int = 0, difficulty=DEFAULT_DIFFICULTY,
                 num_uavs: int | None = None, first_episode: int = 0, stride: int | None = None,
                 auto_reset: bool = True):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs={num_envs} must be >= 1")
        self.config = config or WorldConfig()
        self.num_envs = int(num_envs)
        self.seed = int(seed)
        self.difficulty = check_difficulty(difficulty)
        if num_uavs is not None and not 1 <= num_uavs <= self.config.max_uavs:
            raise ValueError(f"num_uavs={num_uavs} must be in 1..{self.config.max_uavs}")
        self.num_uavs = num_uavs
        self.first_episode = int(first_episode)
        self.stride = self.num_envs if stride is None else int(stride)
        self.auto_reset = auto_reset
        self._next = np.zeros(self.num_envs, dtype=np.int64)  # per env: episodes generated so far
        self.state: EnvState | None = None
        # Each env's next episode, generated ahead in batches: map generation and BFS are batched,
        # so refilling many envs at once costs far less than one env at a time.
        self._ahead: EnvState | None = None
        self._stale = np.zeros(self.num_envs, dtype=bool)
        self.refill_batch = max(1, min(16, self.num_envs // 4))
        """Regenerate look-ahead episodes once this many have been used (batches of maps are cheaper)."""

    def state_dict(self) -> dict:
        """Everything needed to continue the episode streams exactly: the states mid-episode, the
        look-ahead episodes, and the per-environment episode counters (copies, numpy)."""
        every = np.arange(self.num_envs)
        copy = lambda st: None if st is None else st.take(every)  # noqa: E731 (the look-ahead is updated in place)
        return {"next": self._next.copy(), "stale": self._stale.copy(), "state": copy(self.state),
                "ahead": copy(self._ahead)}

    def load_state_dict(self, d: dict) -> None:
        """Restore what `state_dict` returned (the same number of environments)."""
        nxt = np.asarray(d["next"], dtype=np.int64)
        if nxt.shape != (self.num_envs,):
            raise ValueError(f"state_dict holds {nxt.shape[0]} environments; this VectorEnv has {self.num_envs}")
        self._next = nxt.copy()
        self._stale = np.asarray(d["stale"], dtype=bool).copy()
        every = np.arange(self.num_envs)
        self.state, self._ahead = (None if d[k] is None else d[k].take(every) for k in ("state", "ahead"))

    def _episode_id(self, envs: np.ndarray) -> np.ndarray:
        return self.first_episode + envs + self._next[envs] * self.stride

    def _fresh(self, envs: np.ndarray) -> EnvState:
        ids = self._episode_id(envs)
        self._next[envs] += 1
        return reset(sample_episodes(self.seed, ids, self.config, self.difficulty, self.num_uavs), self.config)

    def reset(self) -> EnvState:
        """Start every environment's stream from its first episode."""
        self._next[:] = 0
        every = np.arange(self.num_envs)
        self.state = self._fresh(every)
        self._ahead = self._fresh(every) if self.auto_reset else None
        self._stale[:] = False
        return self.state

    def _refill(self) -> None:
        stale = np.flatnonzero(self._stale)
        self._ahead = put_states(self._ahead, stale, self._fresh(stale), in_place=ALL_FIELDS)
        self._stale[:] = False

    def _next_episodes(self, envs: np.ndarray) -> EnvState:
        """The next episodes of `envs`, taken from the look-ahead; refills it in batches."""
        if self._stale[envs].any():
            self._refill()
        nxt = self._ahead.take(envs)
        self._stale[envs] = True
        if self._stale.sum() >= self.refill_batch:
            self._refill()
        return nxt

    def step(self, actions) -> tuple[EnvState, StepResult, Finished | None]:
        """Step all environments; auto-reset the finished ones (see the module docstring)."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        state, result = step(self.state, actions, self.config)
        finished = None
        ended = result.done & result.was_active.any(axis=1)   # finished in this very step
        if ended.any():
            envs = np.flatnonzero(ended)
            final = state.take(envs)
            finished = Finished(envs=envs, episode_ids=final.episode_id.copy(),
                                metrics=episode_metrics(final), state=final)
            if self.auto_reset:
                state = put_states(state, envs, self._next_episodes(envs), in_place=STEP_FIELDS)
        self.state = state
        return state, result, finished
