"""Preview rendering: a box is drawn, an empty mesh is not."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from atlas.evaluation.preview import _barycentric, preview_camera, render_preview, save_png
from atlas.geometry.projection import project_points


def test_box_is_visible_and_centred():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    box.apply_translation((3.0, -1.0, 0.25))
    img = render_preview(box.vertices, box.faces, None, width=160, height=120)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    fg = np.any(img != 255, axis=-1)
    assert 0.05 < fg.mean() < 0.9
    # the box centre projects to the image centre, and the whole box is in view
    K, P = preview_camera(box.vertices, 160, 120)
    uv, z = project_points(np.asarray(box.vertices), K, P)
    uv, z = uv.numpy(), z.numpy()
    assert (z > 0).all() and (uv[:, 0] > 0).all() and (uv[:, 0] < 159).all() and (uv[:, 1] > 0).all() and (uv[:, 1] < 119).all()
    c_uv, _ = project_points(np.array([[3.0, -1.0, 0.25]]), K, P)
    assert np.allclose(c_uv.numpy()[0], [79.5, 59.5], atol=1e-6)
    # camera above the box looking down (OpenCV y down <-> world z up: the camera's z axis points downwards)
    assert P[2, 3] > 0.5 and P[2, 2] < 0
    # grey, shaded: at least two different intensities (faces at different angles)
    vals = np.unique(img[fg][:, 0])
    assert len(vals) >= 2 and (img[fg][:, 0] == img[fg][:, 1]).all()


def test_vertex_colours_and_empty_mesh(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    red = np.tile([[255, 0, 0]], (len(box.vertices), 1)).astype(np.uint8)
    img = render_preview(box.vertices, box.faces, red, width=64, height=48)
    fg = np.any(img != 255, axis=-1)
    assert fg.any() and (img[fg][:, 1] == 0).all() and (img[fg][:, 0] > 0).all()
    empty = render_preview(np.zeros((0, 3)), np.zeros((0, 3), np.int64), None, width=64, height=48)
    assert empty.shape == (48, 64, 3) and (empty == 255).all()
    path = tmp_path / "sub" / "p.png"
    save_png(path, img)
    back = np.asarray(Image.open(path))
    assert np.array_equal(back, img)
    assert [p.name for p in path.parent.iterdir()] == ["p.png"]  # no temporary left


def test_barycentric():
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    w = _barycentric(np.array([[0.25, 0.5, 0.0]]), tri)
    assert np.allclose(w, [[0.25, 0.25, 0.5]])


def test_demo_preview_puts_the_pictures_side_by_side(tmp_path):
    from PIL import Image

    from atlas.training.demo import _preview

    paths = []
    for i, colour in enumerate(((255, 0, 0), (0, 0, 255))):
        p = tmp_path / f"p{i}.png"
        Image.new("RGB", (120, 90), colour).save(p)
        paths.append(p)
    out = _preview(tmp_path, "room", [("gt", paths[0]), ("model, F 0.50", paths[1]), ("missing", tmp_path / "no.png")])
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert out.name == "preview.png" and img.shape[1] > img.shape[0]  # a row of panels, the missing one left out
    left, right = img[:, : img.shape[1] // 2], img[:, img.shape[1] // 2:]
    red = (left[..., 0] > 200) & (left[..., 2] < 60)
    blue = (right[..., 2] > 200) & (right[..., 0] < 60)
    assert red.sum() > 1000 and blue.sum() > 1000
    assert not list(tmp_path.glob(".preview*"))
