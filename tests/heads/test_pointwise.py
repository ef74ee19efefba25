"""The heads' 1x1x1 convolutions as matrix products: the same values and gradients as ``nn.Conv3d``."""

import pytest
import torch

from atlas.heads.base import pointwise_conv3d


def _inputs(channels, extra, memory_format, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, channels, 6, 5, 4, generator=g).to(memory_format=memory_format).requires_grad_()
    e = torch.randn(2, extra, 6, 5, 4, generator=g).requires_grad_() if extra else None
    return x, e


def _reference(conv, x, e):
    return conv(torch.cat([x, e.to(x.dtype)], dim=1) if e is not None else x)


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last_3d])
@pytest.mark.parametrize("cout,extra", [(1, 2), (1, 0), (21, 0), (3, 1)])
def test_float32_values_and_gradients_match_the_convolution(memory_format, cout, extra):
    torch.manual_seed(0)
    conv = torch.nn.Conv3d(16 + extra, cout, 1)
    x, e = _inputs(16, extra, memory_format)
    ref = _reference(conv, x, e)
    got = pointwise_conv3d(conv, x, e)
    assert got.shape == ref.shape == (2, cout, 6, 5, 4)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    g = torch.randn_like(ref)
    grads_ref = torch.autograd.grad(ref, [x, conv.weight, conv.bias] + ([e] if e is not None else []), g)
    grads_got = torch.autograd.grad(got, [x, conv.weight, conv.bias] + ([e] if e is not None else []), g)
    for a, b in zip(grads_got, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_bf16_autocast_matches_the_convolution_to_its_rounding():
    """Under CPU autocast both compute in bf16 (fp32 sums) and return bf16: equal up to one bf16 step."""
    torch.manual_seed(1)
    conv = torch.nn.Conv3d(18, 1, 1)
    x, e = _inputs(16, 2, torch.channels_last_3d, seed=3)
    xb = x.detach().to(torch.bfloat16).to(memory_format=torch.channels_last_3d).requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = _reference(conv, xb, e)
        got = pointwise_conv3d(conv, xb, e)
    assert got.dtype == ref.dtype == torch.bfloat16
    step = ref.float().abs().clamp(min=1e-3) * 2.0 ** -7  # one bf16 step (8 significant bits)
    assert bool(((got.float() - ref.float()).abs() <= step).all())
    g = torch.randn(ref.shape)
    (wr,) = torch.autograd.grad(ref.float(), [conv.weight], g)
    (wg,) = torch.autograd.grad(got.float(), [conv.weight], g)
    # The weight gradient is sum_v g[v] x[c, v] over the voxels. Both sides round g to bf16 and return a
    # bf16 sum (unit roundoff u = 2**-8 each, the inputs x already bf16), so each lies within 2 u S of the
    # exact sum, S = sum_v |g[v]| |x[c, v]|: the two within 4 u S. A bound from the inputs' own rounding,
    # not from what one instruction set's kernels happen to meet (AVX2 and AVX-512 kernels sum differently).
    full = torch.cat([xb.detach().float(), e.detach().float()], 1)
    s = (g.abs() * full.abs()).sum(dim=(0, 2, 3, 4)).view_as(wr)
    exact = (g.double() * full.double()).sum(dim=(0, 2, 3, 4)).view_as(wr)
    u = 2.0 ** -8
    assert bool(((wr.double() - exact).abs() <= 2 * u * s).all())
    assert bool(((wg.double() - exact).abs() <= 2 * u * s).all())
    assert bool(((wg - wr).abs() <= 4 * u * s).all())


def test_the_tsdf_head_output_is_unchanged():
    """The TSDF head (with the prior channels) gives what conv(cat(...)) + tanh gives."""
    from atlas.heads.tsdf import TSDFHead

    torch.manual_seed(2)
    head = TSDFHead([8, 4], [2, 1], use_prior=True)
    dec = [torch.randn(1, 8, 3, 3, 2), torch.randn(1, 4, 6, 6, 4)]
    prior = torch.randn(1, 2, 6, 6, 4)
    out = head(dec, {"voxel_size_m": 0.04, "prior": prior})
    coarse = torch.tanh(head.convs[0](torch.cat([dec[0], prior[..., ::2, ::2, ::2]], 1)))
    fine = torch.tanh(head.convs[1](torch.cat([dec[1], prior], 1)))
    keys = head.keys(0.04)
    torch.testing.assert_close(out[keys[0]], coarse, rtol=1e-5, atol=1e-6)
    clamped = coarse.abs().repeat_interleave(2, -1).repeat_interleave(2, -2).repeat_interleave(2, -3) >= 0.99
    torch.testing.assert_close(out[keys[1]][~clamped], fine[~clamped], rtol=1e-5, atol=1e-6)


def test_rejects_a_convolution_that_is_not_pointwise():
    with pytest.raises(ValueError, match="1x1x1"):
        pointwise_conv3d(torch.nn.Conv3d(4, 1, 3), torch.randn(1, 4, 3, 3, 3))
    with pytest.raises(ValueError, match="input channels"):
        pointwise_conv3d(torch.nn.Conv3d(4, 1, 1), torch.randn(1, 3, 3, 3, 3))
