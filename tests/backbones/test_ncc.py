"""The normalised-patch backbone against a per-pixel loop, and its variance as the NCC cost."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atlas.backbones import BACKBONES
from atlas.backbones.census import LUMA
from atlas.backbones.ncc import NormalisedPatches, patch_offsets


def _reference(images: np.ndarray, size: int, step: int, eps: float) -> np.ndarray:
    """Each pixel's patch (edge pixels replicated), its mean taken away, divided by its regularised norm."""
    N, _, H, W = images.shape
    grey = np.tensordot(np.asarray(LUMA), images, axes=([0], [1]))  # (N, H, W)
    offsets = patch_offsets(size, step)
    out = np.zeros((N, len(offsets), H, W))
    for n in range(N):
        for y in range(H):
            for x in range(W):
                s = np.array([grey[n, min(max(y + dy, 0), H - 1), min(max(x + dx, 0), W - 1)] for dy, dx in offsets])
                c = s - s.mean()
                out[n, :, y, x] = c / np.sqrt((c ** 2).sum() + len(s) * eps ** 2)
    return out


def test_patch_offsets_are_the_centred_grid():
    assert patch_offsets(3, 2) == [(-2, -2), (-2, 0), (-2, 2), (0, -2), (0, 0), (0, 2), (2, -2), (2, 0), (2, 2)]
    assert len(patch_offsets(5, 1)) == 25 and patch_offsets(5, 1)[12] == (0, 0)


@pytest.mark.parametrize("size,step,eps", [(3, 1, 0.01), (3, 2, 0.002), (5, 1, 0.05)])
def test_patches_match_a_per_pixel_loop(size, step, eps):
    images = torch.rand(2, 3, 9, 11, generator=torch.Generator().manual_seed(size + step))
    net = NormalisedPatches(size=size, step=step, eps=eps)
    out = net(images)
    assert out.shape == (2, size * size, 9, 11) and net.out_channels == size * size
    assert np.allclose(out.numpy(), _reference(images.double().numpy(), size, step, eps), atol=1e-5)


def test_variance_over_views_is_one_minus_the_ncc():
    """For two frames, half the squared distance of the features is 1 - NCC of the patches (textured, eps small)."""
    g = torch.Generator().manual_seed(1)
    a = torch.rand(1, 1, 7, 7, generator=g).expand(1, 3, 7, 7)
    b = (0.5 * a + 0.3 * torch.rand(1, 1, 7, 7, generator=g)).expand(1, 3, 7, 7)  # correlated, not equal
    net = NormalisedPatches(size=3, step=1, eps=1e-6)
    fa, fb = net(a.double())[0, :, 3, 3], net(b.double())[0, :, 3, 3]
    pa, pb = a[0, 0, 2:5, 2:5].double().flatten(), b[0, 0, 2:5, 2:5].double().flatten()
    ncc = torch.corrcoef(torch.stack([pa, pb]))[0, 1]
    assert 0.05 < ncc < 0.95
    assert torch.allclose(0.5 * (fa - fb).square().sum(), 1 - ncc, atol=1e-6)
    mean = 0.5 * (fa + fb)  # the variance over the two views, summed over the channels
    assert torch.allclose(0.5 * ((fa - mean).square() + (fb - mean).square()).sum(), (1 - ncc) / 2, atol=1e-6)


def test_a_frames_gain_and_offset_leave_textured_patches_unchanged():
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, 3, 16, 16, generator=g) * 0.6 + 0.2
    net = NormalisedPatches(eps=0.002)
    a = net(images)
    assert torch.allclose(a, net(images + 0.1), atol=1e-5)  # an offset: exactly, up to rounding
    assert torch.allclose(a, net(images * 0.7), atol=2e-3)  # a gain: up to eps against the patch's spread
    flat = net(torch.full((1, 3, 8, 8), 0.4))
    assert flat.abs().max() < 1e-4  # a flat patch reads 0 (up to rounding), not a random direction


def test_ncc_refuses_bad_settings_and_builds_from_its_yaml():
    for bad in ({"size": 4}, {"size": 1}, {"size": 2.5}):
        with pytest.raises(ValueError, match="size"):
            NormalisedPatches(**bad)
    with pytest.raises(ValueError, match="step"):
        NormalisedPatches(step=0)
    with pytest.raises(ValueError, match="eps"):
        NormalisedPatches(eps=0)
    with pytest.raises(ValueError, match="shape"):
        NormalisedPatches()(torch.rand(1, 1, 8, 8))
    from omegaconf import OmegaConf

    from atlas.plugins.testing import check_backbone
    from conftest import CONF_DIR

    net = BACKBONES.build(dict(OmegaConf.load(f"{CONF_DIR}/backbone/ncc.yaml")))
    assert isinstance(net, NormalisedPatches) and (net.size, net.step, net.eps) == (3, 2, 0.002) and net.out_channels == 9
    check_backbone(net)  # the author kit's contract: shapes, finite, differentiable, fixed
