"""Output heads; importing this package registers the built-in ones."""

from .base import HEADS, Head
from . import semseg, tsdf  # noqa: F401  (register the built-ins)
from .semseg import SemSegHead
from .tsdf import TSDFHead

__all__ = ["HEADS", "Head", "SemSegHead", "TSDFHead"]
