"""agents.processing against plain per-sample references written straight from Eq. 17-25."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.processing import (
    BINARY_CHANNELS,
    ENERGY_CHANNEL,
    ENERGY_SCALE,
    PAD_VALUES,
    VARIANTS,
    branch_kinds,
    branch_shapes,
    center,
    global_pool,
    local_crop,
    local_start,
    process,
    process_packed,
    quantize_maps,
    validate_variant,
    views_to_float,
)

# --------------------------------------------------------------------------------------------
# References: one sample at a time, Python loops, indices exactly as in the paper.
# --------------------------------------------------------------------------------------------


def ref_center(a: np.ndarray, p: tuple[int, int], pad) -> np.ndarray:
    """Eq. 19 element-wise. a [C, M, M] indexed [c, i, j]; p~ = (p0, p1) in the array's axis order."""
    c, m, _ = a.shape
    mc = 2 * m - 1
    b = np.empty((c, mc, mc), dtype=a.dtype)
    p0, p1 = p
    for i in range(mc):
        for j in range(mc):
            if m <= i + p0 + 1 < 2 * m and m <= j + p1 + 1 < 2 * m:
                b[:, i, j] = a[:, i + p0 - m + 1, j + p1 - m + 1]
            else:
                b[:, i, j] = pad
    return b


def ref_local(b: np.ndarray, l: int, start: int) -> np.ndarray:
    """Eq. 22: x[i, j] = b[i + start, j + start] (start = M - ceil(l/2) on a centred map)."""
    x = np.empty((b.shape[0], l, l), dtype=b.dtype)
    for i in range(l):
        for j in range(l):
            x[:, i, j] = b[:, i + start, j + start]
    return x


def ref_global(b: np.ndarray, g: int) -> np.ndarray:
    """Eq. 25: y[i, j] = 1/g^2 * sum_{u,v < g} b[g i + u, g j + v], output side floor(N / g)."""
    c, n, _ = b.shape
    k = n // g
    y = np.zeros((c, k, k), dtype=np.float64)
    for i in range(k):
        for j in range(k):
            for u in range(g):
                for v in range(g):
                    y[:, i, j] += b[:, g * i + u, g * j + v]
    return y / g**2


