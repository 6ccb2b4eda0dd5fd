"""agents.replay: packed storage round trip, next-state links, sampling, memory budget, state_dict."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.policy import pack_active, world_energy_scale
from agents.processing import VARIANTS, PackedView, process
from agents.replay import ReplayBuffer, bytes_per_transition
from benchmark.env import VectorEnv, observe, world_preset


def _collect(variant, steps, capacity, num_envs=3, seed=0, keep=False, world=None, priority_exponent=0.0,
             max_priority=1.0):
    """Random-action transitions into a buffer; optionally keep each slot's raw observation."""
    world = world or world_preset("tight")
    env = VectorEnv(num_envs, world, seed=seed)
    env.reset()
    scale = world_energy_scale(world)  # the divisor of energies in observations (450)
    buf = ReplayBuffer(capacity, variant, num_envs, world.max_uavs, seed=seed, energy_scale=scale,
                       priority_exponent=priority_exponent)
    buf.max_priority = max_priority
    rng = np.random.default_rng(seed)
    raw = {}
    for _ in range(steps):
        obs = observe(env.state, world)
        envs, uavs, packed, energy = pack_active(obs, variant, energy_scale=scale)
        actions = rng.integers(0, 6, size=len(envs))
        full = np.zeros((num_envs, world.max_uavs), dtype=np.int64)
        full[envs, uavs] = actions
        _, res, _ = env.step(full)
        done = (res.landed | res.crashed)[envs, uavs]
        slots = buf.add(envs, uavs, packed, energy, actions, res.reward[envs, uavs], done)
        if keep:
            for j, s in enumerate(slots):
                raw[int(s)] = (obs.maps[envs[j]].copy(), obs.position[envs[j], uavs[j]].copy(),
                               float(obs.energy[envs[j], uavs[j]]), int(actions[j]),
                               float(res.reward[envs[j], uavs[j]]), bool(done[j]), (int(envs[j]), int(uavs[j])))
    return buf, raw


@pytest.mark.parametrize("variant", VARIANTS)
def test_round_trip_float_views_equal_process_of_the_stored_observation(variant):
    buf, raw = _collect(variant, steps=60, capacity=2000, keep=True)
    slots = np.array(sorted(raw))
    rng = np.random.default_rng(1)
    pick = rng.choice(slots, size=40, replace=False)
    b = buf.gather(pick)
    views = buf.float_views(b.views)
    maps = torch.from_numpy(np.stack([raw[int(s)][0] for s in pick]))
    pos = torch.from_numpy(np.stack([raw[int(s)][1] for s in pick]))
    expect = process(maps, pos, variant)
    assert len(views) == len(expect)
    for got, exp in zip(views, expect):
        assert got.shape == exp.shape and torch.allclose(got, exp, atol=1e-6, rtol=0)
    assert torch.equal(b.energy, torch.tensor([raw[int(s)][2] for s in pick], dtype=torch.float32))
    assert torch.equal(b.action, torch.tensor([raw[int(s)][3] for s in pick]))
    assert torch.equal(b.reward, torch.tensor([raw[int(s)][4] for s in pick], dtype=torch.float32))
    assert torch.equal(b.done, torch.tensor([raw[int(s)][5] for s in pick]))


def test_next_state_link_is_the_same_uavs_next_observation():
    variant = "global_local+centering"
    buf, raw = _collect(variant, steps=250, capacity=5000, keep=True)
    nxt = buf.next.numpy()
    complete = [s for s in raw if nxt[s] >= 0]
    pending = [s for s in raw if nxt[s] < 0]
    assert pending and all(not raw[s][5] for s in pending)  # the last step's non-done transitions
    checked_done = checked_link = 0
    for s in complete:
        if raw[s][5]:
            assert nxt[s] == s
            checked_done += 1
        else:
            n = int(nxt[s])
            assert n > s and raw[n][6] == raw[s][6]  # newer slot, same (env, uav)
            e_s = raw[s][2]
            assert abs(e_s - raw[n][2] - 1 / buf.energy_scale) < 1e-6  # one unit of energy later
            checked_link += 1
    assert checked_done > 0 and checked_link > 100
    # s' of a sampled batch is process() of the next observation
    b = buf.sample(64)
    nv = buf.float_views(b.next_views)
    for i in np.flatnonzero(~b.done.numpy())[:10]:
        n = int(b.next_index[i])
        exp = process(torch.from_numpy(raw[n][0][None]), torch.from_numpy(raw[n][1][None]), variant)
        for got, e in zip(nv, exp):
            assert torch.allclose(got[i:i + 1], e, atol=1e-6)


