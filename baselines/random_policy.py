"""The floor: uniform random actions; the world's safety controller filters the unsafe ones."""
from __future__ import annotations

import numpy as np

from benchmark.env import NUM_ACTIONS, EnvState, Observation
from benchmark.policy import episode_uniforms


class RandomPolicy:
    """Uniform random actions 0..5 for every slot, drawn from a stream keyed by (seed, episode id,
    step) (`benchmark.policy.episode_uniforms`, as the learned policies' sampled action selections):
    an episode's actions do not depend on the batch it runs in or on what ran before it.
    """

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        """No per-environment memory."""

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """[E, U] int64 uniform in 0..5."""
        e, u = state.active.shape
        draws = episode_uniforms(self.seed, state, np.repeat(np.arange(e), u), np.tile(np.arange(u), e))
        return np.minimum((draws[:, 0] * NUM_ACTIONS).astype(np.int64), NUM_ACTIONS - 1).reshape(e, u)

    def describe(self) -> dict:
        return {"name": self.name, "variant": "", "checkpoint_sha256": "", "seed": self.seed}
