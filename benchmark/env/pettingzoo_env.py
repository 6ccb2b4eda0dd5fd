"""PettingZoo ParallelEnv for one environment (E = 1) on top of the batched core (`reset`/`step`/`observe`).

Agents are "uav_0" .. "uav_{n-1}", agent "uav_i" is UAV slot i of the core. Episodes come from the
seeded stream: the k-th reset after the constructor, or after `reset(seed=s)` (which restarts the
stream with base seed s), plays `sample_scenario(seed, k, config, difficulty, num_uavs)`; with
`scenario=` every reset plays that Scenario.

Parallel semantics: `step` returns observations, rewards, terminations, truncations and infos for the
agents alive at the start of the step; an agent whose UAV landed or crashed in it is terminated and
leaves `agents`. The episode ends when `agents` is empty (every UAV landed or crashed); nothing is
ever truncated (an episode lasts at most max(b0) steps).

infos[agent] after a step: position (x, y), energy (steps left), active, returned, crashed, t (steps
of the episode), proposed_action, applied_action, replaced, newly_explored, reward_terms (the four
terms of Eq. 14 as floats; their sum is the reward). On the step that ends the episode every agent's
info also has episode_metrics: `episode_metrics` of the final state as Python ints/floats, None where
a metric is undefined (energy_left_at_landing when no UAV returned; NaN in `metrics`).
"""
from __future__ import annotations

from collections.abc import Mapping

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .config import DEFAULT_DIFFICULTY, DEFAULT_WORLD, PENALTIES, WORLD_PRESETS, WorldConfig, check_choice, check_difficulty, world_preset
from .core import reset as core_reset
from .core import step as core_step
from .maps import Episodes, Scenario, sample_episodes
from .metrics import episode_metrics
from .observation import NUM_CHANNELS, observe
from .render import render_rgb
from .state import NUM_ACTIONS, Action, EnvState

DEFAULT_NUM_UAVS = 4
TERM_NAMES = ("explore", "safety", "landing_failure", "energy")


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _plain(value):
    """A numpy scalar metric as a Python int/float; None for NaN (undefined, e.g. no UAV returned), so that
    infos compare equal with == (PettingZoo's seed test)."""
    value = value.item()
    return None if isinstance(value, float) and np.isnan(value) else value


