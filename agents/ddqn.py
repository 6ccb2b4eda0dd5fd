"""The DDQN math of RTN-Explorer (paper Eq. 26-27 and the soft target update; docs/spec.md §10).

Small pure functions shared by the trainer's reference gradient step (`agents.trainer`) and the
fast step that can replace it (`agents.fast.step`)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ddqn_target", "advantage_learning_target", "td_loss", "soft_update_"]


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


def advantage_learning_target(y: torch.Tensor, q_target: torch.Tensor, action: torch.Tensor,
                              alpha: float) -> torch.Tensor:
    """Advantage learning (Baird 1999; Bellemare et al. 2016, "Increasing the action gap"):
    y + alpha * (Q_target(s, a) - max_b Q_target(s, b)), which leaves the greedy action's target as
    Eq. 26 and lowers every other action's by alpha times its gap, so the learned gaps grow by about
    1 / (1 - alpha) and an approximation error must be that much larger to flip an argmax.

    y [B] the DDQN target (`ddqn_target`), q_target [B, A] the target network's Q-values of s with
    unavailable actions at -inf (`agents.policy.mask_unavailable`), action int [B] the taken action,
    alpha in [0, 1) (0: y unchanged).
    """
    taken = q_target.gather(1, action.long().unsqueeze(1)).squeeze(1)
    return y + alpha * (taken - q_target.max(dim=1).values)


def td_loss(q: torch.Tensor, action: torch.Tensor, target: torch.Tensor,
            weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 27: mean over the batch of (Q(s, a) - y)^2 on the taken action; returns (loss, Q(s, a) [B]).
    weight [B] (prioritized replay's importance-sampling weights): the mean of weight * (Q(s, a) - y)^2."""
    q_taken = q.gather(1, action.long().unsqueeze(1)).squeeze(1)
    if weight is None:
        return F.mse_loss(q_taken, target), q_taken
    return (weight * (q_taken - target).square()).mean(), q_taken


@torch.no_grad()
def soft_update_(target: nn.Module, online: nn.Module, tau: float) -> None:
    """theta_target <- (1 - tau) * theta_target + tau * theta_online, in place, every parameter."""
    tp = [p for p in target.parameters()]
    op = [p for p in online.parameters()]
    torch._foreach_lerp_(tp, op, tau)
