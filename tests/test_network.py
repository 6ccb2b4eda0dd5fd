"""agents.network: the paper's parameter count, shapes for every variant, counts of all variants."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from agents.network import RTN_EXPLORER_PARAMETERS, QNetwork, count_parameters, parameter_counts
from agents.processing import ENERGY_SCALE, VARIANTS, branch_shapes, process


def closed_form(variant: str, m: int = 32, n: int = 6, s: int = 1, g: int = 3, l: int = 17) -> int:
    """Count by hand: per branch 2 convs (16 kernels 5x5), dense 256-256-256-6."""
    conv = (n * 25 * 16 + 16) + (16 * 25 * 16 + 16)
    feats = sum(16 * (h - 8) * (w - 8) for _, h, w in branch_shapes(variant, m, n, g, l))
    nb = len(branch_shapes(variant, m, n, g, l))
    return nb * conv + (feats + s) * 256 + 256 + 2 * (256 * 256 + 256) + 256 * 6 + 6


def test_rtn_explorer_parameter_count_is_papers():
    assert RTN_EXPLORER_PARAMETERS == 1_175_302
    assert count_parameters(QNetwork("global_local+centering")) == 1_175_302


@pytest.mark.parametrize("n,s", [(6, 1), (3, 1), (6, 2), (9, 4)])
def test_papers_count_formula(n, s):
    # |theta| = 800 n + 256 s + 1,170,246 for RTN-Explorer (docs/spec.md §7)
    net = QNetwork("global_local+centering", channels=n, scalars=s)
    assert count_parameters(net) == 800 * n + 256 * s + 1_170_246


def test_parameter_counts_all_variants():
    counts = parameter_counts()
    print("\ntrainable parameters (M = 32):")
    for v, c in counts.items():
        print(f"  {v:24s} {c:>12,d}")
    assert tuple(counts) == VARIANTS
    for v, c in counts.items():
        assert c == closed_form(v), v
    assert counts["global_local+centering"] == 1_175_302
    assert max(counts, key=counts.get) == "centering"
    assert min(counts, key=counts.get) == "global_local"
    assert counts["centering"] > counts["none"] > counts["global_local+centering"] > counts["global_local"]


def test_count_parameters_ignores_frozen():
    net = QNetwork("global_local+centering")
    for p in net.branches[0].parameters():
        p.requires_grad_(False)
    assert count_parameters(net) == 1_175_302 - 8_832


@pytest.mark.parametrize("variant", VARIANTS)
def test_forward_shapes_every_variant(variant):
    gen = torch.Generator().manual_seed(7)
    b = 5
    maps = (torch.rand((b, 6, 32, 32), generator=gen) < 0.3).float()
    maps[:, 0] = 0
    pos = torch.randint(0, 32, (b, 2), generator=gen)
    energy = torch.randint(0, ENERGY_SCALE + 1, (b,), generator=gen).float() / ENERGY_SCALE
    net = QNetwork(variant)
    assert net.branch_shapes == branch_shapes(variant)
    views = process(maps, pos, variant)
    q = net(views, energy.unsqueeze(1))
    assert q.shape == (b, 6) and q.dtype == torch.float32
    assert torch.isfinite(q).all()
    assert torch.equal(net(views, energy), q)  # [B] scalar accepted as [B, 1]
    q.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_structure_rtn_explorer():
    net = QNetwork("global_local+centering")
    assert len(net.branches) == 2 and net.map_features == 2_704 + 1_296
    convs = [mod for mod in net.modules() if isinstance(mod, nn.Conv2d)]
    assert len(convs) == 4
    for conv in convs:
        assert conv.out_channels == 16 and conv.kernel_size == (5, 5)
        assert conv.stride == (1, 1) and conv.padding == (0, 0)
    # separate weights for the global and the local branch
    assert net.branches[0][0].weight.data_ptr() != net.branches[1][0].weight.data_ptr()
    linears = [mod for mod in net.modules() if isinstance(mod, nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [
        (4_001, 256), (256, 256), (256, 256), (256, 6)
    ]
    x = (torch.zeros(2, 6, 21, 21), torch.zeros(2, 6, 17, 17))
    assert net.branches[0](x[0]).shape == (2, 2_704)
    assert net.branches[1](x[1]).shape == (2, 1_296)


def test_scalar_reaches_output():
    with torch.random.fork_rng():  # seeded initialisation, global RNG left as it was
        torch.manual_seed(0)
        net = QNetwork("global_local")
    gen = torch.Generator().manual_seed(3)
    views = (torch.rand((3, 6, 10, 10), generator=gen), torch.rand((3, 6, 17, 17), generator=gen))
    assert not torch.allclose(net(views, torch.zeros(3, 1)), net(views, torch.ones(3, 1)))


def test_bad_inputs():
    with pytest.raises(ValueError, match="variant"):
        QNetwork("rtn")
    net = QNetwork("global_local+centering")
    with pytest.raises(ValueError, match="branch"):
        net((torch.zeros(1, 6, 21, 21),), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="too small"):
        QNetwork("global_local", map_size=14, l=9)  # global 4x4 cannot take two 5x5 convolutions


# ----------------------------------------------------------------------------------------------
# The functional forms the trainer uses: q_with_params (differentiable) and fused_q (inference)
# ----------------------------------------------------------------------------------------------


def _inputs(net, batch=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand(batch, *s, generator=gen) for s in net.branch_shapes], torch.rand(batch, generator=gen)


@pytest.mark.parametrize("variant", VARIANTS)
def test_q_with_params_is_the_module_forward_and_bf16_autocast(variant):
    from agents.network import cast_params, q_with_params

    torch.manual_seed(0)
    net = QNetwork(variant)
    x, s = _inputs(net)
    assert torch.equal(q_with_params(net, dict(net.named_parameters()), x, s), net(x, s))
    # bf16 weights and views: what autocast computes, forward and gradient (to the fp32 weights)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = net(x, s)
    ref.float().square().sum().backward()
    ref_grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad(set_to_none=True)
    got = q_with_params(net, cast_params(net, torch.bfloat16), [v.to(torch.bfloat16) for v in x], s)
    got.float().square().sum().backward()
    assert got.dtype == torch.bfloat16 and torch.equal(got, ref)
    assert all(p.grad.dtype == torch.float32 and torch.equal(p.grad, g) for p, g in zip(net.parameters(), ref_grads))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_fused_q_gives_each_networks_q_values(variant, dtype):
    from agents.fast.fused_q import fused_available, fused_q
    from agents.fast.kernels import kernels
    from agents.network import cast_params, q_with_params

    torch.manual_seed(1)
    a, b = QNetwork(variant), QNetwork(variant)
    x, s = _inputs(a, batch=7)
    if not fused_available(x[0].to(dtype)):
        pytest.skip(f"the probe turned the fused {dtype} kernels off here: {kernels().reasons}")
    if True:
        for channels_last in (False, True):
            v = [t.to(dtype) for t in x]
            if channels_last:
                v = [t.contiguous(memory_format=torch.channels_last) for t in v]
            pa, pb = cast_params(a, dtype), cast_params(b, dtype)
            with torch.no_grad():
                want = [q_with_params(a, pa, v, s), q_with_params(b, pb, v, s)]
                got_pair = fused_q(a, [pa, pb], v, s)
                got_one = fused_q(a, [pb], v, s)
            for got, ref in ((got_pair[0], want[0]), (got_pair[1], want[1]), (got_one[0], want[1])):
                assert got.dtype == dtype and got.shape == (7, 6)
                if dtype == torch.bfloat16:  # the same bf16 arithmetic
                    assert torch.equal(got, ref)
                else:  # oneDNN's fp32 kernels round differently from ATen's
                    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="at least one"):
        fused_q(a, [], x, s)


def test_param_dict_stays_the_modules_parameters():
    """param_dict() is built once; it must still be the network's parameters after deepcopy, a dtype
    or memory-format conversion and load_state_dict (the acting copy relies on it)."""
    import copy

    net = QNetwork("global_local+centering")
    assert list(net.param_dict()) == [n for n, _ in net.named_parameters()]
    twin = copy.deepcopy(net).to(torch.bfloat16).to(memory_format=torch.channels_last)
    other = QNetwork("global_local+centering")
    twin.load_state_dict(other.state_dict())
    for (name, p), q in zip(twin.named_parameters(), twin.param_dict().values()):
        assert p is q and q.dtype == torch.bfloat16, name
    assert all(torch.equal(a, b.to(torch.bfloat16)) for a, b in zip(twin.param_dict().values(), other.parameters()))
    assert all(p is q for p, q in zip(net.parameters(), net.param_dict().values()))
