"""Replay buffer of processed, packed observations (docs/spec.md §10: 50,000 transitions, uniform).

Storage. Every transition occupies one slot of a ring of `capacity` slots. A slot holds the
transition's state s in the exact integer form of `agents.processing.process_packed` (per branch:
uint8 counts of the binary channels and int16 energy units, computed once at collection time and
also used for the behaviour policy's forward pass), its own energy / 450 (float32), the action
(uint8), the reward (float32), `done` (bool: the UAV landed or crashed in this step, so the target
does not bootstrap) and `next` (int32), the slot holding s'.

Index scheme (next states are not stored twice). One UAV's consecutive transitions are
(s_t, a_t, r_t, s_{t+1}) and (s_{t+1}, a_{t+1}, ...): the state of its next transition *is* the next
state of this one. So s' is not stored; instead, when the UAV's next transition is written at slot
j, the previous transition's `next` is set to j. A UAV that is not done at step t is active at
t + 1 in the same episode (an episode ends only when all its UAVs are done), so a transition's link
is always set by the very next collection step; until then it is *pending* (`next = -1`) and never
sampled. A done transition has `next` = its own slot (any valid slot: the target masks it out).
Because slots are written in order, a transition's next slot is newer than the transition itself,
so it is overwritten only after the transition is: a stored link is valid as long as the
transition exists. This halves memory: RTN-Explorer needs 5,110 + 14 = 5,124 bytes per transition,
256 MB for 50,000 (storing s' too would be 511 MB), plus one byte (`land_ok`) with the action mask.

Sampling is uniform over the complete (non-pending) transitions [paper], or with `priority_exponent`
> 0 proportional to priority (Schaul et al. 2016, without a sum tree: 50,000 slots are summed in well
under a millisecond) [choice], with the buffer's own `numpy.random.Generator` (its state, and the
priorities, are part of `state_dict`, so a resumed run samples the same minibatches).

n-step returns (`n_step` > 1). `gather` follows the links from a sampled transition through at most
n - 1 later transitions of the same UAV, stopping early at its last transition (done) or at one whose
own link is still pending: reward = sum_k gamma^k r_{t+k} over the k + 1 transitions walked, done =
the last one's, and s' = the last one's next state, to be bootstrapped with `discount` = gamma^(k+1).
Later slots are newer, so every slot on the walk exists while the sampled one does. Without
importance correction, as in Rainbow's n-step target [choice].
"""
from __future__ import annotations

import json
from typing import NamedTuple, Sequence

import numpy as np
import torch

from agents.processing import (DEFAULT_GLOBAL_CELL, DEFAULT_LOCAL_SIZE, ENERGY_SCALE, PackedView, branch_divisor,
                               branch_kinds, branch_shapes, validate_variant, views_to_float)
from agents.fast.unpack import gather_float_views

__all__ = ["ReplayBuffer", "Batch", "bytes_per_transition", "PRIORITY_EPS"]

PRIORITY_EPS = 1e-3
"""Added to |TD error| so that no transition's priority is 0 (it would never be replayed again)."""


class Batch(NamedTuple):
    """A minibatch in packed form (convert with `views_to_float`), or with float views.

    views / next_views: one (binary uint8 [B, C-1, H, W], energy int16 [B, 1, H, W]) pair per branch,
    or (`ReplayBuffer.gather` with a dtype) one float [B, C, H, W] tensor per branch.
    energy / next_energy: float32 [B] own energy / 450. action int64 [B]. reward float32 [B].
    done bool [B] (no bootstrap). index / next_index: int64 [B] slots.
    """

    views: tuple
    energy: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor
    next_views: tuple
    next_energy: torch.Tensor
    index: torch.Tensor
    next_index: torch.Tensor
    next_land_ok: torch.Tensor | None = None
    """bool [B]: "land" is available at s' (Eq. 5); None unless the buffer stores it (action_mask)."""
    discount: torch.Tensor | None = None
    """float32 [B]: gamma^(transitions walked), the bootstrap's discount with n-step returns; None with
    one-step returns (the target uses gamma)."""
    land_ok: torch.Tensor | None = None
    """bool [B]: "land" is available at s (advantage learning's max over the actions of s); None as
    next_land_ok."""
    weight: torch.Tensor | None = None
    """float32 [B]: prioritized replay's importance-sampling weights (`ReplayBuffer.sample`); None with
    uniform sampling."""


