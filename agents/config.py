"""Training configuration of the DDQN agent (docs/spec.md §10) and its named presets.

Every constant of the training recipe is a field of `TrainConfig`; a preset is a named instance
(`PRESETS`). The problem (`TrainConfig.episode`, a `benchmark.env.EpisodeSpec`: world, penalty,
difficulty) and the variant are orthogonal to the preset: `make_config` applies them (and any other
override) to any preset. How a run computes (numerics mode, kernels, threads), which sets its speed
but not its recipe, is `TrainConfig.speed` (`SpeedConfig`).

Field names: the nested fields' entries keep their flat names wherever a user types them
(``--set penalty=euclidean``, ``--set precision=auto``, ``make_config(..., world="tight")``) and on
disk: `TrainConfig.to_dict` writes the flat form every committed config.json and checkpoint holds
(and readers of that JSON, e.g. `agents.policy.RTNPolicy`, read), and `config_from_dict` reads both
that and the nested form (`FLAT_NAMES` maps a flat name to its nested field).

What "a step" counts (used throughout `agents/`):

* **environment step** (`env_steps`): one synchronous step of ONE environment, in which every active
  UAV of that environment acts and adds one transition. One *collection step* steps all
  `num_envs` environments of the batch together, i.e. `num_envs` environment steps.
* **transition** (`transitions`): one (s, a, r, s', done) of one active UAV; an environment step adds
  as many transitions as it has active UAVs (2..6, fewer as UAVs land or run dry).
* **gradient step** (`grad_steps`): one Adam update on a minibatch of `batch_size` transitions,
  followed by one soft target update. `total_gradient_steps` is the run's length; the paper's
  N_max = 3,000,000 "training steps" are gradient steps, taken at 1 gradient step per environment
  step in the ancestor (`gradient_steps_per_env_step = 1`, one environment).

After the random prefill, each collection step adds `gradient_steps_per_env_step * num_envs` to a
running budget and takes the whole gradient steps it holds (the fraction carries over), so over a
run gradient steps / environment steps = `gradient_steps_per_env_step` exactly.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from agents.processing import validate_variant
from agents.symmetry import check_symmetric_variant
from benchmark.env.config import EpisodeSpec, check_choice
from benchmark.policy import ActionSelection

__all__ = ["TrainConfig", "SpeedConfig", "PRESETS", "PRECISIONS", "COMPILE_MODES", "FLAT_NAMES", "FIELD_NAMES",
           "make_config", "with_overrides", "config_from_dict", "flat_config_dict", "parse_field", "preset_names"]

#: Numeric modes of the forward/backward passes; master weights and optimizer state are always fp32.
PRECISIONS = ("auto", "fp32", "bf16")
#: torch.compile modes accepted by `compile_mode`.
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune-no-cudagraphs", "max-autotune")


@dataclass(frozen=True)
class SpeedConfig:
    """How a run computes, not what it learns from: the numerics mode and the kernels' knobs, chosen
    for speed. `precision` (bf16 arithmetic), `compile`, `fused_update` and `threads` may change the
    last bits of the numbers (a kernel's summation order); `inference_pad` and `channels_last` only
    the speed. The device is not here: it is `TrainConfig.device`."""

    precision: str = "fp32"
    """"fp32"; "bf16": forward and backward in bfloat16, exactly what torch.autocast(bfloat16)
    computes (weights cast from fp32 masters once per gradient step; a test compares the two bit for
    bit), with fp32 optimizer state and an fp32 loss; or "auto": bf16 where the kernel probe finds it
    native on this machine (AVX-512/AMX CPUs, CUDA), else fp32 (`agents.fast.kernels`; config.json's
    environment.precision says which ran). PRECISIONS."""
    compile: bool = False
    """torch.compile the whole gradient step (forward, DDQN target, loss, backward, Adam, soft update)."""
    compile_mode: str = "default"
    """torch.compile mode (COMPILE_MODES)."""
    channels_last: bool = False
    """Store network weights and map batches in channels-last memory format (faster oneDNN convs)."""
    fused_adam: bool = True
    """Use the fused (single-kernel) Adam implementation (torch.optim.Adam(fused=True))."""
    fused_update: bool = False
    """bf16, eager, on the CPU (with fused_adam and amsgrad): after the backward pass, one C pass per
    weight tensor does the Adam step, the soft target update and the next step's bf16 copies of both
    networks (`agents.fast.fused_update`), bit-identical to fused Adam + lerp + casts; collection then
    acts with that bf16 copy. Used only where a C compiler exists and the loop's self-check passes
    on this machine; otherwise the torch path runs (config.json says which: environment.fused_update)."""
    threads: int = 0
    """torch.set_num_threads(threads) when > 0; 0 leaves torch's default."""
    inference_pad: int = 16
    """Batched action selection pads the number of active UAVs up to a multiple of this (at most to
    num_envs x 6 rows), so oneDNN sees few distinct batch shapes (a new shape costs a slow primitive
    creation)."""

    def __post_init__(self):
        check_choice("precision", self.precision, PRECISIONS)
        check_choice("compile_mode", self.compile_mode, COMPILE_MODES)
        if self.threads < 0:
            raise ValueError(f"threads={self.threads} must be >= 0")
        if int(self.inference_pad) < 1:
            raise ValueError(f"inference_pad={self.inference_pad!r} must be >= 1")


@dataclass(frozen=True)
class TrainConfig:
    """One DDQN training run. Tags: [paper], [ancestor], [choice] as in docs/spec.md."""

    # --- problem (orthogonal options of every preset) -----------------------------------------
    preset: str = "paper"
    """Name of the preset this config was built from (recorded in every run folder and checkpoint)."""
    variant: str = "global_local+centering"
    """Map-processing variant of Table 2 (agents.processing.VARIANTS); the default is RTN-Explorer."""
    episode: EpisodeSpec = field(default_factory=EpisodeSpec)
    """The problem: world preset, landing-failure penalty of Fig. 4 (shortest_path is the paper's) and
    map-generator difficulty [d_m, d_t] (Fig. 5 sweeps it). UAV count uniform in [2, 6] and energy
    uniform in [400, 450] per episode come from the world (VectorEnv with num_uavs=None) [paper]."""

    global_cell: int = 3
    """g: average-pooling cell of the global view (Eq. 23-25, Table 1) [paper]."""
    local_size: int = 17
    """l: side of the central crop of the local view (Eq. 20-22, Table 1) [paper]."""

    # --- DDQN (docs/spec.md §10) -----------------------------------------------------------------
    gamma: float = 0.95
    """Discount factor of Eq. 26 [paper]."""
    n_step: int = 1
    """Transitions of one UAV summed into the target before it bootstraps: 1 is Eq. 26 [paper]; n > 1
    the n-step return r_t + ... + gamma^(n-1) r_{t+n-1} + gamma^n Q(s_{t+n}), cut short at the UAV's
    landing or crash, so a crash penalty reaches the decisions n steps before it in one update
    [choice; `agents.replay` module docstring]."""
    advantage_learning: float = 0.0
    """0: the target is Eq. 26 [paper]. alpha in (0, 1): advantage learning's target (Baird 1999;
    Bellemare et al. 2016), Eq. 26 plus alpha * (Q_target(s, a) - max_b Q_target(s, b)), which widens
    the learned gaps between an action and the best by about 1 / (1 - alpha), so that a greedy policy
    far from home with nothing left to explore, where the true gap between a step home and a step away
    is about 0.1, is not flipped by errors in Q of that size into a loop [choice;
    `agents.ddqn.advantage_learning_target`]; the max is over the actions the policy may choose at s
    (`action_mask`)."""
    advantage_learning_start: int = 0
    """Gradient step from which `advantage_learning` applies (a continued run's first step, say)."""
    symmetry_augment: bool = False
    """False: each replayed transition as it was collected [paper]. True: each one seen through one of
    the eight reflections and rotations of the square grid, drawn uniformly per transition and gradient
    step: (T s, pi_T(a), r, T s'), exact on the centred views (`agents.symmetry`; the centred variants
    only). The rules prefer no direction, so these are transitions of the same world: what is learned
    in one orientation is learned in all eight, and errors in Q that depend on the view's orientation,
    which a greedy argmax between nearly tied moves turns into loops, are trained away [choice]."""
    tau: float = 0.005
    """Soft target update after every gradient step: target <- (1-tau) target + tau online [paper]."""
    lr: float = 3e-5
    """Adam learning rate [ancestor]."""
    lr_final: float = 0.0
    """0: the learning rate stays `lr` all run [ancestor]. > 0: it falls geometrically from `lr` to this
    value over gradient steps [lr_decay_start, lr_decay_start + lr_decay_steps] and stays there, so the
    late updates average out the minibatch noise in Q that a greedy policy turns into loops [choice;
    `lr_at`]. Not with `compile` (a changing learning rate would recompile the step)."""
    lr_decay_start: int = 0
    """Gradient step at which the learning-rate schedule starts (a continued run's first step, say)."""
    lr_decay_steps: int = 0
    """Length of the learning-rate schedule in gradient steps (0 with lr_final > 0: a step change)."""
    weight_average: float = 0.0
    """0: evaluation and export use the online network [paper]. > 0: Polyak averaging of its weights:
    after every gradient step t >= weight_average_start, avg <- avg + weight_average * (online - avg)
    (an exponential average over about 1/weight_average gradient steps; before that step avg tracks
    the online weights); the in-training evaluation, `Trainer.policy` and the exported policy use avg,
    so a greedy policy reads a Q averaged over the late updates' noise [choice]. Training itself
    (behaviour policy, targets) is unchanged."""
    weight_average_start: int = 0
    """Gradient step from which the weights are averaged (a continued run's first step, say)."""
    amsgrad: bool = True
    """Adam with the AMSGrad variant [ancestor]."""
    adam_eps: float = 1e-7
    """Adam epsilon; 1e-7 is the Keras default the (TensorFlow) ancestor ran with [ancestor]."""
    buffer_size: int = 50_000
    """Replay buffer capacity in transitions [paper]."""
    priority_exponent: float = 0.0
    """0: uniform replay sampling [paper]. alpha > 0: proportional prioritized replay (Schaul et al.
    2016): a transition is replayed with probability proportional to (|TD error of its last replay| +
    0.001)^alpha, a new one at the largest priority so far, and its squared error weighted by the
    importance-sampling weight (N P)^-w / max (w: `priority_correction_at`), so that the rare
    transitions whose value is still wrong (a crash far from home, a landing) are replayed more often
    than the many already learned [choice; `agents.replay.ReplayBuffer`]."""
    priority_correction: float = 0.4
    """Importance-sampling exponent w of prioritized replay at `priority_start`; it rises linearly to 1
    (full correction) at `total_gradient_steps` (Schaul et al.: 0.4 -> 1) [choice]."""
    priority_start: int = 0
    """Gradient step at which the correction's rise begins (a continued run's first step, say)."""
    batch_size: int = 128
    """Minibatch size m [paper]."""
    total_gradient_steps: int = 3_000_000
    """Length of the run in gradient steps (the paper's N_max training steps) [paper]."""
    temperature: float = 0.1
    """beta of the soft-max behaviour policy over Q/beta (Eq. 28) [paper]."""
    temperature_final: float = 0.0
    """0: beta stays `temperature` all run [paper]. > 0: beta falls geometrically from `temperature` to
    this value over gradient steps [temperature_decay_start, temperature_decay_start +
    temperature_decay_steps] and stays there: the behaviour policy moves toward the greedy policy
    that evaluation may use, so the agent learns from (and pays for) its own near-greedy loops
    [choice; `temperature_at`]."""
    temperature_decay_start: int = 0
    """Gradient step at which the temperature schedule starts (a continued run's first step, say)."""
    temperature_decay_steps: int = 0
    """Length of the schedule in gradient steps (0 with temperature_final > 0: a step change)."""
    prefill_fraction: float = 0.5
    """Before the first gradient step the buffer is filled with transitions of uniformly random
    actions until it holds prefill_fraction * buffer_size transitions [ancestor]."""
    action_mask: bool = True
    """Eq. 5's action set [paper]: "land" is available only on a landing-zone cell, so the agent never
    picks it elsewhere: the soft-max behaviour policy, the random prefill, the greedy policy and the
    Double-DQN argmax at s' (Eq. 26) all range over the available actions only (the replay buffer keeps
    one bool per transition for it). False: the agent chooses among all six actions and the safety
    controller turns "land" outside the zone into a hover with the safety penalty (docs/spec.md §3);
    configs saved before this field existed read as False (`config_from_dict`). [choice: the paper
    states both Eq. 5 and the safety controller's landing rule; see README "Deviations and choices"]"""
    own_cell_mark: bool = False
    """Reading of observation channel 4 (active UAVs, docs/spec.md §7). False [spec]: 1 at every active
    UAV's cell, the UAV's own included, so a network without centering sees its team's map alike for
    every member and cannot tell which marked UAV it is. True [choice, not the spec's reading]: the
    UAV's own cell holds 2 in that channel (`agents.processing.OWN_MARK`): the same six channels and
    parameters, each UAV's own copy of the map. A continuation cannot change it."""
    gradient_steps_per_env_step: float = 1.0
    """Gradient steps per environment step (of one environment; see the module docstring) [ancestor]."""
    num_envs: int = 1
    """Environments stepped together per collection step; all their active UAVs' actions come from
    one batched forward pass of the one shared network [paper: one environment]."""

    # --- run management -----------------------------------------------------------------------
    seed: int = 0
    """Seeds the network initialisation, the behaviour policy, the replay sampler and (offset by
    env_seed_offset) the training episode stream."""
    env_seed_offset: int = 1_000_000
    """Training episodes come from seed stream seed + env_seed_offset, kept apart from the small
    stream seeds an evaluation uses; the in-training evaluation uses seed + eval_seed_offset [choice]."""
    env_first_episode: int = 0
    """First episode index of the training stream (env e plays first_episode + e + k * num_envs). 0 for a
    run from scratch; a run continued from a policy export (`continue_from_policy`) starts
    `CONTINUE_EPISODE_OFFSET` (4,000,000) beyond its source, an episode range no run reaches, so it replays none of the earlier run's maps."""
    eval_seed_offset: int = 2_000_000
    """Seed stream of the greedy evaluation run during training = seed + eval_seed_offset [choice]."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"."""
    speed: SpeedConfig = field(default_factory=SpeedConfig)
    """Numerics mode and kernel knobs (`SpeedConfig`)."""
    checkpoint_interval: int = 50_000
    """Write a checkpoint every this many gradient steps (and always at the end)."""
    keep_checkpoints: int = 3
    """Newest periodic checkpoints kept on disk (older ones are deleted; the final one is kept)."""
    save_replay: bool = True
    """Save the replay buffer with each checkpoint (only the newest is kept on disk). With it a
    resumed run continues bit-for-bit; without it the buffer is refilled by the behaviour policy
    after resuming and the run diverges from an uninterrupted one."""
    log_interval: int = 1_000
    """Append a row to metrics.csv every this many gradient steps (and at the end)."""
    stats_window: int = 100
    """Exploration and return rates in metrics.csv are pooled over this many latest finished episodes."""
    eval_episodes: int = 100
    """Episodes of the final evaluation (and of each periodic one), per action selection; 0 disables it."""
    eval_interval: int = 0
    """Evaluation every this many gradient steps (0: only at the end)."""
    eval_action_selections: tuple[str, ...] = ("greedy",)
    """How the evaluations during training pick actions (benchmark.policy.ActionSelection texts: greedy,
    softmax:BETA, epsilon:EPS), one eval.csv row each, on the validation stream seed + eval_seed_offset."""
    record_every: int = 0
    """Record every training episode whose stream index is a multiple of this to an MCAP file under
    <run>/recordings/ (benchmark.recording; one file per process of the run); 0 records nothing."""

    def __post_init__(self):
        validate_variant(self.variant)
        if self.record_every < 0:
            raise ValueError(f"record_every={self.record_every} must be >= 0 (0 = no recording)")
        if not isinstance(self.episode, EpisodeSpec):
            raise ValueError(f"episode={self.episode!r} must be a benchmark.env.EpisodeSpec")
        if not isinstance(self.speed, SpeedConfig):
            raise ValueError(f"speed={self.speed!r} must be a SpeedConfig")
        selections = self.eval_action_selections
        if isinstance(selections, str):  # "greedy,softmax:0.1"
            selections = selections.split(",")
        try:
            selections = tuple(str(ActionSelection.parse(s)) for s in selections)
        except ValueError as err:
            raise ValueError(f"eval_action_selections={self.eval_action_selections!r}: {err}") from None
        if not selections:
            raise ValueError("eval_action_selections: give at least one (e.g. greedy)")
        object.__setattr__(self, "eval_action_selections", selections)
        positive = ("buffer_size", "batch_size", "num_envs", "checkpoint_interval", "log_interval",
                    "stats_window", "keep_checkpoints", "global_cell", "local_size")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 1")
        if not 0.0 <= self.advantage_learning < 1.0 or self.advantage_learning_start < 0:
            raise ValueError(f"advantage_learning={self.advantage_learning} must be in [0, 1) (0: Eq. 26) and "
                             f"advantage_learning_start={self.advantage_learning_start} >= 0")
        if self.symmetry_augment:
            check_symmetric_variant(self.variant, "symmetry_augment=true")
        if self.n_step < 1:
            raise ValueError(f"n_step={self.n_step} must be >= 1 (1: the paper's one-step target, Eq. 26)")
        if self.total_gradient_steps < 0:
            raise ValueError(f"total_gradient_steps={self.total_gradient_steps} must be >= 0")
        if not 0.0 < self.prefill_fraction <= 1.0:
            raise ValueError(f"prefill_fraction={self.prefill_fraction} must be in (0, 1]")
        if self.batch_size > self.buffer_size * self.prefill_fraction:
            raise ValueError(f"batch_size={self.batch_size} exceeds the prefilled buffer "
                             f"({self.prefill_fraction} x {self.buffer_size})")
        if self.gradient_steps_per_env_step <= 0:
            raise ValueError(f"gradient_steps_per_env_step={self.gradient_steps_per_env_step} must be > 0")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau={self.tau} must be in (0, 1]")
        if self.temperature <= 0:
            raise ValueError(f"temperature={self.temperature} must be > 0")
        if self.temperature_final < 0 or self.temperature_decay_start < 0 or self.temperature_decay_steps < 0:
            raise ValueError("temperature_final, temperature_decay_start and temperature_decay_steps must be >= 0 "
                             f"(got {self.temperature_final}, {self.temperature_decay_start}, "
                             f"{self.temperature_decay_steps})")
        if self.lr <= 0 or self.lr_final < 0 or self.lr_decay_start < 0 or self.lr_decay_steps < 0:
            raise ValueError("lr must be > 0 and lr_final, lr_decay_start, lr_decay_steps >= 0 "
                             f"(got {self.lr}, {self.lr_final}, {self.lr_decay_start}, {self.lr_decay_steps})")
        if self.lr_final > 0 and self.speed.compile:
            raise ValueError(f"lr_final={self.lr_final} (a learning-rate schedule) cannot run with compile=true: "
                             "the compiled step would recompile at every new rate; use compile=false")
        if not 0.0 <= self.weight_average <= 1.0 or self.weight_average_start < 0:
            raise ValueError(f"weight_average={self.weight_average} must be in [0, 1] and weight_average_start="
                             f"{self.weight_average_start} >= 0")
        if self.eval_episodes < 0 or self.eval_interval < 0:
            raise ValueError("eval_episodes and eval_interval must be >= 0")
        if self.priority_exponent < 0 or not 0.0 <= self.priority_correction <= 1.0 or self.priority_start < 0:
            raise ValueError(f"priority_exponent={self.priority_exponent} must be >= 0 (0: uniform replay), "
                             f"priority_correction={self.priority_correction} in [0, 1] and priority_start="
                             f"{self.priority_start} >= 0")

    def temperature_at(self, grad_step: int) -> float:
        """beta of the behaviour policy (Eq. 28) at gradient step `grad_step` (the schedule above)."""
        return _geometric(self.temperature, self.temperature_final, self.temperature_decay_start,
                          self.temperature_decay_steps, grad_step)

    def priority_correction_at(self, grad_step: int) -> float:
        """Importance-sampling exponent of prioritized replay at gradient step `grad_step`: from
        `priority_correction` at `priority_start` linearly to 1 at `total_gradient_steps`."""
        span = self.total_gradient_steps - self.priority_start
        if span <= 0 or grad_step >= self.total_gradient_steps:
            return 1.0
        frac = max(0.0, (grad_step - self.priority_start) / span)
        return self.priority_correction + (1.0 - self.priority_correction) * frac

    def lr_at(self, grad_step: int) -> float:
        """Adam learning rate for gradient step `grad_step` (0-based; the schedule above)."""
        return _geometric(self.lr, self.lr_final, self.lr_decay_start, self.lr_decay_steps, grad_step)

    def to_dict(self) -> dict:
        """JSON-able dict of every field in the flat form (the nested fields' entries under their own
        names, in the order of the flat configs written before the nesting; difficulty as a list)."""
        d = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "episode":
                d.update(penalty=value.penalty, difficulty=value.difficulty, world=value.world)
            elif f.name in _NESTED:
                d.update(asdict(value))
            else:
                d[f.name] = value
        d["difficulty"] = list(self.episode.difficulty)
        d["eval_action_selections"] = list(self.eval_action_selections)
        return d


def _geometric(start: float, final: float, begin: int, length: int, step: int) -> float:
    """start until `begin`, then geometric to `final` over `length` steps, then `final` (final <= 0: start)."""
    if final <= 0 or step <= begin:
        return start
    frac = 1.0 if length == 0 else min(1.0, (step - begin) / length)
    return start * (final / start) ** frac


_NESTED = {"episode": EpisodeSpec, "speed": SpeedConfig}
FLAT_NAMES: dict[str, str] = {f.name: group for group, cls in _NESTED.items() for f in fields(cls)}
"""Flat name (as typed in ``--set`` and written in config.json) -> the TrainConfig field holding it."""


def flat_config_dict(d: dict) -> dict:
    """A config dict in the flat form (`TrainConfig.to_dict`'s), from the flat or the nested form;
    partial dicts stay partial (what `RTNPolicy` reads from a checkpoint)."""
    out = {}
    for key, value in d.items():
        if key in _NESTED and isinstance(value, dict):
            out.update(value)
        else:
            out[key] = value
    return out


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of `TrainConfig.to_dict`, reading the flat form and the nested one ("episode" and
    "speed" as dicts); unknown keys are an error (a config of another version)."""
    d = flat_config_dict(d)
    names = {f.name for f in fields(TrainConfig)} - set(_NESTED)
    unknown = sorted(set(d) - names - set(FLAT_NAMES))
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}")
    d.setdefault("action_mask", False)  # configs written before the field existed trained without it
    if "difficulty" in d:
        d["difficulty"] = tuple(d["difficulty"])
    if "eval_action_selections" in d:
        d["eval_action_selections"] = tuple(d["eval_action_selections"])
    top = {k: v for k, v in d.items() if k not in FLAT_NAMES}
    nested = {group: cls(**{k: v for k, v in d.items() if FLAT_NAMES.get(k) == group})
              for group, cls in _NESTED.items()}
    return TrainConfig(**top, **nested)


def with_overrides(cfg: TrainConfig, **changes) -> TrainConfig:
    """`cfg` with `changes`, validated: TrainConfig fields (episode=EpisodeSpec(...), speed=...) or
    the flat names of the nested fields' entries (penalty="euclidean", precision="auto"), which apply
    on top of a nested value given alongside."""
    top = {k: v for k, v in changes.items() if k not in FLAT_NAMES}
    names = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(top) - names)
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}; "
                         f"valid: {', '.join(sorted(names | set(FLAT_NAMES)))}")
    if "variant" in top:
        validate_variant(top["variant"])
    for group in _NESTED:
        entries = {k: v for k, v in changes.items() if FLAT_NAMES.get(k) == group}
        if entries:
            top[group] = replace(top.get(group, getattr(cfg, group)), **entries)
    return replace(cfg, **top)


PAPER = TrainConfig(
    preset="paper", checkpoint_interval=50_000, log_interval=1_000, eval_episodes=100, eval_interval=250_000,
)
"""`paper`: exactly docs/spec.md §10 / Table 1 (DDQN, gamma 0.95, tau 0.005 after every gradient step,
Adam(lr 3e-5, amsgrad), buffer 50,000, batch 128, 3,000,000 gradient steps, soft-max beta = 0.1,
random prefill to half the buffer, 1 gradient step per environment step, one environment), in fp32,
eager, with Eq. 5's action set (`action_mask`: "land" only on the landing zone). Run management only: checkpoint every 50,000 gradient steps, log every 1,000, greedy
evaluation of 100 episodes every 250,000 gradient steps and at the end. On a GPU, `--device cuda`;
precision/compile may be changed with `make_config(..., precision="bf16", compile=True)` without
changing the recipe, but the preset keeps the reference numerics."""

CPU = with_overrides(
    PAPER,
    preset="cpu",
    total_gradient_steps=200_000,
    lr=1e-4,
    num_envs=32,
    gradient_steps_per_env_step=0.25,
    precision="auto",
    compile=False,
    channels_last=True,
    fused_adam=True,
    fused_update=True,
    threads=1,
    checkpoint_interval=10_000,
    log_interval=1_000,
    eval_episodes=100,
    eval_interval=25_000,
    eval_action_selections=("greedy", "softmax:0.1"),
    stats_window=100,
)
"""`cpu`: the paper's recipe cut to what a 2-core CPU trains in a few hours (docs/speed.md has the
measured times per CPU). Differences from `paper`, every one of them:

