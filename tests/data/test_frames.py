"""Frames of a sample: images resized as PIL resizes them (batched through torch's kernel where it gives the same
bytes), intrinsics rescaled with them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atlas.data import scenes as S


def _images(n: int, w: int, h: int, seed: int = 0) -> list:
    """Noise, a smooth ramp and flat extremes: every rounding case of the filter, and its clamping."""
    rng = np.random.default_rng(seed)
    out = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]
    ramp = (np.add.outer(np.arange(h) * 255 // max(h - 1, 1), np.arange(w) * 255 // max(w - 1, 1)) // 2)
    out.append(np.repeat(ramp[..., None], 3, axis=2).astype(np.uint8))
    out.append(np.full((h, w, 3), 255, np.uint8))
    out.append(np.zeros((h, w, 3), np.uint8))
    return out


def _pil(images, w, h) -> torch.Tensor:
    return torch.stack([torch.from_numpy(S.resize_image(im, np.eye(3), (w, h))[0].copy()).permute(2, 0, 1)
                        for im in images])


@pytest.mark.parametrize("src,dst", [((320, 240), (160, 120)), ((320, 240), (80, 60)), ((64, 48), (64, 48)),
                                     ((40, 30), (80, 60)), ((320, 240), (64, 48)), ((97, 61), (40, 30)),
                                     ((130, 98), (64, 48))])
def test_resize_images_gives_pil_bytes(src, dst):
    """Whichever kernel runs (torch's where it was found to agree for this pair of sizes, else PIL's), the batch is
    PIL's bilinear resize of each image, byte for byte: halving and quartering, no change, doubling, and ratios
    torch's kernel rounds differently on some CPUs (1/5, odd sizes)."""
    images = _images(3, *src, seed=sum(src))
    got = S.resize_images(images, dst)
    assert got.dtype == torch.uint8 and got.shape == (len(images), 3, dst[1], dst[0]) and got.is_contiguous()
    assert torch.equal(got, _pil(images, *dst))


def test_the_check_sends_a_disagreeing_kernel_to_pil(monkeypatch):
    """A torch kernel that differs from PIL for a pair of sizes (here: one value off) is found by the check and
    not used: the batch is still PIL's bytes."""
    real = S._torch_resize

    def off_by_one(images, w, h):
        out = real(images, w, h).clone()
        out[..., 0, 0] = out[..., 0, 0] ^ 1
        return out

    monkeypatch.setattr(S, "_torch_resize", off_by_one)
    monkeypatch.setattr(S, "_TORCH_RESIZE_EXACT", {})
    images = _images(2, 320, 240)
    assert not S.torch_resize_matches_pil((320, 240), (160, 120))
    assert torch.equal(S.resize_images(images, (160, 120)), _pil(images, 160, 120))
    # the verdict is kept per pair of sizes: the real kernel is only used again after a fresh check
    assert S._TORCH_RESIZE_EXACT == {(320, 240, 160, 120): False}
    monkeypatch.setattr(S, "_torch_resize", real)
    assert not S.torch_resize_matches_pil((320, 240), (160, 120))
    monkeypatch.setattr(S, "_TORCH_RESIZE_EXACT", {})
    calls = []
    monkeypatch.setattr(S, "_torch_resize", lambda *a: calls.append(1) or real(*a))
    verdict = S.torch_resize_matches_pil((320, 240), (160, 120))
    assert calls and S._TORCH_RESIZE_EXACT == {(320, 240, 160, 120): verdict}
    assert torch.equal(S.resize_images(images, (160, 120)), _pil(images, 160, 120))


def test_resize_images_refuses_mixed_sizes():
    with pytest.raises(ValueError, match="several sizes"):
        S.resize_images([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 9, 3), np.uint8)], (4, 4))
    assert S.resize_images([], (4, 3)).shape == (0, 3, 3, 4)


