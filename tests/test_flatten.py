"""agents.fast.flatten: the C transpose that flattens channels-last feature maps, against torch's flatten."""
import pytest
import torch

from agents.fast import flatten
from agents.fast.flatten import flatten_features
from agents.fast.fused_q import fused_available, fused_q
from agents.network import QNetwork, q_with_params

needs_c = pytest.mark.skipif(not flatten.available(), reason=f"no C transpose: {flatten.unavailable_reason()}")


def bits(x: torch.Tensor) -> torch.Tensor:
    return x.view(torch.int16)  # compares NaN and -0 patterns too


def channels_last(b, c, h, w, extra=0, seed=0):
    """bf16 [b, c, h, w] channels-last (a channel slice of a wider map when extra > 0), every bit
    pattern possible (NaNs, infinities, -0)."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randint(-32768, 32767, (b, h, w, c + extra), generator=g, dtype=torch.int16).view(torch.bfloat16)
    return base.permute(0, 3, 1, 2)[:, extra:]


def test_available_on_this_machine():
    """The C loop builds and passes its self-check here (unless the portable path is forced)."""
    from agents.fast.kernels import PORTABLE_ENV, portable_forced

    if portable_forced():
        assert not flatten.available() and PORTABLE_ENV in flatten.unavailable_reason()
    else:
        assert flatten.available(), flatten.unavailable_reason()


@needs_c
@pytest.mark.parametrize("c,h,w,extra", [
    (16, 13, 13, 0),   # RTN-Explorer's global branch: 169 cells, 10 blocks of 16 and an overlapping one
    (16, 9, 9, 0),     # its local branch: 81 cells
    (16, 4, 4, 0),     # exactly one block
    (16, 3, 5, 0),     # fewer cells than a block: the scalar loop
    (16, 9, 9, 16),    # the target network's half of fused_q's 32 stacked filters
    (16, 13, 13, 16),
    (6, 21, 21, 0),    # not 16 channels: the scalar loop
    (8, 7, 3, 3),
])
def test_forward_and_gradient_are_torchs(c, h, w, extra):
    x = channels_last(7, c, h, w, extra)
    assert flatten._applies(x)
    out = flatten_features(x)
    assert out.shape == (7, c * h * w) and out.is_contiguous()
    assert torch.equal(bits(out), bits(x.flatten(1)))
    # the gradient: an upstream gradient that is a column slice of a wider one (as torch.cat gives)
    xb = (torch.randn(x.shape) * 3).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    xb.requires_grad_(True)
    wide = torch.randn(7, c * h * w + 5).to(torch.bfloat16)
    up = wide[:, 2:2 + c * h * w]
    (g_ours,) = torch.autograd.grad(flatten_features(xb), xb, up)
    (g_torch,) = torch.autograd.grad(xb.flatten(1), xb, up)
    assert g_ours.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(bits(g_ours), bits(g_torch))


@needs_c
def test_torch_path_where_it_does_not_apply():
    x32 = torch.randn(2, 16, 5, 5).contiguous(memory_format=torch.channels_last)
    nchw = torch.randn(2, 16, 5, 5).to(torch.bfloat16)
    for x in (x32, nchw):
        assert not flatten._applies(x)
        assert torch.equal(flatten_features(x), x.flatten(1))


@needs_c
def test_the_networks_values_and_gradients_do_not_change():
    """q_with_params and fused_q with the C flatten give the values and weight gradients of the
    same functions with torch's flatten."""
    torch.manual_seed(0)
    net = QNetwork("global_local+centering").to(memory_format=torch.channels_last)
    params = {n: p.detach().to(torch.bfloat16).requires_grad_(True) for n, p in net.named_parameters()}
    branches = [(torch.rand(16, *s) * 2).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
                for s in net.branch_shapes]
    scalar = torch.rand(16)

    def run():
        q = q_with_params(net, params, branches, scalar)
        grads = torch.autograd.grad(q.float().square().sum(), list(params.values()))
        both = []
        if fused_available(branches[0]):  # where the probe found native bf16 kernels
            with torch.no_grad():
                both = fused_q(net, [params, {n: p * 0.5 for n, p in params.items()}], branches, scalar)
        return [q, *grads, *both]

    ours = run()
    flatten._LOOP.disable("disabled by the test")
    try:
        assert not flatten.available()
        torch_path = run()
    finally:
        flatten._LOOP.enable()
    assert flatten.available()
    assert all(torch.equal(a, b) for a, b in zip(ours, torch_path))
