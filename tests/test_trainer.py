"""agents.trainer: the DDQN math (Eq. 26-28, soft update), a smoke run's folder, and exact SIGKILL resume."""
from __future__ import annotations

import csv
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from agents.config import PRESETS, TrainConfig, make_config, with_overrides
from agents.policy import sample_actions, softmax_policy
from agents.run_folder import EVAL_COLUMNS, METRICS_COLUMNS, TIMING_COLUMNS
from agents.ddqn import advantage_learning_target
from agents.trainer import ddqn_target, soft_update_, td_loss

ROOT = Path(__file__).resolve().parents[1]
SMOKE_ARGS = ["--preset", "smoke", "--world", "tight", "--no-progress"]


# ----------------------------------------------------------------------------------------------
# Eq. 26-28 and the soft update on hand-made numbers
# ----------------------------------------------------------------------------------------------


def test_ddqn_target_uses_online_argmax_target_value_and_no_bootstrap_when_done():
    reward = torch.tensor([1.0, -0.2, 0.5])
    done = torch.tensor([False, False, True])
    q_online = torch.tensor([[0.0, 5.0, 1.0],    # online picks action 1
                             [3.0, 0.0, 2.0],    # online picks action 0
                             [0.0, 0.0, 9.0]])   # done: ignored
    q_target = torch.tensor([[10.0, 2.0, 30.0],  # target values action 1: 2 (not its own max 30)
                             [-1.0, 7.0, 4.0],   # target values action 0: -1
                             [100.0, 100.0, 100.0]])
    y = ddqn_target(reward, done, q_online, q_target, gamma=0.95)
    assert torch.allclose(y, torch.tensor([1.0 + 0.95 * 2.0, -0.2 + 0.95 * -1.0, 0.5]))


def test_advantage_learning_lowers_only_the_non_greedy_targets_by_alpha_times_their_gap():
    y = torch.tensor([1.0, 1.0, -2.0])
    q = torch.tensor([[0.5, 2.0, float("-inf")],   # a = 0, the best is 2.0: gap 1.5
                      [0.5, 2.0, 1.0],             # a = 1 is the best: unchanged
                      [-1.0, -3.0, -4.0]])         # a = 2, the best is -1.0: gap 3.0
    a = torch.tensor([0, 1, 2])
    out = advantage_learning_target(y, q, a, 0.9)
    torch.testing.assert_close(out, torch.tensor([1.0 - 0.9 * 1.5, 1.0, -2.0 - 0.9 * 3.0]))
    torch.testing.assert_close(advantage_learning_target(y, q, a, 0.0), y)
    with pytest.raises(ValueError, match="advantage_learning"):
        make_config("smoke", advantage_learning=1.0)


def test_advantage_learning_applies_from_its_start_step():
    from agents.trainer import Trainer

    t = Trainer(make_config("smoke", world="tight", buffer_size=400, batch_size=16, advantage_learning=0.5,
                            advantage_learning_start=2), None, progress=False)
    while len(t.buffer) < t.prefill_target:
        t.collect_step(random_actions=True)
    alphas, step = [], t._step
    t._step = lambda b, gamma, tau, alpha: (alphas.append(alpha), step(b, gamma, tau, alpha))[1]
    for _ in range(4):
        t.gradient_step()
    assert alphas == [0.0, 0.0, 0.5, 0.5]


def test_td_loss_is_mse_on_the_taken_action():
    q = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    action = torch.tensor([2, 0])
    y = torch.tensor([0.0, 1.0])
    loss, q_taken = td_loss(q, action, y)
    assert torch.equal(q_taken, torch.tensor([3.0, 4.0]))
    assert math.isclose(loss.item(), ((3 - 0) ** 2 + (4 - 1) ** 2) / 2)


