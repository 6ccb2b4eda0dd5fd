"""Determinism and batching: VectorEnv streams, batch == one by one, auto-reset, Finished metrics."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from benchmark.env import VectorEnv, WorldConfig, episode_metrics, observe, reset, sample_episodes, step
from benchmark.env.state import concat_states
from conftest import acts, assert_results_equal, assert_states_equal, scenario

SHORT = WorldConfig(energy_range=(20, 30))   # episodes end within 30 steps whatever the actions


def random_actions(rng, e):
    return rng.choice(6, size=(e, 6), p=[0.1, 0.22, 0.22, 0.22, 0.22, 0.02])


def assert_metrics_equal(a: dict, b: dict, where=""):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=f"{where} metric {k}")


def rollout(env: VectorEnv, actions):
    """[(state copy, result, finished)] of stepping `env` through `actions` after a reset."""
    out = [(copy.deepcopy(env.reset()), None, None)]
    for a in actions:
        st, res, fin = env.step(a)
        out.append((copy.deepcopy(st), res, fin))
    return out


# ----------------------------------------------------------------------------------------------
# Determinism
# ----------------------------------------------------------------------------------------------

def test_same_seed_same_actions_same_trajectory_other_seed_differs():
    rng = np.random.default_rng(0)
    actions = [random_actions(rng, 4) for _ in range(70)]
    a = rollout(VectorEnv(4, SHORT, seed=1), actions)
    b = rollout(VectorEnv(4, SHORT, seed=1), actions)
    finished = 0
    for k, ((sa, ra, fa), (sb, rb, fb)) in enumerate(zip(a, b)):
        assert_states_equal(sa, sb, f"step {k}")
        if ra is not None:
            assert_results_equal(ra, rb, f"step {k}")
            assert (fa is None) == (fb is None)
            if fa is not None:
                finished += len(fa.envs)
                np.testing.assert_array_equal(fa.envs, fb.envs)
                np.testing.assert_array_equal(fa.episode_ids, fb.episode_ids)
                assert_metrics_equal(fa.metrics, fb.metrics)
    assert finished >= 8                                   # auto-resets happened
    c = rollout(VectorEnv(4, SHORT, seed=2), actions)
    assert not np.array_equal(a[0][0].obstacles, c[0][0].obstacles)
    assert any(not np.array_equal(ra.reward, rc.reward) for (_, ra, _), (_, rc, _) in zip(a[1:], c[1:]))


def test_reset_restarts_the_stream():
    env = VectorEnv(3, SHORT, seed=5)
    first = copy.deepcopy(env.reset())
    rng = np.random.default_rng(1)
    for _ in range(40):
        env.step(random_actions(rng, 3))
    assert_states_equal(env.reset(), first)


# ----------------------------------------------------------------------------------------------
# A batch equals its environments run alone
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("num_envs,steps,cfg,kwargs", [
    (5, 90, SHORT, dict()),
    (12, 65, SHORT, dict(difficulty=(2, 2), num_uavs=4)),    # look-ahead refilled in groups; bit-BFS at reset
    # one UAV with b0 in [1, 40]: some envs finish again before the look-ahead is refilled
    (16, 60, WorldConfig(energy_range=(1, 40)), dict(num_uavs=1)),
])
def test_batch_equals_single_envs_across_auto_resets(num_envs, steps, cfg, kwargs):
    rng = np.random.default_rng(num_envs)
    actions = [random_actions(rng, num_envs) for _ in range(steps)]
    batch = rollout(VectorEnv(num_envs, cfg, seed=3, **kwargs), actions)
    resets = 0
    for e in range(num_envs):
        single = rollout(VectorEnv(1, cfg, seed=3, first_episode=e, stride=num_envs, **kwargs),
                         [a[e:e + 1] for a in actions])
        for k, ((sb, rb, fb), (ss, rs, fs)) in enumerate(zip(batch, single)):
            assert_states_equal(sb.take([e]), ss, f"env {e} step {k}")
            if rb is None:
                continue
            for name in ("reward", "proposed", "applied", "replaced", "was_active", "landed", "crashed",
                         "newly_explored", "done"):
                np.testing.assert_array_equal(getattr(rb, name)[e:e + 1], getattr(rs, name), err_msg=name)
            for t in rb.terms:
                np.testing.assert_array_equal(rb.terms[t][e:e + 1], rs.terms[t])
            in_batch = fb is not None and e in fb.envs
            assert in_batch == (fs is not None), f"env {e} step {k}"
            if in_batch:
                resets += 1
                j = int(np.flatnonzero(fb.envs == e)[0])
                assert fb.episode_ids[j] == fs.episode_ids[0]
                assert_metrics_equal({n: v[j:j + 1] for n, v in fb.metrics.items()}, fs.metrics, f"env {e}")
                assert_states_equal(fb.state.take([j]), fs.state)
    assert resets >= 2 * num_envs


def test_episode_ids_follow_first_episode_plus_k_stride_and_reset_is_fresh():
    env = VectorEnv(3, SHORT, seed=8, first_episode=100, stride=7)
    st = env.reset()
    assert st.episode_id.tolist() == [100, 101, 102]
    rng = np.random.default_rng(2)
    seen = {e: [100 + e] for e in range(3)}
    for _ in range(80):
        prev = env.state
        st, res, fin = env.step(a := random_actions(rng, 3))
        if fin is None:
            continue
        # the finished episodes' final states are what core.step gives on the previous state
        expected, _ = step(prev, a, SHORT)
        assert_states_equal(fin.state, expected.take(fin.envs))
        assert_metrics_equal(fin.metrics, episode_metrics(expected.take(fin.envs)))
        assert res.done[fin.envs].all() and not np.delete(res.done, fin.envs).any()
        for e in fin.envs:
            new_id = int(st.episode_id[e])
            assert new_id == seen[e][-1] + 7
            seen[e].append(new_id)
            # the env now holds its next episode, freshly reset (auto-reset rule of vector.py)
            assert_states_equal(st.take([e]), reset(sample_episodes(8, [new_id], SHORT), SHORT))
            assert st.t[e] == 0 and st.active[e].any()
    assert all(len(v) >= 3 for v in seen.values())


def test_finished_metrics_are_episode_metrics_of_final_state():
    env = VectorEnv(6, SHORT, seed=4)
    env.reset()
    rng = np.random.default_rng(3)
    count = 0
    for _ in range(60):
        _, res, fin = env.step(random_actions(rng, 6))
        if fin is None:
            continue
        count += len(fin.envs)
        m = episode_metrics(fin.state)
        assert_metrics_equal(fin.metrics, m)
        np.testing.assert_array_equal(fin.episode_ids, fin.state.episode_id)
        assert fin.state.done.all()
        # consistency of the metrics themselves
        launched = fin.state.present.sum(axis=1)
        assert (m["returned"] + m["crashed"] == launched).all()
        assert ((m["exploration_rate"] > 0) & (m["exploration_rate"] <= 1)).all()
        assert (m["steps"] <= fin.state.initial_energy.max(axis=1)).all()
        for j in range(len(fin.envs)):
            assert math.isnan(m["energy_left_at_landing"][j]) == (m["returned"][j] == 0)
    assert count >= 6


def test_returned_states_are_never_modified_later():
    env = VectorEnv(4, SHORT, seed=6)
    held = [env.reset()]
    copies = [copy.deepcopy(held[0])]
    rng = np.random.default_rng(4)
    for _ in range(70):
        st, _, _ = env.step(random_actions(rng, 4))
        held.append(st)
        copies.append(copy.deepcopy(st))
    for k, (h, c) in enumerate(zip(held, copies)):
        assert_states_equal(h, c, f"state {k}")


def test_no_auto_reset_keeps_finished_envs_frozen():
    env = VectorEnv(2, SHORT, seed=0, auto_reset=False)
    st = env.reset()
    ids = st.episode_id.copy()
    for _ in range(31):
        st, res, fin = env.step(np.zeros((2, 6), int))   # everybody hovers: all run dry at b0 <= 30
    assert st.done.all() and res.done.all()
    assert (st.episode_id == ids).all()
    assert (st.t == st.initial_energy.max(axis=1)).all()
    with pytest.raises(RuntimeError):
        VectorEnv(1, SHORT).step(np.zeros((1, 6), int))
    with pytest.raises(ValueError, match="num_envs"):
        VectorEnv(0, SHORT)


# ----------------------------------------------------------------------------------------------
# core.step: batch == each environment alone
# ----------------------------------------------------------------------------------------------

TINY = [
    # three UAVs into (1,1); lowest index wins
    ([". 2 . . .", "3 . 1 . .", ". . . . .", ". . . . .", ". . . . 0"], [0, 3, 2, 1]),
    # swap
    (["0 1 . . .", ". . . . .", ". . . . .", ". . . . .", ". . . . ."], [1, 3]),
    # chain
    (["0 1 2 . .", ". . . . .", ". . . . .", ". . . . .", ". . . . ."], [1, 1, 1]),
    # obstacle and map edge
    (["0 # . . .", "1 . . . .", ". . . . .", ". . . . .", ". . . . ."], [1, 3, 0]),
]


def test_core_step_on_tiny_batch_equals_each_env_alone():
    cfg = WorldConfig(size=5)
    scs = [scenario(p, energies=6) for p, _ in TINY]
    batch = reset(scs, cfg)
    singles = [reset([sc], cfg) for sc in scs]
    assert_states_equal(batch, concat_states(singles))
    rng = np.random.default_rng(9)
    first = acts(*[a for _, a in TINY])
    for k in range(8):
        a = first if k == 0 else rng.integers(0, 6, size=(len(TINY), 6))
        batch, rb = step(batch, a, cfg)
        for e in range(len(TINY)):
            singles[e], rs = step(singles[e], a[e:e + 1], cfg)
            assert_states_equal(batch.take([e]), singles[e], f"env {e} step {k}")
            np.testing.assert_array_equal(rb.reward[e:e + 1], rs.reward)
            np.testing.assert_array_equal(rb.applied[e:e + 1], rs.applied)
            np.testing.assert_array_equal(rb.replaced[e:e + 1], rs.replaced)
        if k == 0:   # the conflict rules acted per env as in test_env_rules
            assert rb.replaced[0].tolist()[:4] == [False, False, True, True]
            assert rb.replaced[1].tolist()[:2] == [True, True]
            assert rb.replaced[2].tolist()[:3] == [True, True, False]
            assert rb.replaced[3].tolist()[:3] == [True, True, False]


def test_core_step_on_generated_batch_equals_each_env_alone():
    cfg = SHORT
    eps = sample_episodes(11, range(9), cfg, difficulty=(2, 1))
    batch = reset(eps, cfg)
    singles = [reset(sample_episodes(11, [i], cfg, difficulty=(2, 1)), cfg) for i in range(9)]
    assert_states_equal(batch, concat_states(singles))
    rng = np.random.default_rng(10)
    while not batch.done.all():
        a = random_actions(rng, 9)
        batch, rb = step(batch, a, cfg)
        for e in range(9):
            singles[e], rs = step(singles[e], a[e:e + 1], cfg)
            assert_states_equal(batch.take([e]), singles[e], f"env {e}")
            for name in ("reward", "applied", "replaced", "landed", "crashed", "newly_explored", "done"):
                np.testing.assert_array_equal(getattr(rb, name)[e:e + 1], getattr(rs, name), err_msg=name)
    assert_metrics_equal(episode_metrics(batch), episode_metrics(concat_states(singles)))


def test_observe_and_metrics_on_batch_equal_each_env_alone():
    cfg = SHORT
    batch = reset(sample_episodes(12, range(5), cfg), cfg)
    rng = np.random.default_rng(11)
    for _ in range(12):
        batch, _ = step(batch, random_actions(rng, 5), cfg)
    obs = observe(batch, cfg)
    m = episode_metrics(batch)
    for e in range(5):
        one = batch.take([e])
        o = observe(one, cfg)
        np.testing.assert_array_equal(obs.maps[e:e + 1], o.maps)
        np.testing.assert_array_equal(obs.energy[e:e + 1], o.energy)
        assert_metrics_equal({k: v[e:e + 1] for k, v in m.items()}, episode_metrics(one))
    # the channels of different envs really differ (the batch is not one env repeated)
    assert not np.array_equal(obs.maps[0], obs.maps[1])


def test_no_auto_reset_reports_each_finished_episode_once():
    env = VectorEnv(2, WorldConfig(energy_range=(5, 30)), seed=0, num_uavs=1, auto_reset=False)
    env.reset()
    reported = []
    for _ in range(31):
        _, _, fin = env.step(np.zeros((2, 6), int))
        if fin is not None:
            reported += fin.episode_ids.tolist()
    assert sorted(reported) == [0, 1]


def test_vector_env_state_dict_continues_the_streams_exactly():
    """A VectorEnv restored from another's state_dict steps exactly like the original."""
    config = WorldConfig(energy_range=(5, 12))
    rng = np.random.default_rng(3)
    a = VectorEnv(4, config, seed=9)
    a.reset()
    for _ in range(20):
        a.step(rng.integers(0, 6, size=(4, 6)))
    b = VectorEnv(4, config, seed=9)
    b.load_state_dict(a.state_dict())
    for _ in range(40):
        act = rng.integers(0, 6, size=(4, 6))
        sa, ra, _ = a.step(act)
        sb, rb, _ = b.step(act)
        assert_states_equal(sa, sb)
        np.testing.assert_array_equal(ra.reward, rb.reward)
    with pytest.raises(ValueError, match="environments"):
        VectorEnv(3, config, seed=9).load_state_dict(a.state_dict())
