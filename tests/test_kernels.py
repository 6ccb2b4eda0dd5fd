"""agents.fast.kernels: fast kernels are chosen by running them (the probe), and the portable path can be forced."""
from __future__ import annotations

import pytest
import torch

from agents.config import make_config
from agents.fast import kernels as K
from agents.network import QNetwork


def test_the_verdict_is_recorded_with_its_reasons_and_the_cpu_flags():
    k = K.kernels()
    d = k.to_dict()
    assert set(d) >= {"portable", "fused_fp32", "fused_bf16", "bf16_native", "cpu_flags", "reasons"}
    assert set(k.cpu_flags) <= set(K.RELEVANT_FLAGS)
    for name in ("fused_fp32", "fused_bf16"):  # a kernel is off exactly when a reason says why
        assert getattr(k, name) == (name not in k.reasons)
    assert K.kernels() is k  # probed once per process


def test_a_kernel_that_raises_or_computes_wrong_values_is_turned_off():
    def raises(*args):
        raise RuntimeError("mkldnn_convolution: bf16 path needs the cpu support avx_ne_convert")

    def wrong(x, w, b, *rest):
        return torch.nn.functional.conv2d(x, w, b).relu() * 1.01

    def linear(h, w, b, *rest):
        return torch.nn.functional.linear(h, w, b).relu()

    broken = K.probe(conv=raises, linear=linear, portable=False)
    assert not broken.fused_fp32 and not broken.fused_bf16
    assert "avx_ne_convert" in broken.reasons["fused_bf16"] and "RuntimeError" in broken.reasons["fused_fp32"]
    off = K.probe(conv=wrong, linear=linear, portable=False)
    assert not off.fused_fp32 and "differs from the reference" in off.reasons["fused_fp32"]
    ok = K.probe(conv=lambda x, w, b, *r: torch.nn.functional.conv2d(x.float(), w.float(), b.float()).relu(),
                 linear=lambda h, w, b, *r: torch.nn.functional.linear(h.float(), w.float(), b.float()).relu(),
                 portable=False)
    assert ok.fused_fp32 and ok.fused_bf16 and not ok.reasons  # the reference itself passes


def test_consumers_fall_back_when_the_probe_turns_kernels_off(monkeypatch):
    """With every fused kernel off, an RTN policy never calls the fused forward, acts with the
    module's Q-values, and precision "auto" (a bf16-trained config) resolves to fp32."""
    import numpy as np

    from agents import policy as P
    from agents.fast import fused_q
    from agents.processing import process
    from benchmark.env import VectorEnv, observe, world_preset

    off = K.Kernels(False, False, False, (), {"fused_fp32": "test", "fused_bf16": "test"})
    monkeypatch.setattr(fused_q, "kernels", lambda: off)
    monkeypatch.setattr(K, "kernels", lambda: off)
    monkeypatch.setattr(P, "kernels", lambda: off)

    def never(*args, **kwargs):
        raise AssertionError("the fused forward ran although the probe turned it off")

    monkeypatch.setattr(P, "fused_q", never)
    assert K.resolve_precision("auto") == "fp32" and K.resolve_precision("bf16") == "bf16"
    torch.manual_seed(0)
    net = QNetwork("global_local+centering").eval()
    cfg = make_config("cpu", world="tight").to_dict() | {"precision": "bf16"}
    pol = P.RTNPolicy(net, cfg, device="cpu")
    assert pol.precision == "fp32"
    world = world_preset("tight")
    state = VectorEnv(3, world, seed=1, num_uavs=4).reset()
    obs = observe(state, world)
    envs, uavs, q = pol.q_values(obs)
    with torch.no_grad():
        want = net(process(torch.from_numpy(obs.maps[envs]), torch.from_numpy(obs.position[envs, uavs]),
                           "global_local+centering"), torch.from_numpy(obs.energy[envs, uavs]))
    torch.testing.assert_close(q, want, rtol=1e-5, atol=1e-5)
    assert pol.describe()["kernels"] == off.to_dict() and np.all(pol.act(state, obs) >= 0)
    with pytest.raises(ValueError, match="allowed values: 'auto', 'fp32', 'bf16'"):
        K.resolve_precision("fp16")


def test_forcing_the_portable_path_turns_every_fast_kernel_off(monkeypatch):
    from agents.fast import flatten, fused_update, unpack
    from agents.fast.fused_q import fused_available
    from agents.trainer import Trainer

    monkeypatch.setenv(K.PORTABLE_ENV, "1")
    k = K.kernels()
    assert k.portable and not k.fused_fp32 and not k.fused_bf16 and K.PORTABLE_ENV in k.reasons["fused_fp32"]
    assert K.resolve_precision("auto") == "fp32" and not K.bf16_native("cpu")
    assert not fused_available(torch.zeros(1, 6, 4, 4))
    for loop in (flatten, unpack):
        assert not loop.available() and K.PORTABLE_ENV in loop.unavailable_reason()
    assert not fused_update.verified()
    cfg = make_config("smoke", world="tight", precision="auto", channels_last=True, fused_update=True,
                      buffer_size=400, batch_size=16)
    t = Trainer(cfg, None, progress=False)
    assert t.precision == "fp32" and t.fused_update_note.startswith("not applicable") and t.fast is None
    while len(t.buffer) < t.prefill_target:
        t.collect_step(random_actions=True)
    t.gradient_step()  # the reference step runs
    monkeypatch.delenv(K.PORTABLE_ENV)
    assert not K.kernels().portable  # the switch is read, not frozen


def test_auto_is_bf16_exactly_where_the_probe_finds_it_native():
    assert K.resolve_precision("auto") == ("bf16" if K.kernels().fused_bf16 else "fp32")
    assert K.resolve_precision("fp32") == "fp32"