def test_softmax_policy_matches_eq_28():
    q = torch.tensor([[0.1, 0.3, -0.2, 0.0, 0.25, 0.05], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    beta = 0.1
    p = softmax_policy(q, beta)
    direct = np.exp(q.double().numpy() / beta)
    direct /= direct.sum(axis=1, keepdims=True)
    assert np.allclose(p.numpy(), direct, atol=1e-12)
    assert np.allclose(p[1].numpy(), 1 / 6)
    # sampling follows the probabilities
    rng = np.random.default_rng(0)
    many = sample_actions(p[:1].repeat(20000, 1), rng)
    freq = np.bincount(many, minlength=6) / len(many)
    assert np.allclose(freq, direct[0], atol=0.015)


def test_soft_update_moves_target_by_tau():
    online, target = nn.Linear(3, 2), nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    soft_update_(target, online, 0.005)
    for b, t, o in zip(before, target.parameters(), online.parameters()):
        assert torch.allclose(t, 0.995 * b + 0.005 * o, atol=1e-7)


# ----------------------------------------------------------------------------------------------
# Presets
# ----------------------------------------------------------------------------------------------


def _reference_gradient_step(t, b):
    """One DDQN gradient step straight from Eq. 26-27 on the modules, under bf16 autocast for bf16
    (the trainer's fast path must compute exactly this)."""
    from agents.policy import autocast, mask_unavailable
    from agents.processing import views_to_float

    cfg = t.cfg
    s, s2 = (views_to_float(v, cfg.variant, cfg.global_cell, energy_scale=t.energy_scale)
             for v in (b.views, b.next_views))
    with autocast(t.device, cfg.speed.precision):
        with torch.no_grad():
            q_next_online = mask_unavailable(t.online(s2, b.next_energy).float(), b.next_land_ok)
            y = ddqn_target(b.reward, b.done, q_next_online, t.target(s2, b.next_energy).float(),
                            cfg.gamma if b.discount is None else b.discount)
            if cfg.advantage_learning:
                q_now_target = mask_unavailable(t.target(s, b.energy).float(), b.land_ok)
                y = advantage_learning_target(y, q_now_target, b.action, cfg.advantage_learning)
        q = t.online(s, b.energy).float()
    loss, _ = td_loss(q, b.action, y, b.weight)
    t.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    t.optimizer.step()
    soft_update_(t.target, t.online, cfg.tau)
    return loss.detach()


@pytest.mark.parametrize("precision,channels_last,fused_update,n_step,alpha,priority", [
    ("bf16", True, True, 1, 0.0, 0.0), ("bf16", False, True, 1, 0.0, 0.0), ("bf16", True, False, 1, 0.0, 0.0),
    ("bf16", False, False, 1, 0.0, 0.0), ("fp32", True, False, 1, 0.0, 0.0), ("fp32", False, False, 3, 0.0, 0.0),
    ("bf16", True, True, 1, 0.9, 0.0), ("fp32", True, False, 3, 0.9, 0.0), ("bf16", True, True, 1, 0.0, 0.6),
    ("fp32", True, False, 1, 0.0, 0.6)])
def test_gradient_step_is_the_reference_ddqn_step(precision, channels_last, fused_update, n_step, alpha, priority):
    """The trainer's step (weights cast once or kept as bf16 copies by the fused update, oneDNN's
    fused forwards of both networks on s', Adam + soft update + casts in one pass) ends with the
    parameters and optimizer state of the plain autocast step on the modules: bit for bit in bf16,
    to float32 rounding in fp32 (oneDNN's fp32 kernels round differently)."""
    from agents.fast import fused_update as fu
    from agents.trainer import Trainer

    if fused_update and not fu.verified():
        pytest.skip(f"no fused update here: {fu.unavailable_reason()}")
    cfg = make_config("smoke", world="tight", precision=precision, channels_last=channels_last,
                      fused_adam=True, fused_update=fused_update, buffer_size=400, batch_size=16, n_step=n_step,
                      advantage_learning=alpha, priority_exponent=priority)
    fast, ref = Trainer(cfg, None, progress=False), Trainer(cfg, None, progress=False)
    assert (fast.fast is not None and fast.fast.update is not None) == fused_update
    for t in (fast, ref):
        while len(t.buffer) < t.prefill_target:
            t.collect_step(random_actions=True)
    for _ in range(4):
        b = fast.sample_batch()  # float views, read straight from the buffer (agents.fast.unpack)
        assert (b.discount is None) == (n_step == 1) and (b.weight is None) == (priority == 0)
        loss_fast, *_ = fast._step(b, cfg.gamma if b.discount is None else b.discount, cfg.tau, alpha)
        loss_ref = _reference_gradient_step(ref, ref.buffer.gather(b.index)._replace(weight=b.weight))
        assert math.isclose(float(loss_fast), float(loss_ref), rel_tol=1e-5)
    for net in ("online", "target"):
        for (name, p), q in zip(getattr(fast, net).named_parameters(), getattr(ref, net).parameters()):
            if precision == "bf16":
                assert torch.equal(p, q), (net, name)
            else:
                torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7)
    if precision == "bf16":
        for p, q in zip(fast.online.parameters(), ref.online.parameters()):
            for k, v in ref.optimizer.state[q].items():
                assert torch.equal(fast.optimizer.state[p][k], v), k


def test_fused_update_changes_nothing_but_speed():
    """A bf16 run with the fused update (its bf16 copy also acts in collection) takes the same
    actions, stores the same transitions and ends with the same parameters as one without."""
    from agents.fast import fused_update as fu
    from agents.trainer import Trainer

    if not fu.verified():
        pytest.skip(f"no fused update here: {fu.unavailable_reason()}")
    runs = []
    for on in (True, False):
        cfg = make_config("smoke", world="tight", precision="bf16", channels_last=True, fused_adam=True,
                          fused_update=on, buffer_size=400, batch_size=16)
        t = Trainer(cfg, None, progress=False)
        assert (t.fast is not None and t.fast.update is not None) == on
        while len(t.buffer) < t.prefill_target:
            t.collect_step(random_actions=True)
        for _ in range(6):  # behaviour-policy collection between gradient steps
            t.collect_step()
            for _ in range(3):
                t.gradient_step()
        runs.append(t)
    a, b = runs
    assert a.transitions == b.transitions and len(a.buffer) == len(b.buffer)
    assert torch.equal(a.buffer.action, b.buffer.action) and torch.equal(a.buffer.reward, b.buffer.reward)
    for net in ("online", "target"):
        for p, q in zip(getattr(a, net).parameters(), getattr(b, net).parameters()):
            assert torch.equal(p, q), net


def test_paper_preset_is_spec_section_10():
    p = PRESETS["paper"]
    assert (p.gamma, p.tau, p.lr, p.amsgrad, p.buffer_size, p.batch_size) == (0.95, 0.005, 3e-5, True, 50_000, 128)
    assert (p.total_gradient_steps, p.temperature, p.prefill_fraction) == (3_000_000, 0.1, 0.5)
    assert (p.gradient_steps_per_env_step, p.num_envs, p.speed.precision, p.speed.compile) == (1.0, 1, "fp32", False)
    assert (p.variant, p.episode.penalty, p.episode.difficulty, p.episode.world) == (
        "global_local+centering", "shortest_path", (1, 1), "paper")
    assert (p.global_cell, p.local_size) == (3, 17)


def test_cpu_anneal_is_cpu_with_the_two_schedules_at_its_end():
    """cpu_anneal differs from cpu in its length, the two schedules and the weight average only, all
    starting at cpu's end."""
    cpu, ann = PRESETS["cpu"].to_dict(), PRESETS["cpu_anneal"].to_dict()
    changed = {k for k in cpu if cpu[k] != ann[k]}
    assert changed == {"preset", "total_gradient_steps", "temperature_final", "temperature_decay_start",
                       "temperature_decay_steps", "lr_final", "lr_decay_start", "lr_decay_steps",
                       "weight_average", "weight_average_start"}
    c = PRESETS["cpu_anneal"]
    assert (c.weight_average, c.weight_average_start) == (0.0005, 200_000)
    assert (c.temperature_at(200_000), c.lr_at(200_000)) == (0.1, 1e-4)
    assert c.temperature_at(215_000) == pytest.approx(0.01) and c.lr_at(220_000) == pytest.approx(1e-5)


def test_cpu_al_is_cpu_anneal_with_advantage_learning_from_step_30000():
    """cpu_al differs from cpu_anneal in advantage learning only (alpha 0.9 from step 30,000); the other
    presets train with Eq. 26's target."""
    ann, al = PRESETS["cpu_anneal"].to_dict(), PRESETS["cpu_al"].to_dict()
    assert {k: al[k] for k in ann if ann[k] != al[k]} == {
        "preset": "cpu_al", "advantage_learning": 0.9, "advantage_learning_start": 30_000}
    assert all(c.advantage_learning == 0.0 for n, c in PRESETS.items() if n not in ("cpu_al", "cpu_al_d4"))


def test_cpu_al_d4_is_cpu_al_with_symmetry_augmentation():
    """cpu_al_d4 differs from cpu_al in symmetry_augment only; no other preset augments."""
    al, d4 = PRESETS["cpu_al"].to_dict(), PRESETS["cpu_al_d4"].to_dict()
    assert {k: d4[k] for k in al if al[k] != d4[k]} == {"preset": "cpu_al_d4", "symmetry_augment": True}
    assert [n for n, c in PRESETS.items() if c.symmetry_augment] == ["cpu_al_d4"]


def test_temperature_schedule_falls_geometrically_between_its_steps():
    """beta(t): constant by default; 0.1 -> 0.01 over steps 100..300 gives 0.1 up to 100, sqrt(0.1 * 0.01)
    halfway (200), 0.01 from 300 on; a step change without a length; negative fields refused."""
    assert PRESETS["paper"].temperature_at(10**7) == 0.1
    c = replace(PRESETS["paper"], temperature_final=0.01, temperature_decay_start=100, temperature_decay_steps=200)
    for t, want in ((0, 0.1), (100, 0.1), (200, 0.1 ** 1.5), (300, 0.01), (10**6, 0.01)):
        assert c.temperature_at(t) == pytest.approx(want, rel=1e-12), t
    step = replace(c, temperature_decay_steps=0)
    assert (step.temperature_at(100), step.temperature_at(101)) == (0.1, pytest.approx(0.01))
    with pytest.raises(ValueError, match="temperature_final"):
        replace(c, temperature_final=-1.0)


def test_priority_correction_rises_linearly_to_one_at_the_end():
    """Prioritized replay's importance-sampling exponent: 0.4 at priority_start (and before it), 0.7
    halfway to total_gradient_steps, 1 at and after the end; values outside [0, 1] refused."""
    c = replace(PRESETS["paper"], total_gradient_steps=220_000, priority_exponent=0.6, priority_start=200_000)
    for t, want in ((0, 0.4), (200_000, 0.4), (210_000, 0.7), (220_000, 1.0), (10**6, 1.0)):
        assert c.priority_correction_at(t) == pytest.approx(want, rel=1e-12), t
    with pytest.raises(ValueError, match="priority_correction"):
        replace(c, priority_correction=1.5)


def test_learning_rate_schedule_falls_geometrically_and_reaches_adam():
    """lr(t): constant by default; 1e-4 -> 1e-6 over steps 10..30 gives 1e-4 up to 10, 1e-5 halfway (20),
    1e-6 from 30 on; the trainer's Adam takes lr(t) before gradient step t; negative values and a
    schedule under compile are refused, naming the field."""
    from agents.trainer import Trainer

    assert PRESETS["cpu"].lr_at(10**7) == PRESETS["cpu"].lr
    c = replace(PRESETS["paper"], lr=1e-4, lr_final=1e-6, lr_decay_start=10, lr_decay_steps=20)
    for t, want in ((0, 1e-4), (10, 1e-4), (20, 1e-5), (30, 1e-6), (10**6, 1e-6)):
        assert c.lr_at(t) == pytest.approx(want, rel=1e-12), t
    with pytest.raises(ValueError, match="lr_final"):
        replace(c, lr_final=-1.0)
    with pytest.raises(ValueError, match="compile"):
        with_overrides(c, compile=True)
    cfg = make_config("smoke", world="tight", buffer_size=400, batch_size=16, lr=1e-3, lr_final=1e-5,
                      lr_decay_start=0, lr_decay_steps=2)
    t = Trainer(cfg, None, progress=False)
    while len(t.buffer) < t.prefill_target:
        t.collect_step(random_actions=True)
    seen = []
    for _ in range(3):
        t.gradient_step()
        seen.append(t.optimizer.param_groups[0]["lr"])
    assert seen == pytest.approx([1e-3, 1e-4, 1e-5], rel=1e-12)


def test_weight_average_tracks_then_averages_and_is_what_evaluation_uses():
    """weight_average r from step s: avg = online after each step t < s, then avg += r (online - avg);
    off by default; out-of-range values are refused, naming the field."""
    from agents.trainer import Trainer

    assert all(c.weight_average == 0.0 for n, c in PRESETS.items() if n not in ("cpu_anneal", "cpu_al", "cpu_al_d4"))
    with pytest.raises(ValueError, match="weight_average"):
        make_config("smoke", weight_average=1.5)
    cfg = make_config("smoke", world="tight", buffer_size=400, batch_size=16, lr=1e-3, weight_average=0.25,
                      weight_average_start=2)
    t = Trainer(cfg, None, progress=False)
    while len(t.buffer) < t.prefill_target:
        t.collect_step(random_actions=True)
    online = []
    for _ in range(4):
        t.gradient_step()
        online.append([p.detach().clone() for p in t.online.parameters()])
    want = [w1 + 0.25 * (w2 - w1) for w1, w2 in zip(online[1], online[2])]
    want = [a + 0.25 * (w - a) for a, w in zip(want, online[3])]
    for got, w, last in zip(t.averaged.parameters(), want, online[3]):
        torch.testing.assert_close(got, w, rtol=1e-6, atol=1e-7)
        assert not torch.equal(got, last)
    assert t.policy().net is t.averaged


def test_presets_take_orthogonal_options_and_reject_unknown_names():
    for name in PRESETS:
        c = make_config(name, variant="centering", penalty="manhattan", difficulty=(2, 1), world="tight")
        assert (c.preset, c.variant, c.episode.penalty, c.episode.difficulty, c.episode.world) == (
            name, "centering", "manhattan", (2, 1), "tight")
    with pytest.raises(ValueError, match="global_local\\+centering"):
        make_config("paper", variant="nope")
    with pytest.raises(ValueError, match="smoke"):
        make_config("fast")
    with pytest.raises(ValueError, match="shortest_path"):
        make_config("paper", penalty="nope")
    assert TrainConfig.__doc__ and all(PRESETS[n].preset == n for n in PRESETS)


def test_cli_lists_valid_names_for_unknown_ones(capsys):
    from suite.train_cli import main_train

    for opt, bad, good in [("--preset", "fast", "smoke"), ("--variant", "x", "global_local+centering"),
                           ("--penalty", "x", "manhattan"), ("--world", "x", "tight")]:
        with pytest.raises(SystemExit):
            main_train([opt, bad])
        assert good in capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (["--preset", "smoke", "--device", "tpu"], "--device='tpu' is not valid; allowed values: auto, cpu, cuda, cuda:N"),
    (["--preset", "smoke", "--steps", "0"], "--steps=0 must be >= 1"),
    (["--resume", "no/such/run", "--threads", "-1"], "--threads=-1 must be >= 0"),
    (["--resume", "no/such/run", "--device", "gpu"], "--device='gpu' is not valid"),
    (["--preset", "smoke", "--record-every", "-2"], "--record-every=-2 must be >= 0"),
])
def test_cli_bad_values_name_the_flag_before_any_work(capsys, argv, needle):
    from suite.train_cli import main_train

    with pytest.raises(SystemExit) as exc:
        main_train(argv)
    assert exc.value.code == 2 and needle in capsys.readouterr().err


