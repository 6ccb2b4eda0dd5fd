"""Map generator (docs/spec.md §2), distance fields, explorable masks and the seeded episode stream."""
from __future__ import annotations

import hashlib
from collections import deque

import numpy as np
import pytest

from benchmark.env import (GeneratorConfig, WorldConfig, distance_field, distance_fields, explorable_mask,
                           generate_map, generate_maps, sample_episodes, sample_scenario)

SEEDS = np.arange(200)


@pytest.fixture(scope="module")
def maps_by_difficulty():
    """{difficulty: (obstacles [200, 32, 32], landing [200, 32, 32])} for the four difficulty vectors."""
    return {d: generate_maps(SEEDS, d, 32) for d in [(1, 1), (1, 2), (2, 1), (2, 2)]}


# ----------------------------------------------------------------------------------------------
# References written independently of the library
# ----------------------------------------------------------------------------------------------

def ref_bfs(obstacles: np.ndarray, landing: np.ndarray) -> np.ndarray:
    """Plain queue BFS from every free landing cell over 4-connected free cells; -1 elsewhere."""
    m = obstacles.shape[0]
    dist = np.full((m, m), -1, dtype=np.int64)
    q = deque()
    for y, x in zip(*np.nonzero(landing & ~obstacles)):
        dist[y, x] = 0
        q.append((y, x))
    while q:
        y, x = q.popleft()
        for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            ny, nx = y + dy, x + dx
            if 0 <= ny < m and 0 <= nx < m and not obstacles[ny, nx] and dist[ny, nx] < 0:
                dist[ny, nx] = dist[y, x] + 1
                q.append((ny, nx))
    return dist


