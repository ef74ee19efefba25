"""Importers: posed images from other tools -> a scene folder in the custom folder format.

The custom folder format is ScanNet's export layout with depth optional
(``docs/data.md``)::

    color/<i>.jpg|.png               the images, i = 0, 1, ... (sorted by the source's image name)
    pose/<i>.txt                     camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward)
    intrinsic/intrinsic_color.txt    K (3x3 or 4x4) shared by all images, or
    intrinsic/color/<i>.txt          K of image i (when the cameras differ)
    depth/<i>.png                    optional uint16 depth, millimetres, 0 = invalid (evaluation / checks only)
    intrinsic/intrinsic_depth.txt    K of the depth images (with depth)
    import.json                      where each frame came from, and the conversions applied

Each importer converts its source's conventions (world-to-camera, OpenGL
camera axes, Y-up worlds) to these and writes the scene atomically: it is
built in a hidden folder next to the destination and renamed into place when
complete. Metric scale and a Z-up world cannot always be known from the
source; ``python -m atlas.data.check scene=...`` reports and fixes them.
"""

from atlas.data.importers.arkit import import_arkit
from atlas.data.importers.colmap import import_colmap, read_colmap_model, write_colmap_model
from atlas.data.importers.common import ImportedFrame, write_imported_scene
from atlas.data.importers.transforms import import_transforms, write_transforms

IMPORTERS = {"colmap": import_colmap, "transforms": import_transforms, "arkit": import_arkit}

__all__ = [
    "IMPORTERS",
    "ImportedFrame",
    "import_arkit",
    "import_colmap",
    "import_transforms",
    "read_colmap_model",
    "write_colmap_model",
    "write_imported_scene",
    "write_transforms",
]


def _register() -> None:
    """Register one dataset per importer in ``atlas.datasets``: scenes folders read as
    ``SceneDataset``, made from raw captures by ``from_raw`` (what ``prepare_data.py dataset=NAME`` calls)."""
    from atlas.data.base import DATASETS
    from atlas.data.scenes import SceneDataset

    for name, fn in IMPORTERS.items():
        cls = type(f"{name.capitalize()}Scenes", (SceneDataset,), {
            "from_raw": staticmethod(fn), "__module__": __name__,
            "__doc__": f"Scene folders imported by :func:`{fn.__module__}.{fn.__name__}` (``from_raw``)."})
        cls.__qualname__ = cls.__name__
        globals()[cls.__name__] = cls  # importable (and picklable) as atlas.data.importers.<Name>Scenes
        DATASETS.add(name, cls)


_register()
