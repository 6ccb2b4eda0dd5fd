"""The eight symmetries of the square grid (the dihedral group D4) on centred views, with the
permutation of the actions that goes with each.

The world's rules do not prefer a direction (docs/spec.md §1-§7: a square map, moves along its two
axes, a square footprint, a square landing zone), so a state reflected or rotated about its UAV's
cell is worth what the state is worth, its moves relabelled: Q(T s, pi_T(a)) = Q(s, a). The map
generator is symmetric under the swap of x and y and, up to its anchor lattice sitting one cell off
the mirror image (docs/spec.md §2), under the reflections. On a centred view (`centering`: 63x63,
`global_local+centering`: the 21x21 global and the 17x17 local view, each centred on the UAV's
cell; `agents.processing`) a symmetry is a flip or a transpose of the last two axes, exactly; on the
uncentred views it is not (their pooling and crop are not centred on the UAV), so those variants
are refused.

Symmetry t in 0..7 acts on arrays indexed [..., y, x]: bit 0 reverses x, bit 1 reverses y, bit 2
then swaps x and y. Actions (docs/spec.md §3): 0 hover, 1 +x, 2 +y, 3 -x, 4 -y, 5 land.

Two uses: `symmetric_mean` averages a network's Q-values over the eight views of one state (an
inference-time probe, `RTNPolicy(symmetry="d4")`), and `augment` shows each replayed transition to the
network through a random symmetry (`TrainConfig.symmetry_augment`), so that what is learned in one
corner of the map is learned in its mirror images too.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

__all__ = ["NUM_SYMMETRIES", "SYMMETRIC_VARIANTS", "ACTION_PERMUTATIONS", "check_symmetric_variant",
           "transform", "symmetric_mean", "augment"]

NUM_SYMMETRIES = 8
#: The variants whose views are centred on the UAV's cell, where every symmetry is exact.
SYMMETRIC_VARIANTS = ("centering", "global_local+centering")


def _permutation(t: int) -> tuple[int, ...]:
    """pi_t as a tuple: pi_t[a] is the action that does in T_t s what a does in s."""
    perm = list(range(6))
    if t & 1:   # x reversed: +x <-> -x
        perm = [{1: 3, 3: 1}.get(a, a) for a in perm]
    if t & 2:   # y reversed: +y <-> -y
        perm = [{2: 4, 4: 2}.get(a, a) for a in perm]
    if t & 4:   # x and y swapped: +x <-> +y, -x <-> -y
        perm = [{1: 2, 2: 1, 3: 4, 4: 3}.get(a, a) for a in perm]
    return tuple(perm)


ACTION_PERMUTATIONS = np.array([_permutation(t) for t in range(NUM_SYMMETRIES)], dtype=np.int64)  # [8, 6]
"""[t, a]: the action in the transformed state T_t s that corresponds to action a in s."""


def check_symmetric_variant(variant: str, what: str) -> None:
    """ValueError naming `what` unless `variant` has centred views (SYMMETRIC_VARIANTS)."""
    if variant not in SYMMETRIC_VARIANTS:
        raise ValueError(f"{what} needs a variant with centred views ({', '.join(SYMMETRIC_VARIANTS)}); "
                         f"variant {variant!r} is not symmetric about the UAV's cell")


def transform(x: torch.Tensor, t: int) -> torch.Tensor:
    """T_t of x [..., H, W] (indexed [y, x], H = W): flips, then a transpose; a new tensor."""
    if t & 1:
        x = x.flip(-1)
    if t & 2:
        x = x.flip(-2)
    if t & 4:
        x = x.transpose(-1, -2)
    return x.contiguous(memory_format=torch.channels_last) if x.dim() == 4 and _channels_last(x) else x.contiguous()


def _channels_last(x: torch.Tensor) -> bool:
    return x.dim() == 4 and x.shape[1] > 1 and x.stride(1) == 1


def symmetric_mean(q_of, views: Sequence, k: int) -> torch.Tensor:
    """Mean over the eight symmetries of Q(T_t s)[pi_t(a)]: float32 [k, A].

    views: one branch after another, each a tensor [k, C, H, W] or a tuple of them (e.g. a packed
    (binary, energy) pair); q_of(views8) -> [8k, A] evaluates the same structure with 8k rows (the
    eight transformed copies, symmetry t in rows t*k .. t*k + k - 1)."""
    def stack(v):
        if isinstance(v, (tuple, list)):
            return type(v)(stack(u) for u in v)
        return torch.cat([transform(v, t) for t in range(NUM_SYMMETRIES)])

    q = q_of([stack(v) for v in views]).float()
    perm = torch.from_numpy(ACTION_PERMUTATIONS).to(q.device)
    # row block t holds Q(T_t s, .); Q(T_t s, pi_t(a)) is its column pi_t[a]
    return torch.stack([q[t * k:(t + 1) * k].index_select(1, perm[t]) for t in range(NUM_SYMMETRIES)]).mean(0)


def augment(views: Sequence[torch.Tensor], next_views: Sequence[torch.Tensor], action: torch.Tensor,
            symmetry: np.ndarray) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...], torch.Tensor]:
    """A minibatch seen through one symmetry per transition: (views, next_views, action) of
    T_t s, T_t s', pi_t(a) with t = symmetry[i] for row i.

    views, next_views: float branch tensors [B, C, H, W] (any dtype or memory format, kept); action:
    int64 [B]; symmetry: int [B] in 0..7. Energy, reward, done and Eq. 5's land flag do not change
    (land is not a move), and Double DQN's argmax at s' is taken in the transformed frame too."""
    sym = torch.from_numpy(np.asarray(symmetry, dtype=np.int64))
    rows = [torch.nonzero(sym == t).flatten() for t in range(NUM_SYMMETRIES)]

    def apply(x: torch.Tensor) -> torch.Tensor:
        out = x.clone()
        for t in range(1, NUM_SYMMETRIES):
            if len(rows[t]):
                idx = rows[t].to(x.device)
                out.index_copy_(0, idx, transform(x.index_select(0, idx), t))
        return out

    perm = torch.from_numpy(ACTION_PERMUTATIONS).to(action.device)
    new_action = perm[sym.to(action.device), action]
    return tuple(apply(v) for v in views), tuple(apply(v) for v in next_views), new_action
