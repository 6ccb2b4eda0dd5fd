"""The one place that maps policy names to implementations (imported lazily, inside functions)."""
from __future__ import annotations

import os

from benchmark.env import WorldConfig
from benchmark.policy import ActionSelection, Policy

POLICY_NAMES = ("rtn", "rtn_d4", "rtn_ensemble", "half_energy_return", "frontier", "random", "map_aware", "return_shield")
"""Names accepted by `make_policy` and `python -m benchmark evaluate --policy`."""

#: The policies that wrap an inner policy (`inner`): the paper's Fig. 3 baseline, and the hybrid of an
#: inner explorer with the frontier's return rule (its own row, never RTN-Explorer).
WRAPPERS = ("half_energy_return", "return_shield")
#: Names an inner policy may take: not a wrapper, not the map-aware bound (it reads the true map), not
#: the ensemble probe.
INNER_NAMES = tuple(n for n in POLICY_NAMES if n not in WRAPPERS + ("map_aware", "rtn_ensemble", "rtn_d4"))


#: The policies that learn Q-values and so take a checkpoint and an action selection. `rtn_ensemble`
#: (the mean Q of several RTN-Explorer checkpoints) and `rtn_d4` (one checkpoint's mean Q over the eight
#: reflections and rotations of each UAV's view) are probes of RTN-Explorer, their rows their own.
LEARNED = ("rtn", "rtn_d4", "rtn_ensemble")


def make_policy(name: str, *, checkpoint=None, device: str = "auto", world_config: WorldConfig | None = None,
                seed: int = 0, inner: str = "rtn", action_selection: str | ActionSelection | None = None) -> Policy:
    """Build the policy `name` (one of POLICY_NAMES).

    checkpoint: a path (or a list of one), required by `rtn` and by the wrappers with the `rtn` inner
    policy; a list of 2 or more paths for `rtn_ensemble`.
    device: torch device of learned policies (auto, cpu, cuda). world_config: the world the policy
    will act in (baselines check it). seed: RNG seed of stochastic policies. inner: the policy that
    `half_energy_return` runs until half energy (default `rtn`, the paper's Fig. 3 baseline), or that
    `return_shield` runs until the frontier's return rule takes over (default `rtn`).
    action_selection: of a learned policy (`ActionSelection` or its text; default greedy), seeded by `seed`.
    A checkpoint or an action selection given to a policy that does not use it is an error.
    """
    if name not in POLICY_NAMES:
        raise ValueError(f"policy={name!r} is not valid; allowed values: {', '.join(POLICY_NAMES)}")
    learned = name in LEARNED or (name in WRAPPERS and inner in LEARNED)
    if not learned:
        unused = [flag for flag, v in (("checkpoint", checkpoint), ("action_selection", action_selection)) if v is not None]
        if unused:
            what = name if name not in WRAPPERS else f"{name} with inner {inner!r}"
            raise ValueError(f"policy {what} does not use {' or '.join(unused)} (only {', '.join(LEARNED)} does)")
    selection = ActionSelection.parse(action_selection or "greedy")
    if name == "random":
        from baselines.random_policy import RandomPolicy
        return RandomPolicy(seed)
    if name == "frontier":
        from baselines.frontier import FrontierPolicy
        return FrontierPolicy(world_config=world_config)
    if name == "map_aware":  # reads the true map: an upper bound, not a competitor
        from baselines.map_aware import MapAwarePolicy
        return MapAwarePolicy(world_config=world_config)
    paths = [checkpoint] if isinstance(checkpoint, (str, os.PathLike)) else list(checkpoint or [])
    if name == "rtn_ensemble":
        if len(paths) < 2:
            raise ValueError(f"policy 'rtn_ensemble' needs --checkpoint PATH PATH ... (2 or more), got {len(paths)}")
        from agents.policy import RTNEnsemble
        return RTNEnsemble.from_checkpoints(paths, device=device, action_selection=selection, seed=seed)
    if len(paths) > 1:
        raise ValueError(f"policy {name!r} takes one checkpoint, got {len(paths)} (rtn_ensemble takes several)")
    checkpoint = paths[0] if paths else None
    if name in ("rtn", "rtn_d4"):
        if checkpoint is None:
            raise ValueError(f"policy {name!r} needs --checkpoint PATH (a trained RTN-Explorer checkpoint)")
        try:
            from agents.policy import RTNPolicy
        except ImportError as err:
            raise ImportError(f"policy {name!r} needs agents.policy.RTNPolicy, which cannot be imported: {err}") from err
        return RTNPolicy.from_checkpoint(checkpoint, device=device, action_selection=selection, seed=seed,
                                         symmetry="d4" if name == "rtn_d4" else "none")
    # the wrappers: half_energy_return, return_shield
    if inner not in INNER_NAMES:
        raise ValueError(f"inner={inner!r} is not valid; allowed values: {', '.join(INNER_NAMES)}")
    wrapped = make_policy(inner, checkpoint=checkpoint, device=device, world_config=world_config, seed=seed,
                          action_selection=action_selection if learned else None)
    if name == "return_shield":
        from baselines.return_shield import ReturnShield
        return ReturnShield(wrapped, world_config=world_config)
    from baselines.half_energy import HalfEnergyReturn
    return HalfEnergyReturn(inner=wrapped)