def ref_process(a: np.ndarray, xy: tuple[int, int], variant: str, g: int, l: int, pad) -> list[np.ndarray]:
    m = a.shape[-1]
    if variant == "none":
        return [a]
    if variant == "centering":
        return [ref_center(a, (xy[1], xy[0]), pad)]
    if variant == "global_local":
        # uncentred 32x32 map: central crop starts at floor((N - l) / 2) (docs/spec.md §8 choice)
        return [ref_global(a, g), ref_local(a, l, (m - l) // 2)]
    b = ref_center(a, (xy[1], xy[0]), pad)
    return [ref_global(b, g), ref_local(b, l, m - math.ceil(l / 2))]


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


def random_maps(gen: torch.Generator, b: int, m: int, dtype=torch.float32) -> torch.Tensor:
    """Binary channels 0-4 (0 is all 0 inside the map, as the environment gives it; the others
    random 0/1) and channel 5 = random multiples of 1/450, on every cell."""
    maps = (torch.rand((b, 6, m, m), generator=gen) < 0.3).to(dtype)
    maps[:, 0] = 0
    k = torch.randint(0, ENERGY_SCALE + 1, (b, m, m), generator=gen)
    maps[:, ENERGY_CHANNEL] = (k.to(torch.float64) / ENERGY_SCALE).to(dtype)
    return maps


def uav_positions(m: int, gen: torch.Generator, n_random: int = 4) -> torch.Tensor:
    """(x, y) rows: the four corners, one cell on each edge, the middle, and random cells."""
    mid = m // 2
    fixed = [(0, 0), (m - 1, 0), (0, m - 1), (m - 1, m - 1),
             (mid, 0), (0, mid), (m - 1, mid), (mid, m - 1), (1, m - 2), (mid, mid)]
    rnd = torch.randint(0, m, (n_random, 2), generator=gen)
    return torch.cat([torch.tensor(fixed, dtype=torch.long), rnd])




@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


# --------------------------------------------------------------------------------------------
# center (Eq. 17-19)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [32, 7])
def test_center_matches_eq19(gen, m):
    pos = uav_positions(m, gen)
    maps = random_maps(gen, pos.shape[0], m)
    out = center(maps, pos, PAD_VALUES)
    assert out.shape == (pos.shape[0], 6, 2 * m - 1, 2 * m - 1)
    assert out.dtype == maps.dtype
    for b in range(pos.shape[0]):
        x, y = pos[b].tolist()
        ref = ref_center(maps[b].numpy(), (y, x), np.array(PAD_VALUES))
        np.testing.assert_array_equal(out[b].numpy(), ref)
        # the UAV's own cell is at (M-1, M-1)
        assert torch.equal(out[b, :, m - 1, m - 1], maps[b, :, y, x])


def test_center_other_dtypes_and_pads(gen):
    m = 9
    pos = uav_positions(m, gen)
    maps = random_maps(gen, pos.shape[0], m)
    pad = (0.25, -1.0, 2.0, 0.0, 3.0, 0.5)
    ref = center(maps, pos, pad)
    assert torch.equal(center(maps.double(), pos.int(), pad), ref.double())
    binary = (maps[:, :5] > 0).to(torch.uint8)
    assert torch.equal(center(binary, pos, (1, 1, 0, 0, 0)), center(binary.float(), pos, (1, 1, 0, 0, 0)).to(torch.uint8))
    for b in range(pos.shape[0]):
        x, y = pos[b].tolist()
        np.testing.assert_array_equal(ref[b].numpy(), ref_center(maps[b].numpy(), (y, x), np.array(pad)))


def test_center_rejects_bad_shapes(gen):
    maps = random_maps(gen, 3, 8)
    with pytest.raises(ValueError, match="pad_values"):
        center(maps, torch.zeros(3, 2, dtype=torch.long), (1, 1, 0))
    with pytest.raises(ValueError, match="position"):
        center(maps, torch.zeros(2, 2, dtype=torch.long))


# --------------------------------------------------------------------------------------------
# global (Eq. 23-25) and local (Eq. 20-22)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n,g", [(63, 3), (32, 3), (13, 2), (13, 4)])
def test_global_pool_matches_eq25(gen, n, g):
    x = torch.rand((3, 6, n, n), generator=gen)
    out = global_pool(x, g)
    assert out.shape == (3, 6, n // g, n // g)
    for b in range(3):
        np.testing.assert_allclose(out[b].numpy(), ref_global(x[b].double().numpy(), g), rtol=0, atol=1e-6)


def test_global_pool_sizes():
    assert global_pool(torch.zeros(1, 6, 63, 63)).shape[-1] == 21
    assert global_pool(torch.zeros(1, 6, 32, 32)).shape[-1] == 10


@pytest.mark.parametrize("m,l", [(32, 17), (32, 16), (32, 1), (32, 63), (8, 5), (8, 4)])
def test_local_crop_matches_eq22_on_centred_map(gen, m, l):
    n = 2 * m - 1
    x = torch.rand((2, 6, n, n), generator=gen)
    out = local_crop(x, l)
    assert out.shape == (2, 6, l, l)
    start = m - math.ceil(l / 2)  # Eq. 22
    assert local_start(n, l) == start
    for b in range(2):
        np.testing.assert_array_equal(out[b].numpy(), ref_local(x[b].numpy(), l, start))
    # the UAV's cell (M-1, M-1) of a centred map sits at crop index ceil(l/2) - 1
    c = math.ceil(l / 2) - 1
    assert torch.equal(out[:, :, c, c], x[:, :, m - 1, m - 1])


def test_local_crop_uncentred_starts():
    assert local_start(32, 17) == 7
    assert local_start(63, 17) == 23
    for n in range(1, 40):
        for l in range(1, n + 1):
            s = local_start(n, l)
            if n % 2 == 1 and l % 2 == 0:
                assert s == (n - l) // 2 + 1  # Eq. 22 on a centred map
            else:
                assert s == (n - l) // 2
            assert 0 <= s and s + l <= n


def test_global_pool_rejects_integers():
    with pytest.raises(TypeError):
        global_pool(torch.zeros(1, 6, 9, 9, dtype=torch.uint8))


def test_bad_g_l():
    x = torch.zeros(1, 6, 10, 10)
    with pytest.raises(ValueError, match="l "):
        local_crop(x, 11)
    with pytest.raises(ValueError, match="g "):
        global_pool(x, 0)


# --------------------------------------------------------------------------------------------
# process, every variant
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("m,g,l", [(32, 3, 17), (8, 2, 4), (9, 3, 5)])
def test_process_matches_reference(gen, variant, m, g, l):
    pos = uav_positions(m, gen, n_random=2)
    maps = random_maps(gen, pos.shape[0], m)
    views = process(maps, pos, variant, g=g, l=l)
    shapes = branch_shapes(variant, m, 6, g, l)
    assert len(views) == len(shapes) == len(branch_kinds(variant))
    for v, s in zip(views, shapes):
        assert v.shape == (pos.shape[0], *s)
        assert v.dtype == torch.float32
    for b in range(pos.shape[0]):
        ref = ref_process(maps[b].numpy(), tuple(pos[b].tolist()), variant, g, l, np.array(PAD_VALUES))
        for v, r in zip(views, ref):
            np.testing.assert_allclose(v[b].numpy(), r, rtol=0, atol=1e-6)


def test_branch_shapes_paper():
    assert branch_shapes("none") == ((6, 32, 32),)
    assert branch_shapes("centering") == ((6, 63, 63),)
    assert branch_shapes("global_local") == ((6, 10, 10), (6, 17, 17))
    assert branch_shapes("global_local+centering") == ((6, 21, 21), (6, 17, 17))


def test_rtn_local_view_is_centred_on_uav(gen):
    pos = uav_positions(32, gen)
    maps = random_maps(gen, pos.shape[0], 32)
    _, local = process(maps, pos, "global_local+centering")
    own = maps[torch.arange(pos.shape[0]), :, pos[:, 1], pos[:, 0]]
    assert torch.equal(local[:, :, 8, 8], own)


# --------------------------------------------------------------------------------------------
# Bad variant
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call",
    [
        lambda: validate_variant("rtn"),
        lambda: branch_shapes("rtn"),
        lambda: branch_kinds("rtn"),
        lambda: process(torch.zeros(1, 6, 8, 8), torch.zeros(1, 2, dtype=torch.long), "rtn"),
        lambda: process_packed(torch.zeros(1, 6, 8, 8), torch.zeros(1, 2, dtype=torch.long), "rtn"),
    ],
)
def test_bad_variant(call):
    with pytest.raises(ValueError) as err:
        call()
    msg = str(err.value)
    assert "variant" in msg and "'rtn'" in msg
    for v in VARIANTS:
        assert repr(v) in msg


# --------------------------------------------------------------------------------------------
# Exact integer path
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("m,g,l", [(32, 3, 17), (9, 2, 4)])
def test_packed_roundtrip_equals_process(gen, variant, m, g, l):
    pos = uav_positions(m, gen)
    maps = random_maps(gen, pos.shape[0], m)
    packed = process_packed(maps, pos, variant, g=g, l=l)
    ref = process(maps, pos, variant, g=g, l=l)
    assert len(packed) == len(ref)
    for kind, p, r in zip(branch_kinds(variant), packed, ref):
        assert p.binary.dtype == torch.uint8 and p.energy.dtype == torch.int16
        assert p.binary.shape == (r.shape[0], len(BINARY_CHANNELS), *r.shape[2:])
        assert p.energy.shape == (r.shape[0], 1, *r.shape[2:])
        k = g * g if kind == "global" else 1
        assert int(p.binary.max()) <= k and int(p.energy.max()) <= k * ENERGY_SCALE
    back = views_to_float(packed, variant, g=g)
    for b, r in zip(back, ref):
        assert b.dtype == torch.float32 and b.shape == r.shape
        torch.testing.assert_close(b, r, rtol=0, atol=1e-6)
    # also from pre-quantized int16 maps, and from plain (binary, energy) pairs as a buffer stores them
    packed2 = process_packed(quantize_maps(maps), pos, variant, g=g, l=l)
    back2 = views_to_float([(p.binary, p.energy) for p in packed2], variant, g=g)
    for b, r in zip(back2, back):
        assert torch.equal(b, r)


def test_packed_rtn_global_counts(gen):
    pos = uav_positions(32, gen)
    maps = random_maps(gen, pos.shape[0], 32)
    glob, local = process_packed(maps, pos, "global_local+centering")
    # the corner of a UAV at (0, 0): global cell (0, 0) covers 9 out-of-map cells
    b = 0
    assert pos[b].tolist() == [0, 0]
    assert glob.binary[b, 0, 0, 0] == 9 and glob.binary[b, 1, 0, 0] == 9
    assert glob.energy[b, 0, 0, 0] == 0
    assert local.binary[b].max() <= 1


def test_quantize_rejects_inexact(gen):
    maps = random_maps(gen, 2, 8)
    bad = maps.clone()
    bad[0, ENERGY_CHANNEL, 0, 0] = 0.5 / ENERGY_SCALE
    with pytest.raises(ValueError, match="exactly"):
        quantize_maps(bad)
    bad = maps.clone()
    bad[1, 3, 2, 2] = 0.5
    with pytest.raises(ValueError, match="exactly"):
        process_packed(bad, torch.zeros(2, 2, dtype=torch.long), "centering")
    bad = maps.clone()
    bad[1, 2, 2, 2] = 2.0
    with pytest.raises(ValueError, match="exactly"):
        quantize_maps(bad)
    with pytest.raises(ValueError, match="pad_values"):
        process_packed(maps, torch.zeros(2, 2, dtype=torch.long), "centering", pad_values=(0.5, 1, 0, 0, 0, 0))
    with pytest.raises(ValueError, match="int16"):
        process_packed(maps, torch.zeros(2, 2, dtype=torch.long), "global_local", g=3, l=5, energy_scale=4000, check=False)
    quantize_maps(maps)  # exact maps pass


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [False, True])
def test_views_to_float_rounds_each_exact_value_once(dtype, channels_last):
    """Every count 0..255 and every energy 0..4050 comes out as its float32 value rounded once to
    `dtype` (bf16: what autocast would make of the float32 view), in the asked memory format."""
    counts = torch.arange(256, dtype=torch.uint8).repeat(16)[:4051]
    binary = torch.stack([counts.roll(i) for i in range(5)]).view(1, 5, 1, 4051)
    energy = torch.arange(4051, dtype=torch.int16).view(1, 1, 1, 4051)
    local = (binary.clamp(max=1), energy % (ENERGY_SCALE + 1))
    got = views_to_float([(binary, energy), local], "global_local", g=3, dtype=dtype, channels_last=channels_last)
    want = [torch.cat([binary.double() / 9, energy.double() / (9 * ENERGY_SCALE)], 1).float().to(dtype),
            torch.cat([local[0].double(), local[1].double() / ENERGY_SCALE], 1).float().to(dtype)]
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    for g_, w in zip(got, want):
        assert g_.dtype == dtype and g_.is_contiguous(memory_format=fmt)
        assert torch.equal(g_, w)
