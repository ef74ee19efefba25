"""ScanNet .sens: the writer and the reader agree byte for byte; truncated / corrupt files are clear errors."""

import io
import struct

import numpy as np
import pytest
from PIL import Image

from atlas.data.sens import (
    COLOR_COMPRESSION,
    DEPTH_COMPRESSION,
    SensFile,
    SensFrame,
    SensHeader,
    encode_color,
    encode_depth,
    export_sens,
    intrinsic_4x4,
    write_sens,
)
from atlas.runtime.io import DataError


def _stream(color_compression: int, depth_compression: int, n: int = 5, seed: int = 0):
    rng = np.random.default_rng(seed)
    cw, ch, dw, dh = 40, 30, 20, 15
    K = np.array([[35.5, 0, 20.25], [0, 36.0, 14.75], [0, 0, 1]])
    ext = np.eye(4)
    ext[:3, 3] = [0.1, -0.2, 0.3]
    header = SensHeader("StructureSensor", intrinsic_4x4(K), ext, intrinsic_4x4(K / 2 + np.diag([0, 0, 0.5])), np.eye(4),
                        color_compression, depth_compression, cw, ch, dw, dh, 1000.0, n)
    colors, depths, frames = [], [], []
    for i in range(n):
        c = rng.integers(0, 256, (ch, cw, 3), dtype=np.uint8)
        d = rng.integers(0, 5000, (dh, dw)).astype(np.uint16)
        pose = np.eye(4)
        pose[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.array([1, 1, 1])
        if np.linalg.det(pose[:3, :3]) < 0:
            pose[:3, 0] *= -1
        pose[:3, 3] = rng.normal(size=3)
        if i == 2:
            pose[:] = -np.inf  # lost tracking, as ScanNet marks it
        colors.append(c)
        depths.append(d)
        frames.append(SensFrame(pose, 1000 * i + 7, 1000 * i + 3, encode_color(c, color_compression), encode_depth(d, depth_compression)))
    return header, frames, colors, depths


@pytest.mark.parametrize("cc,dc", [(COLOR_COMPRESSION["jpeg"], DEPTH_COMPRESSION["zlib"]),
                                   (COLOR_COMPRESSION["png"], DEPTH_COMPRESSION["raw"]),
                                   (COLOR_COMPRESSION["raw"], DEPTH_COMPRESSION["zlib"])])
def test_written_sens_reads_back_identically(tmp_path, cc, dc):
    header, frames, colors, depths = _stream(cc, dc)
    path = tmp_path / "s.sens"
    write_sens(path, header, frames)
    s = SensFile(path)
    h = s.header
    assert (h.sensor_name, h.color_compression, h.depth_compression) == ("StructureSensor", cc, dc)
    assert (h.color_width, h.color_height, h.depth_width, h.depth_height, h.depth_shift, h.num_frames) == (40, 30, 20, 15, 1000.0, 5)
    for name in ("intrinsic_color", "extrinsic_color", "intrinsic_depth", "extrinsic_depth"):
        np.testing.assert_array_equal(getattr(h, name), getattr(header, name).astype(np.float32))
    poses = s.poses()
    for i, fr in enumerate(s.frames()):
        ref = frames[i]
        np.testing.assert_array_equal(fr.cam_to_world, ref.cam_to_world.astype(np.float32))
        np.testing.assert_array_equal(poses[i], fr.cam_to_world)
        assert (fr.timestamp_color, fr.timestamp_depth) == (ref.timestamp_color, ref.timestamp_depth)
        assert fr.color_bytes == ref.color_bytes and fr.depth_bytes == ref.depth_bytes
        np.testing.assert_array_equal(fr.decode_depth_raw(), depths[i])
        np.testing.assert_allclose(fr.decode_depth(), depths[i] / 1000.0, rtol=1e-6)
        if cc == COLOR_COMPRESSION["jpeg"]:  # lossy: equal to decoding the same bytes
            np.testing.assert_array_equal(fr.decode_color(), np.array(Image.open(io.BytesIO(ref.color_bytes)).convert("RGB")))
        else:
            np.testing.assert_array_equal(fr.decode_color(), colors[i])
    assert not np.isfinite(poses[2]).any()
    np.testing.assert_array_equal(s.frame(3).decode_depth_raw(), depths[3])


def test_byte_layout_matches_the_format_description(tmp_path):
    """Offsets computed by hand from the format table."""
    header, frames, _, _ = _stream(COLOR_COMPRESSION["jpeg"], DEPTH_COMPRESSION["zlib"], n=2)
    path = tmp_path / "s.sens"
    write_sens(path, header, frames)
    data = path.read_bytes()
    assert struct.unpack_from("<I", data, 0)[0] == 4
    n = struct.unpack_from("<Q", data, 4)[0]
    assert data[12:12 + n] == b"StructureSensor"
    o = 12 + n
    K = np.array(struct.unpack_from("<16f", data, o)).reshape(4, 4)
    np.testing.assert_allclose(K[:3, :3], header.intrinsic_color[:3, :3], rtol=1e-6)
    o += 4 * 64
    assert struct.unpack_from("<ii", data, o) == (2, 1)
    assert struct.unpack_from("<4I", data, o + 8) == (40, 30, 20, 15)
    assert struct.unpack_from("<f", data, o + 24)[0] == 1000.0
    assert struct.unpack_from("<Q", data, o + 28)[0] == 2
    o += 36
    head = struct.unpack_from("<16f4Q", data, o)
    assert head[16:18] == (7, 3) and head[18] == len(frames[0].color_bytes) and head[19] == len(frames[0].depth_bytes)
    o += 64 + 32
    assert data[o:o + head[18]] == frames[0].color_bytes
    assert len(data) == o + head[18] + head[19] + 96 + len(frames[1].color_bytes) + len(frames[1].depth_bytes)


def test_truncated_sens_is_a_clear_error_at_every_cut(tmp_path):
    header, frames, _, _ = _stream(COLOR_COMPRESSION["jpeg"], DEPTH_COMPRESSION["zlib"], n=3)
    path = tmp_path / "full.sens"
    write_sens(path, header, frames)
    data = path.read_bytes()
    header_end = 4 + 8 + len("StructureSensor") + 256 + 36
    for cut in (3, 20, header_end - 1, header_end + 10, header_end + 96 + 5, len(data) - 1):
        p = tmp_path / f"cut_{cut}.sens"
        p.write_bytes(data[:cut])
        with pytest.raises(DataError, match="truncated") as err:
            SensFile(p)
        assert str(p) in str(err.value)
    # frame-level messages name the frame
    p = tmp_path / "cut_last.sens"
    p.write_bytes(data[:-1])
    with pytest.raises(DataError, match=r"frame 2 of 3"):
        SensFile(p)


def test_bad_headers_and_payloads_are_clear_errors(tmp_path):
    header, frames, _, _ = _stream(COLOR_COMPRESSION["jpeg"], DEPTH_COMPRESSION["zlib"], n=1)
    path = tmp_path / "s.sens"
    write_sens(path, header, frames)
    data = bytearray(path.read_bytes())
    bad = tmp_path / "v.sens"
    bad.write_bytes(struct.pack("<I", 3) + bytes(data[4:]))
    with pytest.raises(DataError, match="version"):
        SensFile(bad)
    with pytest.raises(DataError, match="not found"):
        SensFile(tmp_path / "missing.sens")
    # a depth payload that is not zlib: reading the header is fine, decoding names the frame
    broken = SensFrame(frames[0].cam_to_world, 0, 0, frames[0].color_bytes, b"not zlib at all")
    write_sens(tmp_path / "d.sens", header, [broken])
    with pytest.raises(DataError, match=r"frame 0: depth does not decompress"):
        SensFile(tmp_path / "d.sens").frame(0).decode_depth_raw()
    # colour whose size disagrees with the header
    wrong = SensFrame(frames[0].cam_to_world, 0, 0, encode_color(np.zeros((10, 12, 3), np.uint8)), frames[0].depth_bytes)
    write_sens(tmp_path / "c.sens", header, [wrong])
    with pytest.raises(DataError, match=r"colour image is 12x10, the header says 40x30"):
        SensFile(tmp_path / "c.sens").frame(0).decode_color()


def test_export_writes_the_scannet_layout(tmp_path):
    from atlas.data.scene import SceneFolder

    header, frames, _, depths = _stream(COLOR_COMPRESSION["jpeg"], DEPTH_COMPRESSION["zlib"], n=4)
    write_sens(tmp_path / "s.sens", header, frames)
    assert export_sens(tmp_path / "s.sens", tmp_path / "exp") == 4
    scene = SceneFolder(tmp_path / "exp")
    assert scene.frame_ids == [0, 1, 3] and scene.num_invalid_poses == 1
    np.testing.assert_array_equal(scene.read_pose(3), frames[3].cam_to_world.astype(np.float32))
    np.testing.assert_array_equal(scene.read_depth(1), (depths[1] / np.float32(1000)).astype(np.float32))
    assert (tmp_path / "exp" / "color" / "1.jpg").read_bytes() == frames[1].color_bytes
    np.testing.assert_array_equal(scene.intrinsics_color, header.intrinsic_color[:3, :3].astype(np.float32))
