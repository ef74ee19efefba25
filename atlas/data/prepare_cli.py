"""``prepare_data.py``: turn raw data into prepared scenes through a registered dataset's ``from_raw``."""

from __future__ import annotations

import inspect
import json
import sys
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from atlas.runtime.cli import print_error
from atlas.runtime.io import DataError


def _call_from_raw(fn, options: dict[str, Any]) -> Any:
    """``fn(path, out, **options)`` with the (non-null) options its signature accepts."""
    params = inspect.signature(fn).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    kwargs = {k: v for k, v in options.items() if k not in ("path", "out") and v is not None and (takes_all or k in params)}
    return fn(options["path"], options["out"], **kwargs)


def run(cfg: DictConfig) -> int:
    """Run one preparation; returns the process exit code (0 ok, 1 data errors or failed check, 2 usage)."""
    from atlas.runtime.registry import RegistryError
    from atlas.data import DATASETS

    opts = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(opts, dict)
    try:
        cls = DATASETS.get(str(opts["dataset"]))
    except RegistryError as err:
        print_error(err)
        return 2
    from_raw = getattr(cls, "from_raw", None)
    if from_raw is None:
        usable = [n for n in DATASETS.names() if getattr(DATASETS.get(n), "from_raw", None)]
        print(f"error: dataset {opts['dataset']!r} has no importer (from_raw); these do: {', '.join(usable)}", file=sys.stderr)
        return 2
    if opts["dataset"] == "scannet":
        opts["scenes"] = list(opts["scenes"]) if opts.get("scenes") else None
    try:
        result = _call_from_raw(from_raw, {k: v for k, v in opts.items() if k not in ("dataset", "check", "fix")})
    except DataError as err:
        print_error(err)
        return 1
    if isinstance(result, dict):  # a summary (scannet)
        print(json.dumps(result, indent=2))
        if result.get("frames_per_s"):
            print(f"prepared {result['prepared']} scene(s), {result['frames']} frames in {result['seconds']:.1f} s "
                  f"= {result['frames_per_s']:.1f} frames/s with {result['num_workers']} worker(s)")
        return 1 if result.get("errors") else 0
    scene_dir = Path(result)
    print(f"wrote {scene_dir}")
    if not opts.get("check") and not opts.get("fix"):
        return 0
    from atlas.data.check import check_scene, fix_scene

    fixes = opts.get("fix")
    if isinstance(fixes, str):
        fixes = [f.strip() for f in fixes.split(",") if f.strip()]
    rep = fix_scene(scene_dir, list(fixes)) if fixes else check_scene(scene_dir)
    print(rep.text())
    return 0 if rep.ok else 1
