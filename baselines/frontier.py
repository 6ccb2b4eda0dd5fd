"""Energy-aware multi-UAV frontier exploration: the classical, non-learned baseline.

Only what the UAVs know is used: the explored map, the known obstacles (`state.known_obstacles`), the
landing zone and every UAV's position, energy and status. Paths are planned over *known-free* cells
(explored cells that are not known obstacles, plus the landing zone, which the UAVs know is free);
unexplored cells are treated as blocked, so every planned move is safe and the distance home is an
upper bound of the true one.

Rule, every step, for every active UAV (vectorised over environments; a loop over the <= 6 slots):

1. Home field H: BFS distance over known-free cells to the nearest landing cell (one batched BFS).
2. Turn home (sticky) when energy <= H(own cell) + return_margin + margin_per_uav * (other active
   UAVs), when the map holds no frontier, or when no frontier can be reached.
3. Returning UAVs (processed first, in slot order) descend H; on a landing cell they land.
4. Exploring UAVs (then, in slot order) descend the BFS distance field of the frontier cells, planned
   with the other active UAVs' cells blocked. A frontier cell is an explored free cell whose sensing
   footprint (Chebyshev radius r, the world's sensing radius) holds an unexplored cell, so that
   standing on it reveals something: for r = 1 that is 8-adjacency. [choice: plain 4-adjacency leaves
   cells that are seen only diagonally past an obstacle corner unexplored for ever.]
   Frontiers within Chebyshev distance `claim_radius` of a target claimed earlier in this step (by a
   lower-index explorer) are left out, unless nothing else is left, so that the team spreads. The
   target is the frontier the descent path ends at.
5. Moves: the first neighbour (action order +x, +y, -x, -y) that decreases the field and is neither
   another active UAV's cell nor a cell a UAV processed earlier moves into this step; else hover. A
   hovering UAV whose cell is wanted by a blocked, higher-priority UAV (returners before explorers,
   then lower index) steps aside to a free neighbour (smallest field value first), which breaks
   face-offs in corridors. The safety controller therefore never has to intervene.

Why it returns: a UAV's energy drops by one per step and H of its cell rises by at most one per step,
so it turns home with at least margin - 1 spare steps over the shortest known path (+1 for the
landing step); the per-UAV part of the margin absorbs waiting for others (e.g. a single-file queue
through a one-cell gap into the landing zone). Requires sensing_radius >= 1 (a UAV's own
cell is then never a frontier).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from benchmark.env import Action, EnvState, Observation, WorldConfig
from benchmark.env.maps import dilate
from benchmark.env.rules import move_table

_HOVER, _LAND = int(Action.HOVER), int(Action.LAND)
_BIG = np.int32(1 << 20)


@dataclass(frozen=True)
class FrontierConfig:
    """Parameters of the frontier baseline."""

    return_margin: int = 3
    """Spare energy (steps) above the known shortest path home at which a UAV turns home."""
    margin_per_uav: int = 2
    """Added to return_margin per other active UAV of the team, to absorb queueing for the landing
    zone: a UAV ahead in a single-file queue holds the entry landing cell for up to 2 steps."""
    claim_radius: int = 2
    """Frontiers within this Chebyshev distance (cells) of a target claimed earlier in the step are
    left out of a UAV's targets (unless nothing else is left). 2 (= twice the sensing radius r = 1)
    explored best on the tight world (tried 0..8)."""

    def __post_init__(self):
        for name in ("return_margin", "margin_per_uav", "claim_radius"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        if self.return_margin < 2:
            raise ValueError(f"return_margin={self.return_margin} must be >= 2 (the return guarantee needs 2 spare steps)")


def adjacent4(mask: np.ndarray) -> np.ndarray:
    """[k, M, M] bool -> cells 4-adjacent to a True cell (off-map counts as False)."""
    out = np.zeros_like(mask)
    out[:, :, 1:] |= mask[:, :, :-1]
    out[:, :, :-1] |= mask[:, :, 1:]
    out[:, 1:, :] |= mask[:, :-1, :]
    out[:, :-1, :] |= mask[:, 1:, :]
    return out


def bfs_until(passable: np.ndarray, sources: np.ndarray, goals: np.ndarray, goal_on: np.ndarray) -> np.ndarray:
    """Layered 4-connected BFS from `sources` over `passable` cells, stopped once every goal is reached.

    passable, sources: [k, M, M] bool; goals: [k, G] flat cells y*M+x; goal_on: [k, G] bool (which
    goals count). Returns [k, M*M+1] int32: distance to the nearest source, -1 where not reached
    (unreachable, or beyond the last layer needed); the last column (off the map) is always -1.
    """
    k, m, _ = passable.shape
    dist = np.full((k, m * m + 1), -1, dtype=np.int32)
    grid = dist[:, :m * m].reshape(k, m, m)
    front = sources & passable
    grid[front] = 0
    todo = passable & ~front
    rows = np.arange(k)[:, None]
    pending = goal_on.copy()
    d = 0
    while True:
        pending &= dist[rows, goals] < 0
        if not pending.any():
            break
        nxt = adjacent4(front)
        nxt &= todo
        if not nxt.any():
            break
        d += 1
        grid[nxt] = d
        todo &= ~nxt
        front = nxt
    return dist


def trace_targets(dist: np.ndarray, start: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """Follow the first descending neighbour (action order) from `start` [k] down to a source cell.

    dist: [k, M*M+1] from `bfs_until` (start cells reached); nbr: [M*M, 4] neighbour table (M*M off
    the map). Returns [k] flat source cells.
    """
    rows = np.arange(len(start))
    cur = start.copy()
    d = dist[rows, cur]
    live = np.flatnonzero(d > 0)
    while live.size:
        cand = nbr[cur[live]]                                       # [n, 4]
        vals = dist[live[:, None], cand]
        pick = np.argmax(vals == (d[live] - 1)[:, None], axis=1)
        cur[live] = cand[np.arange(live.size), pick]
        d[live] -= 1
        live = live[d[live] > 0]
    return cur


class FrontierPolicy:
    """Energy-aware nearest-frontier exploration with target claims (see the module docstring)."""

    name = "frontier"

    def __init__(self, config: FrontierConfig | None = None, world_config: WorldConfig | None = None):
        self.config = config or FrontierConfig()
        if world_config is not None and world_config.sensing_radius < 1:
            raise ValueError(f"FrontierPolicy needs sensing_radius >= 1; got {world_config.sensing_radius}")
        self.sensing_radius = world_config.sensing_radius if world_config is not None else 1
        """r used to find frontier cells (1 when no world config is given; still correct for r > 1)."""
        self.returning: np.ndarray | None = None
        """[E, U] bool: UAVs that have turned home (sticky within an episode)."""

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        """Reset the 'returning' memory of `envs` (reallocated when the batch size changes)."""
        shape = state.active.shape
        if self.returning is None or self.returning.shape != shape:
            self.returning = np.zeros(shape, dtype=bool)
        self.returning[envs] = False

    def describe(self) -> dict:
        return {"name": self.name, "variant": "", "checkpoint_sha256": "", "config": asdict(self.config)}

    # ------------------------------------------------------------------------------------------

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """Actions [E, U] int64 (hover for inactive slots)."""
        if self.returning is None or self.returning.shape != state.active.shape:
            raise RuntimeError("FrontierPolicy.act called before begin() for this batch")
        cfg = self.config
        e, u = state.active.shape
        m = state.size
        mm = m * m
        nbr = move_table(m)[:, 1:5]                                 # [MM, 4] for actions 1..4
        active = state.active
        here = state.position[..., 1] * m + state.position[..., 0]  # [E, U] flat
        occ = np.where(active, here, -1)                            # cells of active UAVs
        known_obs = state.known_obstacles
        known_free = (state.explored & ~known_obs) | state.landing
        frontier = state.explored & ~known_obs & dilate(~state.explored, self.sensing_radius)
        landing_flat = state.landing.reshape(e, mm)
        env = np.arange(e)

        home = bfs_until(known_free, state.landing, here, active)   # [E, MM+1]
        hd = home[env[:, None], here]
        margin = cfg.return_margin + cfg.margin_per_uav * np.maximum(active.sum(axis=1) - 1, 0)
        nothing_left = ~frontier.reshape(e, -1).any(axis=1)
        self.returning |= active & ((hd < 0) | (state.energy <= hd + margin[:, None]) | nothing_left[:, None])

        actions = np.zeros((e, u), dtype=np.int64)
        planned = np.full((e, u), -1, dtype=np.int64)   # cell each processed UAV moves into
        wanted = np.full((e, u), -1, dtype=np.int64)    # first-choice cell of each blocked processed UAV
        claimed = np.full((e, u), -1, dtype=np.int64)   # frontier target of each processed explorer

        def choose(rows, slot, field, here_d, aside):
            """Pick and record the move of UAV `slot` in envs `rows`, descending `field` [n, MM+1]."""
            cur = here[rows, slot]
            cand = nbr[cur]                                                           # [n, 4]
            vals = field[np.arange(len(rows))[:, None], cand]
            others = np.delete(occ[rows], slot, axis=1)
            taken = ((cand[:, :, None] == others[:, None, :]).any(axis=2)
                     | (cand[:, :, None] == planned[rows][:, None, :]).any(axis=2))
            descent = (vals >= 0) & (vals < here_d[:, None])
            ok = descent & ~taken
            move = ok.any(axis=1)
            pick = np.argmax(ok, axis=1)
            act = np.where(move, pick + 1, _HOVER)
            blocked = ~move & descent.any(axis=1)
            wanted[rows[blocked], slot] = cand[blocked, np.argmax(descent[blocked], axis=1)]
            if aside:  # step aside when a blocked higher-priority UAV wants this cell
                want_me = (wanted[rows] == cur[:, None]).any(axis=1) & ~move
                free = known_free.reshape(e, mm)[rows[:, None], np.minimum(cand, mm - 1)] & (cand < mm) & ~taken
                side = want_me & free.any(axis=1)
                if side.any():
                    score = np.where(free, np.where(vals >= 0, vals, _BIG), _BIG + 1)
                    act = np.where(side, np.argmin(score, axis=1) + 1, act)
                    move = move | side
            chosen = cand[np.arange(len(rows)), np.clip(act - 1, 0, 3)]
            planned[rows[move], slot] = chosen[move]
            actions[rows, slot] = act

        def go_home(rows, slot):
            land = landing_flat[rows, here[rows, slot]]
            if land.any():
                actions[rows[land], slot] = _LAND
            rows = rows[~land]
            if rows.size:
                choose(rows, slot, home[rows], hd[rows, slot], aside=False)

        for slot in range(u):
            rows = np.flatnonzero(active[:, slot] & self.returning[:, slot])
            if rows.size:
                go_home(rows, slot)

        for slot in range(u):
            rows = np.flatnonzero(active[:, slot] & ~self.returning[:, slot])
            if not rows.size:
                continue
            n = rows.size
            passable = known_free[rows].reshape(n, mm).copy()
            others = np.delete(occ[rows], slot, axis=1)
            r_o, c_o = np.nonzero(others >= 0)
            passable[r_o, others[r_o, c_o]] = False
            passable = passable.reshape(n, m, m)
            src = frontier[rows] & passable
            excl = np.zeros((n, m, m), dtype=bool)
            cells = np.arange(m)
            for j in range(slot):
                tgt = claimed[rows, j]
                has = tgt >= 0
                if not has.any():
                    continue
                ty, tx = np.divmod(np.where(has, tgt, 0), m)
                near_x = (np.abs(cells[None, :] - tx[:, None]) <= cfg.claim_radius) & has[:, None]
                near_y = np.abs(cells[None, :] - ty[:, None]) <= cfg.claim_radius
                excl |= near_y[:, :, None] & near_x[:, None, :]
            narrowed = src & ~excl
            keep = narrowed.reshape(n, -1).any(axis=1)
            src[keep] = narrowed[keep]
            start = here[rows, slot]
            field = bfs_until(passable, src, start[:, None], np.ones((n, 1), dtype=bool))
            lost = field[np.arange(n), start] < 0
            if lost.any():  # blocked by UAVs, or nothing reachable: plan through the UAVs
                li = np.flatnonzero(lost)
                field[li] = bfs_until(known_free[rows[li]], frontier[rows[li]], start[li, None],
                                      np.ones((li.size, 1), dtype=bool))
                gone = field[np.arange(n), start] < 0
                if gone.any():  # no reachable frontier at all: the known map is done
                    self.returning[rows[gone], slot] = True
                    go_home(rows[gone], slot)
                    keep_rows = ~gone
                    rows, field, start = rows[keep_rows], field[keep_rows], start[keep_rows]
                    if not rows.size:
                        continue
            claimed[rows, slot] = trace_targets(field, start, nbr)
            choose(rows, slot, field, field[np.arange(rows.size), start], aside=True)
        return actions
