"""Map processing of the paper's Section 4.2 (Eq. 17-25) and docs/spec.md §8, batched in torch.

Observation layout (docs/spec.md §7), for a batch of B UAV-observations:

* ``maps``: float tensor ``[B, C, M, M]`` indexed ``[channel, y, x]`` (C = 6, M = 32), channels
  0 out-of-map / no-fly, 1 known obstacles, 2 landing zone, 3 explored cells, 4 active UAVs,
  5 energy of the active UAVs at their cells / 450. Channels 0-4 are binary (values 0 or 1; under
  `TrainConfig.own_cell_mark` channel 4 holds OWN_MARK at the UAV's own cell, added by
  `agents.policy.pack_active` to each UAV's copy); channel 5 is not (multiples of 1/450 in [0, 1]).
* ``position``: integer tensor ``[B, 2]``, the UAV's own cell as ``(x, y)``.

Index convention: the paper's Eq. 19 indexes ``b[i, j]`` with ``p~ = (p~_0, p~_1)`` in the same
order as the array axes, so with our ``[y, x]`` maps ``p~_0 = y = position[:, 1]`` and
``p~_1 = x = position[:, 0]``. After centering the UAV's cell is at row ``M - 1``, column ``M - 1``.

Every function here is a pure batched torch function (no loop over the batch, no RNG).

A second, exact integer path (``process_packed`` / ``views_to_float``) produces the same views in
a compact form for a replay buffer; see ``PackedView``.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

__all__ = [
    "PAD_VALUES",
    "BINARY_CHANNELS",
    "ENERGY_CHANNEL",
    "UAV_CHANNEL",
    "OWN_MARK",
    "ENERGY_SCALE",
    "DEFAULT_GLOBAL_CELL",
    "DEFAULT_LOCAL_SIZE",
    "VARIANTS",
    "validate_variant",
    "uses_centering",
    "uses_global_local",
    "branch_kinds",
    "branch_divisor",
    "branch_to_float",
    "branch_shapes",
    "center",
    "global_pool",
    "local_crop",
    "local_start",
    "process",
    "PackedView",
    "quantize_maps",
    "process_packed",
    "views_to_float",
]

#: Fill value of each channel outside the map (docs/spec.md §7): out-of-map 1, obstacles 1, rest 0.
PAD_VALUES: tuple[float, ...] = (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
#: Channels whose values are 0 or 1 (out-of-map, obstacles, landing zone, explored, active UAVs).
BINARY_CHANNELS: tuple[int, ...] = (0, 1, 2, 3, 4)
#: The one non-binary channel: energy of the active UAVs at their cells, divided by ENERGY_SCALE.
ENERGY_CHANNEL: int = 5
#: The channel of the active UAVs' cells.
UAV_CHANNEL: int = 4
#: Its value at the UAV's own cell under `TrainConfig.own_cell_mark` (1 at every other active UAV's cell).
OWN_MARK: int = 2
#: Configured maximum initial energy (docs/spec.md §1/7); energy channel values are k / ENERGY_SCALE.
ENERGY_SCALE: int = 450
#: Pooling cell g of the global view (Eq. 23-25, Table 1).
DEFAULT_GLOBAL_CELL: int = 3
#: Side l of the local view (Eq. 20-22, Table 1).
DEFAULT_LOCAL_SIZE: int = 17

#: Map processing variants of Table 2, in the paper's order; the last one is RTN-Explorer.
VARIANTS: tuple[str, ...] = ("none", "global_local", "centering", "global_local+centering")


# --------------------------------------------------------------------------------------------
# Variants and shapes
# --------------------------------------------------------------------------------------------


def validate_variant(variant: str) -> str:
    """Return ``variant`` unchanged if it is one of ``VARIANTS``, else raise ``ValueError``."""
    if variant not in VARIANTS:
        raise ValueError(
            f"variant must be one of {', '.join(repr(v) for v in VARIANTS)}; got {variant!r}"
        )
    return variant


def uses_centering(variant: str) -> bool:
    """Whether ``variant`` centres the map on the UAV (Eq. 17-19) before anything else."""
    return validate_variant(variant) in ("centering", "global_local+centering")


def uses_global_local(variant: str) -> bool:
    """Whether ``variant`` splits the map into a global (pooled) and a local (cropped) branch."""
    return validate_variant(variant) in ("global_local", "global_local+centering")


def branch_kinds(variant: str) -> tuple[str, ...]:
    """Names of the branches ``process`` returns, in order: ``("map",)`` or ``("global", "local")``."""
    return ("global", "local") if uses_global_local(variant) else ("map",)


def branch_shapes(
    variant: str,
    map_size: int = 32,
    channels: int = 6,
    g: int = DEFAULT_GLOBAL_CELL,
    l: int = DEFAULT_LOCAL_SIZE,
) -> tuple[tuple[int, int, int], ...]:
    """Per-sample shape ``(C, H, W)`` of each branch tensor ``process`` returns for ``variant``.

    M = 32: none (6,32,32); centering (6,63,63); global_local (6,10,10),(6,17,17);
    global_local+centering (6,21,21),(6,17,17).
    """
    n = 2 * map_size - 1 if uses_centering(variant) else map_size
    if not uses_global_local(variant):
        return ((channels, n, n),)
    _check_g_l(n, g, l)
    return ((channels, n // g, n // g), (channels, l, l))


def _check_g_l(n: int, g: int, l: int) -> None:
    if not 1 <= g <= n:
        raise ValueError(f"g (global pooling cell) must be in [1, {n}] for a {n}x{n} map; got {g}")
    if not 1 <= l <= n:
        raise ValueError(f"l (local crop side) must be in [1, {n}] for a {n}x{n} map; got {l}")


# --------------------------------------------------------------------------------------------
# Eq. 17-25
# --------------------------------------------------------------------------------------------


def center(
    maps: torch.Tensor,
    position: torch.Tensor,
    pad_values: Sequence[float] = PAD_VALUES,
) -> torch.Tensor:
    """Centre each map on its UAV (Eq. 17-19).

    maps ``[B, C, M, M]`` (any dtype, indexed [c, y, x]); position ``[B, 2]`` integer (x, y) in
    [0, M); pad_values: C fill values for cells outside the map.
    Returns ``[B, C, 2M-1, 2M-1]`` of maps' dtype with ``out[b, :, M-1, M-1] = maps[b, :, y, x]``
    and ``out[b, :, i, j] = maps[b, :, i + y - M + 1, j + x - M + 1]`` where that is inside the map.

    Implementation: a canvas pre-filled with the pad values, into which every map is scattered at
    its offset ``(M-1-y, M-1-x)`` (one ``scatter_`` for the whole batch).
    """
    if maps.dim() != 4 or maps.shape[-1] != maps.shape[-2]:
        raise ValueError(f"maps must be [B, C, M, M]; got shape {tuple(maps.shape)}")
    b, c, m, _ = maps.shape
    if len(pad_values) != c:
        raise ValueError(f"pad_values must have one value per channel ({c}); got {len(pad_values)}")
    if position.shape != (b, 2):
        raise ValueError(f"position must be [B, 2] = [{b}, 2]; got shape {tuple(position.shape)}")
    n = 2 * m - 1
    device = maps.device
    pad = torch.as_tensor(pad_values, device=device).to(maps.dtype)
    canvas = torch.empty((b, c, n, n), dtype=maps.dtype, device=device)
    canvas.copy_(pad.view(1, c, 1, 1).expand(b, c, n, n))
    pos = position.to(device=device, dtype=torch.long)
    oy = (m - 1) - pos[:, 1]  # row of map row 0 in the canvas
    ox = (m - 1) - pos[:, 0]  # column of map column 0 in the canvas
    ar = torch.arange(m, device=device)
    idx = (oy.view(b, 1, 1) + ar.view(1, m, 1)) * n + (ox.view(b, 1, 1) + ar.view(1, 1, m))
    canvas.view(b, c, n * n).scatter_(
        2, idx.view(b, 1, m * m).expand(b, c, m * m), maps.reshape(b, c, m * m)
    )
    return canvas


def global_pool(x: torch.Tensor, g: int = DEFAULT_GLOBAL_CELL) -> torch.Tensor:
    """Average pooling with a g x g cell, stride g (Eq. 23-25): ``[..., N, N] -> [..., N//g, N//g]``.

    Floor division: trailing rows/columns that do not fill a cell are dropped (63 -> 21, 32 -> 10).
    Float input only; see ``process_packed`` for the exact integer path.
    """
    if not x.dtype.is_floating_point:
        raise TypeError(f"global_pool needs a float tensor; got {x.dtype} (use process_packed)")
    out = _sum_pool(x, g)
    out /= g * g
    return out


def _sum_pool(x: torch.Tensor, g: int) -> torch.Tensor:
    """g x g sum pooling, stride g, floor division: ``[..., N, N] -> [..., N//g, N//g]``, x's dtype.

    Sums g row-slices, then g column-slices (loops over the g offsets only; about twice as fast as
    ``F.avg_pool2d`` on CPU). Integer input stays integer, so callers must pick a dtype wide enough
    for the sums (uint8 for counts of binary cells up to 255, int16 for energy units).
    """
    n = x.shape[-1]
    _check_g_l(n, g, 1)
    k = n // g
    lead = x.shape[:-2]
    v = x[..., : k * g, : k * g].reshape(*lead, k, g, k * g)
    rows = v[..., 0, :].clone()
    for u in range(1, g):
        rows += v[..., u, :]
    w = rows.view(*lead, k, k, g)
    out = w[..., 0].clone()
    for u in range(1, g):
        out += w[..., u]
    return out


def local_crop(x: torch.Tensor, l: int = DEFAULT_LOCAL_SIZE) -> torch.Tensor:
    """Central l x l crop (Eq. 20-22): ``[B, C, N, N] -> [B, C, l, l]`` (a view, not a copy).

    The crop starts at ``ceil(N / 2) - ceil(l / 2)`` (``local_start``). For a centred map
    (N = 2M - 1) this is exactly Eq. 22's ``M - ceil(l / 2)`` (23 for M = 32, l = 17; the UAV at
    crop index ceil(l/2) - 1 = 8). It equals ``floor((N - l) / 2)`` except when N is odd and l even,
    where Eq. 22 puts the extra row/column after the UAV; for the raw 32 x 32 map it is 7.
    """
    n = x.shape[-1]
    s = local_start(n, l)
    return x[..., s : s + l, s : s + l]


def local_start(n: int, l: int = DEFAULT_LOCAL_SIZE) -> int:
    """First row/column of the central l x l crop of an n x n map: ``ceil(n/2) - ceil(l/2)``."""
    _check_g_l(n, 1, l)
    return (n + 1) // 2 - (l + 1) // 2


def process(
    maps: torch.Tensor,
    position: torch.Tensor,
    variant: str,
    g: int = DEFAULT_GLOBAL_CELL,
    l: int = DEFAULT_LOCAL_SIZE,
    pad_values: Sequence[float] = PAD_VALUES,
) -> tuple[torch.Tensor, ...]:
    """Network input branches for ``variant`` (docs/spec.md §8), float maps ``[B, C, M, M]``.

    Returns, for M = 32, g = 3, l = 17:
    ``none`` -> (maps [B,C,32,32],); ``centering`` -> (centred [B,C,63,63],);
    ``global_local`` -> (global [B,C,10,10], local [B,C,17,17]) of the raw map;
    ``global_local+centering`` -> (global [B,C,21,21], local [B,C,17,17]) of the centred map.
    The local branch is a view into the (centred) map.
    """
    validate_variant(variant)
    x = center(maps, position, pad_values) if uses_centering(variant) else maps
    if not uses_global_local(variant):
        return (x,)
    _check_g_l(x.shape[-1], g, l)
    return (global_pool(x, g), local_crop(x, l))


# --------------------------------------------------------------------------------------------
# Exact integer path for replay storage
# --------------------------------------------------------------------------------------------


class PackedView(NamedTuple):
    """One branch in integer form; ``views_to_float`` turns it back into ``process``'s float view.

    binary: uint8 ``[B, C-1, H, W]``, the binary channels (all but ``energy_channel``, in order);
        per output cell, the *count* of ones among the ``k`` map cells it covers (0..k).
    energy: int16 ``[B, 1, H, W]``, the energy channel in units of 1/energy_scale, summed over the
        same ``k`` cells (0..k*energy_scale; 9 * 450 = 4050 fits int16).
    ``k`` = g*g for a global branch and 1 otherwise, so float = binary / k and
    energy / (k * energy_scale).
    """

    binary: torch.Tensor
    energy: torch.Tensor


def quantize_maps(
    maps: torch.Tensor,
    energy_scale: int = ENERGY_SCALE,
    energy_channel: int = ENERGY_CHANNEL,
    check: bool = True,
) -> torch.Tensor:
    """Float maps ``[B, C, M, M]`` -> int16 maps in integer units.

    Binary channels are rounded to 0/1; the energy channel is multiplied by ``energy_scale`` and
    rounded (energy units). With ``check``, raise ``ValueError`` if this is not exact to 1e-3 (a
    binary channel not in {0, 1}, or energy not a multiple of 1/energy_scale in [0, 1]).
    """
    scale = torch.ones(maps.shape[1], dtype=maps.dtype, device=maps.device)
    scale[energy_channel] = energy_scale
    scaled = maps * scale.view(1, -1, 1, 1)
    q = scaled.round()
    if check:
        # scale doubles as the per-channel maximum: 1 for binary channels, energy_scale for energy
        bad = (
            (scaled.sub_(q).abs_().amax() > 1e-3)  # in place: scaled is not used again
            | (q.amin() < 0)
            | (q.amax(dim=(0, 2, 3)) > scale).any()
        )
        if bool(bad):
            raise ValueError(
                "maps are not exactly representable: binary channels must be 0/1 and channel "
                f"{energy_channel} a multiple of 1/{energy_scale} in [0, 1]"
            )
    return q.to(torch.int16)


def process_packed(
    maps: torch.Tensor,
    position: torch.Tensor,
    variant: str,
    g: int = DEFAULT_GLOBAL_CELL,
    l: int = DEFAULT_LOCAL_SIZE,
    pad_values: Sequence[float] = PAD_VALUES,
    energy_scale: int = ENERGY_SCALE,
    energy_channel: int = ENERGY_CHANNEL,
    check: bool = True,
) -> tuple[PackedView, ...]:
    """Same branches as ``process`` in exact integer form (one ``PackedView`` per branch).

    maps: float ``[B, C, M, M]`` as the environment gives them (binary channels 0/1, energy channel
    a multiple of 1/energy_scale), or already int16 from ``quantize_maps``. The pad values are
    quantized the same way (they must be exact too). RTN-Explorer at M = 32 stores
    5 x (441 + 289) uint8 + (441 + 289) int16 = 5,110 bytes per observation (float32: 17,520).
    """
    validate_variant(variant)
    if maps.dtype.is_floating_point:
        q = quantize_maps(maps, energy_scale, energy_channel, check)
    else:
        q = maps.to(torch.int16)
    e = energy_channel
    scaled_pad = [float(v) * (energy_scale if i == e else 1) for i, v in enumerate(pad_values)]
    qpad = [round(v) for v in scaled_pad]
    if check and any(abs(a - b) > 1e-3 for a, b in zip(scaled_pad, qpad)):
        raise ValueError(f"pad_values {tuple(pad_values)} are not exactly representable")
    x = center(q, position, qpad) if uses_centering(variant) else q
    if uses_global_local(variant):
        _check_g_l(x.shape[-1], g, l)
        if g * g > 255 or g * g * energy_scale > torch.iinfo(torch.int16).max:
            raise ValueError(
                f"g = {g}: counts g*g must fit uint8 and g*g*energy_scale = "
                f"{g * g * energy_scale} int16"
            )
        views = (_sum_pool(x, g), local_crop(x, l))
    else:
        views = (x,)
    return tuple(
        PackedView(
            binary=torch.cat([v[:, :e], v[:, e + 1 :]], dim=1).to(torch.uint8),
            energy=v[:, e : e + 1].contiguous(),
        )
        for v in views
    )


def views_to_float(
    packed: Sequence[PackedView],
    variant: str,
    g: int = DEFAULT_GLOBAL_CELL,
    energy_scale: int = ENERGY_SCALE,
    energy_channel: int = ENERGY_CHANNEL,
    dtype: torch.dtype = torch.float32,
    channels_last: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Inverse of ``process_packed``: float branch tensors ``[B, C, H, W]`` equal to ``process``'s.

    Each ``packed[i]`` is a ``PackedView`` or any ``(binary, energy)`` pair of tensors, e.g. rows
    gathered from a replay buffer (batch dimensions must match). Global branches are divided by
    g*g, the energy channel additionally by energy_scale. Every value is computed in float32 and
    rounded once to `dtype` (bf16: what autocast would round the float32 view to); channels_last
    writes it straight into that memory format (what the network's convolutions want on the CPU).
    """
    kinds = branch_kinds(variant)
    if len(packed) != len(kinds):
        raise ValueError(f"variant {variant!r} has {len(kinds)} branch(es); got {len(packed)}")
    return tuple(branch_to_float(binary, energy, branch_divisor(kind, g), energy_scale, energy_channel, dtype,
                                 channels_last) for kind, (binary, energy) in zip(kinds, packed))


def branch_divisor(kind: str, g: int = DEFAULT_GLOBAL_CELL) -> int:
    """k, the map cells one cell of a branch of this kind covers: g*g for "global", else 1."""
    return g * g if kind == "global" else 1


def branch_to_float(
    binary: torch.Tensor,
    energy: torch.Tensor,
    k: int,
    energy_scale: int = ENERGY_SCALE,
    energy_channel: int = ENERGY_CHANNEL,
    dtype: torch.dtype = torch.float32,
    channels_last: bool = False,
) -> torch.Tensor:
    """One branch of ``views_to_float``: binary uint8 ``[B, C-1, H, W]`` / k and energy int16
    ``[B, 1, H, W]`` / (k * energy_scale), the energy inserted at channel `energy_channel`:
    float ``[B, C, H, W]`` in `dtype`."""
    e = energy_channel
    b, c1, h, w = binary.shape
    if channels_last:
        x = torch.empty((b, h, w, c1 + 1), dtype=dtype, device=binary.device).permute(0, 3, 1, 2)
    else:
        x = torch.empty((b, c1 + 1, h, w), dtype=dtype, device=binary.device)
    # Counts (at most 255) are exact in bf16, and a bf16 division rounds the float32 quotient
    # once, so dividing in `dtype` gives the float32 value rounded to it; energy units (up to
    # 4050) are not exact in bf16 and are divided in float32. Then same-dtype copies into x.
    counts = binary.to(dtype)
    if k > 1:
        counts.div_(k)
    x[:, :e].copy_(counts[:, :e])
    x[:, e : e + 1].copy_(energy.to(torch.float32).div_(k * energy_scale))
    x[:, e + 1 :].copy_(counts[:, e:])
    return x
