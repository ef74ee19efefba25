"""The census backbone against a per-pixel loop, and its invariance to a frame's photometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.backbones import BACKBONES
from atlas.backbones.census import LUMA, Census, census_offsets


def _reference(images: np.ndarray, radius: int, points: int, softness: float) -> np.ndarray:
    """The soft census bits pixel by pixel, with edge pixels replicated."""
    N, _, H, W = images.shape
    grey = np.tensordot(np.asarray(LUMA), images, axes=([0], [1]))  # (N, H, W)
    offsets = census_offsets(radius, points)
    out = np.zeros((N, len(offsets), H, W))
    for n in range(N):
        for c, (dy, dx) in enumerate(offsets):
            for y in range(H):
                for x in range(W):
                    yy, xx = min(max(y + dy, 0), H - 1), min(max(x + dx, 0), W - 1)
                    out[n, c, y, x] = math.tanh((grey[n, yy, xx] - grey[n, y, x]) / softness)
    return out


@pytest.mark.parametrize("radius,points", [(1, 4), (2, 8), (3, 8)])
def test_census_bits_match_a_per_pixel_loop(radius, points):
    images = torch.rand(2, 3, 9, 11, generator=torch.Generator().manual_seed(radius))
    net = Census(radius=radius, points=points, softness=0.05)
    out = net(images)
    assert out.shape == (2, points, 9, 11) and net.out_channels == points
    ref = _reference(images.double().numpy(), radius, points, 0.05)
    assert np.allclose(out.numpy(), ref, atol=1e-5)


def test_census_appends_the_normalised_colour():
    images = torch.rand(1, 3, 6, 8, generator=torch.Generator().manual_seed(0))
    net = Census(colour=True)
    out = net(images)
    assert out.shape == (1, 11, 6, 8) and net.out_channels == 11
    colour = BACKBONES.build({"name": "colour"})(images)
    assert torch.allclose(out[:, 8:], colour) and torch.allclose(out[:, :8], Census()(images))


def test_clear_bits_survive_a_change_of_exposure_and_white_balance():
    """A gain, an offset and a colour cast keep the sign of every difference; bits well past the softness stay put."""
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, 3, 16, 16, generator=g) * 0.6 + 0.2
    grey = (images * torch.tensor(LUMA).view(1, 3, 1, 1)).sum(1, keepdim=True)
    images = grey.expand(1, 3, 16, 16).clone()  # a grey world: a colour cast is a per-channel gain
    cast = images * torch.tensor([1.3, 1.1, 0.9]).view(1, 3, 1, 1) * 0.8 + 0.05
    a, b = Census(softness=0.01)(images), Census(softness=0.01)(cast)
    clear = (a.abs() > 0.999) & (b.abs() > 0.999)
    assert clear.float().mean() > 0.6  # the rest: replicated borders (0) and differences near the softness
    assert torch.equal(torch.sign(a[clear]), torch.sign(b[clear]))
    flat = Census()(torch.full((1, 3, 8, 8), 0.4))
    assert torch.equal(flat, torch.zeros_like(flat))  # a flat patch reads 0, not a coin flip


def test_census_refuses_bad_settings_and_builds_from_its_yaml():
    with pytest.raises(ValueError, match="radius"):
        Census(radius=0)
    with pytest.raises(ValueError, match="points"):
        Census(points=6)
    with pytest.raises(ValueError, match="softness"):
        Census(softness=0)
    from omegaconf import OmegaConf

    from atlas.plugins.testing import check_backbone
    from conftest import CONF_DIR

    net = BACKBONES.build(dict(OmegaConf.load(f"{CONF_DIR}/backbone/census.yaml")))
    assert isinstance(net, Census) and net.softness == 0.01 and net.out_channels == 8
    check_backbone(net)  # the author kit's contract: shapes, finite, differentiable, fixed