def test_sampling_skips_pending_and_is_reproducible():
    buf, _ = _collect("global_local+centering", steps=40, capacity=3000)
    pending = np.flatnonzero(buf.next.numpy()[: len(buf)] < 0)
    assert len(pending) > 0
    idx = np.concatenate([buf.sample_indices(128) for _ in range(50)])
    assert not np.isin(idx, pending).any()
    a = ReplayBuffer(100, "none", 1, 6, seed=5)
    b = ReplayBuffer(100, "none", 1, 6, seed=5)
    assert np.array_equal(a.rng.integers(0, 1000, 10), b.rng.integers(0, 1000, 10))


def test_wrap_around_keeps_links_valid():
    buf, _ = _collect("centering", steps=200, capacity=300)
    assert len(buf) == 300 and buf.added > 300
    nxt = buf.next.numpy()
    ok = nxt >= 0
    # every complete transition's next slot holds the same UAV one step later: energy drops by one unit
    sc = buf.scalar.numpy()
    linked = ok & ~buf.done.numpy() & (nxt != np.arange(300))
    assert linked.sum() > 100
    assert np.allclose(sc[linked] - sc[nxt[linked]], 1 / buf.energy_scale, atol=1e-6)


def test_memory_of_50k_rtn_explorer_transitions_is_under_500_mb():
    per = bytes_per_transition("global_local+centering")  # with the action mask's land_ok byte
    assert per == 5_110 + 14 + 1
    assert per * 50_000 <= 500e6
    buf = ReplayBuffer(50_000, "global_local+centering", 16, 6, store_land_ok=True)
    assert buf.nbytes == 50_000 * per == buf.bytes_per_transition * 50_000
    print(f"\nRTN-Explorer replay: {per} B/transition, {per * 50_000 / 1e6:.1f} MB for 50,000")


def test_state_dict_round_trip_restores_contents_and_sampler():
    buf, _ = _collect("global_local", steps=30, capacity=1000)
    sd = buf.state_dict()
    other = ReplayBuffer(1000, "global_local", 3, 6, seed=99, energy_scale=buf.energy_scale)
    other.load_state_dict(sd)
    assert (other.pos, other.size, other.added) == (buf.pos, buf.size, buf.added)
    assert np.array_equal(other.pending, buf.pending)
    ia, ib = buf.sample_indices(64), other.sample_indices(64)
    assert np.array_equal(ia, ib)
    x, y = buf.gather(ia), other.gather(ib)
    for (b1, e1), (b2, e2) in zip(x.next_views, y.next_views):
        assert torch.equal(b1, b2) and torch.equal(e1, e2)
    with pytest.raises(ValueError, match="does not fit"):
        ReplayBuffer(1000, "none", 3, 6).load_state_dict(sd)


def test_capacity_must_hold_two_collection_steps():
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(50, "none", 8, 6)


def test_packing_refuses_observations_of_another_energy_scale():
    """The exact integer path never rounds silently: energies of another scale are an error."""
    from benchmark.env import WorldConfig

    world = WorldConfig(energy_range=(150, 200), energy_norm=200.0)  # energies k / 200
    obs = observe(VectorEnv(2, world, seed=0).reset(), world)
    with pytest.raises(ValueError, match="not exactly representable"):
        pack_active(obs, "global_local+centering", energy_scale=450)
    pack_active(obs, "global_local+centering", energy_scale=world_energy_scale(world))


def _synthetic(n_step, gamma, rewards_done):
    """One env, one UAV slot: transitions with the given (reward, done) in order, zero views."""
    buf = ReplayBuffer(64, "none", 1, 1, map_size=8, n_step=n_step, gamma=gamma)
    (c, h, w), = buf.shapes
    view = PackedView(torch.zeros((1, c - 1, h, w), dtype=torch.uint8), torch.zeros((1, 1, h, w), dtype=torch.int16))
    for r, d in rewards_done:
        buf.add(np.array([0]), np.array([0]), [view], [0.5], [0], [r], [d])
    return buf


def test_n_step_return_is_hand_computed_and_cut_at_done_and_at_a_pending_link():
    # slots 0..3: one UAV's episode ending (done) at slot 3, then slots 4, 5 of the next; 5 is pending
    buf = _synthetic(3, 0.5, [(1.0, False), (2.0, False), (4.0, False), (-8.0, True), (16.0, False), (32.0, False)])
    b = buf.gather(np.array([0, 1, 2, 3, 4]))
    # slot 0: 1 + 0.5*2 + 0.25*4, bootstrap from slot 3's state with 0.5^3
    # slot 1: 2 + 0.5*4 + 0.25*(-8), done (the crash at slot 3)
    # slot 2: 4 + 0.5*(-8), done; slot 3: -8, done
    # slot 4: 16 only (slot 5's own link is pending), bootstrap from slot 5 with 0.5
    assert b.reward.tolist() == [3.0, 2.0, 0.0, -8.0, 16.0]
    assert b.done.tolist() == [False, True, True, True, False]
    assert b.discount.tolist() == [0.125, 0.125, 0.25, 0.5, 0.5]
    assert b.next_index.tolist()[0] == 3 and b.next_index.tolist()[4] == 5


