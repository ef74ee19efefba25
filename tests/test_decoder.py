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

    up = _Up(6, 3, norm="none", align="grid")
    x = torch.randn(1, 6, 3, 2, 4)
    direct = match_size(upsample2_grid_aligned(x), (5, 4, 8))
    expected = torch.relu(up.conv(direct))
    assert torch.allclose(up(x, (5, 4, 8)), expected, atol=1e-6)
