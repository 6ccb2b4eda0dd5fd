"""Map-aware team explorer: an UPPER BOUND that reads the TRUE map. Not a fair competitor.

!!! Unlike every other policy of the suite, this one reads the true map from the first step on:
!!! `state.obstacles` (where the free cells are), `state.distance` (the true shortest path home from
!!! every cell) and `state.explorable` (which cells are still worth seeing). The Policy protocol
!!! forbids that to the agents and the other baselines (`benchmark/policy.py`). Its numbers answer one
!!! question only: how much of the gap to 100 % exploration is due to NOT KNOWING THE MAP, given the
!!! same bodies, the same sensor and the same energy. Never rank it beside the others as a method.

Rule, every step, for every active UAV (vectorised over environments; a loop over the <= 6 slots):

1. Gain map. The cells still to see are the explorable cells (docs/spec.md §6) not explored yet. The
   gain of a cell is how many of them its sensing footprint (Chebyshev radius r) holds; a target is a
   free cell reachable from the landing zone with gain > 0. H is the true shortest-path distance home
   (`state.distance`), d the BFS distance from the UAV over the TRUE free cells.
2. Margin = return_margin + margin_per_uav * (other active UAVs of the team). A target is feasible
   when energy - d - H(target) >= 1 + margin: d moves there, H moves home, one landing step, the
   margin to spare.
3. Who explores: a UAV with a feasible target (BFS ignoring teammates) explores; the others go home.
   The UAVs going home are processed first (least spare energy, energy - H, first; then by slot),
   then the explorers in slot order; a UAV processed earlier has priority over a later one.
4. Explorers. The BFS runs with the other active UAVs' cells and the cells earlier UAVs move into
   blocked. The footprints of the targets claimed earlier in this step and of the cells earlier UAVs
   move into count as seen, and targets within claim_radius (Chebyshev) of a claimed target are left
   out unless nothing else is left, so that the team spreads.
   a. Last step's target is kept while it is still a target and feasible (no dithering between
      equally good targets as teammates move).
   b. Otherwise the nearest BFS layer d* holding a feasible target is found; among the feasible targets
      within d* + look_ahead layers the UAV takes the highest gain - step_cost * d + next_weight * next,
      where `next` is the gain of the best feasible step beyond the target (the strip of cells just
      outside its footprint); ties go to the higher `next`, then to the target farther from home, then
      to the first cell in row-major order.
   c. It moves one step along a shortest path to the target (traced back from the target, preferring
      cells of high gain). When no target is feasible around the teammates, the search runs through
      them and the UAV waits behind them; when no target is left for it at all (every one claimed),
      it goes home this step.
5. Going home: descend H over the true map, land on the first landing cell reached. Not sticky: when a
   teammate lands the margin shrinks, and a target may become feasible again.
6. Moves never enter another active UAV's cell or a cell an earlier UAV moves into; a blocked UAV
   hovers and records the cell it wants. A hovering UAV whose cell a UAV of higher priority wants
   steps aside to a free neighbour off the requester's way (not straight on, not closer to the
   requester's goal), smallest H first; with no free neighbour it passes the request on to the UAV on a
   neighbouring cell (a push along a corridor), until nothing changes. So UAVs queue for the landing
   zone in priority order, face-offs in corridors resolve, and the safety controller has nothing to
   replace (0 interventions on the tests' seeded episodes).

How close to optimal, and why. It is a heuristic, not an optimal planner:

* Greedy target choice (nearest feasible target, best gain) is not an optimal coverage tour: the
  optimum is an orienteering problem over sets of cells (NP-hard). Greedy takes a near gain that leads
  into a dead end, leaves slivers that cost a detour later, or, with a binding budget, walks out and
  back along one way where the optimum makes a loop. On tiny maps where a lone UAV's action sequences
  can be enumerated (tests/test_map_aware.py) it reaches the brute-force optimum on 287 of 300 seeded
  random 4x4/5x5 maps and is at most MAX_BRUTE_FORCE_GAP = 4 cells short on the others (maps of 16
  or 25 cells); on a hand-drawn ring it is 2 cells short when the energy does not cover the ring.
  On 32x32 maps of the `paper` world it explores everything; in the `tight` world it explores
  everything from 5 UAVs on, 98-100 % at 3-4 UAVs and 86-89 % at 2 (frontier: 53-56 %), the cell
  where a better tour would still gain.
* Team play is by claims, not by a joint plan, so teammates may still overlap or wait for each other.
* The energy check makes returning certain for a lone UAV: energy falls by one per step and a UAV
  only moves one step along a path it has checked (or down H), so energy >= H(cell) + 1 + margin holds
  at every step and the way home, the true shortest path, is always affordable; a lone UAV cannot
  crash under the world's rules, and return_margin = 0 costs it nothing. In a team a UAV may have to
  wait for or step aside for teammates, which the invariant does not cover: margin_per_uav pays for
  that (2 steps per teammate; frontier keeps 3 + 2 per teammate), and the tests check a 100 % return
  rate on seeded episodes of the `paper` and `tight` worlds at 2-6 UAVs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from baselines.frontier import adjacent4
from benchmark.env import Action, EnvState, Observation, WorldConfig
from benchmark.env.rules import move_table

_HOVER, _LAND = int(Action.HOVER), int(Action.LAND)

#: The largest shortfall (cells) from the brute-force optimum measured on the tiny maps of the tests.
MAX_BRUTE_FORCE_GAP = 4


@dataclass(frozen=True)
class MapAwareConfig:
    """Parameters of the map-aware upper bound."""

    return_margin: int = 0
    """Spare energy (steps) kept above the true path to the target, home, and the landing step. 0 is
    exact for a lone UAV (see the module docstring)."""
    margin_per_uav: int = 2
    """Added to return_margin per other active UAV of the team: what waiting for teammates may cost."""
    claim_radius: int = 2
    """Targets within this Chebyshev distance (cells) of a target claimed earlier in the step are left
    out (unless nothing else is left), so that the team spreads."""
    look_ahead: int = 0
    """Feasible targets up to this many BFS layers beyond the nearest feasible one are candidates."""
    step_cost: float = 1.0
    """Score of a candidate target = gain - step_cost * distance + next_weight * next (the distance
    term only matters with look_ahead > 0)."""
    next_weight: float = 0.0
    """Weight of `next`, the gain of the best feasible step beyond the target, in the score (0: it
    only breaks ties of gain)."""

    def __post_init__(self):
        for name in ("return_margin", "margin_per_uav", "claim_radius", "look_ahead"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        if self.step_cost < 0:
            raise ValueError(f"step_cost={self.step_cost} must be >= 0")


def _box_count(mask: np.ndarray, radius: int) -> np.ndarray:
    """[k, M, M] bool -> [k, M, M] int32: True cells within Chebyshev distance `radius` of each cell."""
    k, m, _ = mask.shape
    pad = np.zeros((k, m + 2 * radius, m + 2 * radius), dtype=np.int32)
    pad[:, radius:radius + m, radius:radius + m] = mask
    rows = pad[:, :, 0:m].copy()
    for dx in range(1, 2 * radius + 1):
        rows += pad[:, :, dx:dx + m]
    out = rows[:, 0:m].copy()
    for dy in range(1, 2 * radius + 1):
        out += rows[:, dy:dy + m]
    return out


def _box(cells: np.ndarray, size: int, radius: int) -> np.ndarray:
    """[k] flat cells (or -1 for none) -> [k, M, M] bool: the Chebyshev `radius` block around each."""
    k = cells.shape[0]
    y, x = np.divmod(np.maximum(cells, 0), size)
    g = np.arange(size)
    near_y = (np.abs(g[None, :] - y[:, None]) <= radius) & (cells >= 0)[:, None]
    near_x = np.abs(g[None, :] - x[:, None]) <= radius
    return near_y[:, :, None] & near_x[:, None, :]


class MapAwarePolicy:
    """Team explorer planning on the TRUE map: an upper bound, not a competitor (module docstring)."""

    name = "map_aware"

    def __init__(self, config: MapAwareConfig | None = None, world_config: WorldConfig | None = None):
        self.config = config or MapAwareConfig()
        self.sensing_radius = world_config.sensing_radius if world_config is not None else 1
        """r of the footprint used for gains (1, the world's default, when no world config is given)."""
        self.target: np.ndarray | None = None
        """[E, U] int64: each UAV's target of the last step (flat cell, -1 none), kept while still valid."""

    def begin(self, state: EnvState, envs: np.ndarray) -> None:
        """Forget the targets of `envs` (the memory is reallocated when the batch size changes)."""
        shape = state.active.shape
        if self.target is None or self.target.shape != shape:
            self.target = np.full(shape, -1, dtype=np.int64)
        self.target[envs] = -1

    def describe(self) -> dict:
        return {"name": self.name, "variant": "true_map_upper_bound", "checkpoint_sha256": "",
                "config": asdict(self.config), "sensing_radius": int(self.sensing_radius)}

    # ------------------------------------------------------------------------------------------

    def act(self, state: EnvState, obs: Observation) -> np.ndarray:
        """Actions [E, U] int64 (hover for inactive slots)."""
        if self.target is None or self.target.shape != state.active.shape:
            raise RuntimeError("MapAwarePolicy.act called before begin() for this batch")
        cfg = self.config
        r = self.sensing_radius
        e, u = state.active.shape
        m = state.size
        mm = m * m
        nbr = move_table(m)[:, 1:5]                                  # [MM, 4] for actions 1..4
        active = state.active
        here = state.position[..., 1] * m + state.position[..., 0]  # [E, U] flat
        occ = np.where(active, here, -1)
        home = np.concatenate([state.distance.reshape(e, mm), np.full((e, 1), -1, np.int32)], axis=1)
        free = (state.distance >= 0).reshape(e, mm)                 # true free cells reachable from home
        landing = state.landing.reshape(e, mm)
        unseen = state.explorable & ~state.explored                 # [E, M, M]
        margin = cfg.return_margin + cfg.margin_per_uav * np.maximum(active.sum(axis=1) - 1, 0)  # [E]
        energy = state.energy
        rows_all = np.arange(e)

        actions = np.zeros((e, u), dtype=np.int64)
        planned = np.full((e, u), -1, dtype=np.int64)   # cell each processed UAV moves into
        wanted = np.full((e, u), -1, dtype=np.int64)    # first-choice cell of each blocked processed UAV
        claimed = np.full((e, u), -1, dtype=np.int64)   # target of each processed explorer

        # Which UAVs explore this step: those with a feasible target somewhere (ignoring teammates).
        # Decided up front so that the UAVs going home are processed first.
        gain0 = _box_count(unseen, r).reshape(e, mm)
        target0 = free & (gain0 > 0)
        explore = np.zeros((e, u), dtype=bool)
        for slot in range(u):
            rows = np.flatnonzero(active[:, slot])
            if not rows.size:
                continue
            budget = energy[rows, slot, None] - 1 - margin[rows, None] - home[rows, :mm]   # [n, MM]
            ok = self._search(free[rows], here[rows, slot], target0[rows], budget, probe=True)
            explore[rows, slot] = ok

        rank = np.full((e, u), u, dtype=np.int64)       # processing order (priority) of each UAV
        count = np.zeros(e, dtype=np.int64)

        def move(rows, slots, step_cell, want_cell):
            """Record the move into step_cell (-1: hover) of UAV slots[i] in env rows[i]; want_cell: the
            cell a blocked UAV wishes for (-1: none)."""
            rank[rows, slots] = count[rows]
            count[rows] += 1
            cur = here[rows, slots]
            go = step_cell >= 0
            act = np.zeros(len(rows), dtype=np.int64)
            if go.any():
                act[go] = np.argmax(nbr[cur[go]] == step_cell[go, None], axis=1) + 1
            blocked = ~go & (want_cell >= 0)
            wanted[rows[blocked], slots[blocked]] = want_cell[blocked]
            planned[rows[go], slots[go]] = step_cell[go]
            actions[rows, slots] = act

        homing = np.zeros((e, u), dtype=bool)            # UAVs that go home this step

        def go_home(rows, slots):
            """5. Home: descend H over the true map; land on the first landing cell."""
            self.target[rows, slots] = -1
            homing[rows, slots] = True
            cur = here[rows, slots]
            land = landing[rows, cur]
            actions[rows[land], slots[land]] = _LAND
            rank[rows[land], slots[land]] = count[rows[land]]
            count[rows[land]] += 1
            rows, slots, cur = rows[~land], slots[~land], cur[~land]
            if not rows.size:
                return
            n = len(rows)
            cand = nbr[cur]
            vals = home[rows[:, None], cand]
            descent = (vals >= 0) & (vals == home[rows, cur][:, None] - 1)
            others = occ[rows].copy()
            others[np.arange(n), slots] = -1
            ok = descent & ~self._taken(cand, others, planned[rows])
            can = ok.any(axis=1)
            step_cell = np.where(can, cand[np.arange(n), np.argmax(ok, axis=1)], -1)
            want = np.where(~can & descent.any(axis=1), cand[np.arange(n), np.argmax(descent, axis=1)], -1)
            move(rows, slots, step_cell, want)

        # UAVs going home first, the least spare energy (energy - H) first, then by slot.
        going = active & ~explore
        spare = np.where(going, energy - home[rows_all[:, None], here], 1 << 20)
        order = np.argsort(spare * u + np.arange(u), axis=1)
        for k in range(u):
            slots = order[:, k]
            rows = np.flatnonzero(going[rows_all, slots])
            if rows.size:
                go_home(rows, slots[rows])

        # 4. Explorers, in slot order, with claims.
        for slot in range(u):
            rows = np.flatnonzero(active[:, slot] & explore[:, slot])
            if not rows.size:
                continue
            n = rows.size
            seen = unseen[rows].copy()
            excl = np.zeros((n, m, m), dtype=bool)
            for j in range(u):  # footprints the earlier UAVs claim, and the cells around their targets
                if j == slot:
                    continue
                for cells in (claimed[rows, j], planned[rows, j]):
                    if (cells >= 0).any():
                        seen &= ~_box(cells, m, r)
                if (claimed[rows, j] >= 0).any():
                    excl |= _box(claimed[rows, j], m, cfg.claim_radius)
            gain = _box_count(seen, r).reshape(n, mm)
            target = free[rows] & (gain > 0)
            narrowed = target & ~excl.reshape(n, mm)
            keep = narrowed.any(axis=1)
            target[keep] = narrowed[keep]
            passable = free[rows].copy()
            others = np.delete(occ[rows], slot, axis=1)
            for blockers in (others, planned[rows]):
                r_o, c_o = np.nonzero(blockers >= 0)
                passable[r_o, blockers[r_o, c_o]] = False
            start = here[rows, slot]
            passable[np.arange(n), start] = True
            budget = energy[rows, slot, None] - 1 - margin[rows, None] - home[rows, :mm]
            tgt = np.full(n, -1, dtype=np.int64)
            first = np.full(n, -1, dtype=np.int64)
            # Keep last step's target while it is still a target (not seen, not claimed) and feasible.
            prev = self.target[rows, slot]
            keep_prev = prev >= 0
            keep_prev[keep_prev] = target[np.flatnonzero(keep_prev), prev[keep_prev]]
            if keep_prev.any():
                ki = np.flatnonzero(keep_prev)
                only = np.zeros((ki.size, mm), dtype=bool)
                only[np.arange(ki.size), prev[ki]] = True
                tgt[ki], first[ki] = self._search(passable[ki], start[ki], only, budget[ki], gain=gain[ki],
                                                  home=home[rows[ki]], unseen=seen[ki])
            fresh = np.flatnonzero(tgt < 0)
            if fresh.size:
                tgt[fresh], first[fresh] = self._search(passable[fresh], start[fresh], target[fresh],
                                                        budget[fresh], gain=gain[fresh], home=home[rows[fresh]],
                                                        unseen=seen[fresh])
            lost = tgt < 0
            want = np.full(n, -1, dtype=np.int64)
            if lost.any():  # nothing feasible around the teammates: plan through them and wait
                li = np.flatnonzero(lost)
                t2, f2 = self._search(free[rows[li]], start[li], target[li], budget[li], gain=gain[li],
                                      home=home[rows[li]], unseen=seen[li])
                tgt[li] = t2
                want[li] = f2
            gone = tgt < 0
            if gone.any():  # every target is claimed by teammates (or out of reach): home this step
                go_home(rows[gone], np.full(int(gone.sum()), slot))
                keep_rows = ~gone
                rows, tgt, first, want, lost, others = (a[keep_rows] for a in (rows, tgt, first, want, lost, others))
                if not rows.size:
                    continue
            claimed[rows, slot] = tgt
            self.target[rows, slot] = tgt
            step_cell = first.copy()
            step_cell[lost] = -1
            # a wish that is free after all (an earlier UAV left it) is taken
            w = want >= 0
            if w.any():
                wi = np.flatnonzero(w)
                taken = self._taken(want[wi, None], others[wi], planned[rows[wi]])[:, 0]
                step_cell[wi[~taken]] = want[wi[~taken]]
                want[wi[~taken]] = -1
            move(rows, np.full(rows.size, slot), step_cell, want)
        self._make_room(actions, planned, wanted, rank, here, occ, free, home, homing, claimed)
        return actions

    @staticmethod
    def _make_room(actions, planned, wanted, rank, here, occ, free, home, homing, claimed) -> None:
        """6. A hovering UAV whose cell a blocked UAV of higher priority wants steps aside to a free
        neighbour off the requester's way (not straight on, not closer to the requester's goal: home for
        a UAV going home, its target for an explorer), smallest H first; with none free it passes the
        request on to the UAV on a neighbouring cell (a push along a corridor), keeping the requester's
        priority. Repeated until nothing changes."""
        e, u = actions.shape
        mm = free.shape[1]
        m = int(round(mm ** 0.5))
        nbr = move_table(m)[:, 1:5]
        big = 1 << 20
        home_flat = home[:, :mm]
        carried = np.where(wanted >= 0, rank, big)      # priority each wish carries
        none = np.full((e, u), -1, dtype=np.int64)
        for _ in range(2 * u):
            changed = False
            for slot in range(u):
                cur = here[:, slot]
                asks = (wanted == cur[:, None]) & (np.arange(u) != slot)               # [E, U]
                strongest = np.where(asks, carried, big).min(axis=1)
                need = np.flatnonzero((occ[:, slot] >= 0) & (actions[:, slot] == _HOVER)
                                      & (strongest < rank[:, slot]))
                if not need.size:
                    continue
                cand = nbr[cur[need]]                                                 # [k, 4]
                terrain = free[need[:, None], np.minimum(cand, mm - 1)] & (cand < mm)
                busy = MapAwarePolicy._taken(cand, occ[need], none[need])
                booked = MapAwarePolicy._taken(cand, none[need], planned[need])
                # a cell a weaker UAV (lower priority than the request) means to move into may be taken:
                # that UAV then waits
                booker = planned[need][:, None, :] == cand[:, :, None]                # [k, 4, U]
                weak = booked & (np.where(booker, rank[need][:, None, :], -1).max(axis=2)
                                 > strongest[need, None])
                ok = terrain & ~busy & (~booked | weak)
                side = ok.any(axis=1)
                if side.any():
                    si = need[side]
                    c = cand[side]
                    asker = np.argmin(np.where(asks[si], carried[si], big), axis=1)
                    src = occ[si, asker]
                    me = cur[si]
                    straight = (c - me[:, None]) == (me - src)[:, None]
                    goal = claimed[si, asker]
                    gy, gx = np.divmod(np.maximum(goal, 0), m)
                    cy, cx = np.divmod(c, m)
                    my, mx = np.divmod(me, m)
                    closer = np.where(homing[si, asker][:, None], home[si[:, None], c] < home_flat[si, me][:, None],
                                      (goal >= 0)[:, None] & (np.abs(cy - gy[:, None]) + np.abs(cx - gx[:, None])
                                                              < (np.abs(my - gy) + np.abs(mx - gx))[:, None]))
                    score = (straight | closer) * (4 * big) + weak[side] * (2 * big) + home[si[:, None], c]
                    pick = np.argmin(np.where(ok[side], score, 16 * big), axis=1)
                    k = np.arange(si.size)
                    bumped = weak[side][k, pick]
                    if bumped.any():
                        j = np.argmax(booker[side][k[bumped], pick[bumped]], axis=1)
                        actions[si[bumped], j] = _HOVER
                        planned[si[bumped], j] = -1
                    actions[si, slot] = pick + 1
                    planned[si, slot] = c[k, pick]
                    changed = True
                pi = np.flatnonzero(~side)
                if pi.size:
                    rows = need[pi]
                    strong = asks[rows] & (carried[rows] == strongest[rows, None])          # who asks hardest
                    wanters = np.where(strong, occ[rows], -1)
                    push = terrain[pi] & busy[pi] & ~booked[pi] & ~MapAwarePolicy._taken(cand[pi], wanters, none[rows])
                    has = push.any(axis=1)
                    rows, push, c = rows[has], push[has], cand[pi][has]
                    pick = np.argmin(np.where(push, home[rows[:, None], c], big), axis=1)
                    cell = c[np.arange(rows.size), pick]
                    new = (wanted[rows, slot] != cell) | (carried[rows, slot] > strongest[rows])
                    if new.any():
                        wanted[rows[new], slot] = cell[new]
                        carried[rows[new], slot] = strongest[rows[new]]
                        changed = True
            if not changed:
                break

    # ------------------------------------------------------------------------------------------

    @staticmethod
    def _taken(cand: np.ndarray, occ: np.ndarray, planned: np.ndarray) -> np.ndarray:
        """[n, k] cells -> [n, k] bool: another active UAV's cell, or a cell an earlier UAV moves into."""
        return ((cand[:, :, None] == occ[:, None, :]) & (occ[:, None, :] >= 0)).any(axis=2) | \
               ((cand[:, :, None] == planned[:, None, :]) & (planned[:, None, :] >= 0)).any(axis=2)

    def _strips(self, unseen, ri, ci):
        """[k, 4] unseen cells that a step from cell ci (env row ri) in each direction +x, +y, -x, -y
        adds to the footprint: the (2r+1)-cell strip at distance r+1 on that side."""
        r = self.sensing_radius
        n, m, _ = unseen.shape
        pad = np.zeros((n, m + 4 * r + 2, m + 4 * r + 2), dtype=np.int32)
        o = 2 * r + 1
        pad[:, o:o + m, o:o + m] = unseen
        cols = sum(pad[:, o - r + dy:o - r + dy + m, :] for dy in range(2 * r + 1))     # [n, M, M+pad] sums over y
        rows = sum(pad[:, :, o - r + dx:o - r + dx + m] for dx in range(2 * r + 1))     # [n, M+pad, M] sums over x
        y, x = np.divmod(ci, m)
        return np.stack([cols[ri, y, o + x + r + 1], rows[ri, o + y + r + 1, x],
                         cols[ri, y, o + x - r - 1], rows[ri, o + y - r - 1, x]], axis=1)

    def _search(self, passable, start, target, budget, gain=None, home=None, unseen=None, probe=False):
        """Layered BFS from `start` [n] over `passable` [n, MM] to the nearest feasible targets.

        A target c is feasible at BFS distance d when d <= budget[c]. With probe=True returns [n] bool
        (some target is feasible); else (target [n] flat cell or -1, first step [n] flat cell or -1).
        """
        n, mm = passable.shape
        m = int(round(mm ** 0.5))
        look = self.config.look_ahead
        dist = np.full((n, mm + 1), -1, dtype=np.int32)
        rows = np.arange(n)
        dist[rows, start] = 0
        feasible_cell = target & (budget >= 1)
        reach = np.where(feasible_cell, budget, 0).max(axis=1, initial=0)  # no target feasible farther out
        found = np.full(n, -1, dtype=np.int64)
        idx = np.flatnonzero(reach >= 1)                                # the rows still searching
        front = np.zeros((idx.size, m, m), dtype=bool)
        front.reshape(idx.size, mm)[np.arange(idx.size), start[idx]] = True
        todo = passable[idx].reshape(idx.size, m, m) & ~front
        d = 0
        while idx.size:
            d += 1
            nxt = adjacent4(front)
            nxt &= todo
            todo &= ~nxt
            k, cell = np.nonzero(nxt.reshape(idx.size, mm))
            dist[idx[k], cell] = d
            hit = np.zeros(idx.size, dtype=bool)
            good = feasible_cell[idx[k], cell] & (d <= budget[idx[k], cell])
            hit[k[good]] = True
            new = hit & (found[idx] < 0)
            found[idx[new]] = d
            grown = np.zeros(idx.size, dtype=bool)
            grown[k] = True
            f = found[idx]
            keep = grown & (d < reach[idx]) & ((f < 0) | ((d < f + look) & (not probe)))
            if not keep.all():
                idx, front, todo = idx[keep], nxt[keep], todo[keep]
            else:
                front = nxt
        if probe:
            return found >= 0
        tgt = np.full(n, -1, dtype=np.int64)
        first = np.full(n, -1, dtype=np.int64)
        ok = found >= 0
        if not ok.any():
            return tgt, first
        d_all = dist[:, :mm]
        cand = feasible_cell & (d_all >= 1) & (d_all <= budget) & (d_all <= (found + look)[:, None])
        ri, ci = np.nonzero(cand)
        nbr = move_table(m)[:, 1:5]
        # the gain of the best feasible step beyond each candidate: the strip of cells just outside its
        # footprint on that side (a one-step look-ahead)
        nb = nbr[ci]                                                    # [k, 4]
        nbc = np.minimum(nb, mm - 1)
        step_ok = (nb < mm) & passable[ri[:, None], nbc] & (d_all[ri, ci, None] + 1 <= budget[ri[:, None], nbc])
        nxt_gain = np.where(step_ok, self._strips(unseen, ri, ci), 0).max(axis=1)
        score = gain[ri, ci] - self.config.step_cost * d_all[ri, ci] + self.config.next_weight * nxt_gain
        # ties: the better next step, farther from home, then row-major order
        key = np.full((n, mm), -np.inf)
        key[ri, ci] = (score * (2 * mm + 2) + nxt_gain) * (mm + 2) + np.maximum(home[ri, ci], 0)
        tgt[ok] = np.argmax(key[ok], axis=1)
        # trace back from the target to the first step, preferring high-gain cells
        gain_ext = np.concatenate([gain, np.full((n, 1), -1)], axis=1)
        cur = np.where(ok, tgt, 0)
        dcur = np.where(ok, dist[rows, cur], 0)
        idx = np.flatnonzero(dcur > 1)
        while idx.size:
            c = nbr[cur[idx]]                                          # [k, 4]
            prev = dist[idx[:, None], c] == (dcur[idx] - 1)[:, None]
            pick = np.argmax(np.where(prev, gain_ext[idx[:, None], c], -2), axis=1)
            cur[idx] = c[np.arange(idx.size), pick]
            dcur[idx] -= 1
            idx = idx[dcur[idx] > 1]
        first[ok] = cur[ok]
        return tgt, first
