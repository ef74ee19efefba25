"""Training-frame degradation (``dataset.photometric``): each piece against its analytic effect."""

import math

import numpy as np
import pytest
import torch

from atlas.data.photometric import Photometric, motion_blur, vignette


def _frames(T=4, H=12, W=16, value=0.5):
    return torch.full((T, 3, H, W), value)


def test_all_zero_or_missing_config_is_no_augmentation():
    assert Photometric.from_config(None) is None
    assert Photometric.from_config({}) is None
    assert Photometric.from_config({"exposure": 0, "noise": 0.0}) is None


@pytest.mark.parametrize("bad", [{"exposur": 0.1}, {"noise": -0.1}, {"blur": 1.5}, {"exposure": float("nan")}])
def test_bad_config_names_the_problem(bad):
    with pytest.raises(ValueError, match="photometric"):
        Photometric.from_config(bad)


def test_exposure_is_one_gain_per_frame_drawn_from_the_generator():
    p = Photometric(exposure=0.3)
    x = _frames(value=0.4)
    out = p(x, np.random.default_rng(5))
    gains = np.exp(np.random.default_rng(5).normal(0.0, 0.3, (4, 1)))[:, 0]
    for t in range(4):
        want = min(1.0, 0.4 * gains[t])
        assert torch.allclose(out[t], torch.full_like(out[t], round(want * 255) / 255), atol=1e-6)


def test_white_balance_is_one_gain_per_frame_and_channel():
    out = Photometric(white_balance=0.1)(_frames(T=2, value=0.3), np.random.default_rng(1))
    per = out.amax(dim=(2, 3))
    assert torch.equal(per, out.amin(dim=(2, 3)))  # constant over each frame's channel
    assert len(set(per.flatten().tolist())) > 1


def test_vignetting_is_one_in_the_centre_and_one_minus_k_in_the_corners():
    v = vignette(1001, 1001, 0.4)
    assert v[500, 500] == pytest.approx(1.0, abs=1e-6)
    assert v[0, 0] == pytest.approx(0.6, abs=2e-3) and v[-1, -1] == pytest.approx(0.6, abs=2e-3)
    assert float(v.min()) >= 0.6 - 1e-6 and torch.allclose(v, v.flip(0)) and torch.allclose(v, v.flip(1))


def test_motion_blur_averages_shifted_copies_and_keeps_a_constant():
    img = torch.zeros(1, 5, 7)
    img[0, 2, 3] = 1.0
    out = motion_blur(img, 3, 0.0)  # horizontal: the dot spreads over 3 columns to its left, 1/3 each
    assert torch.allclose(out[0, 2, 1:4], torch.full((3,), 1 / 3))
    assert float(out.sum()) == pytest.approx(1.0)
    flat = torch.full((3, 6, 6), 0.7)
    assert torch.allclose(motion_blur(flat, 2, 1.0), flat)


def test_noise_has_zero_mean_and_the_drawn_level():
    torch.manual_seed(0)
    x = _frames(T=2, H=200, W=200, value=0.5)
    out = Photometric(noise=0.04)(x, np.random.default_rng(3))
    s = np.random.default_rng(3).uniform(0.0, 0.04)
    d = (out - 0.5).flatten()
    assert abs(float(d.mean())) < 1e-3
    # the drawn level at x = 0.5, plus the 8-bit rounding (uniform over one step: variance 1 / (12 * 255^2))
    assert float(d.std()) == pytest.approx(math.sqrt(s ** 2 * 0.75 + 1 / (12 * 255 ** 2)), rel=0.03)


def test_output_is_8_bit_in_range_and_seeded():
    p = Photometric(exposure=0.5, white_balance=0.1, vignetting=0.4, noise=0.03, blur=0.5)
    x = torch.rand(5, 3, 12, 16)
    a, b = p(x, np.random.default_rng(9)), p(x, np.random.default_rng(9))
    assert torch.equal(a, b)
    assert float(a.min()) >= 0 and float(a.max()) <= 1
    assert torch.allclose(a * 255, torch.round(a * 255), atol=1e-4)
    assert not torch.equal(a, p(x, np.random.default_rng(10)))


def test_the_dataset_degrades_training_frames_only(tmp_path):
    from atlas.data.synthetic import generate_scenes
    from atlas.data.scenes import SceneDataset

    generate_scenes(tmp_path, 1, seed=3, gt_voxel_sizes_m=[0.16], num_frames=6, width=32, height=24)
    kw = dict(num_frames=3, image_size=(32, 24), voxel_size_m=0.16, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])
    plain = SceneDataset(str(tmp_path), **kw)
    aug = SceneDataset(str(tmp_path), photometric={"exposure": 0.5, "noise": 0.05}, **kw)
    torch.manual_seed(1)
    a = plain[0]
    torch.manual_seed(1)
    b = aug[0]
    assert torch.equal(a["cam_to_world"], b["cam_to_world"])  # the same frames and placement
    assert not torch.equal(a["images"], b["images"])
    val_plain = SceneDataset(str(tmp_path), split="val", **kw)[0]
    val_aug = SceneDataset(str(tmp_path), split="val", photometric={"exposure": 0.5}, **kw)[0]
    assert torch.equal(val_plain["images"], val_aug["images"])
