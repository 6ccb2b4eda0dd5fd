"""Replay rows straight to the network's bf16 channels-last input, in one C pass (the `cpu` fast path).

A gradient step needs s and s' of 128 transitions as float branch tensors. The replay buffer stores
them packed (`agents.processing.process_packed`: uint8 counts and int16 energy units, channels
first), so the step gathered the rows (``index_select``) and converted them in several strided
torch passes (`agents.processing.branch_to_float`).
`gather_float_views` reads the rows where they lie and writes the bf16 channels-last branch tensor
directly: each value is looked up in a table that `branch_to_float` itself computed for every
possible count (0-255) and energy (every int16), so every value is the one ``branch_to_float``
gives, by construction (tests compare them too). Its gain, with `agents.fast.flatten`'s: ``python -m
agents.bench ab --rev 2de89e6`` (results/bench/ab-2026-12-16-*-flatten-unpack-*.json).

It applies to 16-bit output (bf16, the `cpu` preset's precision) in channels-last on the CPU; any
other request, or a machine without a C compiler, takes the torch path (``index_select`` +
``branch_to_float``), with the same values.
"""
from __future__ import annotations

import ctypes

import torch

from agents.fast import native
from agents.processing import ENERGY_CHANNEL, ENERGY_SCALE, branch_to_float

__all__ = ["gather_float_views", "available", "unavailable_reason"]

C_SOURCE = r"""
#include <stdint.h>
#if defined(__AVX512BW__) && defined(__AVX512VL__)
#include <immintrin.h>
#define VEC 1
#else
#define VEC 0
#endif

/* cells p0..p1-1 of one row: o[p*C + c] for the C = C1 + 1 channels, the energy at channel e */
static void cells(const uint8_t* b, const int16_t* g, int64_t C1, int64_t hw, int64_t e, const uint16_t* lut_c,
                  const uint16_t* lut_e, uint16_t* o, int64_t p0, int64_t p1) {
    const int64_t C = C1 + 1;
    for (int64_t p = p0; p < p1; p++) {
        uint16_t* q = o + p * C;
        for (int64_t c = 0; c < e; c++) q[c] = lut_c[b[c * hw + p]];
        q[e] = lut_e[(uint16_t)g[p]];
        for (int64_t c = e + 1; c < C; c++) q[c] = lut_c[b[(c - 1) * hw + p]];
    }
}

#if VEC
/* 6 channels x 16 cells: one vector of 16 values per channel (counts through a 32-entry table,
   energies gathered from the full one), interleaved into the 96 channels-last values by
   two-source permutes of channels 0-3 blended with one-source permutes of channels 4-5. */
static int16_t IDX[3][32];
static __mmask32 MASK[3];
static int ready = 0;
static void init_idx(void) {
    for (int r = 0; r < 3; r++) {
        MASK[r] = 0;
        for (int j = 0; j < 32; j++) {
            int q = 32 * r + j, cell = q / 6, c = q % 6, z = c / 2, pos = (c % 2) * 16 + cell;
            if (z == 2) { IDX[r][j] = (int16_t)pos; MASK[r] |= (__mmask32)1u << j; }
            else IDX[r][j] = (int16_t)(pos + 32 * z);
        }
    }
    ready = 1;
}
static inline void block16(const uint8_t* b, const int16_t* g, int64_t hw, int64_t e, __m512i tab,
                           const uint16_t* lut_e, uint16_t* o, int64_t p) {
    __m256i v[6];
    int bc = 0;
    for (int c = 0; c < 6; c++) {
        if (c == e) {
            __m512i ix = _mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i*)(g + p)));
            v[c] = _mm512_cvtepi32_epi16(_mm512_i32gather_epi32(ix, (const void*)lut_e, 2));
        } else {
            __m512i ix = _mm512_cvtepu8_epi16(_mm256_castsi128_si256(_mm_loadu_si128((const __m128i*)(b + bc * hw + p))));
            v[c] = _mm512_castsi512_si256(_mm512_permutexvar_epi16(ix, tab));
            bc++;
        }
    }
    __m512i z0 = _mm512_inserti64x4(_mm512_castsi256_si512(v[0]), v[1], 1);
    __m512i z1 = _mm512_inserti64x4(_mm512_castsi256_si512(v[2]), v[3], 1);
    __m512i z2 = _mm512_inserti64x4(_mm512_castsi256_si512(v[4]), v[5], 1);
    for (int r = 0; r < 3; r++) {
        __m512i ix = _mm512_loadu_si512((const void*)IDX[r]);
        __m512i x = _mm512_mask_permutexvar_epi16(_mm512_permutex2var_epi16(z0, ix, z1), MASK[r], ix, z2);
        _mm512_storeu_si512((void*)(o + p * 6 + 32 * r), x);
    }
}
#endif

/* rows idx[j] of bin [N, C1, hw] (uint8) and en [N, hw] (int16) -> out[j, p, c], channels-last,
   C1 + 1 channels: lut_c[count] (256 entries), lut_e[energy as uint16] (65,536 entries and one of
   padding for the vector gather). Six channels take the vector path, 16 cells at a time (the last
   block overlaps the one before), except blocks holding a count above 31 (the vector table's size). */
void rtn_gather_views(const uint8_t* bin, const int16_t* en, const int64_t* idx, int64_t n, int64_t C1, int64_t hw,
                      int64_t e, const uint16_t* lut_c, const uint16_t* lut_e, uint16_t* out) {
    const int64_t C = C1 + 1;
#if VEC
    if (!ready) init_idx();
    const __m512i tab = _mm512_loadu_si512((const void*)lut_c);
    const __m128i top = _mm_set1_epi8(31);
#endif
    for (int64_t j = 0; j < n; j++) {
        const uint8_t* b = bin + idx[j] * C1 * hw;
        const int16_t* g = en + idx[j] * hw;
        uint16_t* o = out + j * hw * C;
        int64_t p = 0;
#if VEC
        if (C1 == 5 && hw >= 16) {
            for (; p < hw; p += 16) {
                const int64_t q = p + 16 <= hw ? p : hw - 16;
                __mmask16 big = 0;
                for (int c = 0; c < 5; c++)
                    big |= _mm_cmpgt_epu8_mask(_mm_loadu_si128((const __m128i*)(b + c * hw + q)), top);
                if (big) cells(b, g, C1, hw, e, lut_c, lut_e, o, q, q + 16);
                else block16(b, g, hw, e, tab, lut_e, o, q);
            }
        }
#endif
        cells(b, g, C1, hw, e, lut_c, lut_e, o, p, hw);
    }
}
"""

_tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _luts(c1: int, k: int, energy_scale: int, energy_channel: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(counts [256], energies [65,537]) as int16 bit patterns of ``branch_to_float``'s values."""
    key = (c1, k, energy_scale, energy_channel, dtype)
    if key not in _tables:
        counts = torch.arange(256, dtype=torch.int32).to(torch.uint8).view(256, 1, 1, 1).expand(256, c1, 1, 1)
        x = branch_to_float(counts.contiguous(), torch.zeros(256, 1, 1, 1, dtype=torch.int16), k, energy_scale,
                            energy_channel, dtype)
        lut_c = x[:, 1 if energy_channel == 0 else 0, 0, 0].contiguous().view(torch.int16)
        bits = torch.arange(65536, dtype=torch.int32)
        units = torch.where(bits >= 32768, bits - 65536, bits).to(torch.int16)  # entry i: the int16 whose bits are i
        x = branch_to_float(torch.zeros(65536, c1, 1, 1, dtype=torch.uint8), units.view(65536, 1, 1, 1), k,
                            energy_scale, energy_channel, dtype)
        lut_e = x[:, energy_channel, 0, 0].contiguous().view(torch.int16)
        _tables[key] = (lut_c, torch.cat([lut_e, lut_e[:1]]))
    return _tables[key]


def _c_gather(lib, binary, energy, index, k, energy_scale, energy_channel, dtype) -> torch.Tensor:
    n, (c1, h, w) = len(index), binary.shape[1:]
    lut_c, lut_e = _luts(c1, k, energy_scale, energy_channel, dtype)
    out = torch.empty((n, h, w, c1 + 1), dtype=dtype)
    lib.rtn_gather_views(binary.data_ptr(), energy.data_ptr(), index.data_ptr(), n, c1, h * w, energy_channel,
                         lut_c.data_ptr(), lut_e.data_ptr(), out.data_ptr())
    return out.permute(0, 3, 1, 2)


def _torch_gather(binary, energy, index, k, energy_scale, energy_channel, dtype, channels_last, device):
    return branch_to_float(binary.index_select(0, index).to(device), energy.index_select(0, index).to(device), k,
                           energy_scale, energy_channel, dtype, channels_last)


def _check(lib) -> bool:
    """The C pass against the torch path: 6 channels (energy last and in the middle, counts above the
    vector table's 31, cell counts below, at and above 16) and 3 channels (the scalar loop)."""
    gen = torch.Generator().manual_seed(0)
    for c1, h, w, e, k, top in [(5, 21, 21, 5, 9, 10), (5, 17, 17, 5, 1, 2), (5, 4, 4, 2, 4, 256),
                                 (5, 3, 3, 5, 9, 10), (5, 7, 5, 0, 9, 40), (2, 6, 6, 1, 9, 10)]:
        binary = torch.randint(0, top, (9, c1, h, w), generator=gen, dtype=torch.int32).to(torch.uint8)
        energy = torch.randint(-32768, 32767, (9, 1, h, w), generator=gen, dtype=torch.int16)
        index = torch.tensor([3, 0, 8, 3, 5], dtype=torch.int64)
        ours = _c_gather(lib, binary, energy, index, k, 450, e, torch.bfloat16)
        ref = _torch_gather(binary, energy, index, k, 450, e, torch.bfloat16, True, "cpu")
        if not torch.equal(ours.view(torch.int16), ref.view(torch.int16)):
            return False
    return True


_i64, _p = ctypes.c_int64, ctypes.c_void_p
_LOOP = native.Loop("unpack", C_SOURCE, {"rtn_gather_views": (None, [_p, _p, _p, _i64, _i64, _i64, _i64, _p, _p, _p])},
                    check=_check, mismatch="the C pass does not reproduce branch_to_float here")
available = _LOOP.available
unavailable_reason = _LOOP.unavailable_reason


def gather_float_views(binary: torch.Tensor, energy: torch.Tensor, index: torch.Tensor, k: int,
                       energy_scale: int = ENERGY_SCALE, energy_channel: int = ENERGY_CHANNEL,
                       dtype: torch.dtype = torch.float32, channels_last: bool = False,
                       device: str | torch.device = "cpu") -> torch.Tensor:
    """``branch_to_float(binary[index], energy[index], k, ...)`` on `device`: float ``[n, C, H, W]``.

    binary uint8 ``[N, C-1, H, W]`` and energy int16 ``[N, 1, H, W]`` (a replay buffer's storage of
    one branch, on the CPU), index int64 ``[n]``. One C pass for 16-bit channels-last output on the
    CPU; otherwise ``index_select`` and the torch conversion."""
    c1 = binary.shape[1]
    fast = (channels_last and dtype.itemsize == 2 and torch.device(device).type == "cpu"
            and binary.device.type == "cpu" and energy.device.type == "cpu" and 0 <= energy_channel <= c1
            and binary.dtype == torch.uint8 and energy.dtype == torch.int16 and binary.is_contiguous()
            and energy.is_contiguous() and index.dtype == torch.int64 and len(index) > 0)
    lib = _LOOP.lib() if fast else None
    if lib is not None:
        index = index.contiguous()
        n = binary.shape[0]
        if int(index.min()) < 0 or int(index.max()) >= n:  # the C pass does not check bounds
            raise IndexError(f"index out of range for {n} rows")
        return _c_gather(lib, binary, energy, index, k, energy_scale, energy_channel, dtype)
    return _torch_gather(binary, energy, index, k, energy_scale, energy_channel, dtype, channels_last, device)
