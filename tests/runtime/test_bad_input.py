"""The bad-input table: each broken input gives a clear error naming the file and leaves no partial output.

(The truncated ``.sens`` row lives in tests/test_sens.py.)
"""

from __future__ import annotations

import errno
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from PIL import Image

from atlas.runtime import io as atlas_io
from atlas.model.checkpoint import AtomicCheckpointIO
from atlas.data.scene import SceneFolder
from atlas.runtime.io import DataError, ensure_writable_dir, load_npz, save_npz_atomic, write_ply
from atlas.model.module import AtlasModel
from atlas.training.run import model_config, run_training

from conftest import compose_train, tiny_overrides


# -- fixtures -------------------------------------------------------------
@pytest.fixture
def scene(tiny_scenes, tmp_path) -> Path:
    """A private copy of one tiny synthetic scene (24 frames, 96x72) to break."""
    return Path(shutil.copytree(tiny_scenes / "synth_0002", tmp_path / "data" / "synth_0002"))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    cfg = compose_train(tiny_overrides(Path("/nonexistent"), tmp_path_factory.mktemp("cfg")))
    torch.manual_seed(0)
    model = AtlasModel(model_config(cfg))
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}, path)
    return path


def _reconstruct_cli(checkpoint: Path, scene: Path, out: Path) -> None:
    from atlas.inference.run import run

    cfg = OmegaConf.create({"ckpt": str(checkpoint), "scene": str(scene), "out": str(out), "num_frames": None,
                            "image_size": None, "chunk_frames": 8, "fit_depth_m": 3.0, "max_extent_m": [16, 16, 4.16],
                            "device": "cpu", "precision": "32", "torch_threads": None})
    run(cfg)


def _files(folder: Path):
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


