"""Two command-line systems (Hydra for the entry scripts, ``atlas.runtime.cli.parse_kv`` for the tools) and one precision mapping.

The data tools ``python -m atlas.data.synthetic`` and ``python -m atlas.data.prepare`` parse
with ``parse_kv``: every spelling the docs use parses, bad arguments give one ``error:`` line
naming the key (exit status 2). Precision strings become dtypes only in
:mod:`atlas.runtime.precision`.
"""

from __future__ import annotations

import ast
import inspect
import json
from pathlib import Path
from typing import List

import pytest
import torch

from atlas.runtime.cli import USAGE_ERROR, as_bool, as_floats, parse_kv
from atlas.data import prepare
from atlas.data.synthetic import cli as synthetic_cli
from atlas.data.synthetic.writer import DEFAULT_GT_VOXEL_SIZES_M, DEFAULT_OPTIONS
from atlas.runtime.precision import PRECISIONS, autocast_dtype

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "atlas"


def _usage_error(capsys, fn, argv, *needles: str) -> str:
    """``fn(argv)`` returns or exits with the usage status and prints one ``error:`` line containing ``needles``."""
    try:
        code = fn(argv)
    except SystemExit as exc:
        code = exc.code
    assert code == USAGE_ERROR
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ---------------------------------------------------------------- parse_kv


def test_parse_kv_positional_and_parsers():
    defaults = {"a": 1, "sizes": [0.5], "flag": False}
    args = parse_kv(["x", "a=3", "y", "sizes=0.1,0.2", "flag=yes"], defaults, "usage", positional="paths",
                    parsers={"sizes": as_floats, "flag": as_bool})
    assert args == {"a": 3, "sizes": [0.1, 0.2], "flag": True, "paths": ["x", "y"]}
    assert parse_kv([], defaults, "usage", positional="paths") == {**defaults, "paths": []}
    # without positional= and parsers= it is the parser the other tools have always used
    assert parse_kv(["a=[1,2]", "flag=true"], defaults, "usage") == {"a": [1, 2], "sizes": [0.5], "flag": True}


def test_parse_kv_errors_name_the_key(capsys):
    defaults = {"n": 1, "need": ...}
    parse = lambda argv: parse_kv(argv, defaults, "usage", parsers={"n": int})  # noqa: E731
    _usage_error(capsys, parse, ["need=1", "nope=2"], "'nope'", "known: n, need")
    _usage_error(capsys, parse, ["need=1", "n=abc"], "bad value for n", "'abc'")
    _usage_error(capsys, parse, ["n=2"], "missing required", "need")
    _usage_error(capsys, parse, ["need=1", "loose"], "expected key=value", "'loose'")


def test_value_parsers():
    for text in ("true", "True", "yes", "on", "1"):
        assert as_bool(text) is True
    for text in ("false", "no", "off", "0"):
        assert as_bool(text) is False
    with pytest.raises(ValueError):
        as_bool("maybe")
    for text in ("0.04,0.08", "[0.04,0.08]", "(0.04, 0.08)"):
        assert as_floats(text) == [0.04, 0.08]
    for text in ("none", "null", "[]", ""):
        assert as_floats(text) == []
    with pytest.raises(ValueError):
        as_floats("0.04,big")


# ---------------------------------------------------------------- python -m atlas.data.synthetic


def test_synthetic_documented_spellings():
    # README / docs/data.md: out=DIR num_scenes=N seed=S [occluders=K]; docs/results.md; benchmarks/train_speed.py
    a = synthetic_cli.parse_args(["out=data/unseen_seed", "num_scenes=4", "seed=90210", "occluders=2"])
    assert (a["out"], a["num_scenes"], a["seed"], a["occluders"]) == ("data/unseen_seed", 4, 90210, 2)
    assert a["gt_voxel_sizes_m"] == list(DEFAULT_GT_VOXEL_SIZES_M) and a["overwrite"] is False
    assert {k: a[k] for k in DEFAULT_OPTIONS if k != "occluders"} == {k: v for k, v in DEFAULT_OPTIONS.items()
                                                                      if k != "occluders"}
    # the help text's options
    a = synthetic_cli.parse_args(["out=D", "first_index=5", "width=320", "height=240", "num_frames=none",
                                  "min_frames=80", "max_frames=150", "max_edge_m=0.10", "l_shape_prob=0.4",
                                  "jpeg_quality=90", "gt_voxel_sizes_m=0.08,0.16,0.32", "overwrite=false"])
    assert a["first_index"] == 5 and a["num_frames"] is None and a["max_edge_m"] == 0.1
    assert a["gt_voxel_sizes_m"] == [0.08, 0.16, 0.32]
    assert synthetic_cli.parse_args(["out=D", "num_frames=12"])["num_frames"] == 12
    for text in ("none", "null", "[]"):
        assert synthetic_cli.parse_args(["out=D", f"gt_voxel_sizes_m={text}"])["gt_voxel_sizes_m"] == []
    assert synthetic_cli.parse_args(["out=D", "gt_voxel_sizes_m=[0.16,0.32]"])["gt_voxel_sizes_m"] == [0.16, 0.32]
    # spellings the old hand parser accepted
    assert synthetic_cli.parse_args(["--out=D", "+seed=3"])["out"] == "D"


