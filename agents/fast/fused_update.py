"""The end of a bf16 gradient step on the CPU in one pass over memory (the `cpu` preset's fast path).

After ``loss.backward()`` a bf16 DDQN step on the CPU otherwise makes five passes over the
1.17 M weights: the gradient cast to float32, fused Adam(amsgrad) on the float32 master weights,
the soft target update (lerp), and the next step's casts of both networks to bf16. Those passes
are memory-bound. `FusedUpdate` does all of it in one pass of a small C loop per weight tensor,
reading the bf16 gradients straight from the bf16 weight copies the forward used (so autograd
casts no gradient either); its gain was measured with ``python -m agents.bench ab --rev ed56a73``
(results/bench/ab-2026-12-16-*-fused-update-*.json).

The result is bit-identical to ``torch.optim.Adam(amsgrad=True, fused=True).step()`` followed by
``torch._foreach_lerp_(target, online, tau)`` and the two ``.to(torch.bfloat16)`` casts
(tests/test_fused_update.py): the loop repeats torch's CPU kernels' float32 operations in their
order, with the fused multiply-adds their build uses (including the scalar tail of the last
``numel % 16`` elements of each tensor), and bf16 round-to-nearest-even. It is compiled once per
machine by `agents.fast.native`; without a C compiler, `available()` is False and the trainer keeps the
unfused path.
"""
from __future__ import annotations

import ctypes
import math

import numpy as np
import torch

from agents.fast import native
from agents.fast.kernels import portable_forced

__all__ = ["available", "unavailable_reason", "verified", "FusedUpdate", "C_SOURCE"]

C_SOURCE = r"""
#include <stdint.h>
#include <math.h>
#include <string.h>

static inline uint16_t to_bf16(float f) {            /* round to nearest even; NaN -> 0x7fc0 */
    uint32_t u; memcpy(&u, &f, 4);
    uint32_t r = (u + 0x7fffu + ((u >> 16) & 1u)) >> 16;
    return (uint16_t)(((u & 0x7fffffffu) > 0x7f800000u) ? 0x7fc0u : r);
}
static inline float from_bf16(uint16_t h) { uint32_t u = ((uint32_t)h) << 16; float f; memcpy(&f, &u, 4); return f; }

/* torch's CPU kernels, float32: exp_avg.lerp_(grad, 1 - beta1) as fma(c1, g - m, m); exp_avg_sq as
   fma(c2 * g, g, v * beta2) in the vectorised body (16 wide, then 8 wide in the tail) and
   fma(v, beta2, (c2 * g) * g) in the last n % 8 scalar elements; max; param += (-step_size * m) / (sqrt(vmax) / bc2_sqrt + eps); target.lerp_(param, tau)
   as fma(tau, p - t, t). */
#define BODY(VFORM) {                                                        \
    float g = from_bf16(g16[i]);                                            \
    float m0 = m[i], v0 = v[i], x0 = vmax[i], t0 = t[i];                    \
    float mi = fmaf(c1, g - m0, m0);                                        \
    float vi = VFORM;                                                       \
    float vm = (x0 > vi || x0 != x0) ? x0 : vi;                             \
    float pi = p[i] + neg_ss * mi / (sqrtf(vm) / bc2s + eps);               \
    float ti = fmaf(tau, pi - t0, t0);                                      \
    m[i] = mi; v[i] = vi; vmax[i] = vm; p[i] = pi; t[i] = ti;               \
    p16[i] = to_bf16(pi); t16[i] = to_bf16(ti); }

static void one(int64_t n, float* restrict p, const uint16_t* restrict g16, float* restrict m,
                float* restrict v, float* restrict vmax, float* restrict t, uint16_t* restrict p16,
                uint16_t* restrict t16, float c1, float b2, float c2, float bc2s, float neg_ss, float eps,
                float tau) {
    const int64_t nv = n - n % 16, nv8 = nv + (n - nv) / 8 * 8;
    for (int64_t i = 0; i < nv8; i++) BODY(fmaf(c2 * g, g, v0 * b2))
    for (int64_t i = nv8; i < n; i++) BODY(fmaf(v0, b2, (c2 * g) * g))
}

/* k weight tensors; per tensor: numel, 8 pointers (p, g, m, v, vmax, t, p16, t16) and its
   (neg_step_size, bc2_sqrt). */
void rtn_adam_soft_update(int64_t k, const int64_t* numel, void* const* ptrs, const float* per_tensor,
                          float c1, float b2, float c2, float eps, float tau) {
    for (int64_t j = 0; j < k; j++) {
        void* const* q = ptrs + 8 * j;
        one(numel[j], (float*)q[0], (const uint16_t*)q[1], (float*)q[2], (float*)q[3], (float*)q[4],
            (float*)q[5], (uint16_t*)q[6], (uint16_t*)q[7], c1, b2, c2, per_tensor[2 * j + 1],
            per_tensor[2 * j], eps, tau);
    }
}
"""

