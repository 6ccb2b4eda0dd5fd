"""Maps: the explicit `Scenario`, the difficulty-vector generator (docs/spec.md §2), distance fields and masks.

Maps are boolean arrays indexed [y, x]; cells and positions are (x, y).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import lru_cache

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from .config import DEFAULT_DIFFICULTY, GeneratorConfig, WorldConfig, check_difficulty


def _as_bool_map(name: str, value) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name} must be a square 2-D array indexed [y, x]; got shape {arr.shape}")
    if arr.dtype != bool:
        if not np.isin(arr, (0, 1)).all():
            raise ValueError(f"{name} must be boolean (or 0/1); got values outside {{0, 1}}")
        arr = arr.astype(bool)
    return arr


@lru_cache(maxsize=8)
def _grid_neighbours(size: int) -> np.ndarray:
    """[M*M, 4] flat index of each cell's 4-neighbours (+x, +y, -x, -y), -1 off the map."""
    y, x = np.divmod(np.arange(size * size), size)
    return np.stack([np.where(x + 1 < size, y * size + x + 1, -1), np.where(y + 1 < size, (y + 1) * size + x, -1),
                     np.where(x > 0, y * size + x - 1, -1), np.where(y > 0, (y - 1) * size + x, -1)], axis=1)


def distance_field(obstacles: np.ndarray, landing_zone: np.ndarray) -> np.ndarray:
    """4-connected shortest-path distance (cells) over free cells to the nearest landing cell (BFS).

    obstacles, landing_zone: [M, M] bool. Returns [M, M] int32, -1 on obstacles and unreachable cells.
    """
    return distance_fields(obstacles[None], landing_zone[None])[0]


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Chebyshev dilation by `radius` cells, clipped to the map. mask: [..., M, M] bool."""
    if radius == 0:
        return mask.copy()
    m = mask.shape[-1]
    pad = np.zeros(mask.shape[:-2] + (m + 2 * radius, m + 2 * radius), dtype=bool)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            pad[..., dy:dy + m, dx:dx + m] |= mask
    return pad[..., radius:radius + m, radius:radius + m]


def explorable_mask(distance: np.ndarray, sensing_radius: int) -> np.ndarray:
    """docs/spec.md §6: cells inside the footprint of at least one free cell reachable from the landing zone.

    distance: [..., M, M] int (-1 = unreachable). Returns [..., M, M] bool.
    """
    return dilate(distance >= 0, sensing_radius)


@dataclass(frozen=True, eq=False)
class Scenario:
    """One episode's world, given explicitly or drawn by `sample_scenario`; validated on construction.

    obstacles, landing_zone: [M, M] bool indexed [y, x]. starts: one (x, y) landing-zone cell per UAV.
    energies: initial energy b0 per UAV (steps, > 0).
    """

    obstacles: np.ndarray
    landing_zone: np.ndarray
    starts: tuple
    energies: tuple
    distance: np.ndarray = field(init=False, repr=False)
    """[M, M] int32 shortest-path distance to the landing zone, -1 where unreachable (derived)."""

    def __post_init__(self):
        obstacles = _as_bool_map("obstacles", self.obstacles)
        landing = _as_bool_map("landing_zone", self.landing_zone)
        if landing.shape != obstacles.shape:
            raise ValueError(f"landing_zone shape {landing.shape} differs from obstacles shape {obstacles.shape}")
        m = obstacles.shape[0]
        if not landing.any():
            raise ValueError("landing_zone must contain at least one cell")
        on_obstacle = landing & obstacles
        if on_obstacle.any():
            y, x = np.argwhere(on_obstacle)[0]
            raise ValueError(f"landing_zone lies on an obstacle at (x, y)=({x}, {y}); landing cells must be free")
        try:
            starts = tuple((int(x), int(y)) for x, y in self.starts)
        except (TypeError, ValueError):
            raise ValueError(f"starts must be a sequence of (x, y) cells; got {self.starts!r}") from None
        n = len(starts)
        if not 1 <= n <= 6:
            raise ValueError(f"number of UAVs (len(starts)={n}) must be in 1..6")
        if n > int(landing.sum()):
            raise ValueError(f"number of UAVs ({n}) exceeds the landing zone's {int(landing.sum())} cells")
        for x, y in starts:
            if not (0 <= x < m and 0 <= y < m):
                raise ValueError(f"start (x, y)=({x}, {y}) is off the {m}x{m} map")
            if not landing[y, x]:
                raise ValueError(f"start (x, y)=({x}, {y}) is not a landing-zone cell")
        if len(set(starts)) != n:
            raise ValueError(f"starts must be distinct cells; got {starts}")
        energies = np.asarray(self.energies)
        if energies.shape != (n,):
            raise ValueError(f"energies must hold one value per UAV ({n}); got shape {energies.shape}")
        if not np.issubdtype(energies.dtype, np.integer) and not np.all(energies == np.round(energies)):
            raise ValueError(f"energies must be whole steps; got {self.energies!r}")
        if (energies <= 0).any():
            raise ValueError(f"energies must be > 0; got {tuple(int(e) for e in energies)}")
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "landing_zone", landing)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "energies", tuple(int(e) for e in energies))
        object.__setattr__(self, "distance", distance_field(obstacles, landing))

    @property
    def size(self) -> int:
        return self.obstacles.shape[0]

    @property
    def num_uavs(self) -> int:
        return len(self.starts)

    @property
    def landing_center(self) -> tuple[float, float]:
        """s of Eq. 16: the mean (x, y) of the landing-zone cells."""
        ys, xs = np.nonzero(self.landing_zone)
        return float(xs.mean()), float(ys.mean())


def generate_maps(seeds, difficulty=DEFAULT_DIFFICULTY, size: int = 32,
                  config: GeneratorConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """docs/spec.md §2 for a batch of seeds; map k is a pure function of (seeds[k], difficulty, size).

    Returns (obstacles [k, M, M] bool, landing_zone [k, M, M] bool), indexed [y, x]. The random
    parameters are drawn per seed; rasterisation and landing-zone placement are batched.
    """
    cfg = config or GeneratorConfig()
    d_m, d_t = check_difficulty(difficulty)
    if size < cfg.min_map_size:
        raise ValueError(f"size={size} is too small for the generator; it needs size >= {cfg.min_map_size}")
    n_a, n_r = cfg.lattice ** 2, cfg.rects_per_obstacle
    reach, side = cfg.shift_scale * d_t, cfg.max_side[d_m - 1]
    # One uniform draw per map holds all its randomness: anchor shifts, rectangle sides, rectangle
    # offsets (the anchor lies inside every rectangle), and the landing-zone pick.
    n_shift, n_rect = n_a * 2, n_a * n_r * 2
    u = np.stack([np.random.default_rng(np.random.SeedSequence(int(s))).random(n_shift + 2 * n_rect + 1)
                  for s in seeds]) if len(seeds) else np.zeros((0, n_shift + 2 * n_rect + 1))
    k = u.shape[0]
    shifts = np.floor(u[:, :n_shift] * (2 * reach + 1)).astype(np.int64).reshape(k, n_a, 2) - reach
    sides = 1 + np.floor(u[:, n_shift:n_shift + n_rect] * side).astype(np.int64).reshape(k, n_a, n_r, 2)  # (w, h)
    offsets = np.floor(u[:, n_shift + n_rect:n_shift + 2 * n_rect].reshape(k, n_a, n_r, 2) * sides).astype(np.int64)
    base = np.array([(i + 1) * size // (cfg.lattice + 1) for i in range(cfg.lattice)])
    anchors = np.stack(np.meshgrid(base, base, indexing="xy"), axis=-1).reshape(-1, 2) + shifts  # [k, 9, 2]
    lo = (anchors[:, :, None, :] - offsets).reshape(k, -1, 2)
    hi = lo + sides.reshape(k, -1, 2)
    cells = np.arange(size)
    in_x = ((cells >= lo[..., 0:1]) & (cells < hi[..., 0:1])).astype(np.float32)   # [k, R, M]
    in_y = ((cells >= lo[..., 1:2]) & (cells < hi[..., 1:2])).astype(np.float32)
    obstacles = np.matmul(in_y.transpose(0, 2, 1), in_x) > 0                        # [k, M(y), M(x)]

    lw, lh = cfg.landing_zone
    ny, nx = size - lh + 1, size - lw + 1
    blocked = np.zeros((k, ny, nx), dtype=bool)                                      # by top-left corner
    for dy in range(lh):
        for dx in range(lw):
            blocked |= obstacles[:, dy:dy + ny, dx:dx + nx]
    free = ~blocked.reshape(k, -1)
    free[~free.any(axis=1)] = True  # practically never: any block, obstacles cleared below
    pick = np.floor(u[:, -1] * free.sum(axis=1)).astype(np.int64)
    corner = np.argmax(free.cumsum(axis=1) > pick[:, None], axis=1)
    y0, x0 = np.divmod(corner, nx)
    landing = (((cells >= y0[:, None]) & (cells < y0[:, None] + lh))[:, :, None]
               & ((cells >= x0[:, None]) & (cells < x0[:, None] + lw))[:, None, :])
    return obstacles & ~landing, landing


def generate_map(seed: int, difficulty=DEFAULT_DIFFICULTY, size: int = 32,
                 config: GeneratorConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """docs/spec.md §2: (obstacles [M, M] bool, landing_zone [M, M] bool) as a pure function of (seed, difficulty, size)."""
    obstacles, landing = generate_maps([seed], difficulty, size, config)
    return obstacles[0], landing[0]


def _pack_rows(b: np.ndarray) -> np.ndarray:
    """[k, M, M] bool (M <= 64) -> [k, M] uint64, bit x of row y = b[y, x]."""
    k, m, _ = b.shape
    by = np.packbits(b, axis=-1, bitorder="little")
    out = np.zeros((k, m, 8), dtype=np.uint8); out[..., :by.shape[-1]] = by
    return out.view("<u8")[..., 0]
def _bfs_bitrows(obstacles: np.ndarray, landing: np.ndarray) -> np.ndarray:
    """Layered BFS on bit-packed rows (M <= 64): the same result as the Dijkstra path, ~3x faster in batches."""
    k, m, _ = obstacles.shape
    free = _pack_rows(~obstacles)
    front = _pack_rows(landing & ~obstacles)
    todo = free & ~front
    nbits = int(m * m).bit_length()
    planes = np.zeros((nbits, k, m), dtype="<u8")
    one = np.uint64(1)
    d = 0
    while True:
        d += 1
        nxt = (front << one) | (front >> one)
        nxt[:, 1:] |= front[:, :-1]
        nxt[:, :-1] |= front[:, 1:]
        nxt &= todo
        if not nxt.any():
            break
        todo &= ~nxt
        for b in range(nbits):
            if (d >> b) & 1:
                planes[b] |= nxt
        front = nxt
    bits = np.unpackbits(planes.astype("<u8", copy=False).view(np.uint8).reshape(nbits, k, m, 8), axis=-1, bitorder="little")[..., :m]
    weights = (1 << np.arange(nbits)).astype(np.float32)
    dist = (weights @ bits.reshape(nbits, -1).astype(np.float32)).reshape(k, m, m).astype(np.int32)
    reached = np.unpackbits((free & ~todo).astype("<u8", copy=False).view(np.uint8).reshape(k, m, 8), axis=-1, bitorder="little")[..., :m].astype(bool)
    dist[~reached] = -1
    return dist

def distance_fields(obstacles: np.ndarray, landing_zone: np.ndarray) -> np.ndarray:
    """`distance_field` for a batch [k, M, M]: [k, M, M] int32, -1 on obstacles and unreachable cells.

    Small batches run scipy's Dijkstra (unit weights, all landing cells as sources) on one
    block-diagonal graph; batches of 4+ maps up to 64 wide run a bit-packed layered BFS instead.
    """
    k, m = obstacles.shape[0], obstacles.shape[-1]
    if k >= 4 and m <= 64:
        return _bfs_bitrows(obstacles, landing_zone)
    free = ~obstacles.reshape(k, m * m)
    nb = _grid_neighbours(m)
    edge = (nb >= 0) & free[:, :, None] & free[:, np.maximum(nb, 0)]                 # [k, MM, 4]
    target = (nb + (np.arange(k) * m * m)[:, None, None])[edge].astype(np.int32)
    indptr = np.zeros(k * m * m + 1, dtype=np.int32)
    np.cumsum(edge.sum(axis=2).ravel(), out=indptr[1:])
    graph = csr_matrix((np.ones(target.size), target, indptr), shape=(k * m * m, k * m * m))
    sources = np.flatnonzero((landing_zone.reshape(k, -1) & free).ravel())
    dist = dijkstra(graph, directed=True, indices=sources, unweighted=True, min_only=True)
    out = np.where(np.isfinite(dist), dist, -1).astype(np.int32).reshape(k, m, m)
    out[obstacles] = -1
    return out


@dataclass(frozen=True)
class Episodes:
    """A batch of k episode starts as arrays (what `reset` consumes). Slots >= num_uavs are unused."""

    obstacles: np.ndarray   # [k, M, M] bool
    landing: np.ndarray     # [k, M, M] bool
    distance: np.ndarray    # [k, M, M] int32, -1 unreachable
    starts: np.ndarray      # [k, U, 2] int64 (x, y)
    energies: np.ndarray    # [k, U] int64 b0 (0 in unused slots)
    num_uavs: np.ndarray    # [k] int64
    ids: np.ndarray         # [k] int64 episode index in its stream (0 for explicit scenarios)

    def __len__(self) -> int:
        return self.obstacles.shape[0]

    @classmethod
    def from_scenarios(cls, scenarios, max_uavs: int = 6, ids=None) -> "Episodes":
        k = len(scenarios)
        if k == 0:
            raise ValueError("at least one scenario is needed")
        starts = np.zeros((k, max_uavs, 2), dtype=np.int64)
        energies = np.zeros((k, max_uavs), dtype=np.int64)
        for i, sc in enumerate(scenarios):
            if sc.num_uavs > max_uavs:
                raise ValueError(f"scenario {i} has {sc.num_uavs} UAVs; max_uavs={max_uavs}")
            starts[i, :sc.num_uavs] = sc.starts
            energies[i, :sc.num_uavs] = sc.energies
        sizes = {sc.size for sc in scenarios}
        if len(sizes) != 1:
            raise ValueError(f"scenarios of one batch must share a map size; got sizes {sorted(sizes)}")
        return cls(obstacles=np.stack([sc.obstacles for sc in scenarios]),
                   landing=np.stack([sc.landing_zone for sc in scenarios]),
                   distance=np.stack([sc.distance for sc in scenarios]),
                   starts=starts, energies=energies,
                   num_uavs=np.array([sc.num_uavs for sc in scenarios], dtype=np.int64),
                   ids=np.zeros(k, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64))

    @classmethod
    def concat(cls, batches) -> "Episodes":
        """One batch of every episode of `batches` (each an `Episodes` of one map size and UAV slots), in order."""
        batches = list(batches)
        if not batches:
            raise ValueError("at least one batch is needed")
        return cls(**{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(cls)})

    def scenario(self, i: int) -> Scenario:
        """Episode i as a validated `Scenario`."""
        n = int(self.num_uavs[i])
        return Scenario(self.obstacles[i].copy(), self.landing[i].copy(),
                        tuple(map(tuple, self.starts[i, :n].tolist())), tuple(self.energies[i, :n].tolist()))


def sample_episodes(seed: int, indices, config: WorldConfig | None = None, difficulty=DEFAULT_DIFFICULTY,
                    num_uavs: int | None = None) -> Episodes:
    """Episodes `indices` of the seeded stream `seed`: generated maps, team sizes, starts and energies.

    Episode i draws, from SeedSequence([seed, i]): its map seed, a team size in config.uav_range, an
    order of the landing-zone cells and max_uavs energies in config.energy_range. A fixed `num_uavs`
    replaces only the team size, so tables over UAV counts compare the same maps, starts and energies.
    """
    cfg = config or WorldConfig()
    u = cfg.max_uavs
    if num_uavs is not None and not 1 <= int(num_uavs) <= u:
        raise ValueError(f"num_uavs={num_uavs} must be in 1..{u}")
    lw, lh = cfg.generator.landing_zone
    if (num_uavs or cfg.uav_range[1]) > lw * lh:
        raise ValueError(f"num_uavs={num_uavs or cfg.uav_range[1]} exceeds the landing zone's {lw * lh} cells")
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    if int(seed) < 0 or (indices < 0).any():
        raise ValueError(f"seed={seed} and episode indices must be >= 0")
    k = len(indices)
    map_seeds = np.empty(k, dtype=np.int64)
    team = np.empty(k, dtype=np.int64)
    order = np.empty((k, lw * lh), dtype=np.int64)
    energies = np.empty((k, u), dtype=np.int64)
    for j, idx in enumerate(indices):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(idx)]))
        map_seeds[j] = rng.integers(2**62)
        team[j] = rng.integers(cfg.uav_range[0], cfg.uav_range[1] + 1)
        order[j] = rng.permutation(lw * lh)
        energies[j] = rng.integers(cfg.energy_range[0], cfg.energy_range[1] + 1, size=u)
    if num_uavs is not None:
        team[:] = int(num_uavs)
    obstacles, landing = generate_maps(map_seeds, difficulty, cfg.size, cfg.generator)
    # Landing cells in row-major order, then the episode's permutation of them.
    zone = np.nonzero(landing.reshape(k, -1))[1].reshape(k, lw * lh)
    cells = np.take_along_axis(zone, order, axis=1)[:, :u]
    starts = np.stack([cells % cfg.size, cells // cfg.size], axis=-1)
    used = np.arange(u) < team[:, None]
    return Episodes(obstacles=obstacles, landing=landing, distance=distance_fields(obstacles, landing),
                    starts=np.where(used[..., None], starts, 0), energies=np.where(used, energies, 0),
                    num_uavs=team, ids=indices.copy())


def sample_scenario(seed: int, index: int, config: WorldConfig | None = None, difficulty=DEFAULT_DIFFICULTY,
                    num_uavs: int | None = None) -> Scenario:
    """Episode `index` of the seeded stream `seed` as a validated `Scenario` (see `sample_episodes`)."""
    return sample_episodes(seed, [index], config, difficulty, num_uavs).scenario(0)