* total_gradient_steps 200,000 instead of 3,000,000 (15x fewer);
* lr 1e-4 instead of 3e-5 (a larger step for the shorter run);
* num_envs 32 instead of 1 (one batched forward picks the actions of all UAVs of 32 environments);
* gradient_steps_per_env_step 0.25 instead of 1: 8 gradient steps per collection step of 32
  environments, so each transition is replayed about 128 x 0.25 / 4 = 8 times (the Atari DQN
  replay ratio) instead of ~32, and the run sees ~800,000 environment steps (~1,900 episodes, i.e.
  maps) instead of ~200,000 (~500): data is cheap here, gradient steps are not;
* precision auto: bf16 where the kernel probe finds it native (autocast's arithmetic; fp32 master
  weights, optimizer state and loss), fp32 elsewhere; channels_last, fused Adam and fused_update
  (the same numbers in one C pass after the backward): speed only (results/bf16_check/ holds the
  bf16-against-fp32 learning check). compile stays False: the eager bf16 step was the faster one
  (docs/speed.md) and needs no compile time;
* threads 1: on a shared machine a second OpenMP thread waits for a descheduled core in every
  parallel region; use ``--threads 2`` on a dedicated machine;
* run management: checkpoint every 10,000 gradient steps, evaluation of 100 validation episodes every
  25,000 gradient steps, greedy and under Eq. 28 (beta 0.1).

