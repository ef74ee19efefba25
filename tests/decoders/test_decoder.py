"""3D encoder-decoder: shapes, channels / scales, gradients, grid alignment."""

from __future__ import annotations

import pytest
import torch

from atlas.decoders import DECODERS, EncoderDecoder3d
from atlas.decoders.encoder_decoder import match_size, upsample2_grid_aligned
from atlas.geometry.grid import VoxelGrid


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def test_paper_config_declares_channels_and_scales() -> None:
    dec = DECODERS.build({"name": "encoder_decoder"}, in_channels=32)
    assert dec.out_channels == [128, 64, 32]
    assert dec.scales == [4, 2, 1]
    assert sum(isinstance(m, torch.nn.BatchNorm3d) for m in dec.modules()) > 0


@pytest.mark.parametrize("dims", [(16, 16, 8), (24, 16, 8), (20, 12, 10)])
@pytest.mark.parametrize(
    "cfg",
    [
        dict(channels=(4, 8, 16, 32), encoder_blocks=(1, 1, 1, 1), decoder_blocks=(1, 1, 1)),
        dict(channels=(4, 8, 16), encoder_blocks=(0, 1, 2), decoder_blocks=(2, 0)),
    ],
)
def test_shapes_follow_the_grid(dims, cfg) -> None:
    dec = EncoderDecoder3d(in_channels=5, **cfg)
    out = dec(torch.randn(2, 5, *dims))
    assert len(out) == len(cfg["channels"]) - 1 == len(dec.scales) == len(dec.out_channels)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, dims)
    for y, c, s in zip(out, dec.out_channels, dec.scales):
        assert y.shape == (2, c, *grid.downsample(s).dims)


def test_gradient_flows_to_every_parameter() -> None:
    dec = EncoderDecoder3d(in_channels=3, channels=(4, 8, 16), encoder_blocks=(1, 1, 1), decoder_blocks=(1, 1))
    x = torch.randn(1, 3, 8, 8, 8, requires_grad=True)
    out = dec(x)
    sum(y.square().mean() for y in out).backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for name, p in dec.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


@pytest.mark.parametrize("norm", ["gn", "none"])
def test_other_norms(norm: str) -> None:
    dec = EncoderDecoder3d(in_channels=2, channels=(4, 8), encoder_blocks=(1, 1), decoder_blocks=(1,), norm=norm)
    out = dec(torch.randn(1, 2, 8, 6, 4))
    assert [tuple(y.shape) for y in out] == [(1, 4, 8, 6, 4)] and dec.scales == [1]


def test_groupnorm_is_not_tiled_because_a_tile_would_be_normalised_by_its_own_statistics() -> None:
    gn = EncoderDecoder3d(in_channels=2, channels=(4, 8), encoder_blocks=(1, 1), decoder_blocks=(1,), norm="gn").eval()
    bn = EncoderDecoder3d(in_channels=2, channels=(4, 8), encoder_blocks=(1, 1), decoder_blocks=(1,), norm="bn")
    assert not gn.supports_tiling and bn.supports_tiling
    x = torch.randn(1, 2, 8, 8, 8)
    x[..., :4] *= 5.0  # two halves with other statistics: a half's GroupNorm differs from the whole's
    with torch.no_grad():
        whole = gn(x)[-1]
        half = gn(x[..., :4])[-1]
    assert not torch.allclose(whole[..., :2], half[..., :2], atol=1e-3)


def test_bad_configs() -> None:
    with pytest.raises(ValueError, match="decoder_blocks"):
        EncoderDecoder3d(4, channels=(4, 8, 16), encoder_blocks=(1, 1, 1), decoder_blocks=(1,))
    with pytest.raises(ValueError, match="encoder_blocks"):
        EncoderDecoder3d(4, channels=(4, 8, 16), encoder_blocks=(1, 1), decoder_blocks=(1, 1))
    with pytest.raises(ValueError, match="expected a volume"):
        EncoderDecoder3d(4, channels=(4, 8), encoder_blocks=(1, 1), decoder_blocks=(1,))(torch.zeros(1, 3, 4, 4, 4))


