"""The DDQN math of RTN-Explorer (paper Eq. 26-27 and the soft target update; docs/spec.md §10).

Small pure functions shared by the trainer's reference gradient step (`agents.trainer`) and the
fast step that can replace it (`agents.fast.step`)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ddqn_target", "td_loss", "soft_update_"]


def ddqn_target(reward: torch.Tensor, done: torch.Tensor, q_next_online: torch.Tensor,
                q_next_target: torch.Tensor, gamma: float | torch.Tensor) -> torch.Tensor:
    """Eq. 26: y = r + gamma * Q_target(s', argmax_a' Q_online(s', a')), and y = r when done.

    reward [B], done [B] bool (the UAV landed or crashed: its last step, no bootstrap), gamma a float
    or [B] (n-step returns: gamma^k of each sample's walk, `agents.replay`),
    q_next_online / q_next_target [B, A] Q-values of s' from the online / target network.
    """
    best = q_next_online.argmax(dim=1, keepdim=True)
    value = q_next_target.gather(1, best).squeeze(1)
    return reward + gamma * (~done).to(value.dtype) * value


def td_loss(q: torch.Tensor, action: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 27: mean over the batch of (Q(s, a) - y)^2 on the taken action; returns (loss, Q(s, a) [B])."""
    q_taken = q.gather(1, action.long().unsqueeze(1)).squeeze(1)
    return F.mse_loss(q_taken, target), q_taken


@torch.no_grad()
def soft_update_(target: nn.Module, online: nn.Module, tau: float) -> None:
    """theta_target <- (1 - tau) * theta_target + tau * theta_online, in place, every parameter."""
    tp = [p for p in target.parameters()]
    op = [p for p in online.parameters()]
    torch._foreach_lerp_(tp, op, tau)
