"""The trainer's fast gradient step: the same DDQN step as `agents.trainer.Trainer.reference_step`,
with this machine's speed tricks (the one call the trainer swaps in; `fast_step` decides).

- bf16: both networks' weights cast to bf16 once per step (the online cast is differentiable, so its
  gradient reaches the fp32 master weights): what bf16 autocast computes, without its per-forward casts.
- `agents.fast.fused_q`: both networks on s' in one pass of oneDNN's fused kernels, where the probe
  (`agents.fast.kernels`) found them running and correct here.
- `agents.fast.fused_update`: Adam + soft update + the next bf16 copies in one C pass (bf16, CPU, eager).

Bit-identical to the reference step in bf16, equal to float32 rounding in fp32 (tests/test_trainer.py).
"""
from __future__ import annotations

import torch

from agents.ddqn import advantage_learning_target, ddqn_target, soft_update_, td_loss
from agents.fast import fused_update
from agents.fast.fused_q import fused_available, fused_q
from agents.network import cast_params, q_with_params
from agents.policy import mask_unavailable

__all__ = ["FastStep", "fast_step"]


class FastStep:
    """Callable (batch, gamma, tau, alpha) -> (loss, mean Q(s, a), TD errors Q(s, a) - y [B]), detached.

    batch: an `agents.replay.Batch` with float views in `dtype`; gamma: float or [B] (n-step discounts);
    alpha: advantage learning (`TrainConfig.advantage_learning`, 0: Eq. 26).
    """

    def __init__(self, online, target, optimizer, dtype: torch.dtype, fused: bool,
                 update: fused_update.FusedUpdate | None):
        self.online, self.target, self.optimizer = online, target, optimizer
        self.dtype, self.fused, self.update = dtype, fused, update

    def acting_weights(self) -> dict[str, torch.Tensor] | None:
        """The fused update's current bf16 copy of the online weights (collection acts with it), or None."""
        return None if self.update is None else self.update.weights()[0]

    def __call__(self, b, gamma, tau: float, alpha: float = 0.0):
        bf16 = self.dtype == torch.bfloat16
        if self.update is not None:  # bf16 copies the last fused update wrote; gradients land on them
            online, target = self.update.weights()
        else:
            online = cast_params(self.online, self.dtype) if bf16 else self.online.param_dict()
            with torch.no_grad():
                target = cast_params(self.target, self.dtype) if bf16 else self.target.param_dict()
        with torch.no_grad():
            online_now = {n: p.detach() for n, p in online.items()}
            if self.fused:
                q_next_online, q_next_target = fused_q(self.online, [online_now, target], b.next_views, b.next_energy)
            else:
                q_next_online = q_with_params(self.online, online_now, b.next_views, b.next_energy)
                q_next_target = q_with_params(self.online, target, b.next_views, b.next_energy)
            q_next_online = mask_unavailable(q_next_online.float(), b.next_land_ok)
            y = ddqn_target(b.reward, b.done, q_next_online, q_next_target.float(), gamma)
            if alpha:
                q_now_target = q_with_params(self.online, target, b.views, b.energy).float()
                y = advantage_learning_target(y, mask_unavailable(q_now_target, b.land_ok), b.action, alpha)
        q = q_with_params(self.online, online, b.views, b.energy).float()
        loss, q_taken = td_loss(q, b.action, y, b.weight)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.update is not None:
            self.update.step(tau)  # the same Adam step and soft update, and the next bf16 copies
        else:
            self.optimizer.step()
            soft_update_(self.target, self.online, tau)
        q_taken = q_taken.detach()
        return loss.detach(), q_taken.mean(), q_taken - y


def fast_step(online, target, optimizer, *, precision: str, device: torch.device, compile: bool,
              fused_adam: bool, amsgrad: bool, want_fused_update: bool) -> tuple[FastStep | None, str]:
    """The fast step for this machine and recipe, or None where it would only be the reference step
    (fp32 without fused kernels: CUDA, the portable path); and the fused update's note ("on", "off"
    or why not). Under torch.compile the oneDNN and C paths stay out (compile fuses itself)."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    fused = not compile and fused_available(torch.empty(0, dtype=dtype, device=device))
    update, note = None, "off"
    if want_fused_update:
        if compile or device.type != "cpu" or precision != "bf16" or not fused_adam or not amsgrad:
            note = "not applicable (needs bf16, eager, CPU, fused_adam, amsgrad)"
        elif not fused_update.verified():
            note = f"unavailable: {fused_update.unavailable_reason()}"
        else:
            update, note = fused_update.FusedUpdate(online, target, optimizer), "on"
    if not (fused or update is not None or dtype == torch.bfloat16):
        return None, note
    return FastStep(online, target, optimizer, dtype, fused, update), note
