"""Uncentred inference with each environment's convolutions run once (`uncentred_q`).

Without centering every UAV of a team sees the same views (docs/spec.md §7: the raw map, or its
pooled global view and the raw map's central crop; only the energy scalar is the UAV's own), so the
convolutions of `none` and `global_local` give the same features for all UAVs of an environment.
With k UAVs in an environment they run once instead of k times, and the dense head reads each UAV's
copy of them with its own energy.

Those Q-values equal the per-UAV path's (`agents.fast.fused_q`) bit for bit where oneDNN computes a
sample's convolution independently of the batch it is in; `RTNPolicy` checks that on its first
batch and otherwise keeps the per-UAV path (`agents.policy`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from agents.fast.flatten import flatten_features
from agents.processing import process_packed, uses_centering, views_to_float

__all__ = ["uncentred_q"]


def uncentred_q(net, params: dict[str, torch.Tensor], q_maps: torch.Tensor, envs: torch.Tensor,
                energy: torch.Tensor, *, g: int, l: int, energy_scale: int, rows: int,
                channels_last: bool = True) -> torch.Tensor:
    """Q-values float32 ``[k, A]`` of k UAVs of an uncentred `net` (weights `params`, float32), the
    values of `agents.fast.fused_q` on their views.

    q_maps: int16 ``[E, C, M, M]`` (`quantize_maps` of the observation); envs: long ``[k]``, the row of
    q_maps each UAV is in; energy: float32 ``[k]``, the scalar input; g, l: the global cell and local
    size of global_local's views; rows >= k: the batch the dense head runs at (the per-UAV path's
    padded batch, so that its matrix products see the same shapes); channels_last: the memory format
    the per-UAV path convolves in."""
    if uses_centering(net.variant):
        raise ValueError(f"uncentred_q: variant {net.variant!r} centres each UAV's view (agents.fast.centered)")
    used, row_env = torch.unique(envs, return_inverse=True)
    # each environment's views once (an uncentred variant ignores the positions)
    packed = process_packed(q_maps.index_select(0, used), torch.zeros((len(used), 2), dtype=torch.long), net.variant,
                            g, l, energy_scale=energy_scale)
    views = views_to_float(packed, net.variant, g, energy_scale=energy_scale, channels_last=channels_last)
    conv_pw = torch.ops.mkldnn._convolution_pointwise
    convs, linears = net.layers()
    feats = []
    for names, x in zip(convs, views):
        for n in names:
            x = conv_pw(x, params[n + ".weight"], params[n + ".bias"], [0, 0], [1, 1], [1, 1], 1, "relu", [], "")
        feats.append(flatten_features(x))                             # [U, D_branch], one row per environment
    k = int(envs.shape[0])
    per_env = torch.cat(feats, dim=1)
    h = torch.zeros(rows, per_env.shape[1] + 1, dtype=torch.float32)
    h[:k, :-1] = per_env.index_select(0, row_env)
    h[:k, -1] = energy
    linear_pw = torch.ops.mkldnn._linear_pointwise
    for name in linears[:-1]:
        h = linear_pw(h, params[name + ".weight"], params[name + ".bias"], "relu", [], "")
    q = F.linear(h, params[linears[-1] + ".weight"], params[linears[-1] + ".bias"])
    return q[:k]
