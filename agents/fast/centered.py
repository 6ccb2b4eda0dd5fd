"""Centering-only inference with each environment's convolutions run once (`centered_q`).

Map centering (Eq. 17-19) translates the team's map so that the UAV's cell is the centre of a
(2M-1) x (2M-1) view padded with `PAD_VALUES`, and a valid convolution commutes with translations.
So the convolution stack of the centering-only network, run once on an environment's map with a
margin of s = conv_layers * (kernel - 1) pad cells on every side, holds the feature maps of all its
UAVs: each UAV's is the (M + s) x (M + s) block its receptive fields reach, placed at the UAV's
offset, and outside that block one value per channel (the stack's output on pad cells alone). Every
UAV of a team sees the same map (docs/spec.md §7), so with k UAVs in an environment the convolutions
cost one (M + 2s)^2 input instead of k (2M - 1)^2 ones (48^2 against k * 63^2 at M = 32) and the
dense head reads the same features.

Those features equal the per-UAV path's bit for bit only where the convolution kernel computes every
output from its receptive field alone, independently of the input's extent. `RTNPolicy` checks that
on its first batch and otherwise keeps the per-UAV path (`agents.policy`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from agents.processing import PAD_VALUES, process_packed, views_to_float

__all__ = ["centered_q"]


def _conv_stack(x: torch.Tensor, params: dict[str, torch.Tensor], names: list[str], channels_last: bool) -> torch.Tensor:
    conv_pw = torch.ops.mkldnn._convolution_pointwise
    x = x.contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    for n in names:
        x = conv_pw(x, params[n + ".weight"], params[n + ".bias"], [0, 0], [1, 1], [1, 1], 1, "relu", [], "")
    return x


def centered_q(net, params: dict[str, torch.Tensor], q_maps: torch.Tensor, envs: torch.Tensor,
               position: torch.Tensor, energy: torch.Tensor, *, energy_scale: int, rows: int,
               channels_last: bool = True) -> torch.Tensor:
    """Q-values float32 ``[k, A]`` of k UAVs of a centering-only `net` (weights `params`, float32), the
    values of `agents.fast.fused_q` on their centred views.

    q_maps: int16 ``[E, C, M, M]`` (`quantize_maps` of the observation); envs: long ``[k]``, the row of
    q_maps each UAV is in; position: long ``[k, 2]`` its cell (x, y); energy: float32 ``[k]``, the
    scalar input; rows >= k: the batch the dense head runs at (the per-UAV path's padded batch, so
    that its matrix products see the same shapes); channels_last: the memory format the per-UAV path
    convolves in (oneDNN picks its kernel by it, and their sums may round differently)."""
    convs, linears = net.layers()
    (names,) = convs
    s = sum(int(params[n + ".weight"].shape[-1]) - 1 for n in names)
    _, c, m, _ = q_maps.shape
    k = int(envs.shape[0])
    used, row_env = torch.unique(envs, return_inverse=True)
    # each environment's raw map as the network reads it: the `none` variant's view, whose values the
    # centred views share (process_packed ignores the positions of an uncentred variant)
    (maps,) = views_to_float(process_packed(q_maps.index_select(0, used), torch.zeros((len(used), 2), dtype=torch.long),
                                            "none", energy_scale=energy_scale), "none", energy_scale=energy_scale)
    pad = torch.tensor(PAD_VALUES, dtype=torch.float32).view(1, c, 1, 1)
    framed = pad.expand(len(used), c, m + 2 * s, m + 2 * s).clone()
    framed[:, :, s:s + m, s:s + m] = maps
    blocks = _conv_stack(framed, params, names, channels_last)                       # [U, F, M + s, M + s]
    outside = _conv_stack(pad.expand(1, c, s + 1, s + 1), params, names, channels_last)  # [1, F, 1, 1]
    n = 2 * m - 1 - s                                                 # side of a UAV's feature map
    f = blocks.shape[1]
    feats = outside.reshape(1, f, 1, 1).expand(rows, f, n, n).contiguous()
    side = m + s
    for r in range(k):
        x, y = int(position[r, 0]), int(position[r, 1])
        oy, ox = m - 1 - s - y, m - 1 - s - x                         # where block row/col 0 lands
        r0, r1, c0, c1 = max(0, oy), min(n, oy + side), max(0, ox), min(n, ox + side)
        feats[r, :, r0:r1, c0:c1] = blocks[int(row_env[r]), :, r0 - oy:r1 - oy, c0 - ox:c1 - ox]
    col = torch.zeros(rows, 1, dtype=torch.float32)
    col[:k, 0] = energy
    h = torch.cat([feats.flatten(1), col], dim=1)
    linear_pw = torch.ops.mkldnn._linear_pointwise
    for name in linears[:-1]:
        h = linear_pw(h, params[name + ".weight"], params[name + ".bias"], "relu", [], "")
    q = F.linear(h, params[linears[-1] + ".weight"], params[linears[-1] + ".bias"])
    return q[:k]
