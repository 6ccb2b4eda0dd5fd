"""Functional batched world: `reset(scenarios) -> state`, `step(state, actions) -> (state, StepResult)`.

No Python loop over environments or UAVs runs inside `step`; `reset` loops over scenarios only to
stack them (once per episode).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import WorldConfig
from .maps import Episodes, explorable_mask
from .rules import wall_map, landing_failure_penalty, reward_terms, safety_controller, sense, validate_actions
from .state import ACTION_DELTAS, Action, EnvState

_LAND = int(Action.LAND)


@dataclass
class StepResult:
    """What one step did, per environment and UAV slot. Rewards are 0 for inactive UAVs."""

    reward: np.ndarray            # [E, U] float64  sum of `terms`
    terms: dict                   # name -> [E, U] float64: explore, safety, landing_failure, energy
    proposed: np.ndarray          # [E, U] int64    actions given to `step`
    applied: np.ndarray           # [E, U] int64    actions after the safety controller
    replaced: np.ndarray          # [E, U] bool     safety controller intervened
    was_active: np.ndarray        # [E, U] bool     UAV acted in this step (one transition each)
    landed: np.ndarray            # [E, U] bool     landed in this step (returned)
    crashed: np.ndarray           # [E, U] bool     ran dry in this step
    newly_explored: np.ndarray    # [E, U] int64    n_i(t) of Eq. 14
    done: np.ndarray              # [E] bool        episode over after this step


def reset(episodes, config: WorldConfig) -> EnvState:
    """Initial state of one environment per episode: every UAV airborne on its start cell, scanning.

    episodes: an `Episodes` batch (from `sample_episodes`) or a list of `Scenario`s.
    """
    if not isinstance(episodes, Episodes):
        episodes = Episodes.from_scenarios(list(episodes), config.max_uavs)
    e, m, u = len(episodes), config.size, config.max_uavs
    if episodes.obstacles.shape[-1] != m:
        raise ValueError(f"episode maps are {episodes.obstacles.shape[-1]} cells wide; the world config has size={m}")
    if episodes.starts.shape[1] != u:
        raise ValueError(f"episodes hold {episodes.starts.shape[1]} UAV slots; the world config has max_uavs={u}")
    present = np.arange(u) < episodes.num_uavs[:, None]
    position = episodes.starts.copy()
    energy = episodes.energies.copy()
    explored, _ = sense(np.zeros((e, m, m), dtype=bool), position, present, config.sensing_radius)
    counts = episodes.landing.sum(axis=(1, 2))
    grid = np.arange(m)
    center = np.stack([(episodes.landing.sum(axis=1) * grid).sum(axis=1) / counts,
                       (episodes.landing.sum(axis=2) * grid).sum(axis=1) / counts], axis=1)
    return EnvState(
        obstacles=episodes.obstacles.copy(),
        landing=episodes.landing.copy(),
        distance=episodes.distance.copy(),
        explorable=explorable_mask(episodes.distance, config.sensing_radius),
        walls=wall_map(episodes.obstacles),
        landing_center=center,
        explored=explored,
        position=position,
        energy=energy,
        initial_energy=energy.copy(),
        present=present,
        active=present.copy(),
        returned=np.zeros((e, u), dtype=bool),
        crashed=np.zeros((e, u), dtype=bool),
        t=np.zeros(e, dtype=np.int64),
        safety_interventions=np.zeros((e, u), dtype=np.int64),
        penalty_paid=np.zeros((e, u), dtype=np.float64),
        episode_return=np.zeros((e, u), dtype=np.float64),
        episode_id=episodes.ids.copy(),
    )


def step(state: EnvState, actions, config: WorldConfig) -> tuple[EnvState, StepResult]:
    """One synchronous step of every environment (docs/spec.md §3–§5). actions: [E, U] ints in 0..5.

    Order: safety controller -> move -> energy -> landing / crash -> sensing from the new cells
    (every UAV active during the step scans) -> rewards. Finished environments do not change.
    """
    actions = validate_actions(actions, state.num_envs, state.position.shape[1])
    active = state.active
    applied, replaced = safety_controller(state, actions)
    position = state.position + ACTION_DELTAS[applied]
    energy = state.energy - active
    landed = active & (applied == _LAND)
    crashed = active & ~landed & (energy <= 0)
    explored, newly = sense(state.explored, position, active, config.sensing_radius)
    failure = np.zeros(active.shape)
    if crashed.any():
        failure = np.where(crashed, landing_failure_penalty(state, position, config.reward), 0.0)
    terms = reward_terms(config.reward, newly, replaced, active, failure)
    reward = terms["explore"] + terms["safety"] + terms["landing_failure"] + terms["energy"]
    still = active & ~landed & ~crashed
    new_state = state.replace(
        explored=explored,
        position=position,
        energy=energy,
        active=still,
        returned=state.returned | landed,
        crashed=state.crashed | crashed,
        t=state.t + active.any(axis=1),
        safety_interventions=state.safety_interventions + replaced,
        penalty_paid=state.penalty_paid + failure,
        episode_return=state.episode_return + reward,
    )
    result = StepResult(reward=reward, terms=terms, proposed=actions.copy(), applied=applied, replaced=replaced,
                        was_active=active, landed=landed, crashed=crashed, newly_explored=newly,
                        done=~still.any(axis=1))
    return new_state, result
