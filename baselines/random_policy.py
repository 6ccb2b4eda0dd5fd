"""The floor: uniform random actions; the world's safety controller filters the unsafe ones."""
from __future__ import annotations

import numpy as np

from benchmark.env import NUM_ACTIONS, EnvState, Observation


class RandomPolicy:
    """Uniform random actions 0..5 for every slot, from the policy's own Generator.

    The Generator is created once from `seed`, so a run is reproducible given the seed and the
    harness's (fixed) order of calls; it is not re-seeded per episode.
    """

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        """No per-environment memory."""

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """[E, U] int64 uniform in 0..5."""
        return self.rng.integers(0, NUM_ACTIONS, size=state.active.shape, dtype=np.int64)

    def describe(self) -> dict:
        return {"name": self.name, "variant": "", "checkpoint_sha256": "", "seed": self.seed}