def test_params_cli_rejects_a_map_too_small(capsys):
    from suite.train_cli import main_params

    with pytest.raises(SystemExit) as exc:
        main_params(["--map-size", "10"])
    assert exc.value.code == 2 and "--map-size=10" in capsys.readouterr().err


def test_set_overrides_are_typed_by_the_field_and_checked():
    from suite.train_cli import parse_overrides

    got = parse_overrides(["temperature=1.5", "compile=true", "num_envs=8", "difficulty=2,1", "precision=bf16"])
    assert got == {"temperature": 1.5, "compile": True, "num_envs": 8, "difficulty": (2, 1), "precision": "bf16"}
    assert type(got["num_envs"]) is int
    for bad, needle in [("temperature", "FIELD=VALUE"), ("nope=1", "unknown TrainConfig field"),
                        ("num_envs=1.5", "not a valid int"), ("compile=maybe", "not a valid bool")]:
        with pytest.raises(ValueError, match=needle):
            parse_overrides([bad])


def test_cli_set_reaches_the_config_and_is_refused_on_resume(capsys, tmp_path):
    from suite.train_cli import main_train

    assert main_train(["--preset", "smoke", "--set", "temperature=0", "--out", str(tmp_path / "r")]) == 2
    assert "temperature=0.0 must be > 0" in capsys.readouterr().err
    assert main_train(["--resume", str(tmp_path), "--set", "temperature=1"]) == 2
    assert "--set" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# A smoke run end to end (subprocess), and a SIGKILLed run resumed
