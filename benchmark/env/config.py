"""Configuration of the world: every constant of docs/spec.md §1–§7 is a named field here.

Presets are named instances (`WORLD_PRESETS`); experiments take the preset name as an option. An
experiment's problem (world preset, landing-failure penalty, difficulty) travels as one `EpisodeSpec`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

PENALTIES = ("shortest_path", "euclidean", "manhattan", "constant")
DIFFICULTY_LEVELS = (1, 2)
DEFAULT_PENALTY = "shortest_path"
"""The landing-failure penalty of the paper's headline agent (its "minimum distance", Eq. 16)."""
DEFAULT_DIFFICULTY = (1, 1)
"""(obstacle level, landing-zone level) of the paper's Table 2 and Fig. 3-4 (docs/spec.md §2)."""
DEFAULT_WORLD = "paper"
"""The world preset of the paper (`WORLD_PRESETS`)."""


def check_choice(name: str, value, allowed) -> None:
    """Raise ValueError naming `name` and the allowed values when `value` is not one of them."""
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not valid; allowed values: {', '.join(map(repr, allowed))}")


def check_difficulty(difficulty) -> tuple[int, int]:
    """Validate a difficulty vector [d_m, d_t] with both entries in {1, 2}; returns it as a tuple."""
    if isinstance(difficulty, (str, bytes)) or any(isinstance(v, (str, bool, np.bool_)) for v in difficulty):
        raise ValueError(f"difficulty={difficulty!r} must be a pair [d_m, d_t] with entries in {{1, 2}}")
    try:
        d = tuple(int(v) for v in difficulty)
    except (TypeError, ValueError):
        raise ValueError(f"difficulty={difficulty!r} must be a pair [d_m, d_t] with entries in {{1, 2}}") from None
    if len(d) != 2 or any(v not in DIFFICULTY_LEVELS for v in d) or any(float(a) != b for a, b in zip(difficulty, d)):
        raise ValueError(f"difficulty={difficulty!r} must be a pair [d_m, d_t] with entries in {{1, 2}}")
    return d


@dataclass(frozen=True)
class RewardConfig:
    """Reward of UAV i at step t (docs/spec.md §5, Eq. 14): alpha*n + safety + landing_failure + energy."""

    alpha: float = 0.4
    """Reward per newly explored cell [ancestor]."""
    safety_penalty: float = -1.0
    """beta_s: added when the safety controller replaces the proposed action [ancestor]."""
    energy_penalty: float = -0.2
    """epsilon: added on every step the UAV is active [ancestor]."""
    penalty: str = DEFAULT_PENALTY
    """Landing-failure penalty variant (Fig. 4): one of PENALTIES."""
    distance_multiplier: float = 0.2
    """lambda of Eq. 16 (paper, Table 1): penalty = -lambda * distance for the distance variants."""
    constant_penalty: float = 150.0
    """C of the `constant` variant: penalty = -C [ancestor]."""

    def __post_init__(self):
        check_choice("penalty", self.penalty, PENALTIES)


@dataclass(frozen=True)
class GeneratorConfig:
    """Map generator after MarsExplorer (docs/spec.md §2)."""

    lattice: int = 3
    """Obstacle anchors on a lattice x lattice grid (3x3 = 9 anchors) [paper]."""
    shift_scale: int = 2
    """k_t: each anchor is shifted by a uniform integer in [-k_t*d_t, +k_t*d_t] per axis [choice]."""
    max_side: tuple[int, int] = (3, 6)
    """s(d_m) for d_m = 1, 2: rectangle sides are drawn uniformly in [1, s(d_m)] (MarsExplorer's 2 and 4 on
    21x21, scaled by 32/21) [choice]."""
    rects_per_obstacle: int = 3
    """Each obstacle is the union of this many rectangles that all contain its anchor [choice]."""
    landing_zone: tuple[int, int] = (3, 3)
    """Landing zone block size (width, height) in cells; >= 6 cells so 6 UAVs start apart [choice]."""

    @property
    def min_map_size(self) -> int:
        """Smallest M for which the anchor lattice, its shifts and the landing zone fit."""
        return max(4 * self.lattice, self.landing_zone[0] + 2, self.landing_zone[1] + 2)


