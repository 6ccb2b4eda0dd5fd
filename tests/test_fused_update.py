"""agents.fast.fused_update: the one-pass Adam(amsgrad) + soft update + bf16 casts against torch's kernels."""
import copy

import pytest
import torch

from agents.fast import fused_update
from agents.network import QNetwork

pytestmark = pytest.mark.skipif(not fused_update.available(), reason=f"no fused update: "
                                f"{fused_update.unavailable_reason()}")


class Params(torch.nn.Module):
    """Weights of awkward sizes: tails only (1, 6, 15), exact multiples of 16 and 32, a tail after a
    vectorised body, a channels-last convolution weight."""

    def __init__(self):
        super().__init__()
        for i, n in enumerate([1, 6, 15, 16, 17, 32, 33, 1000, 4001 * 3]):
            setattr(self, f"w{i}", torch.nn.Parameter(torch.randn(n) * 0.05))
        self.conv = torch.nn.Parameter(torch.randn(16, 6, 5, 5).contiguous(memory_format=torch.channels_last))


def _reference_and_fused(module, lr=1e-4, tau=0.005, betas=(0.9, 0.999), eps=1e-8):
    ref_online = module
    ref_target = copy.deepcopy(module)
    with torch.no_grad():
        for p in ref_target.parameters():
            p.add_(0.01 * torch.randn_like(p))
    online, target = copy.deepcopy(ref_online), copy.deepcopy(ref_target)
    ref_opt = torch.optim.Adam(ref_online.parameters(), lr=lr, betas=betas, eps=eps, amsgrad=True, fused=True)
    opt = torch.optim.Adam(online.parameters(), lr=lr, betas=betas, eps=eps, amsgrad=True, fused=True)
    return ref_online, ref_target, ref_opt, online, target, opt, fused_update.FusedUpdate(online, target, opt)


@pytest.mark.parametrize("lr,tau,betas", [(1e-4, 0.005, (0.9, 0.999)), (3e-2, 0.3, (0.7, 0.9))])
def test_bit_identical_to_fused_adam_lerp_and_casts(lr, tau, betas):
    torch.manual_seed(0)
    ref_online, ref_target, ref_opt, online, target, opt, fu = _reference_and_fused(Params(), lr, tau, betas)
    names = [n for n, _ in ref_online.named_parameters()]
    for step in range(6):
        on16, tg16 = fu.weights()
        for n, p in ref_online.named_parameters():
            # gradients of every magnitude, exactly representable in bf16 (what the backward pass gives)
            g = (torch.randn_like(p) * 10.0 ** torch.randint(-7, 1, p.shape).float()).to(torch.bfloat16)
            p.grad = g.float()
            on16[n].grad = g.clone()
        ref_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(ref_target.parameters()), list(ref_online.parameters()), tau)
        fu.step(tau)
        on16, tg16 = fu.weights()
        for n, p, q, t, u in zip(names, ref_online.parameters(), online.parameters(), ref_target.parameters(),
                                 target.parameters()):
            assert torch.equal(p, q), (step, n)
            assert torch.equal(t, u), (step, n)
            assert torch.equal(on16[n], p.detach().to(torch.bfloat16)), (step, n)
            assert torch.equal(tg16[n], t.to(torch.bfloat16)), (step, n)
            for k in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "step"):
                assert torch.equal(ref_opt.state[p][k], opt.state[q][k]), (step, n, k)
            assert on16[n].grad is None
    # the plain optimizer's state_dict (what checkpoints save) is the same
    a, b = ref_opt.state_dict(), opt.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for i in a["state"]:
        for k, v in a["state"][i].items():
            assert torch.equal(v, b["state"][i][k])


def test_copies_follow_other_changes_to_the_weights():
    torch.manual_seed(1)
    net = QNetwork("global_local")
    tgt = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, amsgrad=True, fused=True)
    fu = fused_update.FusedUpdate(net, tgt, opt)
    on16, tg16 = fu.weights()
    w = "head.0.weight"
    assert torch.equal(on16[w], net.state_dict()[w].to(torch.bfloat16))
    other = QNetwork("global_local")
    net.load_state_dict(other.state_dict())  # e.g. a checkpoint
    on16, tg16 = fu.weights()
    assert torch.equal(on16[w], other.state_dict()[w].to(torch.bfloat16))
    tgt.load_state_dict(other.state_dict())
    assert torch.equal(fu.weights()[1][w], other.state_dict()[w].to(torch.bfloat16))
    net.load_state_dict(tgt.state_dict())
    with pytest.raises(RuntimeError, match="weights\\(\\) first"):
        fu.step(0.005)  # a weight changed after weights(): refused, never an update from stale copies


def test_rejects_what_it_does_not_implement():
    net = QNetwork("global_local")
    tgt = copy.deepcopy(net)
    with pytest.raises(ValueError, match="amsgrad"):
        fused_update.FusedUpdate(net, tgt, torch.optim.Adam(net.parameters(), amsgrad=False))
    with pytest.raises(ValueError, match="amsgrad"):
        fused_update.FusedUpdate(net, tgt, torch.optim.SGD(net.parameters(), lr=0.1))
    with pytest.raises(ValueError, match="beta1"):
        fused_update.FusedUpdate(net, tgt, torch.optim.Adam(net.parameters(), amsgrad=True, betas=(0.3, 0.9)))
    fu = fused_update.FusedUpdate(net, tgt, torch.optim.Adam(net.parameters(), amsgrad=True))
    fu.weights()
    with pytest.raises(RuntimeError, match="no gradient"):
        fu.step(0.005)
    with pytest.raises(ValueError, match="tau"):
        fu.step(0.7)


def test_verified_on_this_machine():
    """The trainer's gate: the self-check passes here (it fails, and the trainer falls back, where
    torch's kernels round differently)."""
    assert fused_update.verified(), fused_update.unavailable_reason()
