"""Q-network of the paper's Fig. 2 / Table 1 (docs/spec.md §9) for the four Table 2 variants.

Per map branch: ``conv_layers`` x [Conv2d(``kernels`` filters, ``kernel_size`` x ``kernel_size``,
stride 1, no padding) + ReLU], flattened. Global-local variants have two branches (global, local)
with separate weights; the others one. The flattened branches and the scalar(s) are concatenated
and passed through ``hidden_layers`` x [Linear(``hidden``) + ReLU] and a linear layer of
``n_actions`` Q-values. For RTN-Explorer (``global_local+centering``, M = 32) this has exactly
1,175,302 trainable parameters: branches 21x21 -> 13x13 and 17x17 -> 9x9, 2,704 + 1,296 = 4,000
features, + 1 scalar.

Weights use PyTorch's default initialisation (the paper does not state one) [choice].
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from agents.fast.flatten import flatten_features
from agents.processing import (
    DEFAULT_GLOBAL_CELL,
    DEFAULT_LOCAL_SIZE,
    VARIANTS,
    branch_shapes,
    validate_variant,
)

__all__ = ["QNetwork", "count_parameters", "parameter_counts", "RTN_EXPLORER_PARAMETERS", "cast_params",
           "params_of", "q_with_params"]

#: Trainable parameters of RTN-Explorer stated by the paper (800*n + 256*s + 1,170,246, n=6, s=1).
RTN_EXPLORER_PARAMETERS: int = 1_175_302


class QNetwork(nn.Module):
    """Q(s, .) for one map-processing variant.

    Args:
        variant: one of ``agents.processing.VARIANTS``.
        map_size: M, side of the raw map. channels: map channels C. scalars: scalar inputs S.
        n_actions: Q-values out. g, l: global pooling cell and local crop side (docs/spec.md §8).
        kernels, kernel_size, conv_layers: per-branch convolution stack (16, 5, 2 in the paper).
        hidden, hidden_layers: dense stack (256, 3 in the paper).

    ``forward(branches, scalar)``: branches as returned by ``agents.processing.process`` (float
    ``[B, C, H, W]`` each, shapes ``self.branch_shapes``), scalar ``[B, S]`` (own energy / 450);
    returns Q-values ``[B, n_actions]``.
    """

    def __init__(
        self,
        variant: str,
        map_size: int = 32,
        channels: int = 6,
        scalars: int = 1,
        n_actions: int = 6,
        g: int = DEFAULT_GLOBAL_CELL,
        l: int = DEFAULT_LOCAL_SIZE,
        kernels: int = 16,
        kernel_size: int = 5,
        conv_layers: int = 2,
        hidden: int = 256,
        hidden_layers: int = 3,
    ) -> None:
        super().__init__()
        self.variant = validate_variant(variant)
        self.map_size = map_size
        self.channels = channels
        self.scalars = scalars
        self.n_actions = n_actions
        self.branch_shapes: tuple[tuple[int, int, int], ...] = branch_shapes(
            variant, map_size, channels, g, l
        )
        shrink = conv_layers * (kernel_size - 1)
        self.branches = nn.ModuleList()
        features = 0
        for c, h, w in self.branch_shapes:
            if h - shrink < 1 or w - shrink < 1:
                raise ValueError(
                    f"branch of {h}x{w} is too small for {conv_layers} convolutions of "
                    f"{kernel_size}x{kernel_size} (variant {variant!r}, map_size {map_size})"
                )
            layers: list[nn.Module] = []
            in_c = c
            for _ in range(conv_layers):
                layers += [nn.Conv2d(in_c, kernels, kernel_size, stride=1, padding=0), nn.ReLU()]
                in_c = kernels
            layers.append(nn.Flatten())
            self.branches.append(nn.Sequential(*layers))
            features += kernels * (h - shrink) * (w - shrink)
        self.map_features = features
        dense: list[nn.Module] = []
        in_f = features + scalars
        for _ in range(hidden_layers):
            dense += [nn.Linear(in_f, hidden), nn.ReLU()]
            in_f = hidden
        dense.append(nn.Linear(in_f, n_actions))
        self.head = nn.Sequential(*dense)
        self._layers: tuple[list[list[str]], list[str]] | None = None  # see layers()
        self._params: dict[str, nn.Parameter] | None = None  # see param_dict()

    def forward(self, branches: Sequence[torch.Tensor], scalar: torch.Tensor) -> torch.Tensor:
        """branches: tuple of ``[B, C, H, W]`` float; scalar ``[B, S]`` (or ``[B]`` if S = 1) -> ``[B, A]``."""
        if len(branches) != len(self.branches):
            raise ValueError(
                f"variant {self.variant!r} takes {len(self.branches)} map branch(es); got {len(branches)}"
            )
        if scalar.dim() == 1:
            scalar = scalar.unsqueeze(1)
        feats = [net(x) for net, x in zip(self.branches, branches)]
        feats.append(scalar.to(feats[0].dtype))
        return self.head(torch.cat(feats, dim=1))

    def param_dict(self) -> dict[str, nn.Parameter]:
        """``dict(self.named_parameters())``, built once instead of walking the modules on every
        collection step. The parameters stay the same objects through ``.to()``,
        ``load_state_dict`` and ``copy.deepcopy``, so the dict stays valid."""
        if self._params is None:
            self._params = dict(self.named_parameters())
        return self._params

    def layers(self) -> tuple[list[list[str]], list[str]]:
        """Parameter-name prefixes of the layers, in order: ``([[conv, ...] per branch], [linear, ...])``;
        ``prefix + ".weight"`` / ``".bias"`` are keys of ``named_parameters()``."""
        if self._layers is None:
            convs = [[f"branches.{b}.{i}" for i, m in enumerate(branch) if isinstance(m, nn.Conv2d)]
                     for b, branch in enumerate(self.branches)]
            linears = [f"head.{i}" for i, m in enumerate(self.head) if isinstance(m, nn.Linear)]
            self._layers = (convs, linears)
        return self._layers


# ----------------------------------------------------------------------------------------------
# The same network as functions of explicit weights (the trainer's fast path)
# ----------------------------------------------------------------------------------------------


def params_of(net: nn.Module) -> dict[str, torch.Tensor]:
    """``{name: parameter}`` of any module (a `QNetwork`'s cached ``param_dict()``)."""
    return net.param_dict() if isinstance(net, QNetwork) else dict(net.named_parameters())


def cast_params(net: nn.Module, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """``{name: parameter.to(dtype)}`` of every parameter, differentiable (the gradient of a cast
    weight flows back to the fp32 master weight): one cast per weight per gradient step, where
    bf16 autocast casts the target network's weights in every forward."""
    return {n: p.to(dtype) for n, p in params_of(net).items()}


def _scalar_column(scalar: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return (scalar.unsqueeze(1) if scalar.dim() == 1 else scalar).to(dtype)


def q_with_params(net: QNetwork, params: dict[str, torch.Tensor], branches: Sequence[torch.Tensor],
                  scalar: torch.Tensor) -> torch.Tensor:
    """``net(branches, scalar)`` computed with the weights `params` (e.g. ``cast_params``) instead of
    net's own, differentiable with respect to them; the arithmetic is the dtype of the weights and
    branches (both bf16: what bf16 autocast computes). ``[B, A]``."""
    convs, linears = net.layers()
    feats = []
    for names, x in zip(convs, branches):
        for n in names:
            x = torch.relu(F.conv2d(x, params[n + ".weight"], params[n + ".bias"]))
        feats.append(flatten_features(x))
    h = torch.cat(feats + [_scalar_column(scalar, feats[0].dtype)], dim=1)
    for i, n in enumerate(linears):
        h = F.linear(h, params[n + ".weight"], params[n + ".bias"])
        if i < len(linears) - 1:
            h = torch.relu(h)
    return h


def count_parameters(module: nn.Module) -> int:
    """Number of trainable (``requires_grad``) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def parameter_counts(map_size: int = 32, **kwargs) -> dict[str, int]:
    """Trainable parameters of ``QNetwork`` for every variant: ``{variant: count}``.

    kwargs are passed to ``QNetwork`` (channels, scalars, g, l, ...).
    """
    return {v: count_parameters(QNetwork(v, map_size=map_size, **kwargs)) for v in VARIANTS}