def test_one_step_gather_has_no_discount_and_n_step_must_be_positive():
    buf = _synthetic(1, 0.5, [(1.0, False), (2.0, False), (4.0, True)])
    b = buf.gather(np.array([0, 1]))
    assert b.discount is None and b.reward.tolist() == [1.0, 2.0] and b.next_index.tolist() == [1, 2]
    with pytest.raises(ValueError, match="n_step"):
        ReplayBuffer(64, "none", 1, 1, map_size=8, n_step=0)


def test_prioritized_sampling_is_proportional_with_hand_computed_weights():
    """priority_exponent alpha: P(i) = p_i^alpha / sum p^alpha over complete slots, p = |TD error| + eps,
    new transitions at the largest p so far; weights (N P(i))^-w / max over the batch."""
    from agents.replay import PRIORITY_EPS

    buf, _ = _collect("none", steps=6, capacity=200)
    pri = ReplayBuffer(200, "none", 3, 6, seed=0, energy_scale=buf.energy_scale, priority_exponent=0.5)
    pri.load_state_dict({**buf.state_dict(), "priority": torch.ones(len(buf), dtype=torch.float64),
                         "max_priority": 1.0})
    complete = np.flatnonzero(pri.next.numpy()[: len(pri)] >= 0)
    pending = np.flatnonzero(pri.next.numpy()[: len(pri)] < 0)
    assert len(complete) > 4 and len(pending) > 0
    a, b = complete[0], complete[1]
    pri.update_priorities(np.array([a, b]), np.array([3.0 - PRIORITY_EPS, -(8.0 - PRIORITY_EPS)]))
    assert pri.priority[a] == pytest.approx(3.0 ** 0.5) and pri.priority[b] == pytest.approx(8.0 ** 0.5)
    assert pri.max_priority == pytest.approx(8.0)
    total = len(complete) - 2 + 3.0 ** 0.5 + 8.0 ** 0.5  # every other complete slot still at p = 1
    idx, w = pri.sample_prioritized(40_000, correction=0.5)
    assert not np.isin(idx, pending).any()
    freq = np.bincount(idx, minlength=len(pri)) / len(idx)
    assert freq[b] == pytest.approx(8.0 ** 0.5 / total, rel=0.05)
    assert freq[a] == pytest.approx(3.0 ** 0.5 / total, rel=0.05)
    n = len(complete)
    expect = (n * pri.priority[idx] / total) ** -0.5
    np.testing.assert_allclose(w, expect / expect.max(), rtol=1e-5)
    assert w[idx == b].max() < w[idx == a].max() < 1.0 + 1e-6  # the likeliest slot weighs least
    batch = pri.sample(16, correction=1.0)
    assert batch.weight.shape == (16,) and batch.weight.dtype == torch.float32
    assert buf.sample(16).weight is None  # uniform sampling carries no weights


def test_prioritized_state_dict_restores_priorities_and_new_slots_take_the_largest():
    buf, _ = _collect("none", steps=8, capacity=300)
    a, _ = _collect("none", steps=8, capacity=300, seed=0, priority_exponent=0.6, max_priority=4.0)
    assert np.allclose(a.priority[: len(a)], 4.0 ** 0.6) and not a.priority[len(a):].any()
    idx, _ = a.sample_prioritized(32, correction=0.4)
    a.update_priorities(idx, np.linspace(0.0, 3.0, 32))  # below the largest (4): it stays
    b = ReplayBuffer(300, "none", 3, 6, seed=7, energy_scale=buf.energy_scale, priority_exponent=0.6)
    b.load_state_dict(a.state_dict())
    assert np.array_equal(a.priority, b.priority) and a.max_priority == b.max_priority == 4.0
    ia, wa = a.sample_prioritized(64, correction=0.7)
    ib, wb = b.sample_prioritized(64, correction=0.7)
    assert np.array_equal(ia, ib) and np.array_equal(wa, wb)
    with pytest.raises(ValueError, match="no priorities"):
        b.load_state_dict(buf.state_dict())
    with pytest.raises(ValueError, match="priority_exponent"):
        ReplayBuffer(300, "none", 3, 6, priority_exponent=-1)
    assert a.bytes_per_transition == buf.bytes_per_transition + 8