class _Scene:
    """A scene whose frames have two sizes (and per-frame intrinsics), like an import of mixed captures."""

    def __init__(self):
        self.frames = {i: _images(0, 80, 60, seed=i)[0] if i % 2 else _images(1, 120, 90, seed=i)[0]
                       for i in range(5)}

    def color_intrinsics(self, i):
        h, w = self.frames[i].shape[:2]
        return np.array([[w * 0.9 + i, 0, w / 2 - 0.5], [0, w * 0.9 + i, h / 2 - 0.5], [0, 0, 1]], np.float64)

    def read_color(self, i):
        return self.frames[i]

    def read_pose(self, i):
        P = np.eye(4)
        P[:3, 3] = (i, -i, 0.5 * i)
        return P


def test_load_frames_equals_resize_image_frame_by_frame():
    """load_frames' batched resizing gives what resize_image gives frame by frame (images and K), with frames of
    two sizes in one call, in the order asked for; uint8 or [0, 1] floats."""
    scene, ids, size = _Scene(), [3, 0, 4, 1, 2], (64, 48)
    got = S.load_frames(scene, ids, size, as_uint8=True)
    for t, i in enumerate(ids):
        img, K = S.resize_image(scene.read_color(i), scene.color_intrinsics(i), size)
        assert torch.equal(got["images"][t], torch.from_numpy(img.copy()).permute(2, 0, 1)), i
        assert torch.equal(got["intrinsics"][t], torch.as_tensor(K, dtype=torch.float32)), i
        assert torch.equal(got["cam_to_world"][t], torch.as_tensor(scene.read_pose(i), dtype=torch.float32)), i
    as_float = S.load_frames(scene, ids, size)
    assert torch.equal(as_float["images"], got["images"].float() / 255.0)


def _jpeg(tmp_path, name, image, mode="RGB", **save):
    from PIL import Image

    p = tmp_path / name
    Image.fromarray(image).convert(mode).save(p, format="JPEG", **save)
    return p


@pytest.mark.parametrize("subsampling", [0, 1, 2])  # 4:4:4, 4:2:2, 4:2:0
@pytest.mark.parametrize("size", [(64, 48), (33, 17)])  # odd sizes: partial blocks and upsampling at the edge
def test_jpeg_colour_frames_decode_to_pils_bytes(tmp_path, subsampling, size):
    """read_image(..., "RGB") of a plain JPEG (torchvision's decoder) gives PIL's bytes, for every chroma
    subsampling, several qualities and sizes that are not whole blocks."""
    from PIL import Image

    from atlas.data.scene import _plain_jpeg, read_image

    rng = np.random.default_rng(subsampling)
    w, h = size
    smooth = np.stack([*np.meshgrid(np.linspace(0, 255, w), np.linspace(0, 255, h)), np.full((h, w), 128.0)], -1)
    for q, image in ((95, rng.integers(0, 256, (h, w, 3), dtype=np.uint8)), (60, smooth.astype(np.uint8))):
        p = _jpeg(tmp_path, f"{q}.jpg", image, quality=q, subsampling=subsampling)
        assert _plain_jpeg(p.read_bytes())
        with Image.open(p) as im:
            want = np.array(im.convert("RGB"))
        got = read_image(p, "RGB")
        assert got.dtype == np.uint8 and got.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(got, want)


def test_other_jpegs_and_broken_files_go_to_pil(tmp_path):
    """Progressive, greyscale and CMYK JPEGs are left to PIL (same result as PIL by construction); a truncated or
    non-JPEG file with a .jpg name still gets read_image's error naming it."""
    from PIL import Image

    from atlas.data.scene import _plain_jpeg, read_image
    from atlas.runtime.io import DataError

    image = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    for name, mode, save in (("prog.jpg", "RGB", {"progressive": True}), ("grey.jpg", "L", {}),
                             ("cmyk.jpg", "CMYK", {})):
        p = _jpeg(tmp_path, name, image, mode=mode, **save)
        assert not _plain_jpeg(p.read_bytes()), name
        with Image.open(p) as im:
            np.testing.assert_array_equal(read_image(p, "RGB"), np.array(im.convert("RGB")))
    good = _jpeg(tmp_path, "good.jpg", image).read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(good[:200])
    png = tmp_path / "png.jpg"
    Image.fromarray(image).save(png, format="PNG")
    assert not _plain_jpeg(png.read_bytes())
    np.testing.assert_array_equal(read_image(png, "RGB"), image)
    with pytest.raises(DataError, match="cut.jpg"):
        read_image(cut, "RGB")
