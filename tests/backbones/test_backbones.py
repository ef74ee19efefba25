"""Backbones: output shapes / strides, local weight loading, clear errors."""

from __future__ import annotations

import pytest
import torch
import torchvision

from atlas.backbones import BACKBONES, ColourPool, LightFPN, ResNetFPN


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.mark.parametrize("name", ["resnet18_fpn", "resnet34_fpn", "resnet50_fpn"])
def test_resnet_fpn_shapes(name: str) -> None:
    model = BACKBONES.build({"name": name, "fpn_channels": 32, "merge_channels": 16}).eval()
    assert model.stride == 4 and model.out_channels == 32
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 96))
    assert out.shape == (1, 32, 16, 24)
    assert torch.isfinite(out).all()


def test_resnet_fpn_non_multiple_of_32_is_padded_and_cropped() -> None:
    model = BACKBONES.build({"name": "resnet18_fpn", "out_channels": 8, "fpn_channels": 16, "merge_channels": 16}).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 40, 52))
    assert out.shape == (2, 8, 10, 13)
    with pytest.raises(ValueError, match="multiple of the backbone stride"):
        model(torch.rand(1, 3, 42, 52))


@pytest.mark.parametrize("norm", ["gn", "frozen_bn"])
def test_resnet_fpn_norms_train_step(norm: str) -> None:
    model = ResNetFPN(depth=18, fpn_channels=16, merge_channels=16, norm=norm)
    out = model(torch.rand(1, 3, 64, 64))  # P5 of a 32x32 image would be 1x1: too small for GroupNorm
    out.mean().backward()
    assert model.project.weight.grad is not None
    assert model.trunk.conv1.weight.grad is not None


def test_resnet_fpn_weights_round_trip(tmp_path) -> None:
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)  # includes fc.* keys: ignored
    model = BACKBONES.build({"name": "resnet18_fpn", "weights": str(path), "fpn_channels": 16, "merge_channels": 16})
    ref = reference.state_dict()
    for key, value in model.trunk.state_dict().items():
        assert torch.equal(value, ref[key]), key

    frozen = ResNetFPN(depth=18, weights=str(path), norm="frozen_bn", fpn_channels=16, merge_channels=16)
    assert torch.equal(frozen.trunk.bn1.running_var, ref["bn1.running_var"])


def test_resnet_fpn_bad_weights(tmp_path) -> None:
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ResNetFPN(depth=18, weights=str(missing))
    wrong = tmp_path / "resnet34.pth"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), wrong)
    with pytest.raises(ValueError, match="resnet34.pth"):
        ResNetFPN(depth=18, weights=str(wrong), fpn_channels=16, merge_channels=16)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pth"):
        ResNetFPN(depth=18, weights=str(garbage))
    with pytest.raises(ValueError, match="depth"):
        ResNetFPN(depth=101)


def test_light_fpn_shapes_and_grad() -> None:
    model = BACKBONES.build({"name": "light_fpn"})
    assert isinstance(model, LightFPN) and model.stride == 4 and model.out_channels == 32
    x = torch.rand(2, 3, 56, 40)  # 56 is not a multiple of 16: levels are resized
    out = model(x)
    assert out.shape == (2, 32, 14, 10)
    out.square().mean().backward()
    assert all(p.grad is not None for p in model.parameters())


def test_light_fpn_weights_round_trip(tmp_path) -> None:
    a = LightFPN(out_channels=8, width=8, fpn_channels=16)
    path = tmp_path / "light.pth"
    torch.save(a.state_dict(), path)
    b = LightFPN(out_channels=8, width=8, fpn_channels=16, weights=str(path)).eval()
    a.eval()
    x = torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        assert torch.equal(a(x), b(x))
    with pytest.raises(ValueError, match="light.pth"):
        LightFPN(out_channels=16, width=8, fpn_channels=16, weights=str(path))
    with pytest.raises(FileNotFoundError):
        LightFPN(weights=str(tmp_path / "missing.pth"))


def test_colour_pool_is_the_pooled_normalised_image() -> None:
    model = BACKBONES.build({"name": "colour_pool"})
    assert isinstance(model, ColourPool) and model.stride == 4 and model.out_channels == 3
    assert list(model.parameters()) == []
    x = torch.rand(2, 3, 8, 12)
    out = model(x)
    assert out.shape == (2, 3, 2, 3)
    # pixel (1, 2) of the output: the mean of the 4x4 block rows 4..7, columns 8..11, normalised per channel
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    ref = ((x[1, :, 4:8, 8:12] - mean[:, None, None]) / std[:, None, None]).mean((1, 2))
    assert torch.allclose(out[1, :, 1, 2], ref, atol=1e-6)
    with pytest.raises(ValueError, match="multiple"):
        model(torch.rand(1, 3, 6, 8))


def test_colour_pool_stride_one_is_the_normalised_image() -> None:
    model = BACKBONES.build({"name": "colour_pool", "stride": 1})
    assert model.stride == 1 and model.input_multiple == 1
    images = torch.rand(2, 3, 5, 7)
    out = model(images)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(out, (images - mean) / std)
    with pytest.raises(ValueError, match="stride"):
        BACKBONES.build({"name": "colour_pool", "stride": 0})
