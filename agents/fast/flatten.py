"""The flatten of a channels-last feature map, as one fast C transpose (the `cpu` fast path).

On the CPU the convolutions run channels-last (``[B, C, H, W]`` with the C values of a cell
adjacent), while the network flattens each branch in the paper's channels-first order
(``[B, C*H*W]``, the dense layer's weight columns are in that order). ``x.flatten(1)`` of a
channels-last tensor is a strided copy, and its gradient comes back channels-first, so the
backward's ReLU and convolution then mix memory formats. `flatten_features` does the same transpose with a blocked 16 x 16 C loop and
returns a channels-last gradient. Pure data movement: every value is the one ``flatten(1)``
gives (tests), so nothing numeric changes. Its gain, with `agents.fast.unpack`'s: ``python -m agents.bench
ab --rev 2de89e6`` (results/bench/ab-2026-12-16-*-flatten-unpack-*.json).

It applies to 16-bit CPU tensors (bf16, the `cpu` preset's precision) whose cells are evenly
strided with adjacent channels (channels-last, or a channel slice of one, as `fused_q` takes);
anything else, or a machine without a C compiler, gets ``x.flatten(1)``.
"""
from __future__ import annotations

import ctypes

import torch

from agents.fast import native

__all__ = ["flatten_features", "available", "unavailable_reason"]

C_SOURCE = r"""
#include <stdint.h>
#ifdef __AVX2__
#include <immintrin.h>
/* a 16 x 16 block of 16-bit values: dst row j, element i <- src row i, element j (rows are 16
   adjacent values, ss / ds apart) */
static inline void tr16(const uint16_t* src, int64_t ss, uint16_t* dst, int64_t ds) {
    __m256i r[16], a[16], b[16], c[16];
    for (int i = 0; i < 16; i++) r[i] = _mm256_loadu_si256((const __m256i*)(src + i * ss));
    for (int h = 0; h < 16; h += 8) {                   /* rows h..h+7: an 8 x 8 transpose per lane */
        for (int i = 0; i < 4; i++) {
            a[h + 2 * i] = _mm256_unpacklo_epi16(r[h + 2 * i], r[h + 2 * i + 1]);
            a[h + 2 * i + 1] = _mm256_unpackhi_epi16(r[h + 2 * i], r[h + 2 * i + 1]);
        }
        for (int i = 0; i < 2; i++) {
            int o = h + 4 * i;
            b[o + 0] = _mm256_unpacklo_epi32(a[o + 0], a[o + 2]);
            b[o + 1] = _mm256_unpackhi_epi32(a[o + 0], a[o + 2]);
            b[o + 2] = _mm256_unpacklo_epi32(a[o + 1], a[o + 3]);
            b[o + 3] = _mm256_unpackhi_epi32(a[o + 1], a[o + 3]);
        }
        for (int j = 0; j < 4; j++) {
            c[h + 2 * j] = _mm256_unpacklo_epi64(b[h + j], b[h + j + 4]);
            c[h + 2 * j + 1] = _mm256_unpackhi_epi64(b[h + j], b[h + j + 4]);
        }
    }
    for (int j = 0; j < 8; j++) {                       /* lane 0: columns 0..7, lane 1: 8..15 */
        _mm256_storeu_si256((__m256i*)(dst + j * ds), _mm256_permute2x128_si256(c[j], c[8 + j], 0x20));
        _mm256_storeu_si256((__m256i*)(dst + (8 + j) * ds), _mm256_permute2x128_si256(c[j], c[8 + j], 0x31));
    }
}
#define BLOCKED 1
#else
#define BLOCKED 0
#endif

/* channels-last -> flat: src[b*sb + p*ld + c] -> dst[b*db + c*hw + p], c < C, p < hw. With 16
   channels, 16 cells at a time (the last block overlaps the one before when 16 does not divide hw). */
void rtn_flatten(const uint16_t* src, uint16_t* dst, int64_t B, int64_t hw, int64_t C, int64_t ld, int64_t sb,
                 int64_t db) {
    for (int64_t b = 0; b < B; b++) {
        const uint16_t* s = src + b * sb;
        uint16_t* d = dst + b * db;
        int64_t p = 0;
        if (BLOCKED && C == 16 && hw >= 16) {
#if BLOCKED
            for (; p + 16 <= hw; p += 16) tr16(s + p * ld, ld, d + p, hw);
            if (p < hw) tr16(s + (hw - 16) * ld, ld, d + hw - 16, hw);
#endif
            p = hw;
        }
        for (; p < hw; p++)
            for (int64_t c = 0; c < C; c++) d[c * hw + p] = s[p * ld + c];
    }
}

/* flat -> channels-last (the gradient): src[b*sb + c*hw + p] -> dst[(b*hw + p)*C + c]. */
void rtn_unflatten(const uint16_t* src, uint16_t* dst, int64_t B, int64_t hw, int64_t C, int64_t sb) {
    for (int64_t b = 0; b < B; b++) {
        const uint16_t* s = src + b * sb;
        uint16_t* d = dst + b * hw * C;
        int64_t p = 0;
        if (BLOCKED && C == 16 && hw >= 16) {
#if BLOCKED
            for (; p + 16 <= hw; p += 16) tr16(s + p, hw, d + p * C, C);
            if (p < hw) tr16(s + hw - 16, hw, d + (hw - 16) * C, C);
#endif
            p = hw;
        }
        for (; p < hw; p++)
            for (int64_t c = 0; c < C; c++) d[p * C + c] = s[c * hw + p];
    }
}
"""

