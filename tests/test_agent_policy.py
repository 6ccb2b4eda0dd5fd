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


def test_bf16_acting_copy_gives_the_autocast_q_values_and_leaves_the_network_alone():
    """A bf16 copy of the weights acts bit-identically to the fp32 network under bf16 autocast, also
    after the fp32 weights change and the copy is synced; the fp32 network itself is not converted."""
    from agents.network import QNetwork
    from agents.policy import acting_copy, autocast, sync_acting_copy

    torch.manual_seed(0)
    net = QNetwork("global_local+centering").eval()
    copy_ = acting_copy(net, "bf16")
    assert acting_copy(net, "fp32") is net
    assert copy_ is not net and all(p.dtype == torch.bfloat16 for p in copy_.parameters())
    assert all(p.dtype == torch.float32 for p in net.parameters())
    xs = tuple(torch.rand(20, c, h, w) for c, h, w in net.branch_shapes)
    en = torch.rand(20)
    for _ in range(2):
        with torch.inference_mode(), autocast(torch.device("cpu"), "bf16"):
            ref, got = net(xs, en), copy_(xs, en)
        assert torch.equal(ref, got)
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p) * 0.01)  # a gradient step changes the weights ...
        with torch.inference_mode(), autocast(torch.device("cpu"), "bf16"):
            assert not torch.equal(net(xs, en), copy_(xs, en))
        sync_acting_copy(copy_, net)  # ... and the copy follows


def test_bf16_policy_acts_like_autocast_on_the_fp32_network(checkpoint):
    path, trainer = checkpoint
    env = VectorEnv(num_envs=4, config=world_preset("tight"), seed=5, difficulty=(2, 1), num_uavs=3)
    obs = observe(env.reset(), env.config)
    fp32 = RTNPolicy(trainer.online, trainer.cfg, device="cpu", precision="fp32")
    bf16 = RTNPolicy(trainer.online, trainer.cfg, device="cpu", precision="bf16")
    assert all(p.dtype == torch.float32 for p in trainer.online.parameters())
    from agents.policy import batched_q, pack_active

    envs, uavs, packed, energy = pack_active(obs, fp32.variant, fp32.g, fp32.l, fp32.energy_scale)
    with torch.inference_mode():
        ref = batched_q(trainer.online, packed, energy, fp32.variant, g=fp32.g, energy_scale=fp32.energy_scale,
                        device=torch.device("cpu"), precision="bf16", max_rows=obs.active.size, pad=fp32.pad)
    assert torch.equal(bf16.q_values(obs)[2], ref)
    assert not torch.equal(fp32.q_values(obs)[2], ref)  # fp32 acts without rounding
