"""agents.policy.RTNPolicy: the Policy protocol, from_checkpoint, act() shapes and greediness."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.checkpoint import file_sha256
from agents.config import make_config
from agents.policy import RTNPolicy, resolve_device
from agents.processing import process
from agents.trainer import Trainer
from benchmark.env import VectorEnv, observe, world_preset
from benchmark.policy import Policy


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("pol") / "run"
    cfg = make_config("smoke", world="tight", penalty="euclidean", difficulty=(2, 1))
    trainer = Trainer(cfg, run, progress=False)
    # make the weights non-trivial: a few gradient steps on random transitions
    while len(trainer.buffer) < 200:
        trainer.collect_step(random_actions=True)
    for _ in range(3):
        trainer.gradient_step()
    return trainer.save(), trainer


def _direct_q(net, obs, envs, uavs, variant):
    maps = torch.from_numpy(obs.maps[envs])
    pos = torch.from_numpy(obs.position[envs, uavs])
    with torch.no_grad():
        return net(process(maps, pos, variant), torch.from_numpy(obs.energy[envs, uavs]))


def test_from_checkpoint_act_is_greedy_and_batched(checkpoint):
    path, trainer = checkpoint
    pol = RTNPolicy.from_checkpoint(path, device="cpu")
    assert isinstance(pol, Policy) and pol.name == "rtn"
    world = world_preset("tight")
    env = VectorEnv(5, world, seed=3, num_uavs=None)
    state = env.reset()
    pol.begin(state, np.arange(5))
    rng = np.random.default_rng(0)
    for t in range(40):
        obs = observe(state, world)
        actions = pol.act(state, obs)
        assert actions.shape == (5, world.max_uavs) and actions.dtype == np.int64
        assert actions.min() >= 0 and actions.max() <= 5
        assert (actions[~obs.active] == 0).all()
        envs, uavs = np.nonzero(obs.active)
        q = _direct_q(trainer.online, obs, envs, uavs, "global_local+centering")
        best = q.argmax(1).numpy()
        # greedy: the chosen action's Q equals the row maximum (ties broken either way)
        chosen = q[np.arange(len(envs)), actions[envs, uavs]]
        assert torch.allclose(chosen, q.max(1).values, atol=1e-5), (actions[envs, uavs], best)
        state, _, _ = env.step(np.where(rng.random(actions.shape) < 0.3, rng.integers(0, 6, actions.shape), actions))


def test_describe(checkpoint):
    path, _ = checkpoint
    d = RTNPolicy.from_checkpoint(path, device="cpu").describe()
    assert d["name"] == "rtn" and d["variant"] == "global_local+centering"
    assert d["penalty"] == "euclidean" and d["difficulty"] == [2, 1] and d["preset"] == "smoke"
    assert d["gradient_steps"] == 3 and d["checkpoint_sha256"] == file_sha256(path)
    assert d["energy_scale"] == 450  # the divisor of energies it reads: the training world's energy_norm


def test_from_run_folder_and_sampling_mode(checkpoint):
    path, _ = checkpoint
    pol = RTNPolicy.from_checkpoint(path.parent.parent, device="auto", action_selection="softmax", seed=1)
    assert pol.device == resolve_device("auto")
    world = world_preset("tight")
    state = VectorEnv(3, world, seed=0).reset()
    a = pol.act(state, observe(state, world))
    assert a.shape == (3, 6)


def test_bf16_acting_copy_gives_the_autocast_q_values_and_leaves_the_network_alone():
    """A bf16 copy of the weights acts bit-identically to the fp32 network under bf16 autocast, also
    after the fp32 weights change and the copy is synced; the fp32 network itself is not converted."""
    from agents.network import QNetwork
    from agents.policy import acting_copy, autocast, sync_acting_copy

    torch.manual_seed(0)
    net = QNetwork("global_local+centering").eval()
    copy_ = acting_copy(net, "bf16")
    assert acting_copy(net, "fp32") is net
    assert copy_ is not net and all(p.dtype == torch.bfloat16 for p in copy_.parameters())
    assert all(p.dtype == torch.float32 for p in net.parameters())
    xs = tuple(torch.rand(20, c, h, w) for c, h, w in net.branch_shapes)
    en = torch.rand(20)
    for _ in range(2):
        with torch.inference_mode(), autocast(torch.device("cpu"), "bf16"):
            ref, got = net(xs, en), copy_(xs, en)
        assert torch.equal(ref, got)
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p) * 0.01)  # a gradient step changes the weights ...
        with torch.inference_mode(), autocast(torch.device("cpu"), "bf16"):
            assert not torch.equal(net(xs, en), copy_(xs, en))
        sync_acting_copy(copy_, net)  # ... and the copy follows


def test_bf16_policy_acts_like_autocast_on_the_fp32_network(checkpoint):
    path, trainer = checkpoint
    env = VectorEnv(num_envs=4, config=world_preset("tight"), seed=5, difficulty=(2, 1), num_uavs=3)
    obs = observe(env.reset(), env.config)
    fp32 = RTNPolicy(trainer.online, trainer.cfg, device="cpu", precision="fp32")
    bf16 = RTNPolicy(trainer.online, trainer.cfg, device="cpu", precision="bf16")
    assert all(p.dtype == torch.float32 for p in trainer.online.parameters())
    from agents.policy import batched_q, pack_active

    envs, uavs, packed, energy = pack_active(obs, fp32.variant, fp32.g, fp32.l, fp32.energy_scale)
    with torch.inference_mode():
        ref = batched_q(trainer.online, packed, energy, fp32.variant, g=fp32.g, energy_scale=fp32.energy_scale,
                        device=torch.device("cpu"), precision="bf16", max_rows=obs.active.size, pad=fp32.pad)
    assert torch.equal(bf16.q_values(obs)[2], ref)
    assert not torch.equal(fp32.q_values(obs)[2], ref)  # fp32 acts without rounding


# ---------------------------------------------------------------------------------------------
# Action selection in evaluation: greedy, Eq. 28 soft-max, epsilon-greedy
# ---------------------------------------------------------------------------------------------


def test_action_selection_text_round_trips_and_bad_input_is_named():
    from benchmark.policy import ActionSelection

    for text, kind, param, back in (("greedy", "greedy", None, "greedy"), ("softmax", "softmax", 0.1, "softmax:0.1"),
                                    ("softmax:0.03", "softmax", 0.03, "softmax:0.03"),
                                    ("epsilon", "epsilon", 0.05, "epsilon:0.05"), ("epsilon:0", "epsilon", 0.0, "epsilon:0")):
        a = ActionSelection.parse(text)
        assert (a.kind, a.parameter, str(a)) == (kind, param, back)
        assert ActionSelection.parse(str(a)) == a
    for bad, needle in (("argmax", "allowed values: greedy, softmax, epsilon"), ("softmax:0", "must be > 0"),
                        ("epsilon:1.5", "in [0, 1]"), ("greedy:1", "takes no parameter"), ("softmax:x", "not a number")):
        with pytest.raises(ValueError, match=needle.replace("[", "\\[").replace("]", "\\]")):
            ActionSelection.parse(bad)


def test_select_actions_by_hand():
    """Q rows [1, 3, 2, 0, 0, -inf (land masked)] and [0, 0, 0, 0, 0, 5]: greedy picks 1 and 5; a cold
    soft-max (beta 1e-3) is greedy; at beta 1 row 0's probabilities are e^q / sum e^q and the inverse
    CDF maps a draw of 0.0 to action 0 and 0.999 to the last available action (4); epsilon 0 is greedy
    and epsilon 1 draws uniformly over the available actions (never land where it is masked)."""
    from agents.policy import select_actions
    from benchmark.policy import ActionSelection

    q = torch.tensor([[1.0, 3.0, 2.0, 0.0, 0.0, float("-inf")], [0.0, 0.0, 0.0, 0.0, 0.0, 5.0]])
    land_ok = np.array([False, True])
    u = np.array([[0.5, 0.999], [0.5, 0.0]])
    assert select_actions(q, ActionSelection("greedy"), land_ok).tolist() == [1, 5]
    assert select_actions(q, ActionSelection("softmax", 1e-3), land_ok, u).tolist() == [1, 5]
    warm = ActionSelection("softmax", 1.0)
    assert select_actions(q, warm, land_ok, np.array([[0.0, 0], [0.0, 0]])).tolist() == [0, 0]
    assert select_actions(q, warm, land_ok, np.array([[0.999, 0], [0.9999, 0]])).tolist() == [4, 5]
    e = np.exp([1.0, 3.0, 2.0, 0.0, 0.0])
    cut = e[:2].sum() / e.sum()  # draws below it pick action 0 or 1, above it 2, 3 or 4
    assert select_actions(q, warm, land_ok, np.array([[cut - 1e-9, 0], [0, 0]]))[0] == 1
    assert select_actions(q, warm, land_ok, np.array([[cut + 1e-9, 0], [0, 0]]))[0] == 2
    assert select_actions(q, ActionSelection("epsilon", 0.0), land_ok, u).tolist() == [1, 5]
    # epsilon 1: row 0 uniform over 5 actions (u 0.999 -> 4, never land), row 1 over 6 (u 0.0 -> 0)
    assert select_actions(q, ActionSelection("epsilon", 1.0), land_ok, u).tolist() == [4, 0]
    draws = np.random.default_rng(0).random((2000, 2))
    picks = select_actions(q[[0] * 2000], ActionSelection("epsilon", 1.0), np.zeros(2000, bool), draws)
    assert set(picks.tolist()) == {0, 1, 2, 3, 4}


@pytest.mark.parametrize("selection", ["softmax:0.1", "epsilon:0.2"])
def test_sampled_evaluation_is_seeded_and_independent_of_batching(checkpoint, selection):
    """The same seed gives the same episodes, whatever the batch size; another seed other ones; the
    CSV names the action selection."""
    from benchmark.evaluate import evaluate

    path, _ = checkpoint

    def run(seed, batch):
        pol = RTNPolicy.from_checkpoint(path, device="cpu", action_selection=selection, seed=seed)
        return evaluate(pol, uavs=(2, 3), episodes=4, seed=0, world="tight", batch_size=batch, progress=False)

    a, b, c = run(7, 4), run(7, 1), run(8, 4)
    assert a.equals(b)
    assert not a[["steps", "exploration_rate"]].equals(c[["steps", "exploration_rate"]])
    assert (a["action_selection"] == selection).all()
    greedy = evaluate(RTNPolicy.from_checkpoint(path, device="cpu"), uavs=(2,), episodes=2, world="tight",
                      progress=False)
    assert (greedy["action_selection"] == "greedy").all()


def test_ensemble_of_one_network_twice_acts_as_that_network(checkpoint):
    """The mean of two equal Q-values is that Q exactly: the ensemble's greedy and sampled actions are
    the member's; its Q is the mean of different members'; its description hashes its members'."""
    from agents.policy import RTNEnsemble
    from benchmark.evaluate import evaluate
    from suite.registry import make_policy

    path, trainer = checkpoint
    for sel in ("greedy", "softmax:0.1"):
        one = evaluate(RTNPolicy.from_checkpoint(path, device="cpu", action_selection=sel, seed=3),
                       uavs=(2, 3), episodes=3, world="tight", progress=False)
        two = evaluate(make_policy("rtn_ensemble", checkpoint=[path, path], device="cpu", action_selection=sel,
                                   seed=3), uavs=(2, 3), episodes=3, world="tight", progress=False)
        cols = ["uavs", "episode", "steps", "exploration_rate", "returned", "crashed"]
        assert one[cols].equals(two[cols]) and (two["policy"] == "rtn_ensemble").all()
        assert (two["action_selection"] == sel).all()
    other = RTNPolicy.from_checkpoint(path, device="cpu")
    with torch.no_grad():
        for p in other.net.parameters():
            p.mul_(0.5)
    other._acting = other.net
    ens = RTNEnsemble([RTNPolicy.from_checkpoint(path, device="cpu"), other])
    world = world_preset("tight")
    state = VectorEnv(2, world, seed=1).reset()
    obs = observe(state, world)
    _, _, q = ens.q_values(obs)
    _, _, q0 = ens.members[0].q_values(obs)
    _, _, q1 = other.q_values(obs)
    assert torch.allclose(q, (q0 + q1) / 2)
    d = ens.describe()
    assert d["name"] == "rtn_ensemble" and d["members"] == 2 and d["member_sha256"] == [file_sha256(path)] * 2
    assert d["checkpoint_sha256"] != file_sha256(path)


def test_ensemble_needs_two_checkpoints_and_rtn_takes_one(checkpoint):
    from suite.registry import make_policy

    path, _ = checkpoint
    with pytest.raises(ValueError, match="2 or more"):
        make_policy("rtn_ensemble", checkpoint=[path], device="cpu")
    with pytest.raises(ValueError, match="takes one checkpoint"):
        make_policy("rtn", checkpoint=[path, path], device="cpu")
    assert make_policy("rtn", checkpoint=[path], device="cpu").name == "rtn"
