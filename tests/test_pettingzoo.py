"""benchmark.env.pettingzoo_env: PettingZoo API and seed tests, equality with the core, infos, bad input."""
from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from benchmark.env import (Action, EnvState, Scenario, WorldConfig, observe, parallel_env, reset, sample_scenario,
                           step, world_preset)
from benchmark.env.pettingzoo_env import UAVExplorationEnv
from benchmark.env.render import PALETTE

M = 8
SMALL = WorldConfig(size=M)


def tiny_scenario(energies=(5, 7)) -> Scenario:
    """8x8: landing zone x 0..2, y 0..1; obstacle at (3, 0) right of UAV 0's start (2, 0); UAV 1 at (0, 0)."""
    obstacles = np.zeros((M, M), dtype=bool)
    obstacles[0, 3] = True
    obstacles[4, 5:8] = True
    landing = np.zeros((M, M), dtype=bool)
    landing[0:2, 0:3] = True
    return Scenario(obstacles, landing, starts=((2, 0), (0, 0)), energies=energies)


def tiny_env(**kwargs) -> UAVExplorationEnv:
    return parallel_env(scenario=tiny_scenario(), config=SMALL, **kwargs)


# ------------------------------------------------------------------------------------ PettingZoo tests
@pytest.mark.parametrize("num_uavs", [1, 3, 6])
def test_parallel_api(num_uavs):
    parallel_api_test(parallel_env(num_uavs=num_uavs, seed=num_uavs), num_cycles=200)


def test_parallel_api_scenario():
    parallel_api_test(parallel_env(scenario=tiny_scenario((30, 40)), config=SMALL), num_cycles=100)


@pytest.mark.parametrize("num_uavs", [1, 2, 6])
def test_parallel_seed(num_uavs):
    parallel_seed_test(lambda: parallel_env(num_uavs=num_uavs, seed=7, difficulty=(2, 2)), num_cycles=100)


def test_parallel_seed_scenario():
    parallel_seed_test(lambda: parallel_env(scenario=tiny_scenario((30, 40)), config=SMALL), num_cycles=100)


