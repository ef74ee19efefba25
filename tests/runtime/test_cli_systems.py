"""One command-line system (Hydra: the entry scripts compose ``conf/``, every tool composes its defaults through
:func:`atlas.runtime.cli.tool_args`) and one precision mapping.

The data tools ``python -m atlas.data.synthetic`` and ``python -m atlas.data.prepare`` parse with ``tool_args``:
every spelling the docs use parses, bad arguments give one ``error:`` line naming the key (exit status 2).
Precision strings become dtypes only in :mod:`atlas.runtime.precision`.
"""

from __future__ import annotations

import ast
import inspect
import json
import re
from pathlib import Path
from typing import List, Optional

import pytest
import torch

from atlas.runtime.cli import USAGE_ERROR, tool_args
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


# ---------------------------------------------------------------- tool_args


def test_tool_args_reads_hydra_override_values():
    defaults = {"a": 1, "sizes": [0.5], "flag": False, "name": "x", "opt": None, "rate": 0.1}
    args = tool_args(["p", "a=3", "q", "sizes=[0.1,0.2]", "flag=true", "name=data/synthetic", "opt=[1,2]",
                      "rate=1e-3"], defaults, "usage", positional="paths")
    assert args == {"a": 3, "sizes": [0.1, 0.2], "flag": True, "name": "data/synthetic", "opt": [1, 2],
                    "rate": 0.001, "paths": ["p", "q"]}
    assert tool_args([], defaults, "usage", positional="paths") == {**defaults, "paths": []}
    # Hydra's spellings: null, quoted text, bools as yes/no/1/0, an int for a float
    args = tool_args(["opt=null", "name='a b'", "flag=yes", "rate=2"], defaults, "usage")
    assert args["opt"] is None and args["name"] == "a b" and args["flag"] is True and args["rate"] == 2.0
    assert tool_args(["flag=0"], defaults, "usage")["flag"] is False


def test_tool_args_commas_are_one_run_not_a_sweep():
    defaults = {"sizes": [0.5], "dims": "64,64,32", "scenes": ...}
    args = tool_args(["sizes=0.04,0.08", "dims=400,400,104", "scenes=a,b"], defaults, "usage")
    assert args == {"sizes": [0.04, 0.08], "dims": "400,400,104", "scenes": "a,b"}  # a list, or the text
    assert tool_args(["scenes=[a,b]"], defaults, "usage")["scenes"] == ["a", "b"]


def test_tool_args_text_arguments_take_the_value_as_typed():
    """A text argument (a str default) is never read by the grammar: paths and another command's overrides pass
    through unchanged, quotes and backslashes included; an explicitly quoted value loses its quotes."""
    defaults = {"out": "x", "overrides": ""}
    for typed in ("~/runs", "outputs/demo(1)", "/tmp/a b", "C:\\x\\", "it's", "a\\'b", "", "a=1 b=[2,3]",
                  "+trainer.max_steps=5", "data/*"):
        assert tool_args([f"out={typed}"], defaults, "usage")["out"] == typed, typed
    assert tool_args(["out='quoted'"], defaults, "usage")["out"] == "quoted"
    # an argument of any type: the grammar where it reads the value, else the text
    assert tool_args(["need=~/x"], {"need": ...}, "usage")["need"] == "~/x"
    assert tool_args(["need=3"], {"need": ...}, "usage")["need"] == 3
    assert tool_args(["need=null"], {"need": ...}, "usage")["need"] is None


def test_tool_args_types_from_the_defaults_or_given():
    args = tool_args(["n=12", "sizes=[1,2]"], {"n": None, "sizes": []}, "usage",
                     types={"n": Optional[int], "sizes": List[float]})
    assert args == {"n": 12, "sizes": [1.0, 2.0]} and isinstance(args["sizes"][0], float)
    assert tool_args([], {"n": None}, "usage", types={"n": Optional[int]}) == {"n": None}
    with pytest.raises(ValueError, match="unknown arguments"):
        tool_args([], {"n": None}, "usage", types={"m": int})


