"""agents.checkpoint: atomic writes, validation errors (truncated, corrupt, other variant, no checkpoint), export."""
from __future__ import annotations

import os

import pytest
import torch

from agents.checkpoint import (POLICY_FORMAT, TRAIN_FORMAT, CheckpointError, atomic_write, export_policy,
                               latest_checkpoint, load_checkpoint, save_checkpoint)
from agents.config import make_config
from agents.policy import RTNPolicy
from agents.trainer import Trainer


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """A training checkpoint of an untrained RTN-Explorer (smoke preset), written by the trainer."""
    run = tmp_path_factory.mktemp("ck") / "run"
    trainer = Trainer(make_config("smoke", world="tight"), run, progress=False)
    for _ in range(3):
        trainer.collect_step(random_actions=True)
    return trainer.save(), trainer


def test_round_trip_and_format(ckpt, tmp_path):
    path, trainer = ckpt
    body = load_checkpoint(path)
    assert body["network"]["variant"] == "global_local+centering"
    for k, v in trainer.online.state_dict().items():
        assert torch.equal(body["online"][k], v)
    raw = torch.load(path, weights_only=True)  # plain torch file, safe loader
    assert raw["format"] == TRAIN_FORMAT and len(raw["sha256"]) == 64
    assert (path.parent / body["replay_file"]).is_file()


def test_truncated_file_is_a_clear_error_and_loads_nothing(ckpt, tmp_path):
    path, _ = ckpt
    bad = tmp_path / "ckpt_000000001.pt"
    data = path.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        RTNPolicy.from_checkpoint(bad, device="cpu")
    bad.write_bytes(b"")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(bad)


def test_corrupt_bytes_are_detected(ckpt, tmp_path):
    path, _ = ckpt
    data = bytearray(path.read_bytes())
    for frac in (0.3, 0.6, 0.9):  # inside tensor data
        d = bytearray(data)
        d[int(len(d) * frac)] ^= 0xFF
        bad = tmp_path / "bad.pt"
        bad.write_bytes(bytes(d))
        with pytest.raises(CheckpointError, match="corrupt"):
            load_checkpoint(bad)


def test_other_variant_is_an_error_naming_both(ckpt, tmp_path):
    path, _ = ckpt
    with pytest.raises(CheckpointError, match=r"global_local\+centering.*'centering'|'centering'.*global_local\+centering"):
        RTNPolicy.from_checkpoint(path, device="cpu", variant="centering")
    other = Trainer(make_config("smoke", variant="global_local", buffer_size=300, batch_size=8), tmp_path / "o",
                    progress=False)
    with pytest.raises(CheckpointError) as err:
        other.load_body(load_checkpoint(path), path)
    assert "global_local+centering" in str(err.value) and "'global_local'" in str(err.value)


