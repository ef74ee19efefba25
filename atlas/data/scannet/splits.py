"""Where the scenes are: the scene folders of a raw ScanNet tree, its official splits, and the split lists
``OUT/splits/{train,val,test}.txt`` of a prepared dataset."""

from __future__ import annotations

from pathlib import Path

from atlas.runtime.io import DataError, PathLike, write_text_atomic

SPLITS = ("train", "val", "test")


def find_raw_scenes(raw_root: PathLike) -> dict[str, Path]:
    """Scene id -> raw folder, under ``raw_root/scans``, ``raw_root/scans_test`` and ``raw_root`` itself."""
    raw_root = Path(raw_root)
    if not raw_root.is_dir():
        raise DataError(f"{raw_root}: raw ScanNet folder does not exist")
    out: dict[str, Path] = {}
    for d in (raw_root, raw_root / "scans", raw_root / "scans_test"):
        if d.is_dir():
            for p in sorted(d.iterdir()):
                if p.is_dir() and p.name.startswith("scene") and ((p / f"{p.name}.sens").is_file() or (p / "pose").is_dir()):
                    out.setdefault(p.name, p)
    return out


def official_splits(raw_root: PathLike, scenes: dict[str, Path]) -> dict[str, list[str]]:
    """Scene ids per official split from ``scannetv2_<split>.txt`` (in ``raw_root``, its parent or ``splits/``).

    Test scenes found under ``scans_test/`` are in ``test`` even without a split file.
    """
    raw_root = Path(raw_root)
    out: dict[str, list[str]] = {}
    for split in SPLITS:
        for d in (raw_root, raw_root / "splits", raw_root.parent):
            p = d / f"scannetv2_{split}.txt"
            if p.is_file():
                out[split] = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
                break
    if "test" not in out:
        tests = [n for n, p in scenes.items() if p.parent.name == "scans_test"]
        if tests:
            out["test"] = tests
    return out



def write_splits(raw_root: PathLike, out_root: PathLike, found: dict[str, Path] | None = None) -> dict[str, list[str]]:
    """Write ``OUT/splits/<split>.txt`` with the prepared scenes of each official split."""
    out_root = Path(out_root)
    found = found if found is not None else find_raw_scenes(raw_root)
    prepared = {p.name for p in out_root.iterdir() if (p / "scene.json").is_file()}
    splits = {}
    for split, names in official_splits(raw_root, found).items():
        have = [n for n in names if n in prepared]
        write_text_atomic(out_root / "splits" / f"{split}.txt", "".join(n + "\n" for n in have))
        splits[split] = have
    return splits


def split_scenes(root: PathLike, split: str) -> list[str] | None:
    """Scene names of ``root/splits/<split>.txt`` (``validation`` reads ``val``), or None without the file."""
    name = {"validation": "val", "valid": "val"}.get(split, split)
    p = Path(root) / "splits" / f"{name}.txt"
    if not p.is_file():
        return None
    return [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