# -- frames ---------------------------------------------------------------
@pytest.mark.parametrize("which", ["color/3.jpg", "depth/3.png"])
@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_jpeg_or_png_names_the_file(scene, which, damage):
    path = scene / which
    data = path.read_bytes()
    path.write_bytes(b"definitely not an image" if damage == "garbage" else data[: len(data) // 3])
    s = SceneFolder(scene)
    read = s.read_color if which.startswith("color") else s.read_depth
    pattern = re.escape(which).replace("/", r"[/\\]") + ".*(corrupt|unreadable)"
    with pytest.raises(DataError, match=pattern):
        read(3)


def test_corrupt_frame_stops_reconstruction_with_no_partial_output(scene, checkpoint, tmp_path):
    (scene / "color" / "5.jpg").write_bytes(b"\xff\xd8\xff broken jpeg")
    out = tmp_path / "rec"
    with pytest.raises(DataError, match=r"color[/\\]5\.jpg"):
        _reconstruct_cli(checkpoint, scene, out)
    assert _files(out) == []


def test_corrupt_frame_in_a_training_sample_names_the_file(scene):
    from atlas.data.scenes import SceneDataset

    for i in range(24):
        (scene / "color" / f"{i}.jpg").write_bytes(b"broken")
    ds = SceneDataset(str(scene.parent), scenes=["synth_0002"], num_frames=4, image_size=(64, 48), voxel_size_m=0.16,
                      grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])
    with pytest.raises(DataError, match=r"synth_0002[/\\]color[/\\]\d+\.jpg"):
        ds[0]


def test_image_size_disagreeing_with_intrinsics_names_both_files(scene):
    img = Image.open(scene / "color" / "4.jpg")
    img.resize((img.width // 2, img.height // 2)).save(scene / "color" / "4.jpg")  # K is for the original size
    s = SceneFolder(scene)
    s.read_color(3)  # the others are fine
    with pytest.raises(DataError, match=r"color[/\\]4\.jpg: image size 48x36 disagrees with the intrinsics in "
                                        r".*intrinsic_color\.txt .*resized without rescaling K"):
        s.read_color(4)


def test_zero_or_negative_depth(scene):
    with pytest.raises(DataError, match=r"synth_0002: depth_scale must be a positive"):
        SceneFolder(scene, depth_scale=0)
    with pytest.raises(DataError, match="depth_scale must be a positive"):
        SceneFolder(scene, depth_scale=-1000)
    # a signed 32-bit image with negative values where a depth PNG should be
    bad = np.full((72, 96), 1500, np.int32)
    bad[10:20, 10:20] = -5
    Image.fromarray(bad, mode="I").save(scene / "depth" / "2.png", format="TIFF")
    s = SceneFolder(scene)
    with pytest.raises(DataError, match=r"depth[/\\]2\.png: negative depth values \(min -5\)"):
        s.read_depth(2)
    # zero is "no measurement": a frame without any valid depth reads as zeros
    Image.fromarray(np.zeros((72, 96), np.uint16)).save(scene / "depth" / "6.png")
    d = s.read_depth(6)
    assert d.dtype == np.float32 and not d.any()


def test_scene_without_any_valid_depth_is_refused_when_training(scene):
    from atlas.data.prepare import prepare_scene_gt
    from atlas.data.scenes import SceneDataset

    for i in range(24):
        Image.fromarray(np.zeros((72, 96), np.uint16)).save(scene / "depth" / f"{i}.png")
    shutil.rmtree(scene / "gt")
    prepare_scene_gt(scene, [0.16])
    ds = SceneDataset(str(scene.parent), scenes=["synth_0002"], num_frames=4, image_size=(64, 48), voxel_size_m=0.16,
                      grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])
    with pytest.raises(DataError, match=r"synth_0002: the ground truth TSDF observes no voxel"):
        ds[0]


# -- poses and scenes -----------------------------------------------------
def test_scene_whose_poses_are_all_invalid(scene, checkpoint, tmp_path):
    for p in (scene / "pose").glob("*.txt"):
        p.write_text("-inf -inf -inf -inf\n" * 4)
    with pytest.raises(DataError, match=r"synth_0002: scene has no valid frames \(all 24 poses are invalid"):
        SceneFolder(scene)
    out = tmp_path / "rec"
    with pytest.raises(DataError, match=r"synth_0002.*(0 of 24 poses valid|all 24 poses are invalid)"):
        _reconstruct_cli(checkpoint, scene, out)
    assert _files(out) == []


def test_empty_scene_and_empty_dataset(tmp_path, checkpoint):
    from atlas.data.scenes import SceneDataset

    empty = tmp_path / "data" / "empty_scene"
    (empty / "pose").mkdir(parents=True)
    with pytest.raises(DataError, match=r"empty_scene: scene has no valid frames \(no pose/<i>\.txt files\)"):
        SceneFolder(empty)
    out = tmp_path / "rec"
    with pytest.raises(DataError, match="empty_scene"):
        _reconstruct_cli(checkpoint, empty, out)
    assert _files(out) == []
    with pytest.raises(DataError, match=r"data: no scenes found"):
        SceneDataset(str(tmp_path / "data"))  # no prepared scene (scene.json) under the root


# -- output ---------------------------------------------------------------
def test_unwritable_output_folder_fails_before_the_expensive_work(scene, checkpoint, tmp_path, monkeypatch):
    import atlas.inference.run as cli

    def must_not_run(*a, **k):
        raise AssertionError("the model was loaded although the output folder is unusable")

    monkeypatch.setattr(cli, "load_model", must_not_run)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(OSError, match=r"cannot create output folder .*a_file[/\\]rec"):
        _reconstruct_cli(checkpoint, scene, blocker / "rec")

    # a folder that exists but refuses new files (simulated: permissions are not enforced for root)
    ro = tmp_path / "read_only"
    ro.mkdir()
    real_mkstemp = atlas_io.tempfile.mkstemp

    def refuse(*args, dir=None, **kwargs):
        if dir is not None and Path(dir) == ro:
            raise PermissionError(errno.EACCES, "Permission denied")
        return real_mkstemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(atlas_io.tempfile, "mkstemp", refuse)
    with pytest.raises(PermissionError, match=r"output folder .*read_only is not writable"):
        _reconstruct_cli(checkpoint, scene, ro)
    assert _files(ro) == []


def test_unwritable_training_folder_fails_before_building_anything(tiny_scenes, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    cfg = compose_train(tiny_overrides(tiny_scenes, blocker / "train"))
    with pytest.raises(OSError, match=r"cannot create output folder .*a_file[/\\]train[/\\]checkpoints"):
        run_training(cfg)


class _FillsUp:
    """A file whose disk fills after ``room`` bytes: the write fails with ENOSPC part-way through."""

    def __init__(self, path: Path, room: int) -> None:
        self.f = open(path, "wb")
        self.room = room

    def write(self, data) -> int:
        data = bytes(data)
        if len(data) > self.room:
            self.f.write(data[: self.room])
            self.room = 0
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self.f.write(data)

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.f.close()


@pytest.mark.parametrize("kind", ["npz", "ply", "checkpoint"])
def test_disk_full_during_a_write_keeps_the_previous_file(tmp_path, monkeypatch, kind):
    out = tmp_path / "out"
    target = out / {"npz": "scene.npz", "ply": "scene.ply", "checkpoint": "last.ckpt"}[kind]
    rng = np.random.default_rng(0)

    def write(scale: float) -> None:
        if kind == "npz":
            save_npz_atomic(target, {"tsdf": rng.random((40, 40, 40)).astype(np.float32) * scale}, compressed=False)
        elif kind == "ply":
            write_ply(target, rng.random((5000, 3)) * scale, rng.integers(0, 5000, (8000, 3)))
        else:
            AtomicCheckpointIO().save_checkpoint({"global_step": int(scale), "w": torch.full((50_000,), scale)},
                                                 str(target))

    write(1.0)
    before = target.read_bytes()
    monkeypatch.setattr(atlas_io, "_open_for_write", lambda p: _FillsUp(p, room=10_000))
    import atlas.model.checkpoint as cio

    monkeypatch.setattr(cio, "_open_for_write", lambda p: _FillsUp(p, room=10_000))
    with pytest.raises(OSError, match=rf"disk full while writing .*{target.name}.*partial file was removed and the "
                                      r"previous file is kept") as err:
        write(2.0)
    assert err.value.errno == errno.ENOSPC
    assert target.read_bytes() == before
    assert _files(out) == [target.name]  # no temporary file left behind
    if kind == "npz":
        assert load_npz(target)["tsdf"].max() <= 1.0


def test_ensure_writable_dir_creates_and_probes(tmp_path):
    d = ensure_writable_dir(tmp_path / "a" / "b")
    assert d.is_dir() and list(d.iterdir()) == []
