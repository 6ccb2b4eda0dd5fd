"""agents.symmetry: the eight reflections and rotations of the grid, their action permutations, the
symmetric mean of Q (`rtn_d4`) and the augmentation of replayed transitions (`symmetry_augment`)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.checkpoint import TRAIN_FORMAT, latest_checkpoint, load_checkpoint
from agents.config import make_config, with_overrides
from agents.run import resume, train
from agents.network import QNetwork
from agents.policy import RTNPolicy
from agents.processing import process_packed, views_to_float
from agents.symmetry import (ACTION_PERMUTATIONS, NUM_SYMMETRIES, augment, check_symmetric_variant, symmetric_mean,
                             transform)
from benchmark.env import ACTION_DELTAS, VectorEnv, observe
from benchmark.env.observation import Observation

M = 32


def _cell(x: int, y: int, t: int) -> tuple[int, int]:
    """Where symmetry t sends cell (x, y) of an M x M map: x reversed, y reversed, then swapped."""
    if t & 1:
        x = M - 1 - x
    if t & 2:
        y = M - 1 - y
    if t & 4:
        x, y = y, x
    return x, y


def test_action_permutations_by_hand():
    # identity; x reversed: +x <-> -x; y reversed: +y <-> -y; swap: +x <-> +y, -x <-> -y
    assert ACTION_PERMUTATIONS[0].tolist() == [0, 1, 2, 3, 4, 5]
    assert ACTION_PERMUTATIONS[1].tolist() == [0, 3, 2, 1, 4, 5]
    assert ACTION_PERMUTATIONS[2].tolist() == [0, 1, 4, 3, 2, 5]
    assert ACTION_PERMUTATIONS[3].tolist() == [0, 3, 4, 1, 2, 5]   # half a turn: every move reversed
    assert ACTION_PERMUTATIONS[4].tolist() == [0, 2, 1, 4, 3, 5]
    # hover and land are no moves: every symmetry keeps them; each row is a permutation
    assert (ACTION_PERMUTATIONS[:, 0] == 0).all() and (ACTION_PERMUTATIONS[:, 5] == 5).all()
    assert all(sorted(row) == list(range(6)) for row in ACTION_PERMUTATIONS.tolist())


@pytest.mark.parametrize("t", range(NUM_SYMMETRIES))
def test_permuted_action_moves_to_the_transformed_cell(t):
    # the world's own move table: a from (x, y) lands where pi_t(a) from T(x, y) lands, transformed
    for x, y in [(3, 7), (10, 20), (16, 15)]:
        for a in range(6):
            dx, dy = ACTION_DELTAS[a]
            ex, ey = ACTION_DELTAS[ACTION_PERMUTATIONS[t, a]]
            tx, ty = _cell(x, y, t)
            assert (tx + ex, ty + ey) == _cell(x + dx, y + dy, t)


def test_transform_by_hand():
    x = torch.zeros(1, 1, 4, 4)
    x[0, 0, 1, 3] = 1  # y = 1, x = 3
    assert torch.nonzero(transform(x, 1))[0, 2:].tolist() == [1, 0]   # x reversed: x = 0
    assert torch.nonzero(transform(x, 2))[0, 2:].tolist() == [2, 3]   # y reversed: y = 2
    assert torch.nonzero(transform(x, 4))[0, 2:].tolist() == [3, 1]   # swapped: y = 3, x = 1


def _random_maps(rng, b):
    maps = np.zeros((b, 6, M, M), dtype=np.float32)
    maps[:, :5] = rng.random((b, 5, M, M)) < 0.3
    maps[:, 5] = rng.integers(0, 451, size=(b, M, M)) / 450 * (rng.random((b, M, M)) < 0.2)
    return torch.from_numpy(maps), torch.from_numpy(rng.integers(0, M, size=(b, 2)))


@pytest.mark.parametrize("variant", ["global_local+centering", "centering"])
@pytest.mark.parametrize("t", range(NUM_SYMMETRIES))
def test_centred_views_of_the_transformed_map_are_the_transformed_views(variant, t):
    rng = np.random.default_rng(t)
    maps, pos = _random_maps(rng, 5)
    views = process_packed(maps, pos, variant)
    tpos = torch.tensor([_cell(int(x), int(y), t) for x, y in pos.tolist()])
    tviews = process_packed(transform(maps, t), tpos, variant)
    for v, tv in zip(views, tviews):
        assert torch.equal(transform(v.binary, t), tv.binary)
        assert torch.equal(transform(v.energy, t), tv.energy)


def test_uncentred_variants_are_refused():
    for variant in ("none", "global_local"):
        with pytest.raises(ValueError, match="centred views"):
            check_symmetric_variant(variant, "x")
        with pytest.raises(ValueError, match="symmetry_augment"):
            make_config("smoke", variant=variant, symmetry_augment=True)
    # and the uncentred global-local views are indeed not symmetric
    maps, pos = _random_maps(np.random.default_rng(0), 3)
    views = process_packed(maps, pos, "global_local")
    tviews = process_packed(transform(maps, 1), torch.stack([M - 1 - pos[:, 0], pos[:, 1]], 1), "global_local")
    assert not torch.equal(transform(views[0].binary, 1), tviews[0].binary)


def _net(seed=0):
    torch.manual_seed(seed)
    return QNetwork("global_local+centering", map_size=M).eval()


def test_symmetric_mean_is_equivariant():
    net = _net()
    maps, pos = _random_maps(np.random.default_rng(1), 4)
    energy = torch.rand(4)

    def q_mean(m, p):
        views = views_to_float(process_packed(m, p, "global_local+centering"), "global_local+centering")
        with torch.no_grad():
            return symmetric_mean(lambda v: net(v, energy.repeat(NUM_SYMMETRIES)), list(views), 4)

    base = q_mean(maps, pos)
    with torch.no_grad():  # not the plain network's Q: that is not equivariant
        plain = net(views_to_float(process_packed(maps, pos, "global_local+centering"), "global_local+centering"),
                    energy)
    assert not torch.allclose(plain, base, atol=1e-4)
    for t in range(1, NUM_SYMMETRIES):
        tpos = torch.tensor([_cell(int(x), int(y), t) for x, y in pos.tolist()])
        moved = q_mean(transform(maps, t), tpos)
        # Q(T s, pi_t(a)) = Q(s, a)
        torch.testing.assert_close(moved[:, ACTION_PERMUTATIONS[t]], base, atol=1e-5, rtol=1e-5)


def _observation(seed=0):
    env = VectorEnv(num_envs=3, seed=seed, num_uavs=4)
    state = env.reset()
    for _ in range(5):
        state, _, _ = env.step(np.random.default_rng(seed).integers(0, 5, size=(3, 6)))
    return state, observe(state, env.config)


def _transformed(obs: Observation, t: int) -> Observation:
    pos = obs.position.copy()
    for e in range(pos.shape[0]):
        for u in range(pos.shape[1]):
            pos[e, u] = _cell(int(pos[e, u, 0]), int(pos[e, u, 1]), t)
    return Observation(maps=transform(torch.from_numpy(obs.maps), t).numpy(), energy=obs.energy, position=pos,
                       active=obs.active)


def test_rtn_d4_policy_averages_the_eight_views():
    net = _net(3)
    cfg = make_config("smoke")
    plain = RTNPolicy(net, cfg, device="cpu", precision="fp32")
    d4 = RTNPolicy(net, cfg, device="cpu", precision="fp32", symmetry="d4")
    assert d4.name == "rtn_d4" and d4.describe()["symmetry"] == "d4" and "symmetry" not in plain.describe()
    _, obs = _observation()
    envs, uavs, q = d4.q_values(obs)
    # by hand: the plain policy on each transformed observation, its columns relabelled, averaged
    manual = torch.zeros_like(q)
    for t in range(NUM_SYMMETRIES):
        e, u, qt = plain.q_values(_transformed(obs, t))
        assert np.array_equal(e, envs) and np.array_equal(u, uavs)
        manual += qt[:, ACTION_PERMUTATIONS[t]]
    torch.testing.assert_close(q, manual / NUM_SYMMETRIES, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="symmetry="):
        RTNPolicy(net, cfg, device="cpu", symmetry="c4")


def test_augment_rows_and_actions():
    views = (torch.arange(3 * 2 * 5 * 5, dtype=torch.float32).reshape(3, 2, 5, 5),)
    nxt = (views[0] + 1000,)
    action = torch.tensor([1, 2, 4])
    sym = np.array([0, 4, 3])
    v, n, a = augment(views, nxt, action, sym)
    assert torch.equal(v[0][0], views[0][0]) and torch.equal(n[0][0], nxt[0][0])        # t = 0: as it was
    assert torch.equal(v[0][1], transform(views[0][1:2], 4)[0])
    assert torch.equal(n[0][2], transform(nxt[0][2:3], 3)[0])                           # s' in the same frame
    assert a.tolist() == [1, 1, 2]   # +x stays; +y under the swap is +x; -y under half a turn is +y


def _final_online(run_dir):
    body = load_checkpoint(latest_checkpoint(run_dir), TRAIN_FORMAT)
    return int(body["counters"]["grad_steps"]), body["online"]


def test_augmented_training_is_seeded_and_resumes(tmp_path):
    cfg = make_config("smoke", symmetry_augment=True, total_gradient_steps=120, checkpoint_interval=60,
                      eval_episodes=0)
    train(cfg, tmp_path / "a", progress=False)
    train(cfg, tmp_path / "b", progress=False)
    steps, a = _final_online(tmp_path / "a")
    assert steps == 120
    for k, v in _final_online(tmp_path / "b")[1].items():
        assert torch.equal(a[k], v), k
    # stopped at 60 and resumed to 120: the augmentation's draws continue where they were
    train(with_overrides(cfg, total_gradient_steps=60), tmp_path / "h", progress=False)
    resume(tmp_path / "h", total_gradient_steps=120, progress=False)
    steps, h = _final_online(tmp_path / "h")
    assert steps == 120
    for k, v in h.items():
        assert torch.equal(a[k], v), k
    # and it changes the training: the same run without it ends elsewhere
    train(with_overrides(cfg, symmetry_augment=False), tmp_path / "c", progress=False)
    c = _final_online(tmp_path / "c")[1]
    assert any(not torch.equal(a[k], v) for k, v in c.items())


def _np_transform(a: np.ndarray, t: int) -> np.ndarray:
    return transform(torch.from_numpy(np.ascontiguousarray(a)), t).numpy()


@pytest.mark.parametrize("t", range(1, NUM_SYMMETRIES))
def test_the_world_prefers_no_direction(t):
    """The premise of agents.symmetry: a transformed episode, flown with the permuted actions, is the
    transformed episode step for step (observations, rewards and their terms, safety replacements,
    landings, crashes), in the tight world, where UAVs also run dry."""
    from benchmark.env import WORLD_PRESETS
    from benchmark.env.core import reset, step
    from benchmark.env.maps import Scenario, sample_scenario

    cfg = WORLD_PRESETS["tight"]
    scenarios = [sample_scenario(5, i, cfg, num_uavs=n) for i, n in enumerate((2, 4, 6))]
    moved = [Scenario(obstacles=_np_transform(s.obstacles, t), landing_zone=_np_transform(s.landing_zone, t),
                      starts=tuple(_cell(x, y, t) for x, y in s.starts), energies=s.energies) for s in scenarios]
    a, b = reset(scenarios, cfg), reset(moved, cfg)
    rng = np.random.default_rng(t)
    seen = {"replaced": 0, "crashed": 0, "landed": 0}
    for _ in range(220):
        actions = np.where(rng.random(a.active.shape) < 0.02, 5, rng.integers(0, 5, size=a.active.shape))
        a, ra = step(a, actions, cfg)
        b, rb = step(b, ACTION_PERMUTATIONS[t][actions], cfg)
        oa, ob = observe(a, cfg), observe(b, cfg)
        assert np.array_equal(_np_transform(oa.maps, t), ob.maps)
        assert np.array_equal(oa.energy, ob.energy) and np.array_equal(oa.active, ob.active)
        live = np.nonzero(oa.active)
        assert [_cell(int(x), int(y), t) for x, y in oa.position[live]] == [tuple(p) for p in ob.position[live].tolist()]
        for name in ("reward", "replaced", "landed", "crashed", "newly_explored", "done"):
            assert np.array_equal(getattr(ra, name), getattr(rb, name)), name
        assert np.array_equal(ACTION_PERMUTATIONS[t][ra.applied], rb.applied)
        seen = {k: v + int(getattr(ra, k).sum()) for k, v in seen.items()}
    assert min(seen.values()) > 0, seen  # the safety controller, landings and the penalty all ran


def test_evaluate_cli_runs_rtn_d4_and_refuses_uncentred_networks(tmp_path, capsys):
    from suite.evaluate_cli import main_evaluate

    for variant in ("global_local+centering", "global_local"):
        train(make_config("smoke", variant=variant, total_gradient_steps=20, eval_episodes=0),
              tmp_path / variant, progress=False)
    out = tmp_path / "d4.csv"
    argv = ["--checkpoint", str(tmp_path / "global_local+centering"), "--uavs", "2", "--episodes", "2",
            "--no-progress"]
    assert main_evaluate(["--policy", "rtn_d4", *argv, "--out", str(out)]) == 0
    rows = out.read_text().splitlines()
    assert len(rows) == 3 and "rtn_d4" in rows[1]
    with pytest.raises(SystemExit):
        main_evaluate(["--policy", "rtn_d4", "--checkpoint", str(tmp_path / "global_local"), "--uavs", "2",
                       "--episodes", "1", "--no-progress"])
    assert "centred views" in capsys.readouterr().err
