"""2D feature extractors; importing this package registers the built-in backbones."""

from atlas.backbones.base import BACKBONES
from atlas.backbones import census, light, ncc, resnet_fpn  # noqa: F401  (register the built-ins)
from atlas.backbones.census import Census
from atlas.backbones.light import Colour, ColourPool, LightFPN
from atlas.backbones.ncc import NormalisedPatches
from atlas.backbones.resnet_fpn import ResNet18FPN, ResNet34FPN, ResNet50FPN, ResNetFPN

__all__ = ["BACKBONES", "Census", "Colour", "ColourPool", "LightFPN", "NormalisedPatches", "ResNetFPN", "ResNet18FPN", "ResNet34FPN", "ResNet50FPN"]
