"""agents.policy.RTNPolicy: the Policy protocol, from_checkpoint, act() shapes and greediness."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.checkpoint import file_sha256
from agents.config import make_config
from agents.policy import RTNPolicy, resolve_device
from agents.processing import process
from agents.trainer import Trainer
from benchmark.env import VectorEnv, observe, world_preset
from benchmark.policy import Policy


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("pol") / "run"
    cfg = make_config("smoke", world="tight", penalty="euclidean", difficulty=(2, 1))
    trainer = Trainer(cfg, run, progress=False)
    # make the weights non-trivial: a few gradient steps on random transitions
    while len(trainer.buffer) < 200:
        trainer.collect_step(random_actions=True)
    for _ in range(3):
        trainer.gradient_step()
    return trainer.save(), trainer


def _direct_q(net, obs, envs, uavs, variant):
    maps = torch.from_numpy(obs.maps[envs])
    pos = torch.from_numpy(obs.position[envs, uavs])
    with torch.no_grad():
        return net(process(maps, pos, variant), torch.from_numpy(obs.energy[envs, uavs]))


def test_from_checkpoint_act_is_greedy_and_batched(checkpoint):
    path, trainer = checkpoint
    pol = RTNPolicy.from_checkpoint(path, device="cpu")
    assert isinstance(pol, Policy) and pol.name == "rtn"
    world = world_preset("tight")
    env = VectorEnv(5, world, seed=3, num_uavs=None)
    state = env.reset()
    pol.begin(state, np.arange(5))
    rng = np.random.default_rng(0)
    for t in range(40):
        obs = observe(state, world)
        actions = pol.act(state, obs)
        assert actions.shape == (5, world.max_uavs) and actions.dtype == np.int64
        assert actions.min() >= 0 and actions.max() <= 5
        assert (actions[~obs.active] == 0).all()
        envs, uavs = np.nonzero(obs.active)
        q = _direct_q(trainer.online, obs, envs, uavs, "global_local+centering")
        best = q.argmax(1).numpy()
        # greedy: the chosen action's Q equals the row maximum (ties broken either way)
        chosen = q[np.arange(len(envs)), actions[envs, uavs]]
        assert torch.allclose(chosen, q.max(1).values, atol=1e-5), (actions[envs, uavs], best)
        state, _, _ = env.step(np.where(rng.random(actions.shape) < 0.3, rng.integers(0, 6, actions.shape), actions))


def test_describe(checkpoint):
    path, _ = checkpoint
    d = RTNPolicy.from_checkpoint(path, device="cpu").describe()
    assert d["name"] == "rtn" and d["variant"] == "global_local+centering"
    assert d["penalty"] == "euclidean" and d["difficulty"] == [2, 1] and d["preset"] == "smoke"
    assert d["gradient_steps"] == 3 and d["checkpoint_sha256"] == file_sha256(path)


def test_from_run_folder_and_sampling_mode(checkpoint):
    path, _ = checkpoint
    pol = RTNPolicy.from_checkpoint(path.parent.parent, device="auto", greedy=False, seed=1)
    assert pol.device == resolve_device("auto")
    world = world_preset("tight")
    state = VectorEnv(3, world, seed=0).reset()
    a = pol.act(state, observe(state, world))
    assert a.shape == (3, 6)