def test_upsampling_is_grid_aligned() -> None:
    # along one axis: fine j <- coarse j / 2, last coarse voxel replicated
    coarse = torch.tensor([0.0, 2.0, 6.0]).view(1, 1, 3, 1, 1).expand(1, 1, 3, 2, 2)
    fine = upsample2_grid_aligned(coarse)
    assert fine.shape == (1, 1, 6, 4, 4)
    assert torch.allclose(fine[0, 0, :, 1, 3], torch.tensor([0.0, 1.0, 2.0, 4.0, 6.0, 6.0]))
    assert match_size(fine, (5, 3, 4)).shape == (1, 1, 5, 3, 4)
    assert match_size(fine, (7, 4, 4))[0, 0, 6].abs().sum() == 0


def test_conv_before_upsampling_equals_conv_after() -> None:
    from atlas.decoders.encoder_decoder import _Up

    up = _Up(6, 3, norm="none")
    x = torch.randn(1, 6, 3, 2, 4)
    direct = match_size(upsample2_grid_aligned(x), (5, 4, 8))
    expected = torch.relu(up.conv(direct))
    assert torch.allclose(up(x, (5, 4, 8)), expected, atol=1e-6)


# -- memory-bounded (tiled) decoding against the dense pass ------------------------------------------


def _randomise_batchnorm(module: torch.nn.Module) -> None:
    """Non-trivial running statistics and affine parameters, so eval-mode batchnorm is not the identity."""
    gen = torch.Generator().manual_seed(1)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.3)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=gen) * 0.5 + 1)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen) * 0.2)


TILED_CFGS = [
    dict(channels=(4, 8, 16, 32), encoder_blocks=(1, 2, 1, 1), decoder_blocks=(1, 1, 2)),
    dict(channels=(4, 8, 16), encoder_blocks=(2, 1, 1), decoder_blocks=(1, 2)),
    dict(channels=(3, 6), encoder_blocks=(0, 1), decoder_blocks=(0,)),
]


@pytest.mark.parametrize("cfg", TILED_CFGS)
@pytest.mark.parametrize("dims,tile", [((24, 24, 20), (16, 8, 8)), ((33, 17, 12), (8, 16, 64)), ((16, 16, 8), (64, 64, 64))])
def test_tiled_decoding_equals_dense(cfg, dims, tile) -> None:
    dec = EncoderDecoder3d(in_channels=3, **cfg)
    _randomise_batchnorm(dec)
    dec.eval()
    x = torch.randn(1, 3, *dims)
    with torch.no_grad():
        dense = dec(x)
        tiled = dec.forward_tiled(x, tile)
    assert len(dense) == len(tiled)
    for a, b in zip(dense, tiled):
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-5), float((a - b).abs().max())


def test_tiled_halo_is_needed() -> None:
    # with a halo one conv short the tiles see the wrong neighbours: the test above is sensitive to it
    dec = EncoderDecoder3d(in_channels=3, **TILED_CFGS[0])
    _randomise_batchnorm(dec)
    dec.eval()
    x = torch.randn(1, 3, 40, 24, 20)
    h_enc, h_dec = dec.tile_halos
    with torch.no_grad():
        dense = dec(x)[-1]
        for halos in [(h_enc - 2, h_dec), (h_enc, h_dec - 2)]:
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(EncoderDecoder3d, "tile_halos", property(lambda self, h=halos: h))
                short = dec.forward_tiled(x, (16, 8, 8))[-1]
            assert (dense - short).abs().max() > 1e-4  # the exact halo agrees within 1e-5


def test_tiled_bf16_close_to_fp32() -> None:
    dec = EncoderDecoder3d(in_channels=3, **TILED_CFGS[0])
    _randomise_batchnorm(dec)
    dec.eval()
    x = torch.randn(1, 3, 24, 24, 16)
    with torch.no_grad():
        ref = dec(x)[-1]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = dec.forward_tiled(x, (16, 16, 8))[-1]
    rel = (low.float() - ref).norm() / ref.norm()
    assert rel < 3e-2


