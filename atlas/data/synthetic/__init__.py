"""Procedural indoor scenes rendered into ScanNet's export layout.

Each scene is a rectangular or L-shaped room (walls, floor, ceiling, door /
window / picture patches on the walls) furnished with box-built furniture of
several NYU40 classes, scanned by a simulated hand-held camera. Everything is
a function of one integer seed, so the same seed gives byte-identical files.

Conventions (as everywhere in atlas):

* World frame: metric (metres), Z up; the floor is at ``z = 0`` and the room
  sits at a random position in x, y (code must not assume a fixed origin).
* Poses are camera-to-world 4x4 matrices of an OpenCV camera (x right, y down,
  z forward). Pixel ``(u, v)`` (integer column, row) looks along
  ``K^-1 (u, v, 1)`` -- the same convention as :class:`MeshRaycaster`.
* Intrinsics: ``fx = fy = 0.9 * width``, ``cx = width / 2``, ``cy = height / 2``.

Files written per scene ``<out>/synth_XXXX/`` (ScanNet's exporter layout)::

    color/<i>.jpg                 (H, W, 3) RGB, JPEG quality 90
    depth/<i>.png                 (H, W) uint16 millimetres along the camera z axis, 0 = no hit
    label-filt/<i>.png            (H, W) uint16 NYU40 id of the surface seen, 0 = none
    pose/<i>.txt                  4x4 camera-to-world, 4 lines of 4 numbers
    intrinsic/intrinsic_color.txt, intrinsic_depth.txt     4x4, K in the top-left 3x3
    intrinsic/extrinsic_color.txt, extrinsic_depth.txt     4x4 identity
    synth_XXXX_vh_clean_2.labels.ply   GT mesh: float x,y,z, uchar red,green,blue, ushort label
    gt/tsdf_XX.npz                optional ground truth volumes (:mod:`atlas.data.prepare`)
    scene.json                    index, written last: the scene is complete only once it exists

Command line (:mod:`.cli`)::

    python -m atlas.data.synthetic out=DIR num_scenes=N seed=S [width=320 height=240 ...]

Modules: :mod:`.mesh` (patches -> triangle meshes), :mod:`.textures` (materials,
procedural albedo), :mod:`.furniture` and :mod:`.room` (pieces of the layout),
:mod:`.layout` (:func:`build_scene`), :mod:`.render` (ray casting), :mod:`.writer`
(scenes on disk), :mod:`.cli`.
"""

from atlas.data.synthetic.cli import CLI_HELP, main
from atlas.data.synthetic.furniture import FURNITURE
from atlas.data.synthetic.layout import SceneModel, build_scene
from atlas.data.synthetic.mesh import MeshBuilder
from atlas.data.synthetic.render import Renderer, camera_intrinsics, shade
from atlas.data.synthetic.room import Room
from atlas.data.synthetic.textures import (
    PATTERN_CHECKER,
    PATTERN_COLOURFUL,
    PATTERN_NOISE,
    PATTERN_PLANKS,
    PATTERN_STRIPES,
    TEX_SIZE,
    TEX_TEXELS_PER_M,
    Material,
    MaterialTable,
    plane_coords,
    surface_albedo,
)
from atlas.data.synthetic.writer import (
    DEFAULT_GT_VOXEL_SIZES_M,
    DEFAULT_OPTIONS,
    GENERATOR_VERSION,
    format_matrix,
    generate_scene,
    generate_scenes,
    scene_name,
    scene_seed_for,
)

__all__ = [
    "CLI_HELP",
    "DEFAULT_GT_VOXEL_SIZES_M",
    "DEFAULT_OPTIONS",
    "FURNITURE",
    "GENERATOR_VERSION",
    "PATTERN_CHECKER",
    "PATTERN_COLOURFUL",
    "PATTERN_NOISE",
    "PATTERN_PLANKS",
    "PATTERN_STRIPES",
    "TEX_SIZE",
    "TEX_TEXELS_PER_M",
    "Material",
    "MaterialTable",
    "MeshBuilder",
    "Renderer",
    "Room",
    "SceneModel",
    "build_scene",
    "camera_intrinsics",
    "format_matrix",
    "generate_scene",
    "generate_scenes",
    "main",
    "plane_coords",
    "scene_name",
    "scene_seed_for",
    "shade",
    "surface_albedo",
]
