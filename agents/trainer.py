"""DDQN training of the RTN-Explorer agent (paper Section 4.3, Algorithm 1; docs/spec.md §10).

Reads top to bottom like CleanRL's ``dqn.py``: the pieces of a run (world, environments, networks,
optimizer, replay buffer), the collection step, the gradient step (`Trainer.reference_step`, the
DDQN math of `agents.ddqn` on the modules; this machine's fast step from `agents.fast.step` takes
its place where it applies), the loop, and the checkpoint state. What "a step" counts is defined in
`agents.config`.

The loop::

    prefill: uniform random actions until the buffer holds prefill_fraction * buffer_size transitions
    repeat until total_gradient_steps gradient steps:
        one collection step: the num_envs environments step together; every active UAV's action is
            sampled from soft-max(Q / beta) (Eq. 28), all Q-values from one batched forward pass of the
            one shared network; every active UAV adds one transition (done = landed or crashed)
        budget += gradient_steps_per_env_step * num_envs; take the whole gradient steps in the budget:
            sample a uniform minibatch, DDQN target (Eq. 26), MSE loss (Eq. 27), one Adam step, one soft
            target update (tau)
        log / checkpoint / evaluate when a multiple of their interval was crossed

Run management (the run folder, train / resume / continue, the CSV logs) is in `agents.run` and
`agents.run_folder`; the trainer hands its metrics and evaluation rows to its `RunFolder`.
"""
from __future__ import annotations

import collections
import copy
import json
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from agents.checkpoint import (REPLAY_FORMAT, TRAIN_FORMAT, CheckpointError, check_same_network, checkpoint_paths,
                               load_checkpoint, network_info, save_checkpoint, export_policy)
from agents.config import TrainConfig
from agents.ddqn import advantage_learning_target, ddqn_target, soft_update_, td_loss
from agents.fast.kernels import bf16_native, kernels, resolve_precision
from agents.fast.step import fast_step
from agents.network import QNetwork
from agents.policy import (LAND, RTNPolicy, acting_copy, autocast, batched_q, landing_available, mask_unavailable,
                           pack_active, resolve_device, sample_actions, softmax_policy, sync_acting_copy,
                           world_energy_scale)
from agents.replay import ReplayBuffer
from agents.symmetry import NUM_SYMMETRIES, augment
from agents.run_folder import RunFolder, git_info
from benchmark.env import NUM_ACTIONS, EnvState, VectorEnv, observe
from benchmark.evaluate import evaluate_pooled

__all__ = ["ddqn_target", "td_loss", "softmax_policy", "soft_update_", "Trainer", "env_state_dict",
           "load_env_state"]


# ==============================================================================================
# 1. The math
# ==============================================================================================


# ddqn_target (Eq. 26), td_loss (Eq. 27) and soft_update_ live in agents/ddqn.py, shared with the fast
# step (agents/fast/step.py); softmax_policy (Eq. 28) in agents/policy.py.


# The evaluation during training (seeded episodes of a validation stream, separate from the training
# stream) is the harness's: `benchmark.evaluate.evaluate_pooled` (see `Trainer.evaluate_now`).


# ==============================================================================================
# 2. The trainer
# ==============================================================================================