def test_metadata_agents_and_spaces():
    env = parallel_env(num_uavs=3)
    assert env.metadata == {"name": "uav_exploration_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}
    assert env.possible_agents == ["uav_0", "uav_1", "uav_2"]
    obs, infos = env.reset(seed=1)
    assert env.agents == env.possible_agents and set(obs) == set(infos) == set(env.agents)
    space = env.observation_space("uav_1")
    assert space is env.observation_space("uav_1") and env.action_space("uav_1") is env.action_space("uav_1")
    assert space["map"].shape == (6, 32, 32) and space["map"].dtype == np.float32
    assert float(space["map"].high.max()) == 1.0 and float(space["energy"].high[0]) == 1.0
    assert space["position"].dtype == np.int64 and int(space["position"].high.max()) == 31
    assert env.action_space("uav_0").n == 6
    for agent in env.agents:
        assert space.contains(obs[agent])
    assert obs["uav_1"]["energy"][0] == pytest.approx(env.scenario.energies[1] / 450)
    assert tuple(obs["uav_2"]["position"]) == env.scenario.starts[2] == infos["uav_2"]["position"]
    assert isinstance(env.state_batch, EnvState) and env.state_batch.num_envs == 1
    with pytest.raises(NotImplementedError):
        env.state()
    with pytest.raises(ValueError, match="agent"):
        env.action_space("uav_3")


# ------------------------------------------------------------------------------------ same as the core
def test_wrapper_matches_core_on_scenario():
    sc = tiny_scenario((40, 60))
    env = parallel_env(scenario=sc, config=SMALL)
    obs, _ = env.reset(seed=0)
    state = reset([sc], SMALL)
    rng = np.random.default_rng(5)
    steps = 0
    while env.agents:
        acts = rng.integers(0, 5, size=2)                      # no LAND: play until both run dry
        actions = {agent: int(acts[int(agent[-1])]) for agent in env.agents}
        live = list(env.agents)
        obs, rew, term, trunc, infos = env.step(actions)
        core_actions = np.zeros((1, 6), dtype=np.int64)
        for agent, a in actions.items():
            core_actions[0, int(agent[-1])] = a
        state, res = step(state, core_actions, SMALL)
        core_obs = observe(state, SMALL)
        assert set(rew) == set(term) == set(obs) == set(live)
        for agent in live:
            i = int(agent[-1])
            assert rew[agent] == res.reward[0, i]
            assert tuple(obs[agent]["position"]) == tuple(state.position[0, i]) == infos[agent]["position"]
            assert np.array_equal(obs[agent]["map"], core_obs.maps[0])
            assert term[agent] == bool(res.landed[0, i] or res.crashed[0, i]) and not trunc[agent]
        steps += 1
    assert res.done[0] and steps == 60 and np.array_equal(env.state_batch.explored, state.explored)


def test_scripted_episode_infos_and_metrics():
    env = tiny_env()
    env.reset()
    # UAV 0 tries +x into the obstacle (replaced by hover); UAV 1 lands at once.
    obs, rew, term, trunc, infos = env.step({"uav_0": int(Action.PLUS_X), "uav_1": int(Action.LAND)})
    i0, i1 = infos["uav_0"], infos["uav_1"]
    assert (i0["proposed_action"], i0["applied_action"], i0["replaced"]) == (1, 0, True)
    assert i0["reward_terms"]["safety"] == -1.0 and i0["reward_terms"]["energy"] == -0.2
    assert i0["position"] == (2, 0) and i0["energy"] == 4 and i0["active"] and not i0["returned"]
    assert term == {"uav_0": False, "uav_1": True} and i1["returned"] and not i1["active"]
    assert i1["applied_action"] == int(Action.LAND) and obs["uav_1"]["energy"][0] == 0.0
    assert env.agents == ["uav_0"] and "episode_metrics" not in i0
    for agent in ("uav_0", "uav_1"):
        terms = infos[agent]["reward_terms"]
        assert set(terms) == {"explore", "safety", "landing_failure", "energy"}
        assert all(type(v) is float for v in terms.values())
        assert sum(terms.values()) == pytest.approx(rew[agent], abs=1e-12)
    with pytest.raises(ValueError, match="missing"):
        env.step({})
    # UAV 0 flies +y three times to (2, 3), two cells from the zone, and runs dry on the 5th step.
    for _ in range(3):
        obs, rew, term, trunc, infos = env.step({"uav_0": int(Action.PLUS_Y), "uav_1": 0})  # dead agent ignored
        assert set(infos) == {"uav_0"}
    obs, rew, term, trunc, infos = env.step({"uav_0": int(Action.HOVER)})
    info = infos["uav_0"]
    assert term == {"uav_0": True} and info["crashed"] and info["position"] == (2, 3) and env.agents == []
    assert info["reward_terms"]["landing_failure"] == pytest.approx(-0.4)
    assert sum(info["reward_terms"].values()) == pytest.approx(rew["uav_0"], abs=1e-12)
    metrics = info["episode_metrics"]
    assert {k: metrics[k] for k in ("returned", "launched", "crashed", "steps", "safety_interventions")} == \
        {"returned": 1, "launched": 2, "crashed": 1, "steps": 5, "safety_interventions": 1}
    assert all(type(metrics[k]) is int for k in ("returned", "launched", "crashed", "steps"))
    assert metrics["energy_left_at_landing"] == 6.0 and metrics["penalty_paid"] == pytest.approx(-0.4)
    assert type(metrics["exploration_rate"]) is float and 0 < metrics["exploration_rate"] < 1
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_metrics_undefined_is_none():
    env = parallel_env(scenario=tiny_scenario((1, 1)), config=SMALL)
    env.reset()
    _, _, term, _, infos = env.step({"uav_0": 0, "uav_1": 0})         # both run dry at once
    assert all(term.values()) and infos["uav_1"]["episode_metrics"]["energy_left_at_landing"] is None
    assert infos["uav_0"]["episode_metrics"] == infos["uav_1"]["episode_metrics"]


# ------------------------------------------------------------------------------------ seeding and stream
def test_reset_seed_and_stream():
    env = parallel_env(num_uavs=2, seed=3, difficulty=(1, 2))
    cfg = world_preset("paper")
    first, _ = env.reset(seed=11)
    again, _ = env.reset(seed=11)
    assert np.array_equal(first["uav_0"]["map"], again["uav_0"]["map"])
    assert np.array_equal(env.scenario.obstacles, sample_scenario(11, 0, cfg, (1, 2), 2).obstacles)
    env.reset()                                                          # next episode of stream 11
    nxt = sample_scenario(11, 1, cfg, (1, 2), 2)
    assert np.array_equal(env.scenario.obstacles, nxt.obstacles) and env.scenario.starts == nxt.starts
    assert (env.base_seed, env.episode_index) == (11, 1)
    other, _ = env.reset(seed=12)
    assert not np.array_equal(first["uav_0"]["map"], other["uav_0"]["map"])
    fresh = parallel_env(num_uavs=2, seed=3, difficulty=(1, 2))
    fresh.reset()                                                        # constructor seed, episode 0
    assert fresh.scenario.energies == sample_scenario(3, 0, cfg, (1, 2), 2).energies


def test_scenario_every_reset_and_penalty_world():
    env = tiny_env(penalty="constant")
    assert env.possible_agents == ["uav_0", "uav_1"] and env.config.reward.penalty == "constant"
    env.reset(seed=4)
    env.reset()
    assert env.scenario is env.fixed_scenario
    assert parallel_env(world="tight").config.energy_range == (150, 200)
    assert parallel_env(config=SMALL.with_penalty("manhattan")).config.reward.penalty == "manhattan"


def test_render():
    env = tiny_env(render_mode="rgb_array")
    env.reset()
    img = env.render()
    assert img.shape == (M * 8, M * 8, 3) and img.dtype == np.uint8
    assert tuple(int(v) for v in img[4, 2 * 8 + 4]) == PALETTE["uav"][0]     # UAV 0 at (2, 0)
    assert tuple(int(v) for v in img[8 + 4, 8 + 4]) == PALETTE["landing_zone"]
    quiet = tiny_env()
    quiet.reset()
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None


def test_energy_space_grows_past_the_normaliser():
    env = parallel_env(scenario=tiny_scenario((900, 5)), config=SMALL)   # 900 > energy_scale 450
    obs, _ = env.reset()
    space = env.observation_space("uav_0")
    assert float(space["energy"].high[0]) == 2.0 and float(space["map"].high[5].max()) == 2.0
    assert float(space["map"].high[:5].max()) == 1.0
    assert space.contains(obs["uav_0"]) and obs["uav_0"]["energy"][0] == pytest.approx(2.0)


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kwargs, name", [
    ({"num_uavs": 0}, "num_uavs"), ({"num_uavs": 7}, "num_uavs"), ({"num_uavs": 2.0}, "num_uavs"),
    ({"penalty": "quadratic"}, "penalty"), ({"difficulty": (3, 1)}, "difficulty"), ({"world": "moon"}, "world"),
    ({"render_mode": "human"}, "render_mode"), ({"seed": -1}, "seed"), ({"config": {"size": 8}}, "config"),
    ({"scenario": "map"}, "scenario"),
])
def test_bad_constructor_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        parallel_env(**kwargs)


def test_bad_scenario_arguments():
    with pytest.raises(ValueError, match="num_uavs"):
        tiny_env(num_uavs=3)
    with pytest.raises(ValueError, match="size"):
        parallel_env(scenario=tiny_scenario())                           # 8x8 map in the 32x32 world
    assert tiny_env(num_uavs=2).num_uavs == 2


@pytest.mark.parametrize("action", [6, -1, 1.5, "1", True, None])
def test_bad_actions(action):
    env = tiny_env()
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"uav_0": 0, "uav_1": 0})
    env.reset()
    with pytest.raises(ValueError, match="uav_1"):
        env.step({"uav_0": 0, "uav_1": action})
    with pytest.raises(ValueError, match="uav_7"):
        env.step({"uav_0": 0, "uav_1": 0, "uav_7": 0})
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-3)
    env.step({"uav_0": np.int64(2), "uav_1": np.array(1)})             # numpy integers are fine
