"""A hybrid, not a method of the paper: an inner policy explores, the frontier baseline's return rule
brings each UAV home.

Rule, per UAV (vectorised over environments and slots): the UAV takes the inner policy's action until
the `frontier` baseline's turn-home condition holds for it (`baselines.frontier`, module docstring,
rule 2: energy <= the known shortest path home + return_margin + margin_per_uav per other active UAV,
or no frontier is left or reachable); from then on (sticky) it takes the frontier's homeward action:
descend the known-free home field, land on a landing cell.

It answers one question of the failure analysis: how much of a learned explorer's return gap is its
timing and homing, and how much its exploring. Reported as its own row (`return_shield` with inner
`rtn`), never as RTN-Explorer. Returning UAVs are planned before the inner policy's UAVs only within
the frontier's own move choice; a conflict with an inner UAV is left to the safety controller.
"""
from __future__ import annotations

import numpy as np

from benchmark.env import EnvState, Observation, WorldConfig
from benchmark.policy import Policy

from .frontier import FrontierConfig, FrontierPolicy


class ReturnShield:
    """Wrap `inner`: its actions, replaced by the frontier's homeward ones from the frontier's turn on."""

    name = "return_shield"

    def __init__(self, inner: Policy, config: FrontierConfig | None = None, world_config: WorldConfig | None = None):
        self.inner = inner
        self.frontier = FrontierPolicy(config, world_config)

    @property
    def returning(self) -> np.ndarray | None:
        """[E, U] bool: UAVs the shield brings home (sticky within an episode)."""
        return self.frontier.returning

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        self.inner.begin(state, envs)
        self.frontier.begin(state, envs)

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """The inner policy's actions, the frontier's for the UAVs that have turned home. [E, U] int64."""
        actions = np.asarray(self.inner.act(state, obs), dtype=np.int64).copy()
        home = self.frontier.act(state, obs)  # updates the sticky turn-home flags first
        shielded = state.active & self.frontier.returning
        actions[shielded] = home[shielded]
        return actions

    def describe(self) -> dict:
        inner = self.inner.describe()
        return {"name": self.name, "variant": inner.get("variant") or inner.get("name", ""),
                "checkpoint_sha256": inner.get("checkpoint_sha256", ""),
                "action_selection": inner.get("action_selection", ""),
                "config": self.frontier.describe()["config"], "inner": inner}