_f, _i64, _p = ctypes.c_float, ctypes.c_int64, ctypes.c_void_p
_LOOP = native.Loop("fused_update", C_SOURCE, {"rtn_adam_soft_update": (None, [_i64, _p, _p, _p] + [_f] * 5)})
available = _LOOP.available
unavailable_reason = _LOOP.unavailable_reason


_verified: bool | None = None


def verified() -> bool:
    """Whether the C loop reproduces this torch build's kernels bit for bit here (checked once per
    process on weights of 1-40, 1,000 and 1,023 elements and a channels-last convolution weight,
    8 steps, gradients of every magnitude); the trainer uses it only then. torch's float32 order of
    operations depends on its build and the CPU's vector width, so another machine may fail this
    and keep the unfused path."""
    global _verified
    if portable_forced():
        return False
    if _verified is None:
        _verified = False
        if available():
            gen = torch.Generator().manual_seed(0)
            shapes = [(n,) for n in range(1, 41)] + [(1000,), (1023,), (16, 6, 5, 5)]

            def make():
                m = torch.nn.Module()
                for i, shape in enumerate(shapes):
                    w = torch.randn(shape, generator=torch.Generator().manual_seed(i)) * 0.05
                    if len(shape) == 4:
                        w = w.contiguous(memory_format=torch.channels_last)
                    m.register_parameter(f"w{i}", torch.nn.Parameter(w))
                return m

            ref, online = make(), make()
            ref_t, target = make(), make()
            with torch.no_grad():
                for a, b in zip(ref_t.parameters(), target.parameters()):
                    a.mul_(0.5)
                    b.mul_(0.5)
            ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-3, amsgrad=True, fused=True)
            fu = FusedUpdate(online, target, torch.optim.Adam(online.parameters(), lr=1e-3, amsgrad=True, fused=True))
            ok = True
            for _ in range(8):
                on16 = fu.weights()[0]
                for (n, p), w16 in zip(ref.named_parameters(), on16.values()):
                    scale = 10.0 ** torch.randint(-7, 1, p.shape, generator=gen).float()
                    g = (torch.randn(p.shape, generator=gen) * scale).to(torch.bfloat16)
                    g = g.contiguous(memory_format=torch.channels_last) if p.dim() == 4 else g
                    p.grad = g.float()
                    w16.grad = g
                ref_opt.step()
                with torch.no_grad():
                    torch._foreach_lerp_(list(ref_t.parameters()), list(ref.parameters()), 0.005)
                fu.step(0.005)
                on16, t16 = fu.weights()
                for p, q, a, b, w16, x16 in zip(ref.parameters(), online.parameters(), ref_t.parameters(),
                                                target.parameters(), on16.values(), t16.values()):
                    ok &= torch.equal(p, q) and torch.equal(a, b) and torch.equal(w16, q.detach().to(torch.bfloat16)) \
                        and torch.equal(x16, b.to(torch.bfloat16)) \
                        and all(torch.equal(v, fu.optimizer.state[q][k]) for k, v in ref_opt.state[p].items())
            _verified = bool(ok)
            if not ok:
                # built but not used: the trainer reads the reason, the bit-identity tests still run it
                _LOOP.error = "the C loop is not bit-identical to this torch build's fused Adam + lerp here"
    return _verified


def _dense(t: torch.Tensor) -> bool:
    return t.is_contiguous() or t.is_contiguous(memory_format=torch.channels_last)