def test_tiled_decoding_needs_eval_mode_and_valid_tiles() -> None:
    dec = EncoderDecoder3d(in_channels=3, **TILED_CFGS[1])
    with pytest.raises(RuntimeError, match="eval"):
        dec.forward_tiled(torch.zeros(1, 3, 8, 8, 8))
    dec.eval()
    with pytest.raises(ValueError, match="tile_size"):
        dec.forward_tiled(torch.zeros(1, 3, 8, 8, 8), (8, 8))
    with pytest.raises(ValueError, match="expected a volume"):
        dec.forward_tiled(torch.zeros(1, 2, 8, 8, 8))


@pytest.mark.parametrize("heads", [["tsdf"], ["tsdf", "semseg"]])
def test_model_decode_tiled_equals_decode(heads) -> None:
    from atlas.model.module import AtlasModel

    cfg = {
        "backbone": {"name": "light_fpn"},
        "accumulator": {"name": "mean"},
        "decoder": {"name": "encoder_decoder", **TILED_CFGS[0]},
        "heads": {h: {} for h in heads},
        "voxel_size_m": 0.04,
    }
    model = AtlasModel(cfg)
    _randomise_batchnorm(model.decoder)
    # a steep coarse tsdf saturates some coarse voxels, so coarse-to-fine clamping takes part
    model.eval()
    C = model.decoder.in_channels
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (32, 24, 16))
    x = torch.randn(1, C, *grid.dims)
    conv = model.heads["tsdf"].convs[0]
    with torch.no_grad():
        pre = conv(model.decoder(x)[0])
        conv.weight.mul_(2 / pre.std())
        conv.bias.sub_(pre.median() * 2 / pre.std())
    weight = (torch.rand(1, 1, *grid.dims) > 0.3).float()
    with torch.no_grad():
        ref, ctx_ref = model.decode(x, [grid], weight)
        out, ctx = model.decode_tiled(x, [grid], weight, tile_size=(16, 8, 8))
    assert sorted(out) == sorted(ref)
    for k in ref:
        assert out[k].shape == ref[k].shape and torch.allclose(out[k], ref[k], atol=1e-5), k
    assert sorted(ctx["c2f_mask"]) == sorted(ctx_ref["c2f_mask"])
    fine = min(ctx_ref["c2f_mask"], key=lambda k: int(k.rsplit("_", 1)[1]))
    assert 0 < ctx_ref["c2f_mask"][fine].float().mean() < 1  # clamping happened, not everywhere
    for k, m in ctx_ref["c2f_mask"].items():
        assert torch.equal(ctx["c2f_mask"][k], m), k


@pytest.mark.parametrize("cfg", TILED_CFGS[:2])
def test_fused_inference_copy_matches(cfg) -> None:
    dec = EncoderDecoder3d(in_channels=3, **cfg)
    _randomise_batchnorm(dec)
    dec.eval()
    x = torch.randn(1, 3, 24, 16, 16)
    with torch.no_grad():
        ref = dec(x)
        fused = dec.fused_for_inference()
        assert not any(isinstance(m, torch.nn.BatchNorm3d) for m in fused.modules())
        assert any(isinstance(m, torch.nn.BatchNorm3d) for m in dec.modules())  # the original is untouched
        for a, b in zip(ref, fused(x)):
            assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
        for a, b in zip(ref, fused.forward_tiled(x, (8, 8, 8))):
            assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
        low = dec.fused_for_inference(torch.bfloat16)
        for a, b in zip(ref, low.forward_tiled(x, (16, 8, 8))):
            assert b.dtype == torch.bfloat16
            assert (b.float() - a).norm() / a.norm() < 3e-2


