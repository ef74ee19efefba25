"""Output heads; importing this package registers the built-in ones."""

from atlas.heads.base import HEADS, Head
from atlas.heads import semseg, tsdf  # noqa: F401  (register the built-ins)
from atlas.heads.semseg import SemSegHead
from atlas.heads.tsdf import TSDFHead

__all__ = ["HEADS", "Head", "SemSegHead", "TSDFHead"]
