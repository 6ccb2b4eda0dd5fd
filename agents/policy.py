"""The trained agent as a `benchmark.policy.Policy`, and the batched Q-value helpers the trainer shares.

Batched action selection (used by training collection and by `RTNPolicy.act`): the active UAVs of
all environments are gathered into one batch; each gets its own processed views (centering is per
UAV) via the exact integer path `agents.processing.process_packed` (the same numbers the replay
buffer stores), and one forward pass of the shared network gives every Q-value. The batch is padded
with zero rows to a multiple of `pad` so oneDNN sees few distinct shapes.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from agents.checkpoint import CheckpointError, check_same_network, load_policy_weights, network_info
from agents.config import flat_config_dict
from agents.fast.centered import centered_q
from agents.fast.uncentred import uncentred_q
from agents.fast.fused_q import fused_available, fused_q
from agents.fast.kernels import kernels, resolve_precision
from agents.network import QNetwork, params_of, q_with_params
from benchmark.env.state import Action
from benchmark.policy import ActionSelection, episode_uniforms
from agents.processing import (DEFAULT_GLOBAL_CELL, DEFAULT_LOCAL_SIZE, ENERGY_SCALE, OWN_MARK, UAV_CHANNEL, PackedView,
                               process_packed, quantize_maps, views_to_float)
from agents.symmetry import NUM_SYMMETRIES, check_symmetric_variant, symmetric_mean

__all__ = ["RTNPolicy", "RTNEnsemble", "resolve_device", "autocast", "pack_active", "landing_available", "mask_unavailable", "LAND",
           "batched_q", "padded_rows", "softmax_policy", "acting_copy", "sync_acting_copy",
           "sample_actions", "select_actions", "episode_uniforms", "world_energy_scale"]


def world_energy_scale(world) -> int:
    """The integer divisor of energies in a world's observations (`WorldConfig.energy_norm`: 450 in every preset).

    The exact integer storage path needs the energy channel to be a multiple of 1/scale."""
    scale = float(world.energy_scale)
    if scale != round(scale) or scale < 1:
        raise ValueError(f"the world's energy scale {scale} must be a positive integer for exact packing")
    return int(round(scale))


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """"auto" -> CUDA when available, else CPU; anything else as torch.device."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return dev


def autocast(device: torch.device, precision: str):
    """torch.autocast to bfloat16 for precision "bf16", a no-op context for "fp32"."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def acting_copy(net: torch.nn.Module, precision: str) -> torch.nn.Module:
    """The network that acts: `net` itself for fp32; for bf16 a copy with bf16 weights (eval mode).

    Under bf16 autocast an fp32 network rounds every weight to bf16 in every forward; a bf16 copy
    gives bit-identical Q-values without those casts (a test). Training collection refreshes it
    before every forward with `sync_acting_copy`; an evaluation policy's weights do not change."""
    if precision != "bf16":
        return net
    return copy.deepcopy(net).to(torch.bfloat16).eval()


def sync_acting_copy(dst: torch.nn.Module, src: torch.nn.Module) -> None:
    """Copy (rounding to dst's dtype) src's current weights into dst, an `acting_copy` of it."""
    if dst is src:
        return
    with torch.no_grad():
        torch._foreach_copy_(list(params_of(dst).values()), list(params_of(src).values()))


def pack_active(obs, variant: str, g: int = DEFAULT_GLOBAL_CELL, l: int = DEFAULT_LOCAL_SIZE,
                energy_scale: int = ENERGY_SCALE, check: bool = True, own_cell_mark: bool = False):
    """The active UAVs of an `Observation`: (envs [k], uavs [k], packed views, energy [k] float32).

    energy_scale: the world's divisor of energies (`world_energy_scale`); with `check`, maps that are
    not exactly representable (e.g. another energy scale) raise ValueError instead of being rounded.
    own_cell_mark: each UAV's own cell holds OWN_MARK in channel UAV_CHANNEL (`TrainConfig.own_cell_mark`)."""
    envs, uavs = np.nonzero(obs.active)
    # quantize once per environment (int16 energy units), then give each UAV its environment's maps
    q = quantize_maps(torch.from_numpy(obs.maps), energy_scale, check=check)
    per_uav = q.index_select(0, torch.from_numpy(envs))  # [k, C, M, M] int16
    pos = torch.from_numpy(np.ascontiguousarray(obs.position[envs, uavs]))
    if own_cell_mark:
        per_uav[torch.arange(len(envs)), UAV_CHANNEL, pos[:, 1], pos[:, 0]] = OWN_MARK
    packed = process_packed(per_uav, pos, variant, g, l, energy_scale=energy_scale, check=check)
    energy = np.ascontiguousarray(obs.energy[envs, uavs], dtype=np.float32)
    return envs, uavs, packed, energy


