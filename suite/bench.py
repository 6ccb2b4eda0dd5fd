"""`python -m benchmark bench`: speed figures of the suite, one JSON object.

Each figure is the median of several timed repeats after a warm-up. This machine is shared and
noisy: compare two versions in one run, never across runs.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from benchmark.env import VectorEnv, WorldConfig

# Sections implemented elsewhere, imported only when run: name -> "module:function"; the function
# takes the parsed arguments (it may read args.quick and args.repeats) and returns a dict of figures.
SECTIONS: dict[str, str] = {
    "train": "agents.bench:section",        # train_steps_per_s, collect_agent_transitions_per_s, replay_bytes_per_transition
}


def _load(ref: str):
    module, _, fn = ref.partition(":")
    return getattr(importlib.import_module(module), fn)


def bench_env(num_envs: int = 64, num_uavs: int = 4, steps: int = 2000, repeats: int = 5, seed: int = 0) -> dict:
    """The batched world under uniform random actions, with auto-reset (map generation included).

    `env_agent_steps_per_s` counts env steps x UAV slots (every UAV of every running episode, the usual
    multi-agent count); `env_active_agent_steps_per_s` counts only UAVs still airborne (transitions).
    """
    env = VectorEnv(num_envs, WorldConfig(), seed=seed, num_uavs=num_uavs)
    env.reset()
    actions = np.random.default_rng(seed).integers(0, 6, size=(512, num_envs, env.config.max_uavs))
    for i in range(300):  # warm-up: caches, and episodes out of lock-step
        env.step(actions[i % 512])
    rates, active_rates = [], []
    for _ in range(repeats):
        active = 0
        t0 = time.perf_counter()
        for i in range(steps):
            _, result, _ = env.step(actions[i % 512])
            active += int(result.was_active.sum())
        dt = time.perf_counter() - t0
        rates.append(steps * num_envs * num_uavs / dt)
        active_rates.append(active / dt)
    return {
        "env_agent_steps_per_s": statistics.median(rates),
        "env_active_agent_steps_per_s": statistics.median(active_rates),
        "env_config": {"num_envs": num_envs, "num_uavs": num_uavs, "steps": steps, "repeats": repeats,
                       "actions": "uniform random 0..5", "auto_reset": True},
    }


def bench_record(episodes: int = 16, num_uavs: int = 4, repeats: int = 5, seed: int = 0) -> dict:
    """Cost of MCAP recording in an evaluation: the `frontier` baseline on `episodes` batched episodes,
    with and without a `Recorder`. The network policy is slower than `frontier`, so its relative
    overhead is smaller than this one."""
    import tempfile
    from pathlib import Path

    from benchmark.env import sample_episodes
    from benchmark.evaluate import run_episodes
    from benchmark.recording import Recorder

    from .registry import make_policy

    config = WorldConfig()
    batch = sample_episodes(seed, np.arange(episodes), config, num_uavs=num_uavs)
    plain, recorded, sizes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats + 1):  # the first round warms up
            t0 = time.perf_counter()
            run_episodes(make_policy("frontier"), batch, config)
            t1 = time.perf_counter()
            path = Path(tmp) / f"r{r}.mcap"
            with Recorder(path, {"bench": "record"}) as rec:
                _, metrics = run_episodes(make_policy("frontier"), batch, config, recorder=rec)
            t2 = time.perf_counter()
            if r:
                plain.append(t1 - t0)
                recorded.append(t2 - t1)
                sizes.append(path.stat().st_size)
    p, q = statistics.median(plain), statistics.median(recorded)
    return {"record_overhead_percent": 100 * (q - p) / p,
            "record_bytes_per_episode": statistics.median(sizes) / episodes,
            "record_config": {"policy": "frontier", "episodes": episodes, "uavs": num_uavs,
                              "mean_steps": float(np.mean(metrics["steps"])), "repeats": repeats}}


def _episodes_per_min(policy, config: WorldConfig, episodes: int, uavs: int, repeats: int) -> float:
    """Median over `repeats` of episodes per minute: generate + run `episodes` batched episodes."""
    from benchmark.env import sample_episodes
    from benchmark.evaluate import run_episodes

    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        run_episodes(policy, sample_episodes(r, np.arange(episodes), config, num_uavs=uavs), config)
        rates.append(episodes * 60.0 / (time.perf_counter() - t0))
    return statistics.median(rates)


def _agent_steps_per_s(num_envs: int, uavs: int, iters: int, repeats: int, precision: str = "auto") -> float:
    """Greedy `RTNPolicy.act` over every active UAV of `num_envs` envs (random weights: the speed does
    not depend on them) of a bf16-trained agent (the `cpu` preset's): agent-steps per second.
    precision: "auto" (what such a checkpoint runs in here: bf16 where native, else fp32), "bf16"
    (emulated where not native) or "fp32"."""
    from agents.network import QNetwork
    from agents.policy import RTNPolicy

    from benchmark.env import observe, reset, sample_episodes

    config = WorldConfig()
    state = reset(sample_episodes(0, np.arange(num_envs), config, num_uavs=uavs), config)
    variant = "global_local+centering"
    policy = RTNPolicy(QNetwork(variant).eval(), {"variant": variant, "precision": "bf16", "channels_last": True},
                       device="cpu", precision=precision)
    obs = observe(state, config)
    policy.begin(state, np.arange(num_envs))
    agents_per_call = int(state.active.sum())
    policy.act(state, obs)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iters):
            policy.act(state, obs)
        rates.append(iters * agents_per_call / (time.perf_counter() - t0))
    return statistics.median(rates)


def bench_eval(quick: bool = False, repeats: int = 5) -> dict:
    """Speed of evaluation: baseline episodes per minute (4 UAVs, batched) and greedy RTN-Explorer
    agent-steps per second (64 envs x 4 UAVs in one batch): ``eval_agent_steps_per_s`` in the precision
    a bf16 checkpoint runs in on this machine (``eval_precision_chosen``), and both paths, bf16 and fp32."""
    import torch

    from agents.fast.kernels import resolve_precision

    from benchmark.env import world_preset

    from .registry import make_policy

    repeats = 1 if quick else max(1, repeats)
    episodes, uavs, num_envs, iters = (16 if quick else 64), 4, 64, (2 if quick else 10)
    config = world_preset("paper")
    return {
        "frontier_episodes_per_min": _episodes_per_min(make_policy("frontier", world_config=config), config,
                                                       episodes, uavs, repeats),
        "random_episodes_per_min": _episodes_per_min(make_policy("random"), config, episodes, uavs, repeats),
        "eval_agent_steps_per_s": _agent_steps_per_s(num_envs, uavs, iters, repeats, "auto"),
        "eval_precision_chosen": resolve_precision("auto"),
        "eval_agent_steps_per_s_bf16": _agent_steps_per_s(num_envs, uavs, iters, repeats, "bf16"),
        "eval_agent_steps_per_s_fp32": _agent_steps_per_s(num_envs, uavs, iters, repeats, "fp32"),
        "eval_config": {"baseline_episodes": episodes, "uavs": uavs, "world": "paper", "repeats": repeats,
                        "agent_batch": f"{num_envs} envs x {uavs} UAVs",
                        "agent_timed": "agents.policy.RTNPolicy.act (greedy, global_local+centering, random weights, cpu)",
                        "torch_threads": torch.get_num_threads()},
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    """What the figures were measured on: CPU model, cores, the kernel probe's verdict (flags included)."""
    out = {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
           "cpu": _cpu_model(), "cores": os.cpu_count()}
    try:
        from agents.fast.kernels import kernels
        out["kernels"] = kernels().to_dict()
    except ImportError as err:  # torch not installed: the env section still runs
        out["kernels"] = f"unavailable: {err}"
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmark bench", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print one JSON object (default: also one)")
    parser.add_argument("--only", nargs="*", default=None,
                        help="sections to run (default all): " + " ".join(["env", "eval", "record", *SECTIONS]))
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per figure (median reported)")
    parser.add_argument("--quick", action="store_true", help="short runs (smoke test of the benchmark itself)")
    args = parser.parse_args(argv)
    sections = {"env": lambda a: bench_env(steps=200 if a.quick else 2000, repeats=a.repeats),
                "eval": lambda a: bench_eval(quick=a.quick, repeats=a.repeats),
                "record": lambda a: bench_record(episodes=4 if a.quick else 16, repeats=1 if a.quick else a.repeats)}
    sections.update({name: (lambda a, ref=ref: _load(ref)(a)) for name, ref in SECTIONS.items()})
    wanted = args.only if args.only else list(sections)
    unknown = [w for w in wanted if w not in sections]
    if unknown:
        parser.error(f"--only: unknown section(s) {unknown}; allowed values: {', '.join(sections)}")
    out = {"machine": machine()}
    for name in wanted:
        try:
            out.update(sections[name](args))
        except ImportError as err:  # a section whose implementation is not installed / not written yet
            out.setdefault("skipped", {})[name] = str(err)
    print(json.dumps(out, indent=None if args.json else 2, sort_keys=True))
    return 0