Unchanged: gamma, tau, Adam(amsgrad, eps), buffer 50,000, batch 128, beta 0.1, prefill half the
buffer with uniform random actions, the action mask of Eq. 5, the network, the processing, the world.
(The first `cpu` agents, trained before `action_mask` existed, chose among all six actions: their
configs read action_mask = False.)"""

CPU_ANNEAL = with_overrides(
    CPU,
    preset="cpu_anneal",
    total_gradient_steps=220_000,
    temperature_final=0.01,
    temperature_decay_start=200_000,
    temperature_decay_steps=15_000,
    lr_final=1e-5,
    lr_decay_start=200_000,
    lr_decay_steps=20_000,
    weight_average=0.0005,
    weight_average_start=200_000,
)
"""`cpu_anneal`: `cpu`, then 20,000 gradient steps more in which the behaviour policy's beta falls
geometrically 0.1 -> 0.01 (over the first 15,000) and Adam's learning rate 1e-4 -> 1e-5 (over all
20,000), so that the agent meets and pays for its own near-greedy loops while the late updates average
out the minibatch noise in Q; over those 20,000 steps the weights are Polyak-averaged (rate 0.0005,
about the last 2,000 steps), and the average is what is evaluated and exported. Differences from
`cpu`: total_gradient_steps 220,000; temperature_final, temperature_decay_start,
temperature_decay_steps; lr_final, lr_decay_start, lr_decay_steps; weight_average,
weight_average_start. Chosen on the validation stream (results/recipe/recipe.md); the headline agents
(results/cpu_anneal/, `make headline`) continue the `cpu` agent of Table 2 with these last 20,000
steps, where a run from scratch would carry its replay buffer and Adam state over step 200,000."""

CPU_AL = with_overrides(
    CPU_ANNEAL,
    preset="cpu_al",
    advantage_learning=0.9,
    advantage_learning_start=30_000,
)
"""`cpu_al`: `cpu_anneal` with advantage learning (alpha 0.9) from gradient step 30,000, for
training from scratch: the target subtracts alpha times the action gap (`advantage_learning`), which
widens the gap between the best action and the rest, so that noise in Q flips a greedy argmax less
often (the loops of docs/deviations.md §2). It starts at 30,000 because from the first step every
run stopped landing at about 16,000 gradient steps and one seed of three never recovered, while the
runs without it land again by 30,000 (results/recipe/). Differences from `cpu_anneal`:
advantage_learning, advantage_learning_start."""

CPU_AL_D4 = with_overrides(
    CPU_AL,
    preset="cpu_al_d4",
    symmetry_augment=True,
)
"""`cpu_al_d4`: `cpu_al` with every replayed transition seen through a random reflection or rotation of
the grid (`symmetry_augment`), so that each collected transition teaches the network all eight of its
orientations for the cost of one. Differences from `cpu_al`: symmetry_augment."""

SMOKE = with_overrides(
    PAPER,
    preset="smoke",
    total_gradient_steps=300,
    buffer_size=2_000,
    batch_size=32,
    lr=1e-4,
    num_envs=4,
    gradient_steps_per_env_step=0.5,
    precision="fp32",
    compile=False,
    threads=1,
    checkpoint_interval=100,
    keep_checkpoints=10,
    log_interval=50,
    stats_window=20,
    eval_episodes=2,
    eval_interval=0,
)
"""`smoke`: an end-to-end run in well under a minute for CI: 300 gradient steps at batch 32 from a
buffer of 2,000 (prefill 1,000 random transitions), 4 environments at 0.5 gradient steps per
environment step (2 per collection step), lr 1e-4, fp32 eager, 1 thread, a checkpoint every 100
gradient steps, a metrics row every 50, a 2-episode greedy evaluation at the end. It exercises every
code path, not learning."""

PRESETS: dict[str, TrainConfig] = {"paper": PAPER, "cpu": CPU, "cpu_anneal": CPU_ANNEAL, "cpu_al": CPU_AL,
                               "cpu_al_d4": CPU_AL_D4, "smoke": SMOKE}

FIELD_NAMES: tuple[str, ...] = tuple(PAPER.to_dict())
"""The names a user types for a config's values (`--set NAME=VALUE`, a sweep's "set"): every
TrainConfig field but the nested ones, whose entries come under their own names (`FLAT_NAMES`)."""


def preset_names() -> tuple[str, ...]:
    return tuple(PRESETS)


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def parse_field(name: str, value):
    """A TrainConfig field's value from text (`--set NAME=VALUE`) or a JSON value, typed by the field.

    bool: true/false, 1/0, yes/no, on/off; int: an integral number ("200000", "2e5"); float; tuple of
    ints or of names: comma-separated ("1,2", "greedy,softmax:0.1") or a list; str: as given. Raises ValueError naming the field and,
    for an unknown one, the valid names. The one parser of `python -m benchmark train --set` and
    `python -m benchmark sweep --set` (and of a sweep config file's "set")."""
    paper = PRESETS["paper"].to_dict()
    paper["difficulty"] = PRESETS["paper"].episode.difficulty
    kinds = {k: type(v) for k, v in paper.items()}
    if name not in kinds:
        raise ValueError(f"--set {name}: unknown TrainConfig field; valid: {', '.join(sorted(FIELD_NAMES))}")
    kind = kinds[name]
    if kind is list:  # eval_action_selections
        kind = tuple
    text = value.strip() if isinstance(value, str) else value
    try:
        if kind is bool:
            if isinstance(text, bool):
                return text
            if str(text).lower() in _TRUE + _FALSE:
                return str(text).lower() in _TRUE
            raise ValueError
        if kind is int:
            return _parse_int(text)
        if kind is float:
            if isinstance(text, bool):
                raise ValueError
            return float(text)
        if kind is tuple:
            items = text.split(",") if isinstance(text, str) else list(text)
            if isinstance(paper[name][0], str):  # a tuple of names
                return tuple(str(v).strip() for v in items)
            return tuple(_parse_int(v) for v in items)
        if not isinstance(text, str):
            raise ValueError
        return text
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"--set {name}={value!r}: not a valid {kind.__name__}") from None


def _parse_int(v) -> int:
    """An integral number (int, or text/float with no fractional part) as int, else ValueError."""
    if isinstance(v, bool) or float(v) != int(float(v)):
        raise ValueError(v)
    return int(float(v))


def make_config(preset: str = "paper", **overrides) -> TrainConfig:
    """The named preset with `overrides` (None values are ignored; names as in `with_overrides`), validated.

    Typical overrides: episode (or its entries world, penalty, difficulty), variant, seed, device,
    total_gradient_steps.
    """
    check_choice("preset", preset, tuple(PRESETS))
    return with_overrides(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})