def test_synthetic_bad_arguments(capsys):
    _usage_error(capsys, synthetic_cli.main, ["out=D", "colour=red"], "'colour'")
    _usage_error(capsys, synthetic_cli.main, ["out=D", "width=wide"], "bad value for width", "'wide'")
    _usage_error(capsys, synthetic_cli.main, ["out=D", "overwrite=perhaps"], "bad value for overwrite")
    _usage_error(capsys, synthetic_cli.main, ["num_scenes=1"], "missing required", "out")


def test_synthetic_help_prints_the_module_doc(capsys):
    for flag in ("--help", "-h", "help"):
        assert synthetic_cli.main(["out=D", flag]) == 0
        out = capsys.readouterr().out
        assert synthetic_cli.__doc__.strip() in out and "occluders=" in out


# ---------------------------------------------------------------- python -m atlas.data.prepare


def test_prepare_documented_spellings():
    params = inspect.signature(prepare.prepare_scene_gt).parameters
    # README / docs/data.md: python -m atlas.data.prepare ROOT/* voxel_sizes_m=0.04,0.08,0.16
    a = prepare.parse_args(["root/scene_a", "root/scene_b", "voxel_sizes_m=0.04,0.08,0.16"])
    assert a["scene_dirs"] == ["root/scene_a", "root/scene_b"] and a["voxel_sizes_m"] == [0.04, 0.08, 0.16]
    for key in ("trunc_vox", "max_depth_m", "margin_m", "origin_quantum_m", "label_radius_m", "frame_stride",
                "chunk_frames", "overwrite"):
        assert a[key] == params[key].default, key
    # the rebuild hint of check / evaluation: python -m atlas.data.prepare SCENE overwrite=true
    a = prepare.parse_args(["scene", "overwrite=true"])
    assert a["scene_dirs"] == ["scene"] and a["overwrite"] is True and a["voxel_sizes_m"] == [0.04, 0.08, 0.16]
    # the usage line's options
    a = prepare.parse_args(["s", "voxel_sizes_m=[0.08]", "trunc_vox=3", "max_depth_m=3", "margin_m=0.25",
                            "origin_quantum_m=0.32", "label_radius_m=0.05", "frame_stride=2", "chunk_frames=64",
                            "overwrite=false"])
    assert a["voxel_sizes_m"] == [0.08] and a["trunc_vox"] == 3.0 and a["frame_stride"] == 2
    assert a["overwrite"] is False
    assert prepare.parse_args(["s", "overwrite=1"])["overwrite"] is True


def test_prepare_bad_arguments_and_help(capsys):
    _usage_error(capsys, prepare.main, ["scene", "voxel_size_m=0.04"], "'voxel_size_m'")
    _usage_error(capsys, prepare.main, ["scene", "frame_stride=two"], "bad value for frame_stride", "'two'")
    _usage_error(capsys, prepare.main, ["scene", "voxel_sizes_m=0.04,x"], "bad value for voxel_sizes_m")
    assert prepare.main([]) == 0  # no arguments: the usage
    assert prepare.main.__doc__.strip() in capsys.readouterr().out
    assert prepare.main(["scene", "--help"]) == 0
    assert "SCENE_DIR..." in capsys.readouterr().out


