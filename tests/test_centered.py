"""agents.fast.centered and agents.fast.uncentred: the convolutions of the networks of one map branch
(centering, none, global_local) once per environment equal the per-UAV path's bit for bit, and
RTNPolicy uses them only after checking that on its first batch."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import agents.policy as policy_module
from agents.config import make_config
from agents.fast.centered import centered_q
from agents.fast.uncentred import uncentred_q
from agents.fast.kernels import kernels
from agents.network import QNetwork, params_of
from agents.policy import RTNPolicy, batched_q, pack_active, padded_rows
from agents.processing import DEFAULT_GLOBAL_CELL, DEFAULT_LOCAL_SIZE, quantize_maps
from benchmark.env import VectorEnv, observe

fused_fp32 = pytest.mark.skipif(not kernels().fused_fp32, reason="the fused fp32 kernels are off here (portable path)")


def _net(seed: int = 0, variant: str = "centering") -> QNetwork:
    torch.manual_seed(seed)
    return QNetwork(variant).eval()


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
@pytest.mark.parametrize("variant", ["none", "global_local"])
def test_uncentred_q_is_the_per_uav_fused_path_bit_for_bit(variant):
    net = _net(variant=variant)
    obs = _observation()
    envs, uavs, packed, energy = pack_active(obs, variant)
    k = len(envs)
    assert len(np.unique(envs)) < k  # teams: several UAVs share an environment's convolutions
    for rows, channels_last in ((k, True), (padded_rows(k, 16, obs.active.size), True), (k, False)):
        ref = batched_q(net, packed, energy, variant, precision="fp32", channels_last=channels_last, pad=rows,
                        max_rows=rows)
        got = uncentred_q(net, params_of(net), quantize_maps(torch.from_numpy(obs.maps)), torch.from_numpy(envs),
                          torch.from_numpy(energy), g=DEFAULT_GLOBAL_CELL, l=DEFAULT_LOCAL_SIZE, energy_scale=450,
                          rows=rows, channels_last=channels_last)
        assert got.shape == (k, 6) and torch.equal(got, ref), (rows, channels_last)
    with pytest.raises(ValueError, match="centres each UAV's view"):
        uncentred_q(_net(), params_of(_net()), quantize_maps(torch.from_numpy(obs.maps)), torch.from_numpy(envs),
                    torch.from_numpy(energy), g=DEFAULT_GLOBAL_CELL, l=DEFAULT_LOCAL_SIZE, energy_scale=450, rows=k)


@fused_fp32
@pytest.mark.parametrize("variant", ["none", "global_local"])
def test_policy_shares_the_uncentred_convolutions_after_checking_them(variant, monkeypatch):
    cfg = make_config("smoke", variant=variant)
    obs = _observation()
    want = RTNPolicy(_net(variant=variant), cfg, device="cpu", precision="fp32", shared_conv=False).q_values(obs)[2]
    pol = RTNPolicy(_net(variant=variant), cfg, device="cpu", precision="fp32")
    calls = []
    real = policy_module.uncentred_q
    monkeypatch.setattr(policy_module, "uncentred_q", lambda *a, **k: calls.append(1) or real(*a, **k))
    for _ in range(2):
        assert torch.equal(pol.q_values(obs)[2], want)
    assert pol.describe()["shared_conv"] == "on" and len(calls) == 2


@fused_fp32
def test_policy_checks_the_shared_convolutions_on_its_first_batch(monkeypatch):
    cfg = make_config("smoke", variant="centering")
    obs = _observation()
    ref = RTNPolicy(_net(), cfg, device="cpu", precision="fp32", shared_conv=False)
    assert ref.describe()["shared_conv"] == "off: shared_conv=False"
    want = ref.q_values(obs)[2]
    pol = RTNPolicy(_net(), cfg, device="cpu", precision="fp32")
    assert pol.describe()["shared_conv"] == "not checked yet"
    calls = []
    real = policy_module.centered_q
    monkeypatch.setattr(policy_module, "centered_q", lambda *a, **k: calls.append(1) or real(*a, **k))
    for _ in range(2):
        assert torch.equal(pol.q_values(obs)[2], want)
    assert pol.describe()["shared_conv"] == "on" and len(calls) == 2


@fused_fp32
def test_policy_keeps_the_per_uav_path_when_the_shared_one_differs(monkeypatch):
    cfg = make_config("smoke", variant="centering")
    obs = _observation()
    real = policy_module.centered_q
    monkeypatch.setattr(policy_module, "centered_q", lambda *a, **k: real(*a, **k) + 1e-6)  # a broken kernel
    pol = RTNPolicy(_net(), cfg, device="cpu", precision="fp32")
    ref = RTNPolicy(_net(), cfg, device="cpu", precision="fp32", shared_conv=False)
    for _ in range(2):
        assert torch.equal(pol.q_values(obs)[2], ref.q_values(obs)[2])
    assert pol.describe()["shared_conv"].startswith("off: differs from the per-UAV path on the first batch")


def test_only_the_one_branch_networks_on_the_fused_fp32_path_share_their_convolutions():
    torch.manual_seed(0)
    other = RTNPolicy(QNetwork("global_local+centering").eval(), make_config("smoke"), device="cpu",
                      precision="fp32")
    assert other._shared is False and "shared_conv" not in other.describe()
    pol = RTNPolicy(_net(), make_config("smoke", variant="centering"), device="cpu", precision="bf16")
    assert pol._shared is False and pol.describe()["shared_conv"] == "off: needs the fused fp32 kernels on the CPU"
    if not kernels().fused_fp32:  # the portable path (RTN_EXPLORER_PORTABLE=1, or no fused kernels here)
        pol = RTNPolicy(_net(), make_config("smoke", variant="centering"), device="cpu", precision="fp32")
        assert pol.describe()["shared_conv"] == "off: needs the fused fp32 kernels on the CPU"
