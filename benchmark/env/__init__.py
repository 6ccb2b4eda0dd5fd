"""The exploration world (docs/spec.md §1–§7): batched, functional, numpy only. Imports nothing else of the project."""
from .config import (DEFAULT_DIFFICULTY, DEFAULT_PENALTY, DEFAULT_WORLD, DIFFICULTY_LEVELS, PENALTIES, WORLD_PRESETS, EpisodeSpec,
                     EpisodeSpecError, GeneratorConfig, RewardConfig, WorldConfig, world_preset)
from .core import StepResult, reset, step
from .rules import move_table
from .maps import (Episodes, Scenario, dilate, distance_field, distance_fields, explorable_mask, generate_map, generate_maps,
                   sample_episodes, sample_scenario)
from .metrics import METRICS, episode_metrics
from .observation import CHANNELS, NUM_CHANNELS, PAD_VALUES, Observation, observe
from .state import ACTION_DELTAS, NUM_ACTIONS, Action, EnvState
from .vector import Finished, VectorEnv


def parallel_env(*args, **kwargs):
    """PettingZoo ParallelEnv for one environment (see benchmark.env.pettingzoo_env.UAVExplorationEnv)."""
    from .pettingzoo_env import UAVExplorationEnv
    return UAVExplorationEnv(*args, **kwargs)


__all__ = [
    "ACTION_DELTAS", "DEFAULT_DIFFICULTY", "DEFAULT_PENALTY", "DEFAULT_WORLD", "Episodes", "EpisodeSpec", "EpisodeSpecError", "dilate", "move_table", "distance_fields", "generate_maps", "sample_episodes", "CHANNELS", "DIFFICULTY_LEVELS", "METRICS", "NUM_ACTIONS", "NUM_CHANNELS", "PAD_VALUES",
    "PENALTIES", "WORLD_PRESETS", "Action", "EnvState", "Finished", "GeneratorConfig", "Observation",
    "RewardConfig", "Scenario", "StepResult", "VectorEnv", "WorldConfig", "distance_field", "episode_metrics",
    "explorable_mask", "generate_map", "observe", "parallel_env", "reset", "sample_scenario", "step",
    "world_preset",
]
