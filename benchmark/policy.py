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

from dataclasses import dataclass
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


#: The ways a value-based policy may turn Q(s, .) into an action (`ActionSelection`).
ACTION_SELECTIONS = ("greedy", "softmax", "epsilon")
#: The parameter each kind takes when none is written: the paper's beta (Eq. 28) and the usual DQN epsilon.
DEFAULT_ACTION_PARAMETER = {"softmax": 0.1, "epsilon": 0.05}


@dataclass(frozen=True)
class ActionSelection:
    """How a value-based policy turns Q(s, .) into an action, in evaluation. Written as text:

    * ``greedy``: argmax Q over the available actions;
    * ``softmax:BETA`` (``softmax`` = ``softmax:0.1``): Eq. 28, pi(a | s) = exp(Q(s, a)/beta) / sum_j
      exp(Q(s, a_j)/beta), the paper's behaviour policy (Algorithm 1);
    * ``epsilon:EPS`` (``epsilon`` = ``epsilon:0.05``): a uniformly random available action with
      probability EPS, else argmax (the usual DQN evaluation).

    Sampled kinds draw from a stream seeded by (policy seed, episode id, step), so a seeded
    evaluation gives the same episodes whatever the batching."""

    kind: str = "greedy"
    parameter: float | None = None  # beta (softmax) or epsilon (epsilon); None for greedy

    def __post_init__(self):
        if self.kind not in ACTION_SELECTIONS:
            raise ValueError(f"action selection {self.kind!r} is not valid; allowed values: "
                             f"{', '.join(ACTION_SELECTIONS)} (e.g. greedy, softmax:0.1, epsilon:0.05)")
        if self.kind == "greedy":
            if self.parameter is not None:
                raise ValueError("action selection 'greedy' takes no parameter")
            return
        p = DEFAULT_ACTION_PARAMETER[self.kind] if self.parameter is None else float(self.parameter)
        if self.kind == "softmax" and not p > 0:
            raise ValueError(f"softmax temperature beta={p} must be > 0")
        if self.kind == "epsilon" and not 0 <= p <= 1:
            raise ValueError(f"epsilon={p} must be in [0, 1]")
        object.__setattr__(self, "parameter", p)

    @classmethod
    def parse(cls, text: "str | ActionSelection") -> "ActionSelection":
        """"greedy", "softmax", "softmax:0.03", "epsilon:0.05" (or an ActionSelection) -> ActionSelection."""
        if isinstance(text, ActionSelection):
            return text
        kind, _, value = str(text).strip().partition(":")
        try:
            parameter = float(value) if value else None
        except ValueError:
            raise ValueError(f"action selection {text!r}: {value!r} is not a number") from None
        return cls(kind, parameter)

    @property
    def sampled(self) -> bool:
        return self.kind != "greedy"

    def __str__(self) -> str:
        return self.kind if self.parameter is None else f"{self.kind}:{self.parameter:g}"


def episode_uniforms(seed: int, state: EnvState, envs: np.ndarray, uavs: np.ndarray, draws: int = 1) -> np.ndarray:
    """[k, draws] uniforms in [0, 1) for UAV (envs[i], uavs[i]) at its environment's current step, from
    a stream keyed by (seed, episode id, step): the same numbers whatever the batch (episode ids
    are global in the seeded stream), so a sampled policy's episodes do not depend on which other
    episodes ran beside them or before them."""
    out = np.empty((len(envs), draws))
    slots = int(state.present.shape[1])
    for e in np.unique(envs):
        rows = np.flatnonzero(envs == e)
        g = np.random.default_rng([int(seed), int(state.episode_id[e]), int(state.t[e])])
        out[rows] = g.random((slots, draws))[uavs[rows]]
    return out