@dataclass(frozen=True)
class WorldConfig:
    """The world of docs/spec.md §1–§7. Positions are (x, y) cells; maps are indexed [y, x]."""

    size: int = 32
    """M: the grid is M x M cells [paper]."""
    max_uavs: int = 6
    """U: UAV slots per environment; the largest team the suite supports [paper: 2..6]."""
    uav_range: tuple[int, int] = (2, 6)
    """Inclusive range of the per-episode UAV count drawn in training [paper]."""
    energy_range: tuple[int, int] = (400, 450)
    """Inclusive range of the initial energy b0 drawn per UAV, in steps [paper]."""
    energy_norm: float = 450.0
    """Energies in observations are divided by this: the paper world's maximum initial energy, kept
    for every world preset so that one trained network reads energies the same way everywhere [choice]."""
    sensing_radius: int = 1
    """r: the camera sees the (2r+1)^2 block around the UAV [paper r=1; ancestor r=2]."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)

    def __post_init__(self):
        if not 1 <= self.max_uavs <= 6:
            raise ValueError(f"max_uavs={self.max_uavs} must be in 1..6")
        lo, hi = self.uav_range
        if not (1 <= lo <= hi <= self.max_uavs):
            raise ValueError(f"uav_range={self.uav_range} must satisfy 1 <= lo <= hi <= max_uavs={self.max_uavs}")
        elo, ehi = self.energy_range
        if not (0 < elo <= ehi):
            raise ValueError(f"energy_range={self.energy_range} must satisfy 0 < lo <= hi (energy > 0)")
        if self.size < 3:
            raise ValueError(f"size={self.size} must be >= 3")
        if self.sensing_radius < 0:
            raise ValueError(f"sensing_radius={self.sensing_radius} must be >= 0")

    @property
    def energy_scale(self) -> float:
        """The divisor of energies in observations."""
        return float(self.energy_norm)

    def with_penalty(self, penalty: str) -> "WorldConfig":
        """The same world with another landing-failure penalty (validated)."""
        return replace(self, reward=replace(self.reward, penalty=penalty))

    def with_energy_budget(self, low: int) -> "WorldConfig":
        """The same world with initial energies drawn in [low, low + w], w the width of this world's
        `energy_range` (50 in the paper's), and the same `energy_norm`: a network trained in this world
        reads the energies of the new one on its own scale. With equal widths, episode i of a seed stream
        has the same map, starts and energy offsets in both worlds (`sample_episodes`)."""
        width = int(self.energy_range[1]) - int(self.energy_range[0])
        return replace(self, energy_range=(int(low), int(low) + width))


_PAPER = WorldConfig()

WORLD_PRESETS: dict[str, WorldConfig] = {
    "paper": _PAPER,
    # A regime where the budget binds: a team cannot cover the map without planning its return. [choice]
    "tight": _PAPER.with_energy_budget(150),  # energy 150-200, the paper's energy_norm (450)
}


def world_preset(name: str, penalty: str | None = None) -> WorldConfig:
    """A named world preset, optionally with another landing-failure penalty."""
    check_choice("world", name, tuple(WORLD_PRESETS))
    cfg = WORLD_PRESETS[name]
    return cfg.with_penalty(penalty) if penalty is not None else cfg


class EpisodeSpecError(ValueError):
    """An invalid `EpisodeSpec` argument; `argument` names it (world, penalty or difficulty)."""

    def __init__(self, argument: str, message: str):
        super().__init__(message)
        self.argument = argument


@dataclass(frozen=True)
class EpisodeSpec:
    """The problem an experiment poses: which world, which landing-failure penalty, which maps.

    Built once (from the command line, a config or a registry entry) and handed down whole; validated
    here. `world_config()` is the `WorldConfig` the episodes run in."""

    world: str = DEFAULT_WORLD
    """World preset, a key of WORLD_PRESETS (energy budget, team sizes, map size)."""
    penalty: str = DEFAULT_PENALTY
    """Landing-failure penalty variant of Fig. 4, one of PENALTIES."""
    difficulty: tuple[int, int] = DEFAULT_DIFFICULTY
    """Map-generator difficulty (d_m obstacle level, d_t landing-zone level), entries in DIFFICULTY_LEVELS."""

    def __post_init__(self):
        for argument, allowed in (("world", tuple(WORLD_PRESETS)), ("penalty", PENALTIES)):
            try:
                check_choice(argument, getattr(self, argument), allowed)
            except ValueError as err:
                raise EpisodeSpecError(argument, str(err)) from None
        try:
            difficulty = check_difficulty(self.difficulty)
        except ValueError as err:
            raise EpisodeSpecError("difficulty", str(err)) from None
        object.__setattr__(self, "difficulty", difficulty)

    def world_config(self) -> WorldConfig:
        """The world preset with this penalty."""
        return world_preset(self.world, self.penalty)

    def override(self, world: str | None = None, penalty: str | None = None, difficulty=None) -> "EpisodeSpec":
        """This spec with the given entries replaced (None keeps an entry), validated."""
        given = {"world": world, "penalty": penalty, "difficulty": difficulty}
        return replace(self, **{k: v for k, v in given.items() if v is not None})

    def to_dict(self) -> dict:
        """{"world", "penalty", "difficulty" (a list)}: JSON-able."""
        return {"world": self.world, "penalty": self.penalty, "difficulty": list(self.difficulty)}
