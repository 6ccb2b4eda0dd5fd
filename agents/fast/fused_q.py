"""The Q-network's forward for inference with oneDNN's fused kernels (`fused_q`), where the probe
(`agents.fast.kernels`) found them running and correct on this machine."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from agents.fast.flatten import flatten_features
from agents.fast.kernels import kernels

__all__ = ["fused_available", "fused_q"]


def _scalar_column(scalar: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return (scalar.unsqueeze(1) if scalar.dim() == 1 else scalar).to(dtype)


def fused_available(x: torch.Tensor) -> bool:
    """Whether ``fused_q`` runs on tensors like `x`: a CPU tensor of a dtype whose fused kernels
    the probe ran here and found correct (`agents.fast.kernels`)."""
    if x.device.type != "cpu":
        return False
    k = kernels()
    return (x.dtype == torch.float32 and k.fused_fp32) or (x.dtype == torch.bfloat16 and k.fused_bf16)


def fused_q(net, params: Sequence[dict[str, torch.Tensor]], branches: Sequence[torch.Tensor],
            scalar: torch.Tensor) -> list[torch.Tensor]:
    """Q-values ``[B, A]`` of ``len(params)`` networks of net's architecture (weights ``params[i]``, e.g.
    the online and the target network, in the branches' dtype) on the same input, for inference only.

    The values of ``q_with_params`` for each (tests), with fewer passes over memory: oneDNN's fused
    convolution + ReLU and linear + ReLU, and the first convolution of each branch run once for all
    networks with their filters stacked (one pass over the input), the later ones as one grouped
    convolution. Needs ``fused_available(branches[0])``."""
    if not params:
        raise ValueError("fused_q needs the weights of at least one network")
    conv_pw = torch.ops.mkldnn._convolution_pointwise
    linear_pw = torch.ops.mkldnn._linear_pointwise
    convs, linears = net.layers()
    k = len(params)
    feats: list[list[torch.Tensor]] = [[] for _ in range(k)]
    for names, x in zip(convs, branches):
        for j, n in enumerate(names):
            w = params[0][n + ".weight"] if k == 1 else torch.cat([p[n + ".weight"] for p in params])
            b = params[0][n + ".bias"] if k == 1 else torch.cat([p[n + ".bias"] for p in params])
            x = conv_pw(x, w, b, [0, 0], [1, 1], [1, 1], 1 if j == 0 else k, "relu", [], "")
        c = x.shape[1] // k
        for i in range(k):
            feats[i].append(flatten_features(x[:, i * c:(i + 1) * c]))
    col = _scalar_column(scalar, feats[0][0].dtype)
    out = []
    for p, f in zip(params, feats):
        h = torch.cat(f + [col], dim=1)
        for n in linears[:-1]:
            h = linear_pw(h, p[n + ".weight"], p[n + ".bias"], "relu", [], "")
        out.append(F.linear(h, p[linears[-1] + ".weight"], p[linears[-1] + ".bias"]))
    return out