def _check(lib: ctypes.CDLL) -> bool:
    """Both loops against torch on channel counts, cell counts and slices of every branch kind."""
    gen = torch.Generator().manual_seed(0)
    for c, h, extra in [(16, 13, 0), (16, 9, 16), (16, 4, 0), (16, 3, 0), (6, 21, 0), (16, 17, 5)]:
        base = torch.randint(-30000, 30000, (5, h, h, c + extra), generator=gen, dtype=torch.int16)
        x = base.view(torch.bfloat16).permute(0, 3, 1, 2)[:, extra:]
        if not torch.equal(_flatten(lib, x).view(torch.int16), x.flatten(1).view(torch.int16)):  # NaNs too
            return False
        g = torch.randint(-30000, 30000, (5, c * h * h + 3), generator=gen, dtype=torch.int16).view(torch.bfloat16)
        g = g[:, 2:2 + c * h * h]
        if not torch.equal(_unflatten(lib, g, x.shape).view(torch.int16), g.reshape(x.shape).view(torch.int16)):
            return False
    return True


_i64, _p = ctypes.c_int64, ctypes.c_void_p
_LOOP = native.Loop("flatten", C_SOURCE, {"rtn_flatten": (None, [_p, _p] + [_i64] * 6),
                                          "rtn_unflatten": (None, [_p, _p] + [_i64] * 4)},
                    check=_check, mismatch="the C transpose does not reproduce torch's flatten here")
available = _LOOP.available
unavailable_reason = _LOOP.unavailable_reason


def _flatten(lib: ctypes.CDLL, x: torch.Tensor) -> torch.Tensor:
    b, c, h, w = x.shape
    out = torch.empty((b, c * h * w), dtype=x.dtype)
    lib.rtn_flatten(x.data_ptr(), out.data_ptr(), b, h * w, c, x.stride(3), x.stride(0), out.stride(0))
    return out


def _unflatten(lib: ctypes.CDLL, g: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    if g.stride(1) != 1:
        g = g.contiguous()
    b, c, h, w = shape
    out = torch.empty((b, h, w, c), dtype=g.dtype).permute(0, 3, 1, 2)  # channels-last
    lib.rtn_unflatten(g.data_ptr(), out.data_ptr(), b, h * w, c, g.stride(0))
    return out


class _Flatten(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        ctx.shape = x.shape
        return _flatten(_LOOP.lib(), x)

    @staticmethod
    def backward(ctx, g):
        return _unflatten(_LOOP.lib(), g, ctx.shape)


def _applies(x: torch.Tensor) -> bool:
    if x.dim() != 4 or x.device.type != "cpu" or x.element_size() != 2 or x.numel() == 0:
        return False
    _, c, h, w = x.shape
    return x.stride(1) == 1 and x.stride(3) >= c and x.stride(2) == w * x.stride(3) and x.stride(0) >= h * x.stride(2)


def flatten_features(x: torch.Tensor) -> torch.Tensor:
    """``x.flatten(1)`` (``[B, C, H, W]`` -> ``[B, C*H*W]``, channels-first order), differentiable;
    for 16-bit channels-last CPU tensors one C transpose each way, the gradient channels-last."""
    lib = _LOOP.lib() if _applies(x) else None
    if lib is not None:
        return _Flatten.apply(x) if x.requires_grad and torch.is_grad_enabled() else _flatten(lib, x)
    return x.flatten(1)
