"""agents.fast.unpack: replay rows straight to bf16 channels-last branch tensors, against the torch path."""
import numpy as np
import pytest
import torch

from agents.fast import unpack
from agents.processing import branch_to_float, process_packed, views_to_float
from agents.replay import ReplayBuffer
from agents.fast.unpack import gather_float_views

needs_c = pytest.mark.skipif(not unpack.available(), reason=f"no C pass: {unpack.unavailable_reason()}")


def bits(x):
    return x.view(torch.int16)


def test_available_on_this_machine():
    """The C loop builds and passes its self-check here (unless the portable path is forced)."""
    from agents.fast.kernels import PORTABLE_ENV, portable_forced

    if portable_forced():
        assert not unpack.available() and PORTABLE_ENV in unpack.unavailable_reason()
    else:
        assert unpack.available(), unpack.unavailable_reason()


@needs_c
@pytest.mark.parametrize("c1,h,w,e,k,top", [
    (5, 21, 21, 5, 9, 10),    # RTN-Explorer's global branch: counts 0-9, energy last, 441 cells
    (5, 17, 17, 5, 1, 2),     # its local branch
    (5, 32, 32, 5, 1, 2),     # a whole map (variants without global-local)
    (5, 4, 4, 2, 16, 256),    # counts up to 255 (beyond the vector table): those blocks take the scalar loop
    (5, 3, 3, 5, 9, 10),      # fewer cells than a vector block
    (5, 7, 5, 0, 9, 40),      # energy first, 35 cells (an overlapping last block)
    (3, 6, 6, 1, 9, 10),      # four channels: the scalar loop
])
def test_c_pass_is_index_select_and_branch_to_float(c1, h, w, e, k, top):
    gen = torch.Generator().manual_seed(c1 * 1000 + h)
    binary = torch.randint(0, top, (50, c1, h, w), generator=gen, dtype=torch.int32).to(torch.uint8)
    energy = torch.randint(-32768, 32767, (50, 1, h, w), generator=gen, dtype=torch.int16)
    index = torch.from_numpy(np.random.default_rng(0).integers(0, 50, 40))
    ours = gather_float_views(binary, energy, index, k, 450, e, torch.bfloat16, channels_last=True)
    ref = branch_to_float(binary[index], energy[index], k, 450, e, torch.bfloat16, channels_last=True)
    assert ours.shape == ref.shape and ours.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(bits(ours), bits(ref))


@needs_c
def test_out_of_range_rows_are_refused():
    binary, energy = torch.zeros(4, 5, 3, 3, dtype=torch.uint8), torch.zeros(4, 1, 3, 3, dtype=torch.int16)
    with pytest.raises(IndexError, match="out of range for 4 rows"):
        gather_float_views(binary, energy, torch.tensor([0, 4]), 1, dtype=torch.bfloat16, channels_last=True)


@pytest.mark.parametrize("dtype,channels_last", [(torch.float32, True), (torch.bfloat16, False), (torch.float32, False)])
def test_other_requests_take_the_torch_path(dtype, channels_last):
    gen = torch.Generator().manual_seed(1)
    binary = torch.randint(0, 10, (8, 5, 5, 5), generator=gen, dtype=torch.int32).to(torch.uint8)
    energy = torch.randint(0, 4050, (8, 1, 5, 5), generator=gen, dtype=torch.int16)
    index = torch.tensor([7, 1, 1])
    ours = gather_float_views(binary, energy, index, 9, 450, 5, dtype, channels_last)
    # the C pass writes 16-bit channels-last only: a wrong route would show in the dtype, layout or values
    assert ours.dtype == dtype
    assert ours.is_contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    assert torch.equal(ours, branch_to_float(binary[index], energy[index], 9, 450, 5, dtype, channels_last))


@pytest.mark.parametrize("variant", ["global_local+centering", "none"])
def test_replay_float_views_are_views_to_float_of_the_packed_batch(variant):
    """ReplayBuffer.gather with a dtype gives views_to_float of the packed gather, for s and s'."""
    torch.manual_seed(0)
    buf = ReplayBuffer(64, variant, num_envs=2, num_uavs=2, seed=0)
    maps = (torch.rand(4, 6, 32, 32) < 0.3).float()
    maps[:, 5] = torch.randint(0, 451, (4, 32, 32)) / 450
    pos = torch.randint(0, 32, (4, 2))
    envs, uavs = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
    for step in range(5):
        buf.add(envs, uavs, process_packed(maps.roll(step, -1), pos, variant), np.full(4, 0.5), np.zeros(4, int),
                np.zeros(4), np.array([False, False, False, step == 4]))
    idx = buf.sample_indices(12)
    packed = buf.gather(idx)
    for dtype, cl in [(torch.bfloat16, True), (torch.float32, False)]:
        fl = buf.gather(idx, dtype, cl)
        for got, want in ((fl.views, packed.views), (fl.next_views, packed.next_views)):
            ref = views_to_float(want, variant, buf.g, energy_scale=buf.energy_scale, dtype=dtype, channels_last=cl)
            assert all(torch.equal(a, b) for a, b in zip(got, ref))
        assert torch.equal(fl.next_index, packed.next_index) and torch.equal(fl.action, packed.action)
