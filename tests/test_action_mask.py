"""TrainConfig.action_mask (Eq. 5: "land" only on a landing-zone cell): math, policy, buffer, trainer."""
from __future__ import annotations

import numpy as np
import torch

from agents.config import make_config
from agents.policy import RTNPolicy, landing_available, pack_active, softmax_policy, world_energy_scale
from agents.replay import ReplayBuffer, bytes_per_transition
from agents.trainer import LAND, Trainer, ddqn_target, mask_unavailable
from benchmark.env import VectorEnv, observe, world_preset


def test_mask_sets_only_unavailable_land_to_minus_inf_and_changes_the_ddqn_argmax():
    q = torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 5.0],
                      [0.0, 1.0, 0.0, 0.0, 0.0, 5.0]])
    ok = torch.tensor([True, False])
    m = mask_unavailable(q, ok)
    assert m[0, LAND] == 5.0 and m[1, LAND] == float("-inf") and torch.equal(m[:, :LAND], q[:, :LAND])
    assert torch.equal(mask_unavailable(q, None), q) and q[1, LAND] == 5.0  # input untouched
    target = torch.tensor([[0.0, 2.0, 0.0, 0.0, 0.0, -3.0]] * 2)
    y = ddqn_target(torch.zeros(2), torch.zeros(2, dtype=torch.bool), m, target, gamma=0.5)
    assert torch.allclose(y, torch.tensor([0.5 * -3.0, 0.5 * 2.0]))  # row 1: argmax falls back to action 1
    p = softmax_policy(m, 0.1)
    assert p[1, LAND] == 0 and torch.isclose(p[1].sum(), torch.tensor(1.0, dtype=p.dtype))


def test_landing_available_reads_the_landing_channel_at_the_uav_cell():
    world = world_preset("tight")
    env = VectorEnv(2, world, seed=0)
    state = env.reset()
    obs = observe(state, world)
    envs, uavs = np.nonzero(obs.active)
    got = landing_available(obs, envs, uavs)
    x, y = state.position[envs, uavs, 0], state.position[envs, uavs, 1]
    assert got.all() and np.array_equal(got, state.landing[envs, y, x])  # every UAV starts on the zone
    moved = state.position.copy()
    moved[envs, uavs] = 0  # every UAV on cell (0, 0): compare with the true landing map there
    from dataclasses import replace
    obs2 = observe(replace(state, position=moved), world)
    assert np.array_equal(landing_available(obs2, envs, uavs), state.landing[envs, 0, 0])


def test_buffer_stores_land_ok_and_returns_it_for_s_prime_and_round_trips():
    world = world_preset("tight")
    env = VectorEnv(2, world, seed=0)
    env.reset()
    scale = world_energy_scale(world)
    buf = ReplayBuffer(400, "global_local+centering", 2, world.max_uavs, energy_scale=scale, store_land_ok=True)
    plain = ReplayBuffer(400, "global_local+centering", 2, world.max_uavs, energy_scale=scale)
    assert buf.nbytes == plain.nbytes + 400 and plain.nbytes == 400 * bytes_per_transition("global_local+centering", land_ok=False)
    assert bytes_per_transition("global_local+centering") == 5125
    rng = np.random.default_rng(0)
    truth = {}
    for _ in range(20):
        obs = observe(env.state, world)
        envs, uavs, packed, energy = pack_active(obs, "global_local+centering", energy_scale=scale)
        ok = landing_available(obs, envs, uavs)
        a = rng.integers(0, 5, size=len(envs))
        full = np.zeros((2, world.max_uavs), dtype=np.int64)
        full[envs, uavs] = a
        _, res, _ = env.step(full)
        slots = buf.add(envs, uavs, packed, energy, a, res.reward[envs, uavs], (res.landed | res.crashed)[envs, uavs],
                        land_ok=ok)
        plain.add(envs, uavs, packed, energy, a, res.reward[envs, uavs], (res.landed | res.crashed)[envs, uavs])
        truth.update({int(s): bool(v) for s, v in zip(slots, ok)})
    idx = buf.sample_indices(64)
    b = buf.gather(idx)
    assert torch.equal(b.next_land_ok, torch.tensor([truth[int(n)] for n in b.next_index]))
    assert plain.land_ok is None and plain.gather(idx).next_land_ok is None
    other = ReplayBuffer(400, "global_local+centering", 2, world.max_uavs, energy_scale=scale, store_land_ok=True)
    other.load_state_dict(buf.state_dict())
    assert torch.equal(other.land_ok, buf.land_ok)


def test_masked_trainer_never_tries_land_off_the_zone_and_its_policy_neither(tmp_path):
    cfg = make_config("smoke", world="tight", action_mask=True, total_gradient_steps=20)
    tr = Trainer(cfg, None, progress=False)
    while len(tr.buffer) < 600:
        tr.collect_step(random_actions=True)
    for _ in range(20):
        tr.gradient_step()
    for _ in range(30):
        tr.collect_step()
    n = len(tr.buffer)
    act, ok = tr.buffer.action[:n].numpy(), tr.buffer.land_ok[:n].numpy()
    assert ok.any() and not ok.all()
    assert not ((act == LAND) & ~ok).any()          # land only where available
    assert ((act == LAND) & ok).any()               # and it is tried there
    pol = tr.policy()
    state = tr.env.state
    obs = observe(state, tr.world)
    pol.q_values = lambda o: (lambda e, u: (e, u, torch.full((len(e), 6), 0.0).index_fill_(1, torch.tensor([LAND]), 9.0)))(
        *np.nonzero(o.active))
    a = pol.act(state, obs)
    envs, uavs = np.nonzero(obs.active)
    home = landing_available(obs, envs, uavs)
    assert np.array_equal(a[envs, uavs] == LAND, home)  # Q(land) = 9 is the argmax exactly where available