# ----------------------------------------------------------------------------------------------


def _cmd(*args):
    return [sys.executable, "-m", "benchmark", "train", *args]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A smoke run to the end, and the same run SIGKILLed after its first checkpoint, both started
    together (the smoke preset uses one thread each), then the killed one resumed. The reference run
    also records every 2nd training episode, so the parameter comparison shows recording changes
    nothing of the training. Both use the `cpu` preset's numerics (precision auto: bf16 where native, channels-last, the fused
    update, whose bf16 weight copies are rebuilt from the checkpoint on resume)."""
    base = tmp_path_factory.mktemp("runs")
    ref, killed = base / "ref", base / "killed"
    fast = ["--set", "precision=auto", "--set", "channels_last=true", "--set", "fused_update=true",
            "--set", "weight_average=0.05", "--set", "weight_average_start=150"]
    p_ref = subprocess.Popen(_cmd(*SMOKE_ARGS, *fast, "--record-every", "2", "--out", str(ref)), cwd=ROOT,
                             env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    p_kill = subprocess.Popen(_cmd(*SMOKE_ARGS, *fast, "--out", str(killed)), cwd=ROOT, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    first = killed / "checkpoints" / "ckpt_000000100.pt"
    deadline = time.monotonic() + 900  # generous: a loaded 2-core machine runs the smoke preset slowly
    while not first.exists() and p_kill.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    alive, written = p_kill.poll() is None, first.exists()
    p_kill.send_signal(signal.SIGKILL)
    p_kill.wait()
    assert written, f"the run to be killed wrote no {first.name} within 900 s"
    out_ref = p_ref.communicate(timeout=300)[0].decode()
    assert p_ref.returncode == 0, out_ref
    assert alive and p_kill.returncode == -signal.SIGKILL, p_kill.stdout.read().decode()
    final = f"ckpt_{PRESETS['smoke'].total_gradient_steps:09d}.pt"
    assert not (killed / "checkpoints" / final).exists()
    cfg_file = killed / "config.json"  # as if its first steps had run on another machine
    before = json.loads(cfg_file.read_text())
    cfg_file.write_text(json.dumps({**before, "environment": {**before["environment"], "processor": "the first CPU"}}))
    res = subprocess.run(_cmd("--resume", str(killed), "--no-progress"), cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    return ref, killed, final


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_smoke_run_writes_every_run_folder_file(runs):
    ref, _, final = runs
    for name in ("config.json", "command.txt", "git.json", "metrics.csv", "eval.csv", "policy.pt",
                 f"checkpoints/{final}"):
        assert (ref / name).is_file(), name
    assert list((ref / "checkpoints").glob("replay_*.pt")), "the newest replay file is kept"
    cfg = json.loads((ref / "config.json").read_text())
    assert cfg["train"]["preset"] == "smoke" and cfg["train"]["world"] == "tight"
    from agents.fast import fused_update as fu
    from agents.fast.kernels import kernels, resolve_precision

    env = cfg["environment"]
    assert env["precision"] == resolve_precision("auto") and env["kernels"] == kernels().to_dict()
    if env["precision"] == "bf16":
        assert env["fused_update"] == ("on" if fu.verified() else f"unavailable: {fu.unavailable_reason()}")
    else:  # fp32 where bf16 is not native: the fused update is a bf16 path
        assert env["fused_update"].startswith("not applicable")
    assert cfg["network"]["trainable_parameters"] == 1_175_302
    assert "--preset smoke" in (ref / "command.txt").read_text()
    git = json.loads((ref / "git.json").read_text())
    assert set(git) >= {"commit", "dirty"}
    rows = _rows(ref / "metrics.csv")
    assert tuple(rows[0]) == METRICS_COLUMNS
    steps = [int(r["grad_step"]) for r in rows]
    assert steps == list(range(50, 301, 50))
    assert all(math.isfinite(float(r["loss"])) for r in rows)
    assert int(rows[-1]["episodes"]) > 0 and rows[-1]["exploration_rate"] != ""
    ev = _rows(ref / "eval.csv")
    assert tuple(ev[0]) == EVAL_COLUMNS and int(ev[-1]["grad_step"]) == 300
    # the run averages its weights (weight_average): policy.pt holds the average, not the online weights
    from agents.checkpoint import POLICY_FORMAT, load_checkpoint
    ck, pol = load_checkpoint(ref / "checkpoints" / final), load_checkpoint(ref / "policy.pt", POLICY_FORMAT)
    assert pol["weights_source"] == "averaged"
    assert all(torch.equal(pol["online"][k], v) for k, v in ck["averaged"].items())
    assert not all(torch.equal(ck["online"][k], v) for k, v in ck["averaged"].items())
    # evaluating the training checkpoint itself gives the same weights as its export
    from agents.checkpoint import load_policy_weights
    loaded = load_policy_weights(ref / "checkpoints" / final)["online"]
    assert all(torch.equal(loaded[k], v.float()) for k, v in ck["averaged"].items())


def test_select_scores_every_kept_checkpoint_and_publishes_the_chosen_one(runs, tmp_path, capsys):
    """`diagnose select`: a row per kept checkpoint, the choice is `choose`'s, agent.pt exports the
    chosen checkpoint; the test stream (seed 0) and an existing selection.csv are refused."""
    import pandas as pd

    from agents.checkpoint import POLICY_FORMAT, checkpoint_paths, load_checkpoint
    from suite.select_cli import choose, main_select

    ref, _, _ = runs
    out, pub = tmp_path / "sel", tmp_path / "pub"
    assert main_select([str(ref), "--from-step", "200", "--episodes", "1", "--uavs", "2",
                        "--out", str(out), "--publish", str(pub)]) == 0
    table = pd.read_csv(out / "selection.csv")
    assert list(table["step"]) == [s for s, _ in checkpoint_paths(ref) if s >= 200] and len(table) >= 2
    chosen = int(table.loc[table["chosen"], "step"].iloc[0])
    assert chosen == choose(table) and table["chosen"].sum() == 1
    assert load_checkpoint(pub / "agent.pt", POLICY_FORMAT)["source_checkpoint"] == f"ckpt_{chosen:09d}.pt"
    assert json.loads((pub / "published.json").read_text()) == {
        "checkpoint": f"ckpt_{chosen:09d}.pt", "grad_step": chosen, "dtype": "fp32"}
    assert (pub / "selection.csv").is_file() and "chosen: step" in capsys.readouterr().out
    for bad in (["--seed", "0"], ["--out", str(out)]):
        with pytest.raises(SystemExit):
            main_select([str(ref), "--episodes", "1", "--uavs", "2", *bad])


def test_choose_prefers_return_then_fewer_loops_then_the_later_step():
    import pandas as pd

    from suite.select_cli import choose

    t = pd.DataFrame({"step": [10, 20, 30, 40], "return %": [90.0, 95.0, 95.0, 95.0],
                      "loop % of UAVs": [0.0, 2.0, 1.0, 1.0]})
    assert choose(t) == 40
    assert choose(t[t["step"] < 40]) == 30


def test_training_records_every_kth_episode(runs):
    """--record-every 2: episodes with an even stream index are in the run's MCAP, complete, and their
    metrics rebuilt from the file equal the recorded summaries."""
    from benchmark.recording import read_episodes, reconstruct_metrics

    ref, _, _ = runs
    files = sorted((ref / "recordings").glob("*.mcap"))
    assert len(files) == 1
    episodes = read_episodes(files[0])
    assert len(episodes) >= 2
    for ep in episodes:
        assert ep.summary["episode_id"] % 2 == 0
        for name, value in reconstruct_metrics(ep).items():
            stored = ep.summary["metrics"][name]   # NaN is stored as null
            assert (stored is None) if (isinstance(value, float) and math.isnan(value)) else stored == value, name


def test_sigkill_resume_ends_with_the_same_parameters(runs):
    """A run killed with SIGKILL after its first checkpoint and resumed equals the uninterrupted run
    bit for bit: online and target networks, optimizer state, counters, and metrics.csv (timing
    columns excepted)."""
    from agents.checkpoint import load_checkpoint

    ref, killed, final = runs
    a = load_checkpoint(ref / "checkpoints" / final)
    b = load_checkpoint(killed / "checkpoints" / final)
    for net in ("online", "target", "averaged"):
        assert a[net].keys() == b[net].keys()
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), (net, k)
    for pid, st in a["optimizer"]["state"].items():
        for k, v in st.items():
            assert torch.equal(v, b["optimizer"]["state"][pid][k]), (pid, k)
    for k in ("grad_steps", "env_steps", "transitions", "episodes", "collect_steps", "budget"):
        assert a["counters"][k] == b["counters"][k], k
    assert a["rng"]["policy"] == b["rng"]["policy"] and a["rng"]["buffer"] == b["rng"]["buffer"]
    ra, rb = _rows(ref / "metrics.csv"), _rows(killed / "metrics.csv")
    assert [int(r["grad_step"]) for r in rb] == [int(r["grad_step"]) for r in ra]
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k not in TIMING_COLUMNS} == \
               {k: v for k, v in y.items() if k not in TIMING_COLUMNS}
    ea, eb = _rows(ref / "eval.csv"), _rows(killed / "eval.csv")
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in ea] == \
           [{k: v for k, v in r.items() if k != "wall_s"} for r in eb]
    cfg = json.loads((killed / "config.json").read_text())
    assert cfg["resumes"] and cfg["resumes"][0]["replay_restored"] is True
    # the machine of the steps before the resume is kept; "environment" is the resuming one's
    assert cfg["resumes"][0]["environment_before"]["processor"] == "the first CPU"
    assert cfg["environment"]["processor"] != "the first CPU"
    assert "# resumed at gradient step" in (killed / "command.txt").read_text()


def test_resume_if_started_trains_skips_resumes_and_refuses_another_config(tmp_path, capsys):
    """`train --resume-if-started` (agents.run.train_cell, the sweep's and the make targets' way): a new
    folder is trained, a finished one left alone, a started one resumed only with the config it began with."""
    from suite.train_cli import main_train

    out = tmp_path / "cell"
    argv = [*SMOKE_ARGS, "--set", "total_gradient_steps=100", "--out", str(out), "--resume-if-started"]
    assert main_train(argv) == 0
    assert "(trained; gradient step 100)" in capsys.readouterr().out
    before = (out / "policy.pt").read_bytes()
    assert main_train(argv) == 0
    assert "training skipped (policy.pt exists)" in capsys.readouterr().out
    assert (out / "policy.pt").read_bytes() == before
    (out / "policy.pt").unlink()  # started, not finished
    assert main_train([*argv, "--set", "lr=0.002"]) == 2
    err = capsys.readouterr().err
    assert "started with another config: lr (started with 0.0001, now 0.002)" in err
    assert main_train([*argv, "--steps", "150"]) == 0  # a longer run: how long it runs may change
    assert "(resumed from gradient step 100; gradient step 150)" in capsys.readouterr().out
    assert main_train(["--preset", "smoke", "--resume-if-started"]) == 2
    assert "--resume-if-started needs --out" in capsys.readouterr().err

    # a process killed before its first checkpoint (no except block ran) left only the run's own files:
    # nothing to resume, so it starts again; a folder that also holds a file of someone else's is refused
    for p in (out / "checkpoints").iterdir():
        p.unlink()
    (out / "policy.pt").unlink()
    assert main_train(argv) == 0
    assert "(trained; gradient step 100)" in capsys.readouterr().out
    (out / "policy.pt").unlink()
    for p in (out / "checkpoints").iterdir():
        p.unlink()
    (out / "notes.txt").write_text("mine")
    assert main_train(argv) == 2
    assert "already holds a run" in capsys.readouterr().err and (out / "notes.txt").read_text() == "mine"


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, capsys):
    from suite.train_cli import main_train

    (tmp_path / "empty").mkdir()
    assert main_train(["--resume", str(tmp_path / "empty")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main_train(["--resume", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_learning_curve_is_drawn_from_the_run_folder(runs, tmp_path):
    from agents.curves import main as curves_main, plot_run

    ref, _, _ = runs
    a, b = plot_run(ref, tmp_path / "a.png"), plot_run(ref, tmp_path / "b.png")
    assert a.read_bytes() == b.read_bytes() and a.stat().st_size > 10_000
    with pytest.raises(SystemExit):
        curves_main([str(tmp_path)])   # no metrics.csv there


def test_learning_curves_of_several_runs_are_compared(runs, tmp_path, capsys):
    """`python -m benchmark curves A B --out PNG`: the runs' evaluations side by side; bad input named."""
    import pandas as pd

    from agents.curves import main as curves_main, plot_runs

    ref, _, _ = runs
    other = tmp_path / "other"
    other.mkdir()
    pd.DataFrame({"grad_step": [100, 200], "episodes": [4, 4], "exploration_rate": [0.5, 0.6],
                  "return_rate": [0.25, 0.5]}).to_csv(other / "eval.csv", index=False)  # no action_selection: greedy
    a = plot_runs([ref, other], tmp_path / "a.png", labels=["ref", "other"])
    assert curves_main([str(ref), str(other), "--out", str(tmp_path / "b.png"), "--labels", "ref", "other"]) == 0
    assert a.read_bytes() == (tmp_path / "b.png").read_bytes() and a.stat().st_size > 10_000
    # a third row of panels, loops, only where a run counted them (ref's trainer did, other's file has none)
    assert all(r["loops"].isdigit() for r in _rows(ref / "eval.csv"))
    height = lambda png: int.from_bytes(png.read_bytes()[20:24], "big")  # the PNG header's IHDR height
    assert height(a) == 3 * height(plot_runs([other], tmp_path / "d.png")) // 2
    for argv, needle in (([str(ref), str(other)], "--out is required"),
                         ([str(ref), str(other), "--out", str(tmp_path / "c.png"), "--labels", "x"], "labels: 1 given"),
                         ([str(ref), str(tmp_path), "--out", str(tmp_path / "c.png")], "has no eval.csv")):
        with pytest.raises(SystemExit):
            curves_main(argv)
        assert needle in capsys.readouterr().err
    assert not (tmp_path / "c.png").exists()