def bytes_per_transition(variant: str, map_size: int = 32, channels: int = 6,
                         g: int = DEFAULT_GLOBAL_CELL, l: int = DEFAULT_LOCAL_SIZE, land_ok: bool = True,
                         prioritized: bool = False) -> int:
    """Bytes one slot of `ReplayBuffer` takes for `variant` (5,125 for RTN-Explorer at M = 32 with the
    action mask's land_ok byte, 5,124 without; 8 more with prioritized replay's float64 priority)."""
    views = sum((c - 1) * h * w * 1 + h * w * 2 for c, h, w in branch_shapes(variant, map_size, channels, g, l))
    # scalar energy float32 + action uint8 + reward float32 + done bool + next int32
    return views + 4 + 1 + 4 + 1 + 4 + (1 if land_ok else 0) + (8 if prioritized else 0)


class ReplayBuffer:
    """Ring buffer of `capacity` transitions of `num_envs` x `num_uavs` UAV slots (see module docstring).

    Args:
        capacity: slots (transitions). variant: map-processing variant (decides the stored views).
        num_envs, num_uavs: shape of the collector's batch (for the pending-link table).
        map_size, channels, g, l: as `agents.processing.branch_shapes`. energy_scale: the divisor of
        the stored energy units (the world's, `agents.policy.world_energy_scale`). seed: the sampler's seed.
        device: where sampled batches are put (storage stays in CPU memory).
        n_step, gamma: `gather` returns n-step returns discounted by gamma (module docstring); 1: one-step.
        priority_exponent: 0: uniform sampling. alpha > 0: proportional prioritized replay (Schaul et
        al. 2016): slot i is drawn with probability p_i^alpha / sum_j p_j^alpha over the complete
        transitions, p_i = |TD error| + PRIORITY_EPS from its last replay (`update_priorities`), a new
        transition at the largest p so far.
    """

    def __init__(self, capacity: int, variant: str, num_envs: int, num_uavs: int, map_size: int = 32,
                 channels: int = 6, g: int = DEFAULT_GLOBAL_CELL, l: int = DEFAULT_LOCAL_SIZE, seed: int = 0,
                 device: str | torch.device = "cpu", energy_scale: int = ENERGY_SCALE, store_land_ok: bool = False,
                 n_step: int = 1, gamma: float = 1.0, priority_exponent: float = 0.0):
        self.variant = validate_variant(variant)
        if float(priority_exponent) < 0:
            raise ValueError(f"priority_exponent={priority_exponent} must be >= 0 (0: uniform sampling)")
        self.priority_exponent = float(priority_exponent)
        if int(n_step) < 1:
            raise ValueError(f"n_step={n_step} must be >= 1 (1: one-step returns)")
        self.n_step, self.gamma = int(n_step), float(gamma)
        self.capacity = int(capacity)
        self.num_envs, self.num_uavs = int(num_envs), int(num_uavs)
        if self.capacity < 2 * self.num_envs * self.num_uavs:
            raise ValueError(f"capacity={capacity} must be >= 2 x num_envs x num_uavs = "
                             f"{2 * self.num_envs * self.num_uavs} (one collection step must not overwrite "
                             "the previous one's pending transitions)")
        self.map_size, self.channels, self.g, self.l = map_size, channels, g, l
        self.energy_scale = int(energy_scale)
        self.shapes = branch_shapes(variant, map_size, channels, g, l)
        n = self.capacity
        self.binary = [torch.zeros((n, c - 1, h, w), dtype=torch.uint8) for c, h, w in self.shapes]
        self.energy_maps = [torch.zeros((n, 1, h, w), dtype=torch.int16) for _, h, w in self.shapes]
        self.scalar = torch.zeros(n, dtype=torch.float32)
        self.action = torch.zeros(n, dtype=torch.uint8)
        self.reward = torch.zeros(n, dtype=torch.float32)
        self.done = torch.zeros(n, dtype=torch.bool)
        self.next = torch.full((n,), -1, dtype=torch.int32)
        # one more byte per slot only for the action-mask option (agents.config.TrainConfig.action_mask)
        self.land_ok = torch.zeros(n, dtype=torch.bool) if store_land_ok else None
        # prioritized replay: p_i^alpha per slot (float64, summed once per sample), and the largest p seen
        self.priority = np.zeros(n, dtype=np.float64) if self.priority_exponent > 0 else None
        self.max_priority = 1.0
        self.pending = np.full((self.num_envs, self.num_uavs), -1, dtype=np.int64)
        self.pos = 0        # next slot to write
        self.size = 0       # filled slots
        self.added = 0      # transitions ever added
        self.rng = np.random.default_rng(seed)
        self.device = torch.device(device)

    # ------------------------------------------------------------------------------------------
    @property
    def bytes_per_transition(self) -> int:
        return bytes_per_transition(self.variant, self.map_size, self.channels, self.g, self.l,
                                    land_ok=self.land_ok is not None, prioritized=self.priority is not None)

    @property
    def nbytes(self) -> int:
        """Bytes of the allocated storage (capacity x bytes_per_transition)."""
        tensors = [*self.binary, *self.energy_maps, self.scalar, self.action, self.reward, self.done, self.next]
        if self.land_ok is not None:
            tensors.append(self.land_ok)
        return sum(t.numel() * t.element_size() for t in tensors) + (0 if self.priority is None else self.priority.nbytes)

    def __len__(self) -> int:
        return self.size

    # ------------------------------------------------------------------------------------------
    def add(self, envs: np.ndarray, uavs: np.ndarray, views: Sequence[PackedView], energy, action, reward,
            done, land_ok=None) -> np.ndarray:
        """Store the k transitions of one collection step; returns their slots [k].

        envs, uavs: [k] the (environment, UAV slot) of each transition, each pair at most once; views:
        `process_packed` of their states (batch k); energy [k] own energy / 450; action [k]; reward [k];
        done [k] (landed or crashed in this step); land_ok [k] bool ("land" available in s, Eq. 5), required
        when the buffer stores it and ignored otherwise. Every pending transition of the previous step is
        linked to the same UAV's transition here, which must be present.
        """
        envs = np.asarray(envs, dtype=np.int64)
        uavs = np.asarray(uavs, dtype=np.int64)
        k = len(envs)
        done_np = np.asarray(done, dtype=bool)
        pending_before = self.pending >= 0
        covered = np.zeros_like(pending_before)
        covered[envs, uavs] = True
        if (pending_before & ~covered).any():
            missing = np.argwhere(pending_before & ~covered)[:4].tolist()
            raise RuntimeError(f"pending transitions of (env, uav) {missing} got no next transition: a UAV "
                               "that was not done must act in the next step")
        slots = (self.pos + np.arange(k)) % self.capacity
        st = torch.from_numpy(slots)
        for i, v in enumerate(views):
            self.binary[i].index_copy_(0, st, v.binary)
            self.energy_maps[i].index_copy_(0, st, v.energy)
        self.scalar[st] = torch.as_tensor(np.asarray(energy, dtype=np.float32))
        self.action[st] = torch.as_tensor(np.asarray(action).astype(np.uint8))
        self.reward[st] = torch.as_tensor(np.asarray(reward, dtype=np.float32))
        self.done[st] = torch.from_numpy(done_np)
        if self.land_ok is not None:
            if land_ok is None:
                raise ValueError("this buffer stores land_ok (action_mask); add() needs it")
            self.land_ok[st] = torch.from_numpy(np.asarray(land_ok, dtype=bool))
        self.next[st] = torch.from_numpy(np.where(done_np, slots, -1).astype(np.int32))
        if self.priority is not None:
            self.priority[slots] = self.max_priority ** self.priority_exponent
        prev = self.pending[envs, uavs]
        linked = prev >= 0
        if linked.any():
            self.next[torch.from_numpy(prev[linked])] = torch.from_numpy(slots[linked].astype(np.int32))
        self.pending[envs, uavs] = np.where(done_np, -1, slots)
        self.pos = int((self.pos + k) % self.capacity)
        self.size = min(self.size + k, self.capacity)
        self.added += k
        return slots

    # ------------------------------------------------------------------------------------------
    def sample_indices(self, batch_size: int) -> np.ndarray:
        """[batch_size] slots drawn uniformly (with replacement) among complete transitions."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        nxt = self.next.numpy()
        idx = self.rng.integers(0, self.size, size=batch_size)
        bad = nxt[idx] < 0
        tries = 0
        while bad.any():
            idx[bad] = self.rng.integers(0, self.size, size=int(bad.sum()))
            bad = nxt[idx] < 0
            tries += 1
            if tries > 1000:
                raise RuntimeError("replay buffer holds no complete transition")
        return idx

    def sample_prioritized(self, batch_size: int, correction: float) -> tuple[np.ndarray, np.ndarray]:
        """[batch_size] slots drawn (with replacement) with probability P(i) = p_i^alpha / sum p^alpha among
        complete transitions, and their importance-sampling weights (N P(i))^-correction / max, float32
        [batch_size] (N: complete transitions; the max over the batch, as Schaul et al. normalise)."""
        if self.priority is None:
            raise RuntimeError("this buffer samples uniformly (priority_exponent=0)")
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        complete = self.next.numpy()[:self.size] >= 0
        p = np.where(complete, self.priority[:self.size], 0.0)
        cum = np.cumsum(p)
        total = cum[-1]
        if not total > 0:
            raise RuntimeError("replay buffer holds no complete transition")
        idx = np.searchsorted(cum, self.rng.random(batch_size) * total, side="right")
        idx = np.minimum(idx, self.size - 1)
        prob = p[idx] / total
        w = (complete.sum() * prob) ** -float(correction)
        return idx.astype(np.int64), (w / w.max()).astype(np.float32)

    def update_priorities(self, idx: np.ndarray, td_error: np.ndarray) -> None:
        """p_i = |td_error| + PRIORITY_EPS for the replayed slots idx [B] (a slot drawn twice keeps its last)."""
        p = np.abs(np.asarray(td_error, dtype=np.float64)) + PRIORITY_EPS
        self.priority[np.asarray(idx, dtype=np.int64)] = p ** self.priority_exponent
        self.max_priority = max(self.max_priority, float(p.max()))

    def n_step_walk(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For complete slots idx [B]: (last slot walked int64 [B], discounted reward sum float32 [B],
        done bool [B], bootstrap discount float32 [B]) of the n-step walk (module docstring)."""
        nxt, done, reward = self.next.numpy(), self.done.numpy(), self.reward.numpy()
        last = np.asarray(idx, dtype=np.int64).copy()
        ret = reward[last].astype(np.float32)
        term = done[last].copy()
        disc = np.full(len(last), self.gamma, dtype=np.float32)
        for _ in range(self.n_step - 1):
            j = nxt[last].astype(np.int64)
            go = ~term & (nxt[j] >= 0)   # the UAV's next transition exists and is itself complete
            if not go.any():
                break
            ret[go] += disc[go] * reward[j[go]]
            term[go] = done[j[go]]
            last[go] = j[go]
            disc[go] *= np.float32(self.gamma)
        return last, ret, term, disc

    def gather(self, idx: np.ndarray, dtype: torch.dtype | None = None, channels_last: bool = False) -> Batch:
        """The transitions at slots `idx` on `self.device`: views and next_views packed, or with
        `dtype` the float branch tensors of `views_to_float` in that dtype (and memory format),
        read straight from the storage (`agents.fast.unpack`: one C pass for bf16 channels-last on the CPU).
        With n_step > 1, reward, done, next_* and discount are those of the n-step return."""
        it = torch.from_numpy(np.asarray(idx, dtype=np.int64))
        if self.n_step > 1:
            last, ret, term, disc = self.n_step_walk(idx)
            nt = self.next[torch.from_numpy(last)].long()
            n_reward, n_done = torch.from_numpy(ret), torch.from_numpy(term)
        else:
            nt = self.next[it].long()
            n_reward, n_done = self.reward.index_select(0, it), self.done.index_select(0, it)
        both = torch.cat([it, nt])
        b = len(it)
        dev = self.device
        views, next_views = [], []
        for kind, binary, energy in zip(branch_kinds(self.variant), self.binary, self.energy_maps):
            if dtype is None:
                bb = binary.index_select(0, both).to(dev, non_blocking=True)
                ee = energy.index_select(0, both).to(dev, non_blocking=True)
                views.append((bb[:b], ee[:b]))
                next_views.append((bb[b:], ee[b:]))
            else:
                x = gather_float_views(binary, energy, both, branch_divisor(kind, self.g), self.energy_scale,
                                       dtype=dtype, channels_last=channels_last, device=dev)
                views.append(x[:b])
                next_views.append(x[b:])
        sc = self.scalar.index_select(0, both).to(dev, non_blocking=True)
        return Batch(
            views=tuple(views),
            energy=sc[:b],
            action=self.action.index_select(0, it).long().to(dev, non_blocking=True),
            reward=n_reward.to(dev, non_blocking=True),
            done=n_done.to(dev, non_blocking=True),
            next_views=tuple(next_views),
            next_energy=sc[b:],
            index=it,
            next_index=nt,
            next_land_ok=None if self.land_ok is None else self.land_ok.index_select(0, nt).to(dev, non_blocking=True),
            discount=torch.from_numpy(disc).to(dev, non_blocking=True) if self.n_step > 1 else None,
            land_ok=None if self.land_ok is None else self.land_ok.index_select(0, it).to(dev, non_blocking=True),
        )

    def sample(self, batch_size: int, dtype: torch.dtype | None = None, channels_last: bool = False,
               correction: float = 1.0) -> Batch:
        """A minibatch of complete transitions (`gather`'s dtype and channels_last): uniform, or with
        priority_exponent > 0 prioritized, its `weight` the importance-sampling weights at exponent
        `correction` (`sample_prioritized`)."""
        if self.priority is None:
            return self.gather(self.sample_indices(batch_size), dtype, channels_last)
        idx, w = self.sample_prioritized(batch_size, correction)
        return self.gather(idx, dtype, channels_last)._replace(weight=torch.from_numpy(w).to(self.device))

    def float_views(self, packed: Sequence, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, ...]:
        """`views_to_float` for this buffer's variant: the network's float branch tensors."""
        return views_to_float(packed, self.variant, self.g, energy_scale=self.energy_scale, dtype=dtype)

    # ------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to restore the buffer exactly (filled slots only), as tensors and strings."""
        n = self.size
        return {
            "variant": self.variant,
            "capacity": self.capacity,
            "shape": [self.num_envs, self.num_uavs, self.map_size, self.channels, self.g, self.l, self.energy_scale],
            "binary": [t[:n].clone() for t in self.binary],
            "energy_maps": [t[:n].clone() for t in self.energy_maps],
            "scalar": self.scalar[:n].clone(),
            "action": self.action[:n].clone(),
            "reward": self.reward[:n].clone(),
            "done": self.done[:n].clone(),
            "next": self.next[:n].clone(),
            "pending": torch.from_numpy(self.pending.copy()),
            "pos": self.pos,
            "size": self.size,
            "added": self.added,
            "rng": json.dumps(self.rng.bit_generator.state),
            **({} if self.land_ok is None else {"land_ok": self.land_ok[:n].clone()}),
            **({} if self.priority is None else {"priority": torch.from_numpy(self.priority[:n].copy()),
                                                 "max_priority": self.max_priority}),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore `state_dict()`; the buffer must have been built with the same variant and sizes."""
        mine = [self.num_envs, self.num_uavs, self.map_size, self.channels, self.g, self.l, self.energy_scale]
        if d["variant"] != self.variant or int(d["capacity"]) != self.capacity or list(d["shape"]) != mine:
            raise ValueError(f"replay state of variant {d['variant']!r}, capacity {d['capacity']}, shape "
                             f"{list(d['shape'])} does not fit this buffer (variant {self.variant!r}, capacity "
                             f"{self.capacity}, shape {mine})")
        n = int(d["size"])
        for dst, src in zip(self.binary + self.energy_maps, list(d["binary"]) + list(d["energy_maps"])):
            dst[:n] = src
        for name in ("scalar", "action", "reward", "done", "next"):
            getattr(self, name)[:n] = d[name]
        self.next[n:] = -1
        if self.land_ok is not None:
            if "land_ok" not in d:
                raise ValueError("replay state has no land_ok (saved without action_mask); this buffer needs it")
            self.land_ok[:n] = d["land_ok"]
        if self.priority is not None:
            if "priority" not in d:
                raise ValueError("replay state has no priorities (saved with uniform sampling); this buffer "
                                 "samples by priority (priority_exponent > 0)")
            self.priority[:] = 0.0
            self.priority[:n] = d["priority"].numpy()
            self.max_priority = float(d["max_priority"])
        self.pending = d["pending"].numpy().astype(np.int64).copy()
        self.pos, self.size, self.added = int(d["pos"]), n, int(d["added"])
        self.rng.bit_generator.state = json.loads(d["rng"])