def test_generate_then_prepare_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "synthetic"
    assert synthetic_cli.main([f"out={out}", "num_scenes=1", "seed=3", "width=40", "height=30", "num_frames=4",
                               "max_edge_m=0.5", "gt_voxel_sizes_m=none"]) == 0
    scene = out / "synth_0000"
    assert json.loads((scene / "scene.json").read_text())["gt_voxel_sizes_m"] == []
    assert prepare.main([str(scene), "voxel_sizes_m=0.16,0.32"]) == 0
    assert sorted(p.name for p in (scene / "gt").glob("*.npz")) == ["tsdf_16.npz", "tsdf_32.npz"]
    assert "computed [0.16, 0.32]" in capsys.readouterr().out
    assert prepare.main([str(tmp_path / "missing")]) == 1  # bad data: one error line, status 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: ")


# ---------------------------------------------------------------- precision


@pytest.mark.parametrize("spelling,dtype", [
    ("bf16", torch.bfloat16), ("bf16-mixed", torch.bfloat16), ("BF16", torch.bfloat16),
    ("16", torch.float16), ("16-mixed", torch.float16), ("fp16", torch.float16), (16, torch.float16),
    ("32", None), ("fp32", None), ("32-true", None), (32, None), (None, None),
])
def test_autocast_dtype_spellings(spelling, dtype):
    assert autocast_dtype(spelling) is dtype


@pytest.mark.parametrize("bad", ["bf61", "half", "64", "bf16-true", ""])
def test_autocast_dtype_rejects_unknown(bad):
    with pytest.raises(ValueError) as exc:
        autocast_dtype(bad)
    msg = str(exc.value)
    assert repr(bad) in msg and all(s in msg for s in PRECISIONS)


def test_reconstruct_rejects_a_bad_precision_before_loading(tmp_path):
    from atlas.inference.run import reconstruct_all

    with pytest.raises(ValueError, match="bf61"):
        reconstruct_all(str(tmp_path / "none.ckpt"), str(tmp_path), ["s"], tmp_path, None, "bf61",
                        chunk_frames=8)


# ---------------------------------------------------------------- static: one place maps precision to dtype

_PRECISION_WORDS = {k for k in PRECISIONS if k not in ("32", "fp32", "32-true")}
_DTYPE_ATTRS = {"bfloat16", "float16", "half"}


def _own_nodes(node: ast.AST) -> List[ast.AST]:
    """``node``'s sub-tree without nested function and class bodies."""
    out, todo = [], [node]
    while todo:
        n = todo.pop()
        out.append(n)
        for child in ast.iter_child_nodes(n):
            if not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
                todo.append(child)
    return out


def _precision_to_dtype_sites(source: str) -> List[int]:
    """Lines of statements (an ``if`` with its branches) naming both a precision spelling and a half dtype."""
    sites = []
    for stmt in ast.walk(ast.parse(source)):
        if not isinstance(stmt, ast.stmt) or isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        if hasattr(stmt, "body") and not isinstance(stmt, ast.If):
            continue  # with / for / try: their simple statements are checked one by one
        nodes = _own_nodes(stmt)
        words = any(isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value.lower() in _PRECISION_WORDS
                    for n in nodes)
        dtypes = any(isinstance(n, ast.Attribute) and n.attr in _DTYPE_ATTRS for n in nodes)
        if words and dtypes:
            sites.append(stmt.lineno)
    return sites


def test_the_static_check_finds_the_old_mappings():
    assert _precision_to_dtype_sites('dtype = {"bf16": torch.bfloat16, "16": torch.float16}.get(p)')
    assert _precision_to_dtype_sites('dtype = torch.bfloat16 if precision == "bf16" else None')
    assert _precision_to_dtype_sites('if precision == "16-mixed":\n    dtype = torch.half\n')
    assert not _precision_to_dtype_sites('x = torch.ones(2, dtype=torch.bfloat16)\nname = "bf16"\n')


def test_only_the_precision_module_maps_precision_to_dtype():
    own = PACKAGE / "runtime" / "precision.py"
    offenders = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path == own:
            continue
        sites = _precision_to_dtype_sites(path.read_text())
        if sites:
            offenders[str(path.relative_to(ROOT))] = sites
    assert not offenders, f"precision strings mapped to dtypes outside atlas/runtime/precision.py: {offenders}"
    assert _precision_to_dtype_sites(own.read_text())  # the check does see the one mapping