def test_a_snapshot_resumes_without_the_replay_file_refilling_it_and_warns(runs, tmp_path, capsys):
    """`python -m agents.checkpoint snapshot` (a run's state as committed under results/runs/): the newest
    training checkpoint without its replay buffer, the record up to its step and how to continue; copied
    back, it resumes: the buffer is refilled by the behaviour policy, with a warning that the run is no
    longer exact. A second snapshot replaces the first (also after a resume with other run settings,
    e.g. threads or steps); a folder holding anything else is refused."""
    import shutil

    from agents.checkpoint import main as checkpoint_main

    ref, _, final = runs
    snap = tmp_path / "snap"
    for _ in range(2):  # the second replaces the first
        assert checkpoint_main(["snapshot", str(ref), str(snap)]) == 0
    assert sorted(p.name for p in (snap / "checkpoints").iterdir()) == [final]
    assert {p.name for p in snap.iterdir()} == {"checkpoints", "config.json", "command.txt", "git.json",
                                                "metrics.csv", "eval.csv", "README.md"}
    step = int(final[5:14])
    assert max(int(r["grad_step"]) for r in _rows(snap / "metrics.csv")) == step
    assert f"cp -r {snap} {ref} && python -m benchmark train --resume {ref}" in (snap / "README.md").read_text()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert checkpoint_main(["snapshot", str(ref), str(other)]) == 1
    assert "is not a snapshot of" in capsys.readouterr().out and (other / "notes.txt").read_text() == "mine"
    assert checkpoint_main(["snapshot", str(tmp_path / "nothing"), str(tmp_path / "x")]) == 1
    copy = tmp_path / "copy"
    shutil.copytree(snap, copy)
    out = subprocess.run(_cmd("--resume", str(copy), "--steps", "320", "--no-progress"), cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "replay buffer restarts empty" in out.stderr
    assert (copy / "checkpoints" / "ckpt_000000320.pt").is_file()
    assert json.loads((copy / "config.json").read_text())["resumes"][-1]["replay_restored"] is False
    # resumed with other run settings (here --steps) it is the same run: its snapshot replaces the earlier one
    assert json.loads((copy / "config.json").read_text())["train"] != json.loads((snap / "config.json").read_text())["train"]
    assert checkpoint_main(["snapshot", str(copy), str(snap)]) == 0
    assert sorted(p.name for p in (snap / "checkpoints").iterdir()) == ["ckpt_000000320.pt"]


def test_continue_from_a_published_run_continues_its_counters_and_record(runs, tmp_path):
    """`--continue-from PUBLISHED_DIR`: a published run (bf16 export + run record, no training checkpoint)
    continues into a new folder from its gradient step, keeps its metrics rows up to that step, records
    what was not restored, plays episodes from a range the earlier run never reached, and the new
    folder resumes like any run folder."""
    from agents.checkpoint import publish_run
    from agents.config import config_from_dict
    from agents.run import CONTINUE_EPISODE_OFFSET
    from agents.trainer import Trainer

    ref, _, _ = runs
    pub = tmp_path / "pub"
    publish_run(ref, pub, dtype="bf16")
    total = PRESETS["smoke"].total_gradient_steps
    new = tmp_path / "continued"
    out = subprocess.run(_cmd("--continue-from", str(pub), "--out", str(new), "--steps", str(total + 100),
                              "--set", "temperature_final=0.05", "--set", f"temperature_decay_start={total}",
                              "--no-progress"), cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert (new / "checkpoints" / f"ckpt_{total + 100:09d}.pt").is_file()
    old_rows, new_rows = _rows(pub / "metrics.csv"), _rows(new / "metrics.csv")
    assert new_rows[:len(old_rows)] == old_rows                       # the earlier record, unchanged
    later = new_rows[len(old_rows):]
    assert later and all(int(r["grad_step"]) > total for r in later)
    assert int(later[0]["transitions"]) > int(old_rows[-1]["transitions"])   # the counters continue
    assert float(later[0]["wall_s"]) > float(old_rows[-1]["wall_s"])         # and the wall-clock
    cfg = json.loads((new / "config.json").read_text())
    last = cfg["resumes"][-1]
    assert last["grad_step"] == total and last["weights_dtype"] == "bf16"
    assert not (last["replay_restored"] or last["optimizer_restored"] or last["target_restored"])
    assert cfg["train"]["env_first_episode"] == CONTINUE_EPISODE_OFFSET
    assert cfg["train"]["temperature_final"] == 0.05 and last["changes"]["temperature_final"] == 0.05  # --set
    assert "--continue-from" in (new / "command.txt").read_text()
    # a later --resume of the continued folder rebuilds its environments in the same episode range
    trainer = Trainer(config_from_dict(cfg["train"]), None, progress=False)
    assert trainer.env.first_episode == CONTINUE_EPISODE_OFFSET
    # bad input: an existing run folder, a folder without agent.pt, a budget already reached, a fixed flag
    for args, needle in [((str(pub), "--out", str(new)), "already holds a run"),
                         ((str(tmp_path), "--out", str(tmp_path / "x")), "has no agent.pt"),
                         ((str(pub), "--out", str(tmp_path / "y")), "pass a larger --steps"),
                         ((str(pub), "--out", str(tmp_path / "z"), "--variant", "none"), "--variant cannot be given"),
                         ((str(pub), "--out", str(tmp_path / "w"), "--steps", str(total + 200), "--set",
                           "penalty=constant"), "penalty cannot be changed")]:
        res = subprocess.run(_cmd("--continue-from", *args, "--no-progress"), cwd=ROOT, env=_env(),
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 2 and needle in res.stderr, (args, res.stderr)


def test_continuation_with_another_preset_keeps_the_published_action_set(monkeypatch):
    """Another preset's recipe on a published agent keeps that agent's action set: `cpu_anneal` (Eq. 5's
    mask on) continuing the unmasked Table 2 agent stays unmasked, unless an override asks otherwise."""
    import agents.run as run

    unmasked = with_overrides(PRESETS["cpu"], action_mask=False)
    monkeypatch.setattr(run, "_published_config", lambda published_dir: (unmasked, {}))
    assert PRESETS["cpu_anneal"].action_mask is True
    kept = run.continuation_config("pub", PRESETS["cpu_anneal"])
    assert kept.action_mask is False
    assert kept.temperature_final == PRESETS["cpu_anneal"].temperature_final   # the recipe is the preset's
    assert run.continuation_config("pub", PRESETS["cpu_anneal"], overrides={"action_mask": True}).action_mask is True


def test_continue_from_with_another_preset_resumes_if_started(runs, tmp_path):
    """`--preset P --continue-from PUBLISHED_DIR --resume-if-started`: the published run's problem and
    network with P's recipe (how `cpu_anneal`'s last steps continue a `cpu` agent), the seed given;
    run again, a finished continuation is left alone."""
    from agents.checkpoint import publish_run

    ref, _, _ = runs
    pub = tmp_path / "pub"
    publish_run(ref, pub, dtype="fp32")
    total = PRESETS["smoke"].total_gradient_steps
    new = tmp_path / "continued"
    args = _cmd("--preset", "smoke", "--continue-from", str(pub), "--out", str(new), "--steps", str(total + 50),
                "--seed", "3", "--set", "lr=3e-4", "--resume-if-started", "--no-progress")
    first = subprocess.run(args, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr
    assert f"continued from {pub}" in first.stdout
    cfg = json.loads((new / "config.json").read_text())
    published = json.loads((pub / "run.json").read_text())["train"]
    assert cfg["train"]["seed"] == 3 and cfg["train"]["lr"] == 3e-4 and cfg["resumes"][-1]["changes"]["lr"] == 3e-4
    assert all(cfg["train"][k] == published[k] for k in ("variant", "penalty", "difficulty", "world"))
    again = subprocess.run(args, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "training skipped" in again.stdout, again.stdout + again.stderr
    # a continuation cannot move the problem, whichever recipe it takes
    bad = subprocess.run(_cmd("--preset", "smoke", "--continue-from", str(pub), "--out", str(tmp_path / "b"),
                              "--set", "penalty=constant", "--no-progress"), cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "penalty cannot be changed" in bad.stderr, bad.stderr


def test_bench_train_section_quick():
    """`python -m benchmark bench --only train --quick`: every figure is there and positive."""
    import types

    from agents.bench import RTN_CHECKPOINT, section

    out = section(types.SimpleNamespace(quick=True, repeats=1))
    assert out["replay_bytes_per_transition"] == 5125  # 5,124 + the action mask's land_ok byte
    assert set(out["train_steps_per_s_by_variant"]) == {"none", "global_local", "centering", "global_local+centering"}
    assert all(v > 0 for v in out["train_steps_per_s_by_variant"].values())
    assert out["train_steps_per_s"] > 0 and out["collect_agent_transitions_per_s"] > 0
    assert 0 < out["collect_config"]["active_uavs_per_env"] <= 6
    # the preset's mode and the same without the fused update, in interleaved rounds
    runs = out["train_steps_per_s_runs"]
    from agents.fast.kernels import kernels, resolve_precision

    chosen = resolve_precision("auto")
    assert out["precision_chosen"] == chosen and out["kernels"] == kernels().to_dict()
    main = f"{chosen}_eager"
    assert set(runs) == ({main, f"{main}_without_fused_update"} if chosen == "bf16" else {main})
    assert all(len(r) == 2 for r in runs.values())
    assert out["train_steps_per_s"] == statistics.median(runs[main])
    assert out["train_config"]["fused_update"] == "on" or out["train_config"]["fused_update"].startswith(
        ("unavailable", "not applicable"))
    if RTN_CHECKPOINT.is_file():
        assert out["collect_agent_transitions_per_s_trained"] > 0
        assert 0 < out["collect_config_trained"]["active_uavs_per_env"] <= 6


@pytest.mark.parametrize("native", ["fp32", "bf16"])
def test_bench_train_section_times_each_mode_in_its_own_precision(monkeypatch, native):
    """The full train section (timings faked): the compiled figures in both precisions, the 2-thread and
    per-network figures in the precision the cpu preset resolves to here, each labelled by it."""
    import types

    import agents.bench as bench

    calls = []

    def fake_speed(precision, compile, steps, repeats, threads=1, variant="global_local+centering", warmup=10):
        calls.append((precision, compile, threads, variant))
        return {"steps_per_s": 1.0, "first_call_s": 0.0}

    monkeypatch.setattr(bench, "resolve_precision", lambda p: native)
    monkeypatch.setattr(bench, "train_speed", fake_speed)
    monkeypatch.setattr(bench, "interleaved_train_speeds",
                        lambda modes, steps, rounds, warmup: {m: {"steps_per_s": 1.0, "runs": [1.0]} for m in modes})
    monkeypatch.setattr(bench, "collect_speed", lambda *a, **k: {
        "transitions_per_s": 1.0, "num_envs": 32, "precision": native, "active_uavs_per_env": 2.0, "ms_per_step": 1.0})
    out = bench.section(types.SimpleNamespace(quick=False, repeats=1))
    assert ("fp32", True, 1, "global_local+centering") in calls and ("bf16", True, 1, "global_local+centering") in calls
    assert (native, False, 2, "global_local+centering") in calls
    assert {c for c in calls if c[3] != "global_local+centering"} == {
        (native, False, 1, v) for v in ("none", "global_local", "centering")}
    assert f"{native}_eager_2_threads" in out["train_steps_per_s_by_mode"] and out["precision_chosen"] == native


def test_bench_ab_compares_the_working_tree_with_a_revision(tmp_path, monkeypatch):
    """`python -m agents.bench ab --rev REV`: both versions measured, alternating; bad input named;
    nothing left behind (neither the worktree nor its temporary folder)."""
    import tempfile

    from agents.bench import ab_compare
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))

    def worktrees():
        return subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout

    before = worktrees()
    out = ab_compare("HEAD", rounds=1, what=("train",), quick=True)
    assert out["rev"] == "HEAD" and len(out["rev_commit"]) == 40
    for tree in ("working_tree", "rev"):
        assert len(out["train"][tree]["runs"]) == 1 and out["train"][tree]["median"] > 0
    assert out["train"]["median_ratio"] > 0
    from agents.fast.kernels import cpu_flags
    assert out["machine"]["cpu"] and out["machine"]["kernels"]["cpu_flags"] == cpu_flags()  # what it ran on
    assert out["machine"]["precision"] in ("bf16", "fp32")
    for kwargs, needle in (({"rev": "no-such-rev"}, "not a git revision"), ({"rev": "HEAD", "rounds": 0}, "rounds"),
                           ({"rev": "HEAD", "what": ("eval",)}, "allowed values")):
        with pytest.raises(ValueError, match=needle):
            ab_compare(**kwargs)
    assert worktrees() == before and not list(tmp_path.iterdir())  # the temporary worktree is gone


def test_train_refuses_a_non_empty_folder_and_leaves_nothing_half_made(tmp_path, monkeypatch, capsys):
    """`train --out` into a folder holding other files is refused; a run that fails before its first
    checkpoint removes the folder it made (or empties the empty one it was given), so no folder is
    left that `--resume` could not start from."""
    from suite.train_cli import main_train
    from agents.run import train
    from agents.trainer import Trainer

    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main_train(["--preset", "smoke", "--out", str(busy), "--no-progress"]) == 2
    assert "not an empty folder" in capsys.readouterr().err and (busy / "notes.txt").read_text() == "mine"

    def fail(self):
        raise RuntimeError("a kernel failed")

    monkeypatch.setattr(Trainer, "run", fail)
    cfg = make_config("smoke")
    for out, made in ((tmp_path / "new" / "run", True), (tmp_path / "empty", False)):
        if not made:
            out.mkdir()
        with pytest.raises(RuntimeError, match="a kernel failed"):
            train(cfg, out, progress=False)
        assert (not out.exists()) if made else (out.is_dir() and not any(out.iterdir()))
    # a caller's own file (the sweep's log) neither blocks the run nor is removed with it
    with pytest.raises(RuntimeError, match="a kernel failed"):
        train(cfg, busy, progress=False, keep=("notes.txt",))
    assert [p.name for p in busy.iterdir()] == ["notes.txt"]


def test_in_training_evaluation_runs_each_action_selection_on_the_validation_stream(tmp_path):
    """One eval.csv row per cfg.eval_action_selections entry; the harness's episodes are those the
    VectorEnv of the same stream plays; an eval.csv written before the column existed is migrated
    (its rows were greedy evaluations)."""
    from agents.run_folder import _append_csv
    from agents.trainer import Trainer
    from benchmark.evaluate import evaluate_pooled
    from benchmark.env import VectorEnv, observe
    from benchmark.env.metrics import episode_metrics

    cfg = make_config("smoke", world="tight", eval_episodes=3, eval_action_selections="greedy,softmax:0.1")
    assert cfg.eval_action_selections == ("greedy", "softmax:0.1")
    t = Trainer(cfg, tmp_path, progress=False)
    first = t.evaluate_now()
    rows = _rows(tmp_path / "eval.csv")
    assert [r["action_selection"] for r in rows] == ["greedy", "softmax:0.1"] and first["action_selection"] == "greedy"
    # the same episodes as a VectorEnv of the validation stream, one environment per episode
    seed = cfg.seed + cfg.eval_seed_offset
    env = VectorEnv(3, t.world, seed=seed, difficulty=cfg.episode.difficulty, num_uavs=None, stride=1, auto_reset=False)
    state, pol = env.reset(), t.policy()
    while not state.done.all():
        state, _, _ = env.step(pol.act(state, observe(state, t.world)))
    m = episode_metrics(state)
    res = evaluate_pooled(t.policy(), t.world, cfg.episode.difficulty, 3, seed)
    assert res["exploration_rate"] == pytest.approx(float(np.mean(m["exploration_rate"])), abs=1e-12)
    assert res["returned"] == int(m["returned"].sum()) and float(rows[0]["exploration_rate"]) == pytest.approx(
        res["exploration_rate"], abs=1e-9)
    old = tmp_path / "old.csv"
    old.write_text("grad_step,episodes,exploration_rate,return_rate,returned,launched,mean_steps,wall_s\n"
                   "100,3,0.5,0.5,3,6,200,1.0\n")
    _append_csv(old, EVAL_COLUMNS, {**first, "grad_step": 200})
    rows = _rows(old)
    assert list(rows[0]) == list(EVAL_COLUMNS) and [r["action_selection"] for r in rows] == ["greedy", "greedy"]
    assert [r["loops"] for r in rows] == ["", str(first["loops"])]  # not counted before the column existed
    with pytest.raises(ValueError, match="eval_action_selections"):
        make_config("smoke", eval_action_selections=("argmax",))


def test_prioritized_replay_run_resumes_bit_for_bit(tmp_path, monkeypatch):
    """With prioritized replay (priority_exponent > 0) a run stopped after its first checkpoint and
    resumed ends with the uninterrupted run's networks and priorities: they travel with the replay."""
    from agents.checkpoint import load_checkpoint
    from agents.run import resume, train
    from agents.trainer import Trainer

    cfg = make_config("smoke", world="tight", total_gradient_steps=200, priority_exponent=0.6,
                      priority_correction=0.4, eval_episodes=0)
    train(cfg, tmp_path / "ref", progress=False)
    real = Trainer.gradient_step

    def stop_at_150(self):
        if self.grad_steps == 150:
            raise KeyboardInterrupt
        real(self)

    monkeypatch.setattr(Trainer, "gradient_step", stop_at_150)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "stopped", progress=False)
    monkeypatch.setattr(Trainer, "gradient_step", real)
    resume(tmp_path / "stopped", progress=False)
    name = "ckpt_000000200.pt"
    a, b = (load_checkpoint(tmp_path / r / "checkpoints" / name) for r in ("ref", "stopped"))
    for net in ("online", "target"):
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), (net, k)
    ra, rb = (torch.load(tmp_path / r / "checkpoints" / a["replay_file"], weights_only=True) for r in ("ref", "stopped"))
    pa, pb = ra["body"]["buffer"]["priority"], rb["body"]["buffer"]["priority"]
    assert torch.equal(pa, pb) and len(set(pa.tolist())) > 10  # priorities moved off the initial one
