"""Checks of command-line values shared by every command (evaluate, train, paper_figures): each raises
ValueError naming the flag and what it allows, so that a typo fails before any work."""
from __future__ import annotations

import re

from .env import EpisodeSpec, EpisodeSpecError

DEVICES = ("auto", "cpu", "cuda", "cuda:N")
"""Device names a learned policy (and the trainer) accepts: auto = CUDA when available, else CPU."""


def check_device(name: str, flag: str = "--device") -> str:
    """`name` if it is one of DEVICES (cuda:N with N a non-negative integer). Whether CUDA is present
    is checked when the device is used."""
    if name in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:\d+", str(name)):
        return name
    raise ValueError(f"{flag}={name!r} is not valid; allowed values: {', '.join(DEVICES)}")


def check_at_least(*checks: tuple[str, int | None, int]) -> None:
    """Each (flag, value, low): value >= low; a None value (flag not given) is skipped."""
    for flag, value, low in checks:
        if value is not None and value < low:
            raise ValueError(f"{flag}={value} must be >= {low}")


def episode_spec(world: str | None = None, penalty: str | None = None, difficulty=None,
                 base: EpisodeSpec | None = None) -> EpisodeSpec:
    """The EpisodeSpec of --world, --penalty and --difficulty: `base` (default `EpisodeSpec()`) with
    the flags given (not None) replacing its entries. A bad value's ValueError names its flag."""
    try:
        return (base or EpisodeSpec()).override(world=world, penalty=penalty, difficulty=difficulty)
    except EpisodeSpecError as err:
        raise ValueError(f"--{err.argument}: {err}") from None


def check_uavs(uavs, max_uavs: int, flag: str = "--uavs") -> None:
    """Every UAV count in 1..max_uavs."""
    bad = [n for n in uavs if not 1 <= n <= max_uavs]
    if bad:
        raise ValueError(f"{flag}: {bad} not allowed; every UAV count must be in 1..{max_uavs}")
