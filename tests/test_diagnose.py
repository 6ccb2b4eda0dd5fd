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


class OscillatesInTheLandingZone:
    """UAV 0 flies back and forth inside the landing zone: Q(+x) = 1.0 where the cell at +x is a landing
    cell, else 0.95, and Q(-x) the other of the two (its gap: 0.05 everywhere); UAV 1 lands at once
    (Q(land) = 2, every other action 0: gap 2)."""

    name, config = "oscillates", {"action_mask": False}

    def begin(self, state, envs):
        pass

    def q_values(self, obs):
        envs, uavs = np.nonzero(obs.active)
        x, y = obs.position[envs, uavs, 0], obs.position[envs, uavs, 1]
        m = obs.maps.shape[-1]
        right_is_home = obs.maps[envs, 2, y, np.minimum(x + 1, m - 1)] > 0
        q = torch.zeros((len(envs), 6))
        q[:, 1] = torch.from_numpy(np.where(right_is_home, 1.0, 0.95)).float()   # +x
        q[:, 3] = torch.from_numpy(np.where(right_is_home, 0.95, 1.0)).float()   # -x
        q[:, LAND] = -5.0
        one = torch.from_numpy(uavs == 1)
        q[one] = 0.0
        q[one, LAND] = 2.0
        return envs, uavs, q


def test_action_gaps_label_the_steps_of_a_final_loop():
    from agents.diagnose import GAP_LABELS, action_gaps, gap_table

    gaps = action_gaps(OscillatesInTheLandingZone(), world_preset("paper"), uavs=(2,), episodes=2, seed=0)
    looping, landing = gaps[gaps["uav"] == 0], gaps[gaps["uav"] == 1]
    assert len(landing) == 2 and (landing["label"] == GAP_LABELS[2]).all()
    assert np.allclose(landing["gap"], 2.0)
    assert len(looping) >= 2 * 400 and (looping["label"] == GAP_LABELS[0]).all()  # it loops until it runs dry
    assert np.allclose(looping["gap"], 0.05, atol=1e-6)
    table = gap_table(gaps).set_index("steps")
    assert table.loc[GAP_LABELS[0], "UAV-steps"] == len(looping) and table.loc[GAP_LABELS[1], "UAV-steps"] == 0
    assert table.loc[GAP_LABELS[0], "median gap"] == pytest.approx(0.05, abs=1e-6)
    assert table.loc[GAP_LABELS[0], "% below 0.1"] == 100.0 and table.loc[GAP_LABELS[2], "% below 0.1"] == 0.0


def test_gaps_command_writes_its_table_and_keeps_it(tmp_path, capsys):
    from pathlib import Path

    from suite.diagnose_cli import main_diagnose as main

    from agents.diagnose import _GreedyGaps
    from agents.policy import RTNPolicy
    from benchmark.env import VectorEnv, observe

    agent = Path(__file__).resolve().parents[1] / "results/checkpoints/table2/global_local+centering/agent.pt"
    policy = RTNPolicy.from_checkpoint(agent, device="cpu")
    env = VectorEnv(num_envs=4, config=world_preset("paper"), seed=5)
    state = env.reset()
    for _ in range(20):  # the probe acts as the greedy policy does
        obs = observe(state, env.config)
        actions = policy.act(state, obs)
        assert np.array_equal(_GreedyGaps(policy).act(state, obs), actions)
        state, _, _ = env.step(actions)
    args = ["gaps", "--checkpoint", str(agent), "--uavs", "2", "--episodes", "1", "--out", str(tmp_path)]
    assert main(args) == 0
    assert (tmp_path / "gaps.csv").is_file() and "in the final loop" in (tmp_path / "gaps.md").read_text()
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2 and "--force" in capsys.readouterr().err