def test_not_a_checkpoint_and_wrong_kind(ckpt, tmp_path):
    path, _ = ckpt
    plain = tmp_path / "plain.pt"
    torch.save({"a": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="not an RTN-Explorer checkpoint"):
        load_checkpoint(plain)
    with pytest.raises(CheckpointError, match="rtn-explorer-train"):
        load_checkpoint(path, POLICY_FORMAT)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


def test_resume_folder_without_checkpoint(tmp_path):
    from agents.run import resume

    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        latest_checkpoint(tmp_path / "run")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        resume(tmp_path / "run")


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "x.pt"
    save_checkpoint(target, {"v": torch.ones(3)})

    def boom(f):
        f.write(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(target, boom)
    assert torch.equal(load_checkpoint(target)["v"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["x.pt"]


@pytest.mark.parametrize("dtype,max_mb", [("fp32", 5.0), ("bf16", 2.6)])
def test_export_is_small_and_loads_as_a_policy(ckpt, tmp_path, dtype, max_mb):
    path, trainer = ckpt
    out = export_policy(path, tmp_path / f"policy_{dtype}.pt", dtype)
    assert os.path.getsize(out) < max_mb * 1e6
    body = load_checkpoint(out, POLICY_FORMAT)
    assert body["weights_dtype"] == dtype and body["config"]["variant"] == "global_local+centering"
    pol = RTNPolicy.from_checkpoint(out, device="cpu")
    ref = trainer.online.state_dict()
    for k, v in pol.net.state_dict().items():
        if dtype == "fp32":
            assert torch.equal(v, ref[k])
        else:
            assert torch.allclose(v, ref[k], rtol=1e-2, atol=1e-2)
    assert pol.describe()["checkpoint_sha256"] and pol.describe()["checkpoint_kind"] == POLICY_FORMAT


def test_resume_without_replay_refills_the_buffer(tmp_path):
    """save_replay=False: the checkpoint has no replay file; a resumed run restores everything else,
    refills the buffer with the behaviour policy (no gradient steps meanwhile) and finishes."""
    from agents.checkpoint import checkpoint_paths
    from agents.run import resume, train

    cfg = make_config("smoke", world="tight", save_replay=False, buffer_size=400, batch_size=8,
                      total_gradient_steps=20, checkpoint_interval=10, log_interval=10, eval_episodes=0)
    run = train(cfg, tmp_path / "run", progress=False)
    first = load_checkpoint(checkpoint_paths(run)[0][1])
    assert first["replay_file"] is None and not list((run / "checkpoints").glob("replay_*"))
    for _, p in checkpoint_paths(run)[1:]:
        p.unlink()  # as if killed after the first checkpoint
    resume(run, progress=False)
    last = load_checkpoint(checkpoint_paths(run)[-1][1])
    assert last["counters"]["grad_steps"] == 20
    # the refill added transitions beyond those of the uninterrupted schedule
    assert last["counters"]["transitions"] > first["counters"]["transitions"] + 200
    cfg_json = (run / "config.json").read_text()
    assert '"replay_restored": false' in cfg_json


def test_bf16_export_acts_like_the_fp32_checkpoint_under_bf16_autocast(ckpt, tmp_path):
    """A bf16-trained agent (autocast) rounds its fp32 weights to bf16 in every forward, so its bf16
    export gives the same Q-values as the fp32 weights under autocast (why the large centering network
    ships as bf16)."""
    import numpy as np

    from benchmark.env import VectorEnv, observe

    path, trainer = ckpt  # smoke preset (fp32): run it as a bf16-trained agent would be
    env = VectorEnv(num_envs=8, config=trainer.world, seed=3)
    state = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        state, _, _ = env.step(rng.integers(0, 6, size=(8, trainer.world.max_uavs)))
    obs = observe(state, trainer.world)
    from agents.policy import batched_q, pack_active

    pol = RTNPolicy.from_checkpoint(export_policy(path, tmp_path / "p_bf16.pt", "bf16"), device="cpu",
                                    precision="bf16")
    # the reference: the checkpoint's fp32 weights under bf16 autocast, as a bf16-trained agent acts
    online = trainer.online
    assert all(p.dtype == torch.float32 for p in online.parameters())
    envs, uavs, packed, energy = pack_active(obs, pol.variant, pol.g, pol.l, pol.energy_scale)
    ref = batched_q(online, packed, energy, pol.variant, g=pol.g, energy_scale=pol.energy_scale,
                    device=torch.device("cpu"), precision="bf16", max_rows=obs.active.size, pad=pol.pad)
    envs_p, uavs_p, q = pol.q_values(obs)
    assert len(q) > 0 and np.array_equal(envs_p, envs) and np.array_equal(uavs_p, uavs)
    assert torch.equal(q, ref)


def test_publish_writes_the_export_and_the_run_record(tmp_path):
    """`publish`: agent.pt that loads as a policy, the run record files, the checkpoint list, the curve."""
    from agents.checkpoint import main, publish_run
    from agents.run import train

    cfg = make_config("smoke", world="tight", buffer_size=400, batch_size=8, total_gradient_steps=4,
                      checkpoint_interval=2, log_interval=2, eval_episodes=0)
    run = train(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "published"
    assert main(["publish", str(run), str(out), "--dtype", "bf16"]) == 0
    assert RTNPolicy.from_checkpoint(out / "agent.pt", device="cpu").net is not None
    assert load_checkpoint(out / "agent.pt", POLICY_FORMAT)["weights_dtype"] == "bf16"
    for name in ("run.json", "metrics.csv", "command.txt", "git.json", "learning_curve.png"):
        assert (out / name).is_file(), name
    assert (out / "run.json").read_bytes() == (run / "config.json").read_bytes()
    listed = (out / "checkpoints_at_stop.txt").read_text().split()
    assert listed == sorted(p.name for p in (run / "checkpoints").iterdir()) and "ckpt_000000004.pt" in listed
    with pytest.raises(CheckpointError, match="config.json"):
        publish_run(tmp_path / "nothing", tmp_path / "x")
