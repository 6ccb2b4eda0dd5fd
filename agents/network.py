"""Q-network of the paper's Fig. 2 / Table 1 (SPEC section 9) for the four Table 2 variants.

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
from torch import nn

from agents.processing import (
    DEFAULT_GLOBAL_CELL,
    DEFAULT_LOCAL_SIZE,
    VARIANTS,
    branch_shapes,
    validate_variant,
)

__all__ = ["QNetwork", "count_parameters", "parameter_counts", "RTN_EXPLORER_PARAMETERS"]

#: Trainable parameters of RTN-Explorer stated by the paper (800*n + 256*s + 1,170,246, n=6, s=1).
RTN_EXPLORER_PARAMETERS: int = 1_175_302


class QNetwork(nn.Module):
    """Q(s, .) for one map-processing variant.

    Args:
        variant: one of ``agents.processing.VARIANTS``.
        map_size: M, side of the raw map. channels: map channels C. scalars: scalar inputs S.
        n_actions: Q-values out. g, l: global pooling cell and local crop side (SPEC section 8).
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


def count_parameters(module: nn.Module) -> int:
    """Number of trainable (``requires_grad``) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def parameter_counts(map_size: int = 32, **kwargs) -> dict[str, int]:
    """Trainable parameters of ``QNetwork`` for every variant: ``{variant: count}``.

    kwargs are passed to ``QNetwork`` (channels, scalars, g, l, ...).
    """
    return {v: count_parameters(QNetwork(v, map_size=map_size, **kwargs)) for v in VARIANTS}