def test_tool_args_errors_name_the_key(capsys):
    defaults = {"n": 1, "need": ..., "flag": False}
    parse = lambda argv: tool_args(argv, defaults, "usage")  # noqa: E731
    _usage_error(capsys, parse, ["need=1", "nope=2"], "'nope'", "known: n, need, flag")
    _usage_error(capsys, parse, ["need=1", "n=abc"], "bad value for n", "'abc'")
    _usage_error(capsys, parse, ["need=1", "flag=perhaps"], "bad value for flag", "'perhaps'")
    _usage_error(capsys, parse, ["n=2"], "missing required", "need")
    _usage_error(capsys, parse, ["need=1", "loose"], "expected key=value", "'loose'")
    _usage_error(capsys, lambda a: tool_args(a, {"n": [1]}, "u"), ["n=[1"], "bad value for n")  # not a list


def test_tool_args_help_lists_the_arguments(capsys):
    with pytest.raises(SystemExit) as stop:
        tool_args(["--help"], {"n": 1, "need": ...}, "usage: the tool", positional="scenes")
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert "usage: the tool" in out and "SCENES..." in out and "n=1" in out and "need=<required>" in out


def test_tool_args_inside_a_hydra_app(tmp_path):
    """Called while Hydra is initialised (a tool run from a Hydra app or a test), it composes there too."""
    from hydra import initialize

    with initialize(version_base="1.3", config_path=None):
        assert tool_args(["n=2"], {"n": 1}, "usage") == {"n": 2}


def test_no_other_command_line_parser():
    """Every command parses through Hydra: no other argument parser is imported, and ``parse_kv`` (the
    second system this package once had) is gone."""
    offenders = []
    for root in ("atlas", "benchmarks", "experiments", "scripts", "tests"):
        for path in sorted((ROOT / root).rglob("*.py")):
            if path == Path(__file__).resolve():
                continue
            text = path.read_text()
            if re.search(r"^\s*(import|from)\s+(argparse|getopt|optparse|click|typer|fire)\b", text, re.M) or \
                    "parse_" + "kv" in text:
                offenders.append(str(path.relative_to(ROOT)))
    for path in ROOT.glob("*.py"):  # the entry scripts are Hydra apps
        assert "@hydra.main" in path.read_text(), path.name
    assert not offenders, f"command-line parsing outside Hydra / atlas.runtime.cli.tool_args: {offenders}"


# ---------------------------------------------------------------- python -m atlas.data.synthetic


def test_synthetic_documented_spellings():
    # README / docs/data.md: out=DIR num_scenes=N seed=S [occluders=K]; docs/results.md; benchmarks/train_speed.py
    a = synthetic_cli.parse_args(["out=data/unseen_seed", "num_scenes=4", "seed=90210", "occluders=2"])
    assert (a["out"], a["num_scenes"], a["seed"], a["occluders"]) == ("data/unseen_seed", 4, 90210, 2)
    assert a["gt_voxel_sizes_m"] == list(DEFAULT_GT_VOXEL_SIZES_M) and a["overwrite"] is False
    assert {k: a[k] for k in DEFAULT_OPTIONS if k != "occluders"} == {k: v for k, v in DEFAULT_OPTIONS.items()
                                                                      if k != "occluders"}
    # the help text's options
    a = synthetic_cli.parse_args(["out=D", "first_index=5", "width=320", "height=240", "num_frames=null",
                                  "min_frames=80", "max_frames=150", "max_edge_m=0.10", "l_shape_prob=0.4",
                                  "jpeg_quality=90", "gt_voxel_sizes_m=0.08,0.16,0.32", "overwrite=false"])
    assert a["first_index"] == 5 and a["num_frames"] is None and a["max_edge_m"] == 0.1
    assert a["gt_voxel_sizes_m"] == [0.08, 0.16, 0.32]
    assert synthetic_cli.parse_args(["out=D", "num_frames=12"])["num_frames"] == 12
    assert synthetic_cli.parse_args(["out=D", "gt_voxel_sizes_m=[]"])["gt_voxel_sizes_m"] == []
    assert synthetic_cli.parse_args(["out=D", "gt_voxel_sizes_m=[0.16,0.32]"])["gt_voxel_sizes_m"] == [0.16, 0.32]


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
                               "max_edge_m=0.5", "gt_voxel_sizes_m=[]"]) == 0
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
