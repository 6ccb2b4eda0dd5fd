"""agents.fast.centered: the centering-only network's convolutions once per environment equal the
per-UAV centred views' bit for bit, and RTNPolicy uses them only after checking that on its first batch."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import agents.policy as policy_module
from agents.config import make_config
from agents.fast.centered import centered_q
from agents.fast.kernels import kernels
from agents.network import QNetwork, params_of
from agents.policy import RTNPolicy, batched_q, pack_active, padded_rows
from agents.processing import quantize_maps
from benchmark.env import VectorEnv, observe

fused_fp32 = pytest.mark.skipif(not kernels().fused_fp32, reason="the fused fp32 kernels are off here (portable path)")


def _net(seed: int = 0) -> QNetwork:
    torch.manual_seed(seed)
    return QNetwork("centering").eval()


def _observation(envs: int = 5, steps: int = 12, seed: int = 3):
    """A real team observation after some random steps, the UAVs of env 0 moved to the map's corners."""
    env = VectorEnv(num_envs=envs, seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.integers(0, 5, size=(envs, env.config.max_uavs)))
    obs = observe(env.state, env.config)
    pos = obs.position.copy()
    pos[0, :4] = [(0, 0), (31, 31), (0, 31), (31, 0)]
    active = obs.active.copy()
    active[0, :4] = True
    return dataclasses.replace(obs, position=pos, active=active)


@fused_fp32
def test_centered_q_is_the_per_uav_fused_path_bit_for_bit():
    net = _net()
    obs = _observation()
    envs, uavs, packed, energy = pack_active(obs, "centering")
    k = len(envs)
    for rows, channels_last in ((k, True), (padded_rows(k, 16, obs.active.size), True), (k, False)):
        ref = batched_q(net, packed, energy, "centering", precision="fp32", channels_last=channels_last, pad=rows,
                        max_rows=rows)
        got = centered_q(net, params_of(net), quantize_maps(torch.from_numpy(obs.maps)), torch.from_numpy(envs),
                         torch.from_numpy(obs.position[envs, uavs]), torch.from_numpy(energy), energy_scale=450,
                         rows=rows, channels_last=channels_last)
        assert got.shape == (k, 6) and torch.equal(got, ref), (rows, channels_last)


@fused_fp32
def test_policy_checks_the_shared_convolutions_on_its_first_batch(monkeypatch):
    cfg = make_config("smoke", variant="centering")
    obs = _observation()
    ref = RTNPolicy(_net(), cfg, device="cpu", precision="fp32", centered_conv=False)
    assert ref.describe()["centered_conv"] == "off: centered_conv=False"
    want = ref.q_values(obs)[2]
    pol = RTNPolicy(_net(), cfg, device="cpu", precision="fp32")
    assert pol.describe()["centered_conv"] == "not checked yet"
    calls = []
    real = policy_module.centered_q
    monkeypatch.setattr(policy_module, "centered_q", lambda *a, **k: calls.append(1) or real(*a, **k))
    for _ in range(2):
        assert torch.equal(pol.q_values(obs)[2], want)
    assert pol.describe()["centered_conv"] == "on" and len(calls) == 2


@fused_fp32
def test_policy_keeps_the_per_uav_path_when_the_shared_one_differs(monkeypatch):
    cfg = make_config("smoke", variant="centering")
    obs = _observation()
    real = policy_module.centered_q
    monkeypatch.setattr(policy_module, "centered_q", lambda *a, **k: real(*a, **k) + 1e-6)  # a broken kernel
    pol = RTNPolicy(_net(), cfg, device="cpu", precision="fp32")
    ref = RTNPolicy(_net(), cfg, device="cpu", precision="fp32", centered_conv=False)
    for _ in range(2):
        assert torch.equal(pol.q_values(obs)[2], ref.q_values(obs)[2])
    assert pol.describe()["centered_conv"].startswith("off: differs from the per-UAV path on the first batch")


def test_only_the_centering_network_on_the_fused_fp32_path_shares_its_convolutions():
    torch.manual_seed(0)
    other = RTNPolicy(QNetwork("global_local+centering").eval(), make_config("smoke"), device="cpu",
                      precision="fp32")
    assert other._centered is False and "centered_conv" not in other.describe()
    pol = RTNPolicy(_net(), make_config("smoke", variant="centering"), device="cpu", precision="bf16")
    assert pol._centered is False and pol.describe()["centered_conv"] == "off: needs the fused fp32 kernels on the CPU"
    if not kernels().fused_fp32:  # the portable path (RTN_EXPLORER_PORTABLE=1, or no fused kernels here)
        pol = RTNPolicy(_net(), make_config("smoke", variant="centering"), device="cpu", precision="fp32")
        assert pol.describe()["centered_conv"] == "off: needs the fused fp32 kernels on the CPU"
