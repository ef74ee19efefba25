"""2D feature extractors; importing this package registers the built-in backbones."""

from .base import BACKBONES
from . import light, resnet_fpn  # noqa: F401  (register the built-ins)
from .light import Colour, ColourPool, LightFPN
from .resnet_fpn import ResNet18FPN, ResNet34FPN, ResNet50FPN, ResNetFPN

__all__ = ["BACKBONES", "Colour", "ColourPool", "LightFPN", "ResNetFPN", "ResNet18FPN", "ResNet34FPN", "ResNet50FPN"]