def landing_available(obs, envs: np.ndarray, uavs: np.ndarray) -> np.ndarray:
    """[k] bool: UAV (envs[i], uavs[i]) is on a landing-zone cell (observation channel 2), i.e. "land"
    is in its action set (Eq. 5)."""
    x = obs.position[envs, uavs, 0]
    y = obs.position[envs, uavs, 1]
    return obs.maps[envs, 2, y, x] > 0.5


LAND = int(Action.LAND)  # the land action (docs/spec.md §3)


def mask_unavailable(q: torch.Tensor, land_ok: torch.Tensor | None) -> torch.Tensor:
    """Eq. 5: q [B, A] with Q(land) set to -inf where land_ok [B] is False (None: q unchanged)."""
    if land_ok is None:
        return q
    q = q.clone()
    q[:, LAND] = q[:, LAND].masked_fill(~land_ok, float("-inf"))
    return q


def padded_rows(k: int, pad: int, max_rows: int | None = None) -> int:
    """The batch `batched_q` runs k rows at: k rounded up to a multiple of `pad`, capped at max_rows (>= k)."""
    kp = -(-k // pad) * pad
    return kp if max_rows is None else max(k, min(kp, int(max_rows)))


def batched_q(net: torch.nn.Module, packed: Sequence[PackedView], energy: np.ndarray, variant: str, *,
              g: int = DEFAULT_GLOBAL_CELL, energy_scale: int = ENERGY_SCALE, device: torch.device | None = None,
              precision: str = "fp32", channels_last: bool = False, pad: int = 32,
              max_rows: int | None = None, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
    """Q-values float32 [k, A] on the CPU of k packed observations, in one forward pass.

    The batch is padded with zero rows to a multiple of `pad`, capped at `max_rows` (the number of
    UAV slots, so a single environment is padded to 6 rows, not 32). params: weights to act with
    instead of net's own (same names; e.g. the trainer's bf16 copy from `agents.fast.fused_update`)."""
    device = device or next(net.parameters()).device
    k = len(energy)
    if k == 0:
        return torch.zeros((0, net.n_actions))
    kp = padded_rows(k, pad, max_rows)
    with torch.inference_mode():
        pairs = []
        for v in packed:
            b, e = v[0], v[1]
            if kp > k:
                b = torch.cat([b, b.new_zeros((kp - k,) + tuple(b.shape[1:]))])
                e = torch.cat([e, e.new_zeros((kp - k,) + tuple(e.shape[1:]))])
            pairs.append((b.to(device, non_blocking=True), e.to(device, non_blocking=True)))
        en = torch.zeros(kp, dtype=torch.float32)
        en[:k] = torch.from_numpy(energy)
        en = en.to(device)
        params = params if params is not None else params_of(net)
        # an `acting_copy` holds bf16 weights under bf16: views rounded to bf16 as autocast would
        # round them, then bf16 arithmetic throughout; otherwise float32 views under autocast
        bf16_weights = precision == "bf16" and next(iter(params.values())).dtype == torch.bfloat16
        views = views_to_float(pairs, variant, g, energy_scale=energy_scale, channels_last=channels_last,
                               dtype=torch.bfloat16 if bf16_weights else torch.float32)
        # fused kernels where the probe found them (bf16 weights, or plain fp32), never under autocast
        if (bf16_weights or precision == "fp32") and fused_available(views[0]):
            q = fused_q(net, [params], views, en)[0]
        else:  # q_with_params with net's own weights is net's forward (tests)
            with autocast(device, precision):
                q = q_with_params(net, params, views, en)
        return q[:k].float().cpu()


def softmax_policy(q: torch.Tensor, temperature: float) -> torch.Tensor:
    """Eq. 28: pi(a | s) = exp(Q(s, a) / beta) / sum_j exp(Q(s, a_j) / beta), rows of q [k, A]."""
    return torch.softmax(q.double() / temperature, dim=-1)


def sample_actions(probs: torch.Tensor | np.ndarray, rng: np.random.Generator | None = None, *,
                   u: np.ndarray | None = None) -> np.ndarray:
    """One action per row of probs [k, A], by inverse CDF with one uniform draw per row: from `rng`,
    or the given uniforms u [k] in [0, 1)."""
    p = probs.numpy() if isinstance(probs, torch.Tensor) else np.asarray(probs)
    cdf = np.cumsum(p, axis=1)
    u = (rng.random(len(p)) if u is None else np.asarray(u, dtype=np.float64)) * cdf[:, -1]
    return np.minimum((cdf <= u[:, None]).sum(axis=1), p.shape[1] - 1).astype(np.int64)


def select_actions(q: torch.Tensor, selection: ActionSelection, land_ok: np.ndarray | None,
                   uniforms: np.ndarray | None = None) -> np.ndarray:
    """Actions [k] from Q-values q [k, A] (Q(land) already -inf where land is unavailable, if masked):
    argmax, an Eq. 28 sample, or epsilon-greedy over the available actions (land_ok [k] or None: all
    six). uniforms [k, 2]: the draws of sampled kinds (`episode_uniforms`)."""
    if selection.kind == "greedy":
        return q.argmax(dim=1).numpy()
    if selection.kind == "softmax":
        return sample_actions(softmax_policy(q, selection.parameter), u=uniforms[:, 0])
    avail = np.ones(tuple(q.shape), dtype=np.float64)
    if land_ok is not None:
        avail[:, LAND] = land_ok
    explore = uniforms[:, 0] < selection.parameter
    return np.where(explore, sample_actions(avail / avail.sum(1, keepdims=True), u=uniforms[:, 1]),
                    q.argmax(dim=1).numpy())


def act_on_q(q: torch.Tensor, state, obs, envs: np.ndarray, uavs: np.ndarray, selection: ActionSelection,
             seed: int, *, action_mask: bool) -> np.ndarray:
    """Actions [k] of the active UAVs (envs [k], uavs [k]) from their Q-values q [k, A]: Eq. 5's mask
    (land only on the landing zone) when `action_mask`, then `selection` with draws keyed by (seed,
    episode id, step)."""
    land_ok = None
    if action_mask:
        land_ok = landing_available(obs, envs, uavs)
        q = mask_unavailable(q, torch.from_numpy(land_ok))
    draws = episode_uniforms(seed, state, envs, uavs, 2) if selection.sampled else None
    return select_actions(q, selection, land_ok, draws)


SHARED_CONV_VARIANTS = ("none", "global_local", "centering")
"""The networks whose convolutions see one map per team (all but RTN-Explorer's, whose global-local
views of the centred map are the UAV's own), run once per environment in inference."""


class RTNPolicy:
    """A trained Q-network as a batched `benchmark.policy.Policy`: greedy (argmax Q) by default.

    Args:
        net: a `QNetwork`. config: the training config (TrainConfig or its dict). device: where the
        network runs ("auto": CUDA when available). precision: "fp32", "bf16" or "auto": the
        precision the network was trained with where that is native here, else fp32 (bf16 weights
        widen to fp32 exactly; `agents.fast.kernels`). action_selection: `benchmark.policy.ActionSelection`
        or its text ("greedy", "softmax:0.1", "epsilon:0.05"); sampled kinds draw from streams keyed by
        (`seed`, episode id, step). meta: extra `describe()` fields. shared_conv: False keeps the
        networks of one map branch (`none`, `global_local`, `centering`) on the per-UAV path instead of
        running their convolutions once per environment (`agents.fast.uncentred`, `agents.fast.centered`;
        for comparison). symmetry: "none" (RTN-Explorer: one forward pass per UAV) or "d4": the mean of
        the Q-values of the eight reflections and rotations of each UAV's centred views, the moves
        relabelled (`agents.symmetry.symmetric_mean`; policy name `rtn_d4`): not RTN-Explorer but a probe
        of it, which asks whether a greedy choice that flips with the view's orientation is noise.
    """

    name = "rtn"
    SYMMETRIES = ("none", "d4")

    def __init__(self, net: QNetwork, config, *, device: str | torch.device = "auto", precision: str = "auto",
                 action_selection: ActionSelection | str = "greedy", seed: int = 0, meta: dict | None = None,
                 channels_last: bool | None = None, pad: int | None = None, energy_scale: int | None = None,
                 shared_conv: bool = True, symmetry: str = "none"):
        cfg = config.to_dict() if hasattr(config, "to_dict") else flat_config_dict(config)
        self.config = cfg
        self.variant = cfg["variant"]
        if net.variant != self.variant:
            raise ValueError(f"network variant {net.variant!r} != config variant {self.variant!r}")
        if symmetry not in self.SYMMETRIES:
            raise ValueError(f"symmetry={symmetry!r} is not valid; allowed values: {', '.join(self.SYMMETRIES)}")
        if symmetry == "d4":
            check_symmetric_variant(self.variant, "symmetry='d4'")
            self.name = "rtn_d4"
        self.symmetry = symmetry
        self.g = int(cfg.get("global_cell", DEFAULT_GLOBAL_CELL))
        self.l = int(cfg.get("local_size", DEFAULT_LOCAL_SIZE))
        if energy_scale is None:  # the training world's (observations of another world must match it)
            from benchmark.env import DEFAULT_WORLD, world_preset

            energy_scale = world_energy_scale(world_preset(cfg.get("world", DEFAULT_WORLD)))
        self.energy_scale = int(energy_scale)
        self.device = resolve_device(device)
        if precision == "auto":  # bf16 (or auto) training: bf16 where it is native here, else fp32
            precision = "fp32" if cfg.get("precision", "fp32") == "fp32" else "auto"
        self.precision = resolve_precision(precision, self.device)
        self.channels_last = bool(cfg.get("channels_last", False) if channels_last is None else channels_last)
        self.pad = int(pad or cfg.get("inference_pad", 32))
        self.own_cell_mark = bool(cfg.get("own_cell_mark", False))
        self.net = net.to(self.device).eval()
        if self.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        # bf16: act with a bf16 copy of the weights as they are now (same Q-values, no per-forward casts)
        self._acting = acting_copy(self.net, self.precision)
        self.action_selection = ActionSelection.parse(action_selection)
        self.seed = int(seed)
        self.meta = dict(meta or {})
        # every network but RTN-Explorer's runs its convolutions once per environment where the fused
        # fp32 kernels run (a team shares its map: agents.fast.uncentred, agents.fast.centered): None
        # until the first batch has checked it against the per-UAV path
        self._shared: bool | None = None
        self._shared_why = ""
        if self.variant not in SHARED_CONV_VARIANTS:
            self._shared, self._shared_why = False, ""
        elif symmetry != "none":
            self._shared, self._shared_why = False, "off: the symmetric mean runs the per-UAV path"
        elif not shared_conv:
            self._shared, self._shared_why = False, "off: shared_conv=False"
        elif self.own_cell_mark:
            self._shared, self._shared_why = False, "off: own_cell_mark gives every UAV its own map"
        elif self.device.type != "cpu" or self.precision != "fp32" or not kernels().fused_fp32:
            self._shared, self._shared_why = False, "off: needs the fused fp32 kernels on the CPU"

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str | torch.device = "auto", *,
                        variant: str | None = None, **kwargs) -> "RTNPolicy":
        """Load a training checkpoint (``ckpt_<step>.pt``), a run folder (its newest checkpoint) or a
        policy export. With `variant`, a checkpoint of another variant is a CheckpointError naming both."""
        path = Path(path)
        if path.is_dir():
            from agents.checkpoint import latest_checkpoint

            export = path / "policy.pt"
            path = export if export.is_file() else latest_checkpoint(path)
        loaded = load_policy_weights(path)
        cfg = loaded["config"]
        net = QNetwork(cfg["variant"], map_size=int(loaded["network"]["map_size"]),
                       channels=int(loaded["network"]["channels"]),
                       g=int(cfg.get("global_cell", DEFAULT_GLOBAL_CELL)),
                       l=int(cfg.get("local_size", DEFAULT_LOCAL_SIZE)))
        if variant is not None and variant != cfg["variant"]:
            expected = network_info(QNetwork(variant, map_size=int(loaded["network"]["map_size"])))
            check_same_network(expected, loaded["network"], path)
        check_same_network(network_info(net), loaded["network"], path)
        try:
            net.load_state_dict(loaded["online"])
        except RuntimeError as err:
            raise CheckpointError(f"checkpoint {path} does not fit the {cfg['variant']!r} network: {err}") from err
        meta = {"checkpoint": str(path), "checkpoint_sha256": loaded["sha256"],
                "gradient_steps": int(loaded["counters"]["grad_steps"]), "checkpoint_kind": loaded["kind"]}
        return cls(net, cfg, device=device, meta=meta, **kwargs)

    # --- Policy protocol ------------------------------------------------------------------------
    def begin(self, state, envs: np.ndarray) -> None:
        """No per-episode memory: the network sees only the current observation."""

    def q_values(self, obs):
        """(envs [k], uavs [k], Q float32 [k, A]) of the active UAVs of an Observation."""
        if obs.maps.shape[-1] != self.net.map_size:
            raise ValueError(f"observation maps are {obs.maps.shape[-1]} cells wide; the network was built "
                             f"for {self.net.map_size}")
        if self._shared is not False and obs.active.any():
            return self._shared_q_values(obs)
        envs, uavs, packed, energy = pack_active(obs, self.variant, self.g, self.l, self.energy_scale,
                                                 own_cell_mark=self.own_cell_mark)
        if self.symmetry == "d4":
            def q_of(views, copies=NUM_SYMMETRIES):
                return self._batched_q(views, np.tile(energy, copies), obs.active.size * copies)
            return envs, uavs, symmetric_mean(q_of, [tuple(v) for v in packed], len(envs))
        return envs, uavs, self._batched_q(packed, energy, obs.active.size)

    def _batched_q(self, packed, energy: np.ndarray, max_rows: int) -> torch.Tensor:
        return batched_q(self._acting, packed, energy, self.variant, g=self.g, energy_scale=self.energy_scale,
                         device=self.device, precision=self.precision, channels_last=self.channels_last,
                         pad=self.pad, max_rows=max_rows)

    def _shared_q_values(self, obs):
        """`q_values` with each environment's convolutions run once (`agents.fast.centered.centered_q`,
        `agents.fast.uncentred.uncentred_q`). On the first batch both paths run: the shared convolutions
        are used from then on only if their Q-values equal the per-UAV path's bit for bit."""
        envs, uavs = np.nonzero(obs.active)
        rows = padded_rows(len(envs), self.pad, obs.active.size)
        q_maps = quantize_maps(torch.from_numpy(obs.maps), self.energy_scale)
        energy = torch.from_numpy(np.ascontiguousarray(obs.energy[envs, uavs], dtype=np.float32))
        with torch.inference_mode():
            if self.variant == "centering":
                q = centered_q(self.net, params_of(self._acting), q_maps, torch.from_numpy(envs),
                               torch.from_numpy(np.ascontiguousarray(obs.position[envs, uavs])), energy,
                               energy_scale=self.energy_scale, rows=rows, channels_last=self.channels_last)
            else:
                q = uncentred_q(self.net, params_of(self._acting), q_maps, torch.from_numpy(envs), energy, g=self.g,
                                l=self.l, energy_scale=self.energy_scale, rows=rows, channels_last=self.channels_last)
        if self._shared is None:
            self._shared = False  # the reference path below, not this one
            e, u, ref = self.q_values(obs)
            same = torch.equal(q, ref)
            self._shared = same
            self._shared_why = "on" if same else (
                f"off: differs from the per-UAV path on the first batch (max |dQ| {float((q - ref).abs().max()):.3g})")
            return e, u, ref
        return envs, uavs, q

    def act(self, state, obs) -> np.ndarray:
        """Actions [E, U] int64 by `action_selection` for every active UAV, 0 elsewhere."""
        e, u = obs.active.shape
        actions = np.zeros((e, u), dtype=np.int64)
        envs, uavs, q = self.q_values(obs)
        if not len(envs):
            return actions
        actions[envs, uavs] = act_on_q(q, state, obs, envs, uavs, self.action_selection, self.seed,
                                       action_mask=bool(self.config.get("action_mask", False)))
        return actions

    def describe(self) -> dict:
        cfg = self.config
        out = {
            "name": self.name,
            "variant": self.variant,
            "penalty": cfg.get("penalty"),
            "difficulty": list(cfg.get("difficulty", [])),
            "world": cfg.get("world"),
            "preset": cfg.get("preset"),
            "gradient_steps": self.meta.get("gradient_steps"),
            "checkpoint_sha256": self.meta.get("checkpoint_sha256"),
            "action_selection": str(self.action_selection),
            "energy_scale": self.energy_scale,  # the divisor of energies it expects in observations
            "seed": self.seed,
            "precision": self.precision,
            "kernels": kernels().to_dict() if self.device.type == "cpu" else {"device": str(self.device)},
        }
        if self.symmetry != "none":
            out["symmetry"] = self.symmetry
        if self.variant in SHARED_CONV_VARIANTS:
            out["shared_conv"] = self._shared_why if self._shared is not None else "not checked yet"
        out.update({k: v for k, v in self.meta.items() if k not in out})
        return out


class RTNEnsemble:
    """Several trained Q-networks acting as one (`rtn_ensemble`): the mean of their Q-values [k, A],
    then `action_selection` as `RTNPolicy` applies it (Eq. 5's mask, seeded draws).

    Not RTN-Explorer (one network, Algorithm 1) but a probe of it: were the members' errors in Q
    independent, the mean of K networks would shrink them about sqrt(K)-fold, and a greedy choice
    between nearly tied actions that only noise decides would stop flipping. Its rows are its own.

    Args:
        members: `RTNPolicy` objects (2 or more) of one world: the same map size, energy scale and
        action mask. action_selection, seed: as `RTNPolicy`'s (the members' own are not used).
    """

    name = "rtn_ensemble"

    def __init__(self, members: Sequence[RTNPolicy], *, action_selection: ActionSelection | str = "greedy",
                 seed: int = 0):
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs 2 or more checkpoints, got {len(members)}")
        for what in ("energy_scale", "action_mask", "map_size"):
            values = {_member_fact(m, what) for m in members}
            if len(values) > 1:
                raise ValueError(f"the ensemble's checkpoints differ in {what}: {sorted(map(str, values))}")
        self.members = members
        self.action_selection = ActionSelection.parse(action_selection)
        self.seed = int(seed)

    @classmethod
    def from_checkpoints(cls, paths: Sequence[str | os.PathLike], device: str | torch.device = "auto", *,
                         action_selection: ActionSelection | str = "greedy", seed: int = 0) -> "RTNEnsemble":
        """Each path as `RTNPolicy.from_checkpoint` reads it (a checkpoint, a run folder or an export)."""
        return cls([RTNPolicy.from_checkpoint(p, device=device) for p in paths],
                   action_selection=action_selection, seed=seed)

    def begin(self, state, envs: np.ndarray) -> None:
        """No per-episode memory."""

    def q_values(self, obs):
        """(envs [k], uavs [k], the members' mean Q float32 [k, A]) of the active UAVs."""
        envs, uavs, q = self.members[0].q_values(obs)
        total = q.clone()
        for m in self.members[1:]:
            e, u, qm = m.q_values(obs)
            if not (np.array_equal(e, envs) and np.array_equal(u, uavs)):
                raise RuntimeError("ensemble members listed the active UAVs in different orders")
            total += qm
        return envs, uavs, total / len(self.members)

    def act(self, state, obs) -> np.ndarray:
        """Actions [E, U] int64 for every active UAV, 0 elsewhere."""
        actions = np.zeros(obs.active.shape, dtype=np.int64)
        envs, uavs, q = self.q_values(obs)
        if not len(envs):
            return actions
        actions[envs, uavs] = act_on_q(q, state, obs, envs, uavs, self.action_selection, self.seed,
                                       action_mask=_member_fact(self.members[0], "action_mask"))
        return actions

    def describe(self) -> dict:
        """Its members' descriptions, and one hash of their checkpoints (sha256 of their hashes in order)."""
        members = [m.describe() for m in self.members]
        shas = [str(d.get("checkpoint_sha256") or "") for d in members]
        first = members[0]
        same = {k: first.get(k) for k in ("variant", "penalty", "difficulty", "world")
                if all(d.get(k) == first.get(k) for d in members)}
        return {"name": self.name, **same, "members": len(members),
                "checkpoint_sha256": hashlib.sha256("\n".join(shas).encode()).hexdigest(),
                "action_selection": str(self.action_selection), "seed": self.seed,
                "member_checkpoints": [d.get("checkpoint") for d in members], "member_sha256": shas,
                "gradient_steps": [d.get("gradient_steps") for d in members]}


def _member_fact(member: RTNPolicy, what: str):
    if what == "action_mask":
        return bool(member.config.get("action_mask", False))
    if what == "map_size":
        return int(member.net.map_size)
    return int(member.energy_scale)