def ref_explorable(distance: np.ndarray, r: int) -> np.ndarray:
    m = distance.shape[0]
    out = np.zeros((m, m), dtype=bool)
    for y, x in zip(*np.nonzero(distance >= 0)):
        out[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = True
    return out


def random_grids(seed, k, m, density):
    """k random obstacle maps (with many unreachable pockets at high density) and random landing blocks."""
    rng = np.random.default_rng(seed)
    obstacles = rng.random((k, m, m)) < density
    landing = np.zeros((k, m, m), dtype=bool)
    for i in range(k):
        w, h = rng.integers(1, 4, size=2)
        x0, y0 = rng.integers(0, m - w + 1), rng.integers(0, m - h + 1)
        landing[i, y0:y0 + h, x0:x0 + w] = True
    obstacles &= ~landing
    return obstacles, landing


# ----------------------------------------------------------------------------------------------
# Generator: determinism, landing zone, difficulty semantics
# ----------------------------------------------------------------------------------------------

def test_same_seed_same_map_other_seed_other_map():
    for d in [(1, 1), (2, 2)]:
        o1, l1 = generate_map(5, d)
        o2, l2 = generate_map(5, d)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(l1, l2)
    o, l = generate_map(5)
    others = [generate_map(s) for s in range(6, 16)]
    assert all(not np.array_equal(o, oo) or not np.array_equal(l, ll) for oo, ll in others)
    assert o.shape == l.shape == (32, 32) and o.dtype == l.dtype == bool


def test_batched_generation_equals_one_by_one():
    seeds = [11, 3, 2**40 + 7, 0, 99]
    obs, land = generate_maps(seeds, (2, 1), 32)
    for k, s in enumerate(seeds):
        o, l = generate_map(s, (2, 1), 32)
        np.testing.assert_array_equal(obs[k], o)
        np.testing.assert_array_equal(land[k], l)


# sha256 (first 16 hex digits) of packbits(obstacles) + packbits(landing) for seeds 0, 1, 2 at M = 32.
PINNED = {(1, 1): "7789ddd0b4c39fad", (1, 2): "cead7dc78bab3c2e", (2, 1): "ad6277a900b4ea4c", (2, 2): "da5b7e372f86ce98"}


@pytest.mark.parametrize("difficulty", sorted(PINNED))
def test_maps_are_pinned_across_machines(difficulty):
    """docs/spec.md §2: the same seed gives the same map on every machine. Pinned digests catch a silent change
    (numpy RNG, float rasterisation, platform); after a deliberate generator change, update PINNED
    (every published number depends on these maps)."""
    o, l = generate_maps([0, 1, 2], difficulty, 32)
    digest = hashlib.sha256(np.packbits(o).tobytes() + np.packbits(l).tobytes()).hexdigest()[:16]
    assert digest == PINNED[difficulty]


def test_landing_zone_is_one_3x3_block_clear_of_obstacles(maps_by_difficulty):
    for d, (obs, land) in maps_by_difficulty.items():
        assert not (obs & land).any(), d
        assert (land.sum(axis=(1, 2)) == 9).all(), d
        for k in range(len(SEEDS)):
            ys, xs = np.nonzero(land[k])
            assert ys.max() - ys.min() == 2 and xs.max() - xs.min() == 2, (d, k)   # 9 cells in a 3x3 box


def test_landing_zone_position_varies(maps_by_difficulty):
    _, land = maps_by_difficulty[(1, 1)]
    corners = {tuple(np.argwhere(l)[0]) for l in land}
    assert len(corners) > 50


def test_landing_zone_size_is_configurable():
    cfg = GeneratorConfig(landing_zone=(2, 4))
    o, l = generate_map(1, (1, 1), 32, cfg)
    ys, xs = np.nonzero(l)
    assert l.sum() == 8 and xs.max() - xs.min() == 1 and ys.max() - ys.min() == 3
    assert not (o & l).any()


def test_obstacle_area_grows_with_morphological_difficulty(maps_by_difficulty):
    area = {d: obs.sum(axis=(1, 2)).mean() for d, (obs, _) in maps_by_difficulty.items()}
    assert area[(2, 1)] > 1.5 * area[(1, 1)]
    assert area[(2, 2)] > 1.5 * area[(1, 2)]
    # each obstacle is 3 rectangles with sides <= s(d_m) = 3 or 6: area <= 9 anchors * 3 * s^2
    for d, (obs, _) in maps_by_difficulty.items():
        s = GeneratorConfig().max_side[d[0] - 1]
        assert obs.sum(axis=(1, 2)).max() <= 9 * 3 * s * s
        assert obs.sum(axis=(1, 2)).min() > 0


def anchor_shifts(seeds, d_t, size=32):
    """Per-axis |shift| of every anchor, measured from maps whose obstacles are single cells.

    With max_side = (1, 1) and one rectangle per obstacle, each obstacle is exactly its anchor cell, so
    the obstacle cells are the shifted anchors (minus the few that collide with each other, the map
    edge or the landing zone). The shift per axis is the distance to the nearest lattice coordinate
    (8, 16, 24 on 32 cells); |shift| <= k_t * d_t <= 4 is at most half the lattice spacing, so the
    nearest lattice line is the anchor's own.
    """
    cfg = GeneratorConfig(max_side=(1, 1), rects_per_obstacle=1)
    obs, _ = generate_maps(seeds, (1, d_t), size, cfg)
    base = np.array([(i + 1) * size // 4 for i in range(3)])
    shifts = []
    for o in obs:
        ys, xs = np.nonzero(o)
        assert len(xs) <= 9
        for c in (xs, ys):
            shifts.append(np.abs(c[:, None] - base[None, :]).min(axis=1))
    return np.concatenate(shifts)


def test_anchor_displacement_grows_with_topological_difficulty():
    k_t = GeneratorConfig().shift_scale
    s1, s2 = anchor_shifts(SEEDS, 1), anchor_shifts(SEEDS, 2)
    assert s1.max() <= k_t * 1 and s2.max() <= k_t * 2
    assert set(np.unique(s1)) == set(range(k_t + 1))          # every shift in [-2, 2] occurs
    assert set(np.unique(s2)) == set(range(2 * k_t + 1))      # every shift in [-4, 4] occurs
    assert s2.mean() > s1.mean() + 0.5
    # uniform integer shift in [-n, n]: E|shift| = n (n + 1) / (2n + 1)
    for s, n in [(s1, k_t), (s2, 2 * k_t)]:
        assert s.mean() == pytest.approx(n * (n + 1) / (2 * n + 1), abs=0.1)


def test_default_maps_centroids_move_more_with_topological_difficulty(maps_by_difficulty):
    """The same on default maps, estimated from obstacle centroids per lattice cell (a coarser check)."""
    def spread(obs):
        base = np.array([8, 16, 24])
        edges = [0, 12, 20, 32]
        out = []
        for o in obs:
            for i in range(3):
                for j in range(3):
                    ys, xs = np.nonzero(o[edges[i]:edges[i + 1], edges[j]:edges[j + 1]])
                    if len(xs):
                        out.append(np.hypot(xs.mean() + edges[j] - base[j], ys.mean() + edges[i] - base[i]))
        return np.mean(out)
    assert spread(maps_by_difficulty[(1, 2)][0]) > spread(maps_by_difficulty[(1, 1)][0]) + 0.3


def test_generator_size_is_a_parameter():
    o, l = generate_map(3, (2, 2), 21)
    assert o.shape == (21, 21) and l.sum() == 9 and not (o & l).any()
    o12, _ = generate_map(3, (2, 2), GeneratorConfig().min_map_size)
    assert o12.shape == (12, 12)


# ----------------------------------------------------------------------------------------------
# Distance field and explorable mask
# ----------------------------------------------------------------------------------------------

def test_distance_field_bellman_property_on_generated_maps(maps_by_difficulty):
    obs_all, land_all = maps_by_difficulty[(2, 2)]
    dist_all = distance_fields(obs_all[:20], land_all[:20])
    for o, l, d in zip(obs_all[:20], land_all[:20], dist_all):
        m = o.shape[0]
        assert (d[l] == 0).all()
        assert (d[o] == -1).all()
        pad = np.pad(d, 1, constant_values=-1)
        nbrs = np.stack([pad[1:-1, 2:], pad[1:-1, :-2], pad[2:, 1:-1], pad[:-2, 1:-1]])   # [4, M, M]
        reach = d >= 0
        best = np.where(nbrs >= 0, nbrs, np.iinfo(np.int32).max).min(axis=0)
        inner = reach & ~l
        assert (d[inner] == best[inner] + 1).all()            # 1 + min over reachable free neighbours
        # a free unreachable cell has no reachable neighbour (otherwise it would be reachable)
        unreach = ~o & ~reach
        assert not (nbrs[:, unreach] >= 0).any()
        np.testing.assert_array_equal(d, ref_bfs(o, l))
        assert d.dtype == np.int32 and d.shape == (m, m)


@pytest.mark.parametrize("m,density", [(5, 0.3), (13, 0.45), (32, 0.35), (63, 0.4), (64, 0.4), (70, 0.4)])
def test_distance_fields_batched_equals_single_and_reference(m, density):
    """Large batches take the bit-packed BFS, single maps Dijkstra: both must equal a queue BFS."""
    obs, land = random_grids(m, 16, m, density)
    batched = distance_fields(obs, land)
    for k in range(16):
        ref = ref_bfs(obs[k], land[k])
        np.testing.assert_array_equal(batched[k], ref, err_msg=f"batched map {k}")
        np.testing.assert_array_equal(distance_field(obs[k], land[k]), ref, err_msg=f"single map {k}")
    # small batches too (whatever the threshold between the two algorithms is)
    for n in (2, 3, 4, 7, 8):
        np.testing.assert_array_equal(distance_fields(obs[:n], land[:n]), batched[:n])
    assert (batched < 0).sum() > (obs.sum())   # the random maps do have unreachable free cells


def test_explorable_mask_matches_reference(maps_by_difficulty):
    obs, land = maps_by_difficulty[(2, 2)]
    d = distance_fields(obs[:10], land[:10])
    for r in (0, 1, 2):
        batched = explorable_mask(d, r)
        for k in range(10):
            np.testing.assert_array_equal(batched[k], ref_explorable(d[k], r))
    # every reachable free cell is explorable; unexplorable cells are unreachable pockets or walls around them
    e1 = explorable_mask(d, 1)
    assert e1[d >= 0].all()
    ob, la = random_grids(1, 16, 32, 0.45)
    dd = distance_fields(ob, la)
    e = explorable_mask(dd, 1)
    assert (~e).any()
    assert not (~e & (dd >= 0)).any()


# ----------------------------------------------------------------------------------------------
# Episode stream
# ----------------------------------------------------------------------------------------------

EPISODE_FIELDS = ("obstacles", "landing", "distance", "starts", "energies", "num_uavs", "ids")


def test_episode_is_a_function_of_seed_and_index_not_of_the_batch():
    a = sample_episodes(4, [3], difficulty=(2, 2))
    b = sample_episodes(4, [10, 3, 1, 2, 5, 6, 7, 8, 9], difficulty=(2, 2))    # a big batch (bit-BFS path)
    c = sample_episodes(4, range(0, 5), difficulty=(2, 2))
    for name in EPISODE_FIELDS:
        np.testing.assert_array_equal(getattr(a, name)[0], getattr(b, name)[1], err_msg=name)
        np.testing.assert_array_equal(getattr(a, name)[0], getattr(c, name)[3], err_msg=name)
    sc = sample_scenario(4, 3, difficulty=(2, 2))
    n = int(a.num_uavs[0])
    assert sc.num_uavs == n
    np.testing.assert_array_equal(sc.obstacles, a.obstacles[0])
    np.testing.assert_array_equal(sc.distance, a.distance[0])
    assert sc.starts == tuple(map(tuple, a.starts[0, :n].tolist()))
    assert sc.energies == tuple(a.energies[0, :n].tolist())


def test_other_seed_or_index_gives_other_episode():
    a, b, c = sample_episodes(0, [0]), sample_episodes(1, [0]), sample_episodes(0, [1])
    assert not np.array_equal(a.obstacles, b.obstacles)
    assert not np.array_equal(a.obstacles, c.obstacles)
    assert a.ids[0] == 0 and c.ids[0] == 1


def test_fixed_team_size_keeps_maps_starts_energies_prefix():
    idx = range(20)
    eps = {n: sample_episodes(9, idx, num_uavs=n) for n in range(1, 7)}
    six = eps[6]
    for n, e in eps.items():
        assert (e.num_uavs == n).all()
        np.testing.assert_array_equal(e.obstacles, six.obstacles)
        np.testing.assert_array_equal(e.landing, six.landing)
        np.testing.assert_array_equal(e.starts[:, :n], six.starts[:, :n])
        np.testing.assert_array_equal(e.energies[:, :n], six.energies[:, :n])
        assert (e.energies[:, n:] == 0).all()
    free = sample_episodes(9, idx)           # drawn team size: the same maps and prefixes again
    np.testing.assert_array_equal(free.obstacles, six.obstacles)
    for k in range(20):
        n = free.num_uavs[k]
        np.testing.assert_array_equal(free.starts[k, :n], six.starts[k, :n])
        np.testing.assert_array_equal(free.energies[k, :n], six.energies[k, :n])


def test_starts_distinct_in_zone_energies_and_team_sizes_in_range():
    cfg = WorldConfig(energy_range=(20, 30))
    eps = sample_episodes(2, range(300), cfg)
    assert set(np.unique(eps.num_uavs)) == {2, 3, 4, 5, 6}
    for k in range(len(eps)):
        n = int(eps.num_uavs[k])
        cells = [tuple(c) for c in eps.starts[k, :n].tolist()]
        assert len(set(cells)) == n
        assert all(eps.landing[k, y, x] for x, y in cells)
        assert ((eps.energies[k, :n] >= 20) & (eps.energies[k, :n] <= 30)).all()
        assert (eps.energies[k, n:] == 0).all()
    used = eps.energies[eps.energies > 0]
    assert used.min() == 20 and used.max() == 30                  # inclusive range
    # the default world draws b0 in [400, 450]
    d = sample_episodes(2, range(50))
    e = d.energies[d.energies > 0]
    assert e.min() >= 400 and e.max() <= 450


def test_sample_episodes_bad_input():
    with pytest.raises(ValueError, match="num_uavs"):
        sample_episodes(0, [0], num_uavs=0)
    with pytest.raises(ValueError, match="num_uavs"):
        sample_episodes(0, [0], num_uavs=7)
    with pytest.raises(ValueError, match="seed"):
        sample_episodes(-1, [0])
    with pytest.raises(ValueError, match="difficulty"):
        sample_episodes(0, [0], difficulty=(1, 3))