def _space_seed(seed: int, index: int) -> int:
    """A per-agent seed for the spaces, derived from the reset seed."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


class UAVExplorationEnv(ParallelEnv):
    """One multi-UAV exploration environment as a PettingZoo ParallelEnv.

    num_uavs: team size 1..config.max_uavs (None: 4, or the scenario's team size when `scenario` is
    given; an explicit value must then match it). seed: base seed (>= 0) of the episode stream.
    difficulty: [d_m, d_t] with entries in {1, 2}. penalty: landing-failure penalty, one of PENALTIES
    (None: the world's own, `shortest_path` for the presets). scenario: a fixed `Scenario` for every
    reset. world: preset name (WORLD_PRESETS), used when `config` is None. config: a WorldConfig that
    replaces the preset. render_mode: None or "rgb_array".

    Observation of each agent: {"map": [6, M, M] float32 (CHANNELS), "energy": [1] float32 (own energy
    / config.energy_scale), "position": [2] int64 (x, y)}. Action: Discrete(6), the `Action` order.
    """

    metadata = {"name": "uav_exploration_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, num_uavs: int | None = None, seed: int = 0, difficulty=DEFAULT_DIFFICULTY, penalty: str | None = None,
                 scenario: Scenario | None = None, world: str = DEFAULT_WORLD, config: WorldConfig | None = None,
                 render_mode: str | None = None):
        check_choice("world", world, tuple(WORLD_PRESETS))
        if penalty is not None:
            check_choice("penalty", penalty, PENALTIES)
        if config is None:
            config = world_preset(world, penalty)
        elif not isinstance(config, WorldConfig):
            raise ValueError(f"config must be a WorldConfig or None; got {type(config).__name__}")
        elif penalty is not None:
            config = config.with_penalty(penalty)
        self.config: WorldConfig = config
        self.difficulty = check_difficulty(difficulty)
        if render_mode is not None:
            check_choice("render_mode", render_mode, (None, *self.metadata["render_modes"]))
        self.render_mode = render_mode
        if not _is_int(seed) or int(seed) < 0:
            raise ValueError(f"seed={seed!r} must be an integer >= 0")

        if scenario is not None:
            if not isinstance(scenario, Scenario):
                raise ValueError(f"scenario must be a Scenario or None; got {type(scenario).__name__}")
            if scenario.size != config.size:
                raise ValueError(f"scenario is {scenario.size}x{scenario.size} cells but the world config has "
                                 f"size={config.size}; pass config=WorldConfig(size={scenario.size}, ...)")
            if scenario.num_uavs > config.max_uavs:
                raise ValueError(f"scenario has {scenario.num_uavs} UAVs; the world config allows "
                                 f"max_uavs={config.max_uavs}")
            if num_uavs is not None and (not _is_int(num_uavs) or int(num_uavs) != scenario.num_uavs):
                raise ValueError(f"num_uavs={num_uavs!r} differs from the scenario's team size "
                                 f"{scenario.num_uavs}; leave num_uavs=None or pass {scenario.num_uavs}")
            num_uavs = scenario.num_uavs
        else:
            num_uavs = DEFAULT_NUM_UAVS if num_uavs is None else num_uavs
            cells = config.generator.landing_zone[0] * config.generator.landing_zone[1]
            top = min(config.max_uavs, cells)
            if not _is_int(num_uavs) or not 1 <= int(num_uavs) <= top:
                raise ValueError(f"num_uavs={num_uavs!r} must be an integer in 1..{top}")
        self.num_uavs = int(num_uavs)
        self.fixed_scenario = scenario
        self._seed = int(seed)
        self._episode = 0                  # index of the next episode in the stream
        self._state: EnvState | None = None
        self._scenario: Scenario | None = None

        self.possible_agents = [f"uav_{i}" for i in range(self.num_uavs)]
        self.agents: list[str] = []
        self._slot = {agent: i for i, agent in enumerate(self.possible_agents)}
        m = config.size
        max_energy = max(scenario.energies) if scenario is not None else config.energy_range[1]
        e_high = max(1.0, max_energy / config.energy_scale)  # 1 unless energies exceed the normaliser
        map_high = np.ones((NUM_CHANNELS, m, m), dtype=np.float32)
        map_high[NUM_CHANNELS - 1] = e_high
        self.observation_spaces = {
            agent: spaces.Dict({
                "map": spaces.Box(0.0, map_high, dtype=np.float32),
                "energy": spaces.Box(0.0, e_high, shape=(1,), dtype=np.float32),
                "position": spaces.Box(0, m - 1, shape=(2,), dtype=np.int64),
            }) for agent in self.possible_agents}
        self.action_spaces = {agent: spaces.Discrete(NUM_ACTIONS) for agent in self.possible_agents}
        self._seed_spaces(self._seed)

    # ----------------------------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Dict:
        """The (cached) observation space of `agent`."""
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> spaces.Discrete:
        """The (cached) action space of `agent`: Discrete(6) in the `Action` order."""
        return self.action_spaces[self._check_agent(agent)]

    def _check_agent(self, agent) -> str:
        if agent not in self._slot:
            raise ValueError(f"agent={agent!r} is not one of possible_agents {self.possible_agents}")
        return agent

    def _seed_spaces(self, seed: int) -> None:
        for i, agent in enumerate(self.possible_agents):
            self.action_spaces[agent].seed(_space_seed(seed, i))
            self.observation_spaces[agent].seed(_space_seed(seed, i))

    # ----------------------------------------------------------------------------------- accessors
    @property
    def scenario(self) -> Scenario | None:
        """The current episode's Scenario (true obstacles, landing zone, starts, energies); None before reset."""
        return self._scenario

    @property
    def state_batch(self) -> EnvState | None:
        """The core EnvState (E = 1) of the current episode; None before reset. Treat it as read-only."""
        return self._state

    @property
    def base_seed(self) -> int:
        """Base seed of the episode stream (the constructor's, or the last reset(seed=s))."""
        return self._seed

    @property
    def episode_index(self) -> int:
        """Index in the stream of the current episode (-1 before the first reset)."""
        return self._episode - 1

    def state(self) -> np.ndarray:
        raise NotImplementedError(
            "uav_exploration_v0 has no global state() array: the six map channels are already shared by "
            "the team (obs['map']); use env.state_batch for the full core EnvState")

    # ----------------------------------------------------------------------------------- episode
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start the next episode of the stream (seed=s restarts the stream with base seed s).

        options are accepted for API compatibility and ignored. Returns (observations, infos).
        """
        if seed is not None:
            if not _is_int(seed) or int(seed) < 0:
                raise ValueError(f"seed={seed!r} must be an integer >= 0 or None")
            self._seed = int(seed)
            self._episode = 0
            self._seed_spaces(self._seed)
        k = self._episode
        if self.fixed_scenario is not None:
            episodes = Episodes.from_scenarios([self.fixed_scenario], self.config.max_uavs, ids=[k])
            self._scenario = self.fixed_scenario
        else:
            episodes = sample_episodes(self._seed, [k], self.config, self.difficulty, self.num_uavs)
            self._scenario = episodes.scenario(0)
        self._episode += 1
        self._state = core_reset(episodes, self.config)
        self.agents = list(self.possible_agents)
        observations = self._observations(self.agents)
        infos = {agent: self._status(self._slot[agent]) for agent in self.agents}
        return observations, infos

    def step(self, actions: Mapping):
        """One synchronous step of every live agent. actions: {agent: int in 0..5} for every live agent.

        Returns (observations, rewards, terminations, truncations, infos), each keyed by the agents
        alive at the start of the step.
        """
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (no live agents); call reset()")
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: action}}; got {type(actions).__name__}")
        unknown = [a for a in actions if a not in self._slot]
        if unknown:
            raise ValueError(f"actions has unknown agents {unknown}; possible agents: {self.possible_agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions is missing live agents {missing}; every agent in env.agents needs one")
        live = list(self.agents)
        arr = np.zeros((1, self.config.max_uavs), dtype=np.int64)  # hover for dead and absent slots
        for agent in live:
            arr[0, self._slot[agent]] = self._parse_action(agent, actions[agent])
        self._state, result = core_step(self._state, arr, self.config)

        observations = self._observations(live)
        rewards, terminations, truncations, infos = {}, {}, {}, {}
        for agent in live:
            i = self._slot[agent]
            rewards[agent] = float(result.reward[0, i])
            terminations[agent] = bool(result.landed[0, i] or result.crashed[0, i])
            truncations[agent] = False
            info = self._status(i)
            info.update(proposed_action=int(result.proposed[0, i]), applied_action=int(result.applied[0, i]),
                        replaced=bool(result.replaced[0, i]), newly_explored=int(result.newly_explored[0, i]),
                        reward_terms={name: float(result.terms[name][0, i]) + 0.0 for name in TERM_NAMES})
            infos[agent] = info
        self.agents = [agent for agent in live if not terminations[agent]]
        if result.done[0]:
            metrics = {name: _plain(value[0]) for name, value in episode_metrics(self._state).items()}
            for agent in live:
                infos[agent]["episode_metrics"] = dict(metrics)
        return observations, rewards, terminations, truncations, infos

    def _parse_action(self, agent: str, action) -> int:
        value = action
        if isinstance(value, np.ndarray) and value.size == 1 and value.ndim <= 1:
            value = value.reshape(()).item() if value.dtype.kind in "iu" else value
        if not _is_int(value) or not 0 <= int(value) < NUM_ACTIONS:
            raise ValueError(f"actions[{agent!r}]={action!r} must be an integer in 0..{NUM_ACTIONS - 1} "
                             f"({', '.join(a.name for a in Action)})")
        return int(value)

    def _observations(self, agents: list[str]) -> dict:
        obs = observe(self._state, self.config)
        return {agent: {"map": obs.maps[0].copy(),
                        "energy": obs.energy[0, self._slot[agent]:self._slot[agent] + 1].copy(),
                        "position": obs.position[0, self._slot[agent]].copy()} for agent in agents}

    def _status(self, i: int) -> dict:
        s = self._state
        return {"position": (int(s.position[0, i, 0]), int(s.position[0, i, 1])),
                "energy": int(s.energy[0, i]),
                "active": bool(s.active[0, i]),
                "returned": bool(s.returned[0, i]),
                "crashed": bool(s.crashed[0, i]),
                "t": int(s.t[0])}

    # ----------------------------------------------------------------------------------- rendering
    def render(self):
        """[M*8, M*8, 3] uint8 frame (render_rgb) when render_mode == "rgb_array"; None otherwise."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        return render_rgb(self._state, 0)

    def close(self) -> None:
        pass