class Trainer:
    """One DDQN run: build everything from `cfg`; `run()` trains to `cfg.total_gradient_steps`.

    run_dir: the run folder (`agents.run_folder.RunFolder`: the trainer hands it the metrics.csv and
    eval.csv rows and writes checkpoints/ and policy.pt into it; None: nothing is written).
    progress: tqdm bar (default: only on a TTY).
    """

    def __init__(self, cfg: TrainConfig, run_dir: str | Path | None = None, progress: bool | None = None):
        self.cfg = cfg
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.folder = RunFolder(self.run_dir) if self.run_dir is not None else None
        self.progress = sys.stderr.isatty() if progress is None else progress
        speed = cfg.speed
        if speed.threads > 0:
            torch.set_num_threads(speed.threads)
        self.device = resolve_device(cfg.device)
        self.precision = resolve_precision(speed.precision, self.device)  # "auto": bf16 where native here
        self.step_dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32  # the gradient step's arithmetic
        if self.precision == "bf16" and not bf16_native(self.device):
            print(f"warning: precision bf16 is not native here ({kernels().reasons.get('fused_bf16')}); it runs "
                  "emulated and slowly. precision=auto (--set precision=auto) runs fp32 on this machine.",
                  file=sys.stderr)

        # --- world and environments: team size in [2, 6] and energy in [400, 450] per episode come
        # from the world (num_uavs=None); the training stream is seed + env_seed_offset.
        self.world = cfg.episode.world_config()
        self.env = VectorEnv(cfg.num_envs, self.world, seed=cfg.seed + cfg.env_seed_offset,
                             difficulty=cfg.episode.difficulty, num_uavs=None, first_episode=cfg.env_first_episode)
        self.env.reset()
        self.num_uavs = self.world.max_uavs
        self.energy_scale = world_energy_scale(self.world)  # observations' energies are k / energy_scale

        # --- networks: one online network shared by every UAV, a target copy, Adam(amsgrad)
        torch.manual_seed(cfg.seed)
        self.online = QNetwork(cfg.variant, map_size=self.world.size, g=cfg.global_cell, l=cfg.local_size)
        self.online.to(self.device)
        if speed.channels_last:
            self.online = self.online.to(memory_format=torch.channels_last)
        self.target = copy.deepcopy(self.online)
        self._acting = acting_copy(self.online, self.precision)  # collection's network: bf16 weights under bf16
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.averaged = None  # cfg.weight_average > 0: the Polyak-averaged weights that evaluation and export use
        if cfg.weight_average > 0:
            self.averaged = copy.deepcopy(self.target)
        fused = bool(speed.fused_adam)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, eps=cfg.adam_eps, amsgrad=cfg.amsgrad,
                                          **({"fused": True} if fused else {}))

        # --- replay buffer and the two numpy Generators (behaviour policy, sampler)
        self.buffer = ReplayBuffer(cfg.buffer_size, cfg.variant, cfg.num_envs, self.num_uavs, map_size=self.world.size,
                                   g=cfg.global_cell, l=cfg.local_size, seed=_sub_seed(cfg.seed, 2), device=self.device,
                                   energy_scale=self.energy_scale, store_land_ok=cfg.action_mask,
                                   n_step=cfg.n_step, gamma=cfg.gamma, priority_exponent=cfg.priority_exponent)
        self.policy_rng = np.random.default_rng(_sub_seed(cfg.seed, 1))
        self.symmetry_rng = np.random.default_rng(_sub_seed(cfg.seed, 3))  # symmetry_augment's draws only
        self.prefill_target = int(cfg.prefill_fraction * cfg.buffer_size)

        # --- counters (see agents/config.py for what each step counts)
        self.grad_steps = 0
        self.env_steps = 0
        self.transitions = 0
        self.episodes = 0
        self.collect_steps = 0
        self.budget = 0.0
        self.elapsed = 0.0          # wall-clock seconds of all earlier processes of this run
        self.last_log = 0
        self.last_ckpt = 0
        self.last_eval = 0
        self.stats = collections.deque(maxlen=cfg.stats_window)  # (exploration, returned, launched, return)
        self._acc = torch.zeros(3, dtype=torch.float64, device=self.device)  # loss sum, Q sum, gradient steps
        self._one = torch.ones((), dtype=torch.float64, device=self.device)
        self.resumed_from: str | None = None
        self._checked_steps = 0

        self.recorder = None          # benchmark.recording.Recorder when cfg.record_every > 0
        # the gradient step: the reference step below, or this machine's fast step in its place
        # (agents/fast/step.py: bf16 weight casts, oneDNN's fused kernels, the fused Adam + soft update)
        self.fast, self.fused_update_note = fast_step(
            self.online, self.target, self.optimizer, precision=self.precision, device=self.device,
            compile=speed.compile, fused_adam=speed.fused_adam, amsgrad=cfg.amsgrad,
            want_fused_update=speed.fused_update)
        step = self.fast or self.reference_step
        self._step = torch.compile(step, mode=speed.compile_mode, dynamic=False) if speed.compile else step

    # ------------------------------------------------------------------------------------------
    # collection: one synchronous step of all environments
    # ------------------------------------------------------------------------------------------
    def collect_step(self, random_actions: bool = False) -> int:
        """Step every environment once; every active UAV adds a transition. Returns how many."""
        cfg = self.cfg
        obs = observe(self.env.state, self.world)
        # The exactness check of the integer packing (observations must be multiples of 1/energy_scale)
        # costs ~8 % of a collection step: run it on the first step of a process and every 1000th.
        check = self._checked_steps == 0 or self.collect_steps % 1000 == 0
        self._checked_steps += 1
        envs, uavs, packed, energy = pack_active(obs, cfg.variant, cfg.global_cell, cfg.local_size,
                                                 self.energy_scale, check=check, own_cell_mark=cfg.own_cell_mark)
        k = len(envs)
        land_ok = landing_available(obs, envs, uavs) if cfg.action_mask else None
        if random_actions:  # replay prefill [ancestor]
            if land_ok is None:
                actions = self.policy_rng.integers(0, NUM_ACTIONS, size=k)
            else:  # uniform over the available actions (Eq. 5)
                avail = np.ones((k, NUM_ACTIONS), dtype=np.float64)
                avail[:, LAND] = land_ok
                actions = sample_actions(avail / avail.sum(1, keepdims=True), self.policy_rng)
        else:  # Eq. 28: soft-max over Q / beta, one batched forward for all active UAVs
            weights = self.fast.acting_weights() if self.fast is not None else None
            if weights is None:  # the fused update's bf16 copy of the online weights is current: no copy
                sync_acting_copy(self._acting, self.online)
            q = batched_q(self._acting, packed, energy, cfg.variant, g=cfg.global_cell,
                          energy_scale=self.energy_scale, device=self.device,
                          precision=self.precision, channels_last=cfg.speed.channels_last, pad=cfg.speed.inference_pad,
                          max_rows=cfg.num_envs * self.num_uavs, params=weights)
            if land_ok is not None:
                q = mask_unavailable(q, torch.from_numpy(land_ok))
            actions = sample_actions(softmax_policy(q, cfg.temperature_at(self.grad_steps)), self.policy_rng)
        full = np.zeros((cfg.num_envs, self.num_uavs), dtype=np.int64)
        full[envs, uavs] = actions
        prev = self.env.state
        state, result, finished = self.env.step(full)
        if self.recorder is not None:
            self._record(prev, state, result, finished)
        # One transition per active UAV; no bootstrap past its last step (landed or crashed).
        done = (result.landed | result.crashed)[envs, uavs]
        self.buffer.add(envs, uavs, packed, energy, actions, result.reward[envs, uavs], done, land_ok=land_ok)
        self.collect_steps += 1
        self.env_steps += cfg.num_envs
        self.transitions += k
        if finished is not None:
            m = finished.metrics
            present = finished.state.present
            team_return = (finished.state.episode_return * present).sum(1) / np.maximum(present.sum(1), 1)
            for i in range(len(finished.envs)):
                self.stats.append((float(m["exploration_rate"][i]), int(m["returned"][i]), int(m["launched"][i]),
                                   float(team_return[i])))
            self.episodes += len(finished.envs)
        return k

    def _open_recorder(self) -> None:
        """Record every cfg.record_every-th episode (by stream index) that starts from now on."""
        from benchmark.recording import Recorder  # only when recording is asked for
        recordings = self.run_dir / "recordings"
        recordings.mkdir(parents=True, exist_ok=True)
        meta = {"policy": {"name": "rtn-training", "variant": self.cfg.variant, "behaviour": "soft-max",
                           "temperature": self.cfg.temperature},
                "config": self.cfg.to_dict(), "seed": self.cfg.seed, "git": git_info(),
                "from_gradient_step": self.grad_steps}
        self.recorder = Recorder(recordings / f"train_from_{self.grad_steps:09d}.mcap", meta)
        self._recording = np.zeros(self.cfg.num_envs, dtype=bool)  # [E] env's current episode is recorded
        state = self.env.state  # episodes already under way (after a resume) are not recorded
        starting = np.flatnonzero((state.t == 0) & (state.episode_id % self.cfg.record_every == 0))
        if starting.size:
            self.recorder.begin(state, starting)
            self._recording[starting] = True

    def _record(self, prev, state, result, finished) -> None:
        """Feed the recorder one collection step (VectorEnv auto-reset: end finished, begin new)."""
        running = np.flatnonzero(self._recording & prev.active.any(axis=1))
        self.recorder.step(prev, state, result, running, finished=finished)
        if finished is None:
            return
        rows = np.flatnonzero(self._recording[finished.envs])
        if rows.size:
            self.recorder.end(finished.state.take(rows), finished.envs[rows],
                              {k: v[rows] for k, v in finished.metrics.items()})
        self._recording[finished.envs] = False
        starting = finished.envs[state.episode_id[finished.envs] % self.cfg.record_every == 0]
        if starting.size:
            self.recorder.begin(state, starting)
            self._recording[starting] = True

    # ------------------------------------------------------------------------------------------
    # one gradient step
    # ------------------------------------------------------------------------------------------
    def reference_step(self, b, gamma, tau: float, alpha: float = 0.0):
        """One DDQN gradient step on the modules, straight from Eq. 26-27: the target network's value
        at the online network's argmax over the available actions of s' (no gradient), the squared
        error on Q(s, a), one Adam step, one soft target update; bf16 under autocast. b: a `Batch`
        with float views (`sample_batch`); gamma: float or [B] (n-step); alpha: advantage learning
        (`TrainConfig.advantage_learning`, 0: Eq. 26); b.weight: prioritized replay's importance-sampling
        weights (None: uniform). Returns (loss, mean Q(s, a), TD errors Q(s, a) - y [B]), detached."""
        with autocast(self.device, self.precision):
            with torch.no_grad():
                q_next_online = mask_unavailable(self.online(b.next_views, b.next_energy).float(), b.next_land_ok)
                q_next_target = self.target(b.next_views, b.next_energy).float()
                y = ddqn_target(b.reward, b.done, q_next_online, q_next_target, gamma)
                if alpha:
                    q_now_target = mask_unavailable(self.target(b.views, b.energy).float(), b.land_ok)
                    y = advantage_learning_target(y, q_now_target, b.action, alpha)
            q = self.online(b.views, b.energy).float()
        loss, q_taken = td_loss(q, b.action, y, b.weight)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        soft_update_(self.target, self.online, tau)
        q_taken = q_taken.detach()
        return loss.detach(), q_taken.mean(), q_taken - y

    def sample_batch(self):
        """A minibatch whose views are the step's float branch tensors (bf16 or float32, in the
        step's memory format), read straight from the buffer's storage."""
        b = self.buffer.sample(self.cfg.batch_size, self.step_dtype, self.cfg.speed.channels_last,
                               correction=self.cfg.priority_correction_at(self.grad_steps))
        if self.cfg.symmetry_augment:  # each transition through a random reflection or rotation of the grid
            t = self.symmetry_rng.integers(0, NUM_SYMMETRIES, size=len(b.action))
            views, next_views, action = augment(b.views, b.next_views, b.action, t)
            b = b._replace(views=views, next_views=next_views, action=action)
        return b

    def gradient_step(self) -> None:
        if self.cfg.lr_final > 0:  # the learning-rate schedule (TrainConfig.lr_at); fused Adam reads it per step
            for group in self.optimizer.param_groups:
                group["lr"] = self.cfg.lr_at(self.grad_steps)
        b = self.sample_batch()
        alpha = self.cfg.advantage_learning if self.grad_steps >= self.cfg.advantage_learning_start else 0.0
        loss, q, td = self._step(b, self.cfg.gamma if b.discount is None else b.discount, self.cfg.tau, alpha)
        if b.weight is not None:  # prioritized replay: the replayed transitions' new priorities
            self.buffer.update_priorities(b.index.numpy(), td.float().cpu().numpy())
        self._acc += torch.stack([loss.double(), q.double(), self._one])  # no host sync per step
        if self.averaged is not None:
            self.average_weights()
        self.grad_steps += 1

    def average_weights(self, rate: float | None = None) -> None:
        """avg <- avg + rate * (online - avg) after gradient step `grad_steps` (TrainConfig.weight_average;
        rate 1 before weight_average_start: the average tracks the online weights until it starts)."""
        if rate is None:
            rate = self.cfg.weight_average if self.grad_steps >= self.cfg.weight_average_start else 1.0
        with torch.no_grad():
            torch._foreach_lerp_(list(self.averaged.parameters()), list(self.online.parameters()), float(rate))

    # ------------------------------------------------------------------------------------------
    # the loop
    # ------------------------------------------------------------------------------------------
    def run(self) -> Path | None:
        cfg = self.cfg
        total = cfg.total_gradient_steps
        from tqdm import tqdm

        bar = tqdm(total=total, initial=self.grad_steps, disable=not self.progress, unit="step", dynamic_ncols=True,
                   smoothing=0.05, desc="prefill" if self.grad_steps == 0 else "train")
        self._t0 = time.perf_counter()
        self._last_t, self._last_trans, self._last_grad = self._t0, self.transitions, self.grad_steps
        if cfg.record_every and self.run_dir is not None:
            self._open_recorder()
        try:
            while self.grad_steps < total:
                filling = len(self.buffer) < self.prefill_target
                self.collect_step(random_actions=filling and self.grad_steps == 0)
                if filling:
                    if self.progress and self.collect_steps % 50 == 0:
                        bar.set_postfix_str(f"buffer {len(self.buffer)}/{self.prefill_target}")
                    if len(self.buffer) >= self.prefill_target:  # rates of the first row: training only
                        self._last_t, self._last_trans = time.perf_counter(), self.transitions
                    continue
                self.budget += cfg.gradient_steps_per_env_step * cfg.num_envs
                n = min(int(self.budget), total - self.grad_steps)
                self.budget -= n
                for _ in range(n):
                    self.gradient_step()
                if n:
                    bar.update(n)
                    bar.set_description("train", refresh=False)
                self._after_steps(bar)
            self._finish(bar)
        finally:
            bar.close()
            if self.recorder is not None:
                self.recorder.close()
                self.recorder = None
        return self.run_dir

    def _now(self) -> float:
        """Wall-clock seconds of the run so far (earlier processes' and, inside `run`, this one's)."""
        t0 = getattr(self, "_t0", None)
        return self.elapsed if t0 is None else self.elapsed + time.perf_counter() - t0

    def _crossed(self, last: int, interval: int) -> bool:
        return interval > 0 and self.grad_steps // interval > last // interval

    def _after_steps(self, bar) -> None:
        cfg = self.cfg
        if self._crossed(self.last_log, cfg.log_interval):
            self.log(bar)
        if cfg.eval_episodes and self._crossed(self.last_eval, cfg.eval_interval):
            self.evaluate_now()
        if self._crossed(self.last_ckpt, cfg.checkpoint_interval):
            self.save()

    def _finish(self, bar) -> None:
        cfg = self.cfg
        if self.grad_steps != self.last_log or self.grad_steps == 0:
            self.log(bar)
        if cfg.eval_episodes and self.last_eval != self.grad_steps:
            self.evaluate_now()
        if self.run_dir is not None:
            if self.last_ckpt != self.grad_steps or not checkpoint_paths(self.run_dir):
                self.save()
            ck = self.run_dir / "checkpoints" / f"ckpt_{self.grad_steps:09d}.pt"
            export_policy(ck, self.run_dir / "policy.pt", "fp32")

    # ------------------------------------------------------------------------------------------
    # logging and evaluation
    # ------------------------------------------------------------------------------------------
    def episode_stats(self) -> dict:
        if not self.stats:
            return {"exploration_rate": float("nan"), "return_rate": float("nan"), "episode_return": float("nan")}
        a = np.array(self.stats, dtype=np.float64)
        return {"exploration_rate": float(a[:, 0].mean()), "return_rate": float(a[:, 1].sum() / max(a[:, 2].sum(), 1)),
                "episode_return": float(a[:, 3].mean())}

    def log(self, bar=None) -> dict:
        now = time.perf_counter()
        dt = max(now - self._last_t, 1e-9)
        acc = self._acc.cpu().tolist()
        n = acc[2]
        row = {"grad_step": self.grad_steps, "env_steps": self.env_steps, "transitions": self.transitions,
               "episodes": self.episodes, "loss": acc[0] / n if n else float("nan"),
               "mean_q": acc[1] / n if n else float("nan"), **self.episode_stats(),
               "buffer_size": len(self.buffer), "transitions_per_s": (self.transitions - self._last_trans) / dt,
               "grad_steps_per_s": (self.grad_steps - self._last_grad) / dt, "wall_s": self._now()}
        self._acc.zero_()
        self._last_t, self._last_trans, self._last_grad = now, self.transitions, self.grad_steps
        self.last_log = self.grad_steps
        if self.folder is not None:
            self.folder.log_metrics(row)
        if bar is not None and not bar.disable:
            bar.set_postfix(loss=f"{row['loss']:.3g}", expl=f"{row['exploration_rate']:.3f}",
                            ret=f"{row['return_rate']:.3f}", tps=f"{row['transitions_per_s']:.0f}", refresh=False)
        return row

    def policy(self, action_selection: str = "greedy", seed: int = 0) -> RTNPolicy:
        """The evaluation policy: the averaged weights where cfg.weight_average > 0, else the online ones."""
        return RTNPolicy(self.online if self.averaged is None else self.averaged, self.cfg, device=self.device, precision=self.precision,
                         channels_last=self.cfg.speed.channels_last, pad=self.cfg.speed.inference_pad,
                         energy_scale=self.energy_scale, action_selection=action_selection, seed=seed)

    def evaluate_now(self) -> dict:
        """Evaluate on the validation stream (seed + eval_seed_offset; each episode's team size from the
        stream) with the harness's `evaluate_pooled` under every one of cfg.eval_action_selections (one
        eval.csv row each); returns the first's row."""
        cfg = self.cfg
        seed = cfg.seed + cfg.eval_seed_offset
        rows = []
        for selection in cfg.eval_action_selections:
            res = evaluate_pooled(self.policy(selection, seed), self.world, cfg.episode.difficulty,
                                  cfg.eval_episodes, seed)
            rows.append({"grad_step": self.grad_steps, **res, "wall_s": self._now(), "action_selection": selection})
        self.online.train()
        self.last_eval = self.grad_steps
        if self.folder is not None:
            for res in rows:
                self.folder.log_eval(res)
        return rows[0]

    # ------------------------------------------------------------------------------------------
    # checkpoints
    # ------------------------------------------------------------------------------------------
    def state_body(self, replay_file: str | None) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "network": network_info(self.online),
            "counters": {"grad_steps": self.grad_steps, "env_steps": self.env_steps, "transitions": self.transitions,
                         "episodes": self.episodes, "collect_steps": self.collect_steps, "budget": self.budget,
                         "elapsed": self._now(),
                         "last_log": self.last_log, "last_ckpt": self.grad_steps, "last_eval": self.last_eval,
                         "acc": self._acc.detach().cpu().clone()},
            "online": {k: v.detach().cpu().clone() for k, v in self.online.state_dict().items()},
            "target": {k: v.detach().cpu().clone() for k, v in self.target.state_dict().items()},
            **({} if self.averaged is None else
               {"averaged": {k: v.detach().cpu().clone() for k, v in self.averaged.state_dict().items()}}),
            "optimizer": self.optimizer.state_dict(),
            "rng": {"policy": json.dumps(self.policy_rng.bit_generator.state),
                    "buffer": json.dumps(self.buffer.rng.bit_generator.state),
                    **({"symmetry": json.dumps(self.symmetry_rng.bit_generator.state)}
                       if self.cfg.symmetry_augment else {}),
                    "torch": torch.get_rng_state()},
            "env": env_state_dict(self.env),
            "stats": [list(s) for s in self.stats],
            "replay_file": replay_file,
            "versions": {"torch": str(torch.__version__), "numpy": str(np.__version__), "python": platform.python_version()},
        }

    def save(self) -> Path | None:
        if self.run_dir is None:
            return None
        ckpt_dir = self.run_dir / "checkpoints"
        step = self.grad_steps
        replay_file = None
        if self.cfg.save_replay:  # written first: a checkpoint never points to a replay file that is not there
            replay_file = f"replay_{step:09d}.pt"
            save_checkpoint(ckpt_dir / replay_file, {"grad_steps": step, "buffer": self.buffer.state_dict()},
                            REPLAY_FORMAT)
        path = ckpt_dir / f"ckpt_{step:09d}.pt"
        save_checkpoint(path, self.state_body(replay_file), TRAIN_FORMAT)
        self.last_ckpt = step
        # prune: the newest keep_checkpoints periodic ones (the final one is always kept), newest replay only
        periodic = [(s, p) for s, p in checkpoint_paths(self.run_dir) if s != self.cfg.total_gradient_steps]
        for s, p in periodic[:-self.cfg.keep_checkpoints]:
            if p != path:
                p.unlink(missing_ok=True)
        for p in ckpt_dir.glob("replay_*.pt"):
            if p.name != replay_file:
                p.unlink(missing_ok=True)
        return path

    def load_body(self, body: dict, path: Path, load_replay: bool = True) -> None:
        """Restore everything from a checkpoint body (see `agents.run.resume`)."""
        check_same_network(network_info(self.online), body["network"], path)
        self.online.load_state_dict(body["online"])
        self.target.load_state_dict(body["target"])
        if self.averaged is not None:  # a checkpoint of a run without averaging: it starts from the online weights
            self.averaged.load_state_dict(body.get("averaged", body["online"]))
        self.optimizer.load_state_dict(body["optimizer"])
        c = body["counters"]
        self.grad_steps, self.env_steps, self.transitions = int(c["grad_steps"]), int(c["env_steps"]), int(c["transitions"])
        self.episodes, self.collect_steps, self.budget = int(c["episodes"]), int(c["collect_steps"]), float(c["budget"])
        self.elapsed = float(c["elapsed"])
        self.last_log, self.last_ckpt, self.last_eval = int(c["last_log"]), int(c["last_ckpt"]), int(c["last_eval"])
        self._acc = c["acc"].clone().to(dtype=torch.float64, device=self.device)
        self.policy_rng.bit_generator.state = json.loads(body["rng"]["policy"])
        if "symmetry" in body["rng"]:
            self.symmetry_rng.bit_generator.state = json.loads(body["rng"]["symmetry"])
        torch.set_rng_state(body["rng"]["torch"])
        load_env_state(self.env, body["env"])
        self.stats.clear()
        for s in body["stats"]:
            self.stats.append((float(s[0]), int(s[1]), int(s[2]), float(s[3])))
        replay = body.get("replay_file")
        if load_replay and replay and not (path.parent / replay).exists():
            # e.g. a run folder committed without its (large) replay file: resume, inexactly
            print(f"warning: {path.parent / replay} is missing; the replay buffer restarts empty and is "
                  "refilled by the behaviour policy, so the run is no longer exact", file=sys.stderr)
            replay = None
        if load_replay and replay:
            rbody = load_checkpoint(path.parent / replay, REPLAY_FORMAT)
            if int(rbody["grad_steps"]) != self.grad_steps:
                raise CheckpointError(f"replay file {replay} is of gradient step {rbody['grad_steps']}, the "
                                      f"checkpoint {path.name} of {self.grad_steps}")
            self.buffer.load_state_dict(rbody["buffer"])
            self.replay_restored = True
        else:
            # No replay: the buffer restarts empty and is refilled by the behaviour policy; the sampler
            # continues from the recorded RNG state.
            self.buffer.rng.bit_generator.state = json.loads(body["rng"]["buffer"])
        self.resumed_from = str(path)


def _sub_seed(seed: int, stream: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(stream)])


# ==============================================================================================
# 3. Checkpoint state of the environments (numpy arrays <-> tensors for the safe loader)
# ==============================================================================================


def _state_to_tensors(state: EnvState | None) -> dict | None:
    if state is None:
        return None
    return {k: torch.from_numpy(np.array(v, copy=True)) for k, v in asdict(state).items()}


def _state_from_tensors(d: dict | None) -> EnvState | None:
    if d is None:
        return None
    return EnvState(**{k: v.numpy().copy() for k, v in d.items()})


def env_state_dict(env: VectorEnv) -> dict:
    """Everything a VectorEnv needs to continue its episode streams exactly (state mid-episode,
    the pre-generated next episodes, per-environment episode counters)."""
    d = env.state_dict()
    return {"next": torch.from_numpy(d["next"]), "stale": torch.from_numpy(d["stale"]),
            "state": _state_to_tensors(d["state"]), "ahead": _state_to_tensors(d["ahead"])}


def load_env_state(env: VectorEnv, d: dict) -> None:
    env.load_state_dict({"next": d["next"].numpy(), "stale": d["stale"].numpy(),
                         "state": _state_from_tensors(d["state"]), "ahead": _state_from_tensors(d["ahead"])})
