"""The policy interface every agent and baseline implements; the harness only knows this.

A policy is batched: it sees the world state and observations of E environments and returns one
action per UAV slot. It may keep per-environment memory (e.g. a path to retrace), which it resets
when `begin` is called for environments whose episodes start.

What a policy may use: a UAV knows the landing zone, the explored map, the known obstacles
(`state.known_obstacles`), every UAV's position, energy and status. It must NOT read the true map
(`state.obstacles`, `state.distance`, `state.explorable`) of cells it has not explored: the baselines
are held to that, and a researcher plugging in a method should be too.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .env import EnvState, Observation


@runtime_checkable
class Policy(Protocol):
    name: str
    """Short name, as the registry and the result tables spell it."""

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        """Episodes start in environments `envs` ([k] int indices into the batch); reset their memory."""

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """Actions [E, U] int64 in 0..5 for every slot (entries of inactive UAVs are ignored)."""

    def describe(self) -> dict:
        """What identifies this policy in a results file: name, variant, checkpoint hash, ... (JSON-able)."""