class FusedUpdate:
    """Adam(amsgrad) + soft target update + bf16 weight copies of a DDQN online/target pair, in one pass.

    online, target: the float32 master networks (same architecture and memory format); optimizer:
    ``torch.optim.Adam`` over ``online.parameters()`` (one group, amsgrad, no weight decay, not
    maximize): its ``state`` holds the moments, as torch creates them, so checkpoints and
    ``state_dict()`` stay those of the plain optimizer.

    ``weights()`` -> (online_bf16, target_bf16): ``{name: bf16 tensor}``; the online copies are leaf
    tensors that require grad, so the backward pass leaves bf16 gradients on them. ``step(tau)``
    then updates everything from those gradients. The copies are recast whenever a float32 weight
    was changed by anything else (``load_state_dict``, a checkpoint), detected by the tensors'
    version counters.
    """

    def __init__(self, online: torch.nn.Module, target: torch.nn.Module, optimizer: torch.optim.Optimizer):
        lib = _LOOP.lib()
        if lib is None:
            raise RuntimeError(f"the fused update is unavailable: {_LOOP.error}")
        self._lib = lib
        if len(optimizer.param_groups) != 1:
            raise ValueError("FusedUpdate needs an optimizer with one parameter group")
        group = optimizer.param_groups[0]
        if not isinstance(optimizer, torch.optim.Adam) or not group["amsgrad"] or group["weight_decay"] != 0 \
                or group["maximize"] or group.get("differentiable") or group.get("capturable"):
            raise ValueError("FusedUpdate implements Adam(amsgrad=True, weight_decay=0, maximize=False) only")
        b1, b2 = group["betas"]
        if not 0.5 < b1 < 1 or not 0 <= b2 < 1:
            raise ValueError(f"FusedUpdate needs 0.5 < beta1 < 1 and 0 <= beta2 < 1; got {group['betas']}")
        self.optimizer = optimizer
        self.names = [n for n, _ in online.named_parameters()]
        self.params = [p for _, p in online.named_parameters()]
        self.targets = [p for _, p in target.named_parameters()]
        if [id(p) for p in group["params"]] != [id(p) for p in self.params]:
            raise ValueError("the optimizer must hold exactly online.parameters(), in order")
        for p, t in zip(self.params, self.targets):
            if p.dtype != torch.float32 or p.device.type != "cpu" or not _dense(p) or p.stride() != t.stride() \
                    or t.dtype != torch.float32 or p.shape != t.shape:
                raise ValueError("FusedUpdate needs dense float32 CPU weights of the same layout in both networks")
        self.online16 = [torch.empty_like(p, dtype=torch.bfloat16).requires_grad_(True) for p in self.params]
        self.target16 = [torch.empty_like(p, dtype=torch.bfloat16) for p in self.targets]
        self._versions: list[int] | None = None
        self._numel = np.array([p.numel() for p in self.params], dtype=np.int64)
        self._ptrs = np.zeros((len(self.params), 8), dtype=np.uint64)
        self._per_tensor = np.zeros((len(self.params), 2), dtype=np.float32)

    # -- the bf16 copies ------------------------------------------------------------------------
    def _current_versions(self) -> list[int]:
        return [p._version for p in self.params] + [t._version for t in self.targets]

    @torch.no_grad()
    def refresh(self) -> None:
        """Recast both bf16 copies from the float32 weights."""
        torch._foreach_copy_(self.online16, self.params)
        torch._foreach_copy_(self.target16, self.targets)
        self._versions = self._current_versions()

    def weights(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """(online, target) bf16 weights by parameter name, recast first if a float32 weight changed."""
        if self._versions != self._current_versions():
            self.refresh()
        return dict(zip(self.names, self.online16)), dict(zip(self.names, self.target16))

    # -- the update -----------------------------------------------------------------------------
    def _state(self, p: torch.Tensor) -> dict:
        st = self.optimizer.state[p]
        if not st:  # what torch.optim.Adam(fused=True) creates on its first step
            st["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            st["max_exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        return st

    @torch.no_grad()
    def step(self, tau: float) -> None:
        """One Adam step from the bf16 gradients on the online copies, then target <- lerp(target,
        online, tau), then both bf16 copies; the gradients are cleared."""
        if not 0 <= tau < 0.5:
            raise ValueError(f"FusedUpdate needs 0 <= tau < 0.5; got {tau}")
        if self._versions != self._current_versions():
            raise RuntimeError("a float32 weight changed between weights() and step(); call weights() first")
        group = self.optimizer.param_groups[0]
        lr, (b1, b2), eps = float(group["lr"]), group["betas"], group["eps"]
        states = [self._state(p) for p in self.params]
        steps = [st["step"] for st in states]
        torch._foreach_add_(steps, 1)
        ptrs, per = self._ptrs, self._per_tensor
        for j, (p, st, w16, t, t16) in enumerate(zip(self.params, states, self.online16, self.targets,
                                                     self.target16)):
            g = w16.grad
            if g is None:
                raise RuntimeError(f"no gradient on {self.names[j]!r}: call backward() before step()")
            if g.stride() != p.stride():  # autograd keeps the weight's layout; be safe if it did not
                g = w16.grad = torch.empty_like(w16).copy_(g)
            s = float(st["step"].item())
            bc1, bc2 = 1 - b1 ** s, 1 - b2 ** s
            per[j, 0] = -(lr / bc1)
            per[j, 1] = math.sqrt(bc2)
            ptrs[j] = (p.data_ptr(), g.data_ptr(), st["exp_avg"].data_ptr(), st["exp_avg_sq"].data_ptr(),
                       st["max_exp_avg_sq"].data_ptr(), t.data_ptr(), w16.data_ptr(), t16.data_ptr())
        self._lib.rtn_adam_soft_update(len(self.params), self._numel.ctypes.data, ptrs.ctypes.data,
                                       per.ctypes.data, 1 - b1, b2, 1 - b2, eps, tau)
        for w16 in self.online16:
            w16.grad = None