def test_model_decode_tiled_equals_decode_with_a_prior() -> None:
    from atlas.model.module import AtlasModel

    cfg = {
        "backbone": {"name": "colour"},
        "accumulator": {"name": "ray_cue", "mean": True, "variance": True},
        "decoder": {"name": "encoder_decoder", **TILED_CFGS[0]},
        "heads": {"tsdf": {"use_prior": True}, "semseg": {}},
        "voxel_size_m": 0.04,
    }
    model = AtlasModel(cfg)
    _randomise_batchnorm(model.decoder)
    model.eval()
    C = model.decoder.in_channels
    assert C == 3 * 2 + 2
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (32, 24, 16))
    x = torch.randn(1, C, *grid.dims)
    x[:, 6] = torch.rand(1, *grid.dims) * 2 - 1  # the prior tsdf channel
    weight = (torch.rand(1, 1, *grid.dims) > 0.3).float()
    prior = x[:, 6:8]  # ray_cue's prior: its ray channels, the last two of the volume (VolumeResult.prior)
    with torch.no_grad():
        ref, ctx_ref = model.decode(x, [grid], weight, prior)
        out, _ = model.decode_tiled(x, [grid], weight, tile_size=(16, 8, 8), prior=prior)
    assert ctx_ref["prior"] is prior
    for k in ref:
        assert out[k].shape == ref[k].shape and torch.allclose(out[k], ref[k], atol=1e-5), k


def test_channels_last_training_equals_the_default_layout() -> None:
    """``channels_last=True`` computes what the default layout computes. In fp32: outputs and every parameter's
    gradient in training mode equal (to summation order). Under bf16 autocast both layouts round, differently:
    each is as close to the fp32 result as the other (outputs and gradients, relative error of the norm)."""
    cfg = dict(channels=[8, 16, 32], encoder_blocks=[1, 1, 1], decoder_blocks=[1, 1])
    torch.manual_seed(0)
    plain = EncoderDecoder3d(5, **cfg).train()
    fast = EncoderDecoder3d(5, channels_last=True, **cfg).train()
    fast.load_state_dict(plain.state_dict())
    conv = fast.stem[0].weight
    assert conv.is_contiguous(memory_format=torch.channels_last_3d) and not conv.is_contiguous()
    x = torch.randn(2, 5, 16, 12, 8)

    def run(dec, bf16):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            outs = dec(x)
            loss = sum((o.float() * torch.linspace(-1, 1, o.numel()).reshape(o.shape)).sum() for o in outs)
        dec.zero_grad()
        loss.backward()
        return [o.float() for o in outs], {n: p.grad.clone() for n, p in dec.named_parameters()}

    ref_out, ref_grad = run(plain, False)
    out, grad = run(fast, False)
    for a, b in zip(ref_out, out):
        assert b.is_contiguous(memory_format=torch.channels_last_3d)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    for n, g in ref_grad.items():
        scale = float(g.abs().max()) or 1.0
        torch.testing.assert_close(g / scale, grad[n] / scale, rtol=0, atol=1e-4)

    def err(a, b):
        return float((a - b).norm() / b.norm().clamp(min=1e-12))

    (p_out, p_grad), (c_out, c_grad) = run(plain, True), run(fast, True)
    for r, a, b in zip(ref_out, p_out, c_out):
        assert err(b, r) < 0.05 and err(b, r) <= 2 * err(a, r) + 0.01
    for n, r in ref_grad.items():
        if float(r.norm()) > 0:
            assert err(c_grad[n], r) <= 2 * err(p_grad[n], r) + 0.05, n


def test_thin_volumes_convolve_in_float32_under_cpu_autocast():
    """The decoder's Conv3d runs in float32 under CPU autocast where the input is at most 2 voxels deep on an axis
    (oneDNN's bf16 weight gradient there is wrong on some CPUs, see the class): its weight gradient is then the
    float32 one, the same every run, with 2 threads; thicker inputs keep the bf16 convolution."""
    import torch

    from atlas.decoders.encoder_decoder import Conv3d

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        conv = Conv3d(64, 64, 3, padding=1, bias=False)
        x = torch.randn(1, 64, 2, 2, 1)
        ref = torch.autograd.grad(torch.nn.functional.conv3d(x, conv.weight, padding=1).square().sum(), conv.weight)[0]
        for _ in range(5):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                y = conv(x)
            assert y.dtype == torch.float32
            g = torch.autograd.grad(y.square().sum(), conv.weight)[0]
            assert torch.allclose(g, ref, rtol=1e-5, atol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert conv(torch.randn(1, 64, 4, 4, 4)).dtype == torch.bfloat16
    finally:
        torch.set_num_threads(before)
