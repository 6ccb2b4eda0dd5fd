"""TrainConfig.own_cell_mark: the UAV's own cell holds OWN_MARK in channel 4 of its own copy of the map
(a reading of docs/spec.md §7 that lets an uncentred network tell which marked UAV it is)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from agents.config import make_config
from agents.network import QNetwork
from agents.policy import RTNPolicy, pack_active
from agents.processing import OWN_MARK, UAV_CHANNEL
from agents.run import continued_config
from agents.trainer import Trainer
from benchmark.env import VectorEnv, observe


def _two_uavs():
    """One environment, UAVs 0 and 1 active at (x, y) = (3, 5) and (10, 2) with the same energy, every
    other slot inactive."""
    env = VectorEnv(num_envs=1, seed=0)
    env.reset()
    obs = observe(env.state, env.config)
    maps = obs.maps.copy()
    maps[:, UAV_CHANNEL] = 0.0
    maps[0, UAV_CHANNEL, 5, 3] = maps[0, UAV_CHANNEL, 2, 10] = 1.0
    active = np.zeros_like(obs.active)
    active[0, :2] = True
    pos = obs.position.copy()
    pos[0, 0], pos[0, 1] = (3, 5), (10, 2)
    energy = obs.energy.copy()
    energy[0, :2] = 0.9  # the same own energy: the UAVs differ only by their cells
    return dataclasses.replace(obs, maps=maps, active=active, position=pos, energy=energy)


def test_the_own_cell_is_marked_in_each_uavs_copy_only():
    obs = _two_uavs()
    _, _, plain, _ = pack_active(obs, "none")
    _, _, marked, _ = pack_active(obs, "none", own_cell_mark=True)
    uav = plain[0].binary[:, UAV_CHANNEL]            # [2, 32, 32]: channel 4 among the 0/1 channels
    assert uav[0, 5, 3] == uav[0, 2, 10] == uav[1, 5, 3] == uav[1, 2, 10] == 1
    own = marked[0].binary[:, UAV_CHANNEL]
    assert (own[0, 5, 3], own[0, 2, 10], own[1, 5, 3], own[1, 2, 10]) == (OWN_MARK, 1, 1, OWN_MARK)
    assert torch.equal(torch.where(own == OWN_MARK, 1, own), uav)  # nothing else changed
    assert torch.equal(marked[0].energy, plain[0].energy)
    assert (obs.maps[0, UAV_CHANNEL] <= 1).all()  # the observation itself is untouched
    # with centering the own cell is the centre (M - 1, M - 1), the other UAV at its offset
    _, _, centred, _ = pack_active(obs, "centering", own_cell_mark=True)
    c = centred[0].binary[:, UAV_CHANNEL]
    assert c[0, 31, 31] == c[1, 31, 31] == OWN_MARK
    assert c[0, 31 + 2 - 5, 31 + 10 - 3] == c[1, 31 + 5 - 2, 31 + 3 - 10] == 1
    # pooled (global_local): a 3x3 cell's count of ones counts the own cell twice
    _, _, pooled, _ = pack_active(obs, "global_local", own_cell_mark=True)
    assert pooled[0].binary[0, UAV_CHANNEL, 5 // 3, 3 // 3] == OWN_MARK


def test_policy_and_trainer_read_the_config():
    torch.manual_seed(0)
    net = QNetwork("none").eval()
    obs = _two_uavs()
    plain = RTNPolicy(net, make_config("smoke", variant="none"), device="cpu", precision="fp32").q_values(obs)[2]
    marked = RTNPolicy(net, make_config("smoke", variant="none", own_cell_mark=True), device="cpu",
                       precision="fp32").q_values(obs)[2]
    # the spec's reading gives both UAVs (same map, same energy) the same Q-values; the mark tells them apart
    assert torch.equal(plain[0], plain[1]) and not torch.equal(marked[0], marked[1])
    pol = RTNPolicy(QNetwork("centering").eval(), make_config("smoke", variant="centering", own_cell_mark=True),
                    device="cpu", precision="fp32")
    assert pol.describe()["shared_conv"] == "off: own_cell_mark gives every UAV its own map"


def test_the_trainer_stores_marked_views(tmp_path):
    t = Trainer(make_config("smoke", variant="none", own_cell_mark=True, buffer_size=400), tmp_path / "r",
                progress=False)
    t.collect_step(random_actions=True)
    n = len(t.buffer)
    uav = t.buffer.binary[0][:n, UAV_CHANNEL]  # [n, 32, 32]: every stored view has one own cell
    assert n > 0 and ((uav == OWN_MARK).sum((1, 2)) == 1).all() and (uav <= OWN_MARK).all()


def test_a_continuation_keeps_the_reading(tmp_path):
    with pytest.raises(ValueError, match="own_cell_mark"):
        from agents.run import continue_from_policy
        continue_from_policy("results/checkpoints/table2/global_local+centering", tmp_path / "c",
                             overrides={"own_cell_mark": True})
    assert continued_config("results/checkpoints/table2/global_local+centering", make_config("cpu")).own_cell_mark is False
