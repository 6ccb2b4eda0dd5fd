"""The landing probe (`python -m benchmark diagnose`): hand-made Q functions with a known answer."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.diagnose import landing_probe
from agents.policy import LAND
from benchmark.env.config import world_preset
from suite.diagnose_cli import main_diagnose


class LandsAtHome:
    """Q = 0 for every move; Q(land) = +1 on a landing cell, -3 elsewhere. Acts: hover (action 0)."""

    def __init__(self):
        self.queried = []

    def q_values(self, obs):
        envs, uavs = np.nonzero(obs.active)
        x, y = obs.position[envs, uavs, 0], obs.position[envs, uavs, 1]
        home = obs.maps[envs, 2, y, x] > 0  # channel 2: landing zone
        q = torch.zeros((len(envs), 6))
        q[:, LAND] = torch.from_numpy(np.where(home, 1.0, -3.0)).float()
        self.queried.append(home.copy())
        return envs, uavs, q

    def act(self, state, obs):
        return np.zeros(obs.active.shape, dtype=np.int64)


def test_probe_puts_uav_0_on_a_landing_cell_and_reads_the_gap():
    config = world_preset("paper")
    pol = LandsAtHome()
    rows = landing_probe(pol, config, episodes=3, uavs=2, times=(0, 5))
    assert [r["t"] for r in rows] == [0, 5]
    for r in rows:
        assert r["probed"] == 3
        assert r["land_gap"] == pytest.approx(1.0) and r["best_other"] == pytest.approx(0.0)
    # both UAVs were queried; UAV 0 (first row of each env) was on a landing cell
    assert all(q.any() for q in pol.queried)


def test_probe_skips_landed_uavs_and_rejects_bad_times():
    config = world_preset("paper")

    class Lands(LandsAtHome):
        def act(self, state, obs):
            a = np.zeros(obs.active.shape, dtype=np.int64)
            a[:, 0] = LAND  # UAV 0 starts in the landing zone: it lands at once
            return a

    rows = landing_probe(Lands(), config, episodes=2, uavs=2, times=(0, 3))
    assert rows[0]["probed"] == 2 and rows[1]["probed"] == 0 and np.isnan(rows[1]["land_gap"])
    with pytest.raises(ValueError, match="times"):
        landing_probe(Lands(), config, episodes=1, times=(-1,))


def test_cli_bad_input(capsys, tmp_path):
    assert main_diagnose([str(tmp_path / "missing.pt")]) == 2
    assert "error" in capsys.readouterr().err
    assert main_diagnose(["x.pt", "--uavs", "7"]) == 2
    assert "--uavs" in capsys.readouterr().err
