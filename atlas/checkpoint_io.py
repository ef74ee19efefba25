"""Checkpoint files: written atomically, read without running code, checked against the registries.

* :class:`AtomicCheckpointIO` (the Lightning checkpoint plugin used for
  training) writes to a temporary file in the same folder, ``fsync``-s it and
  renames it into place: a process killed during a save, or a disk that fills
  up, leaves the previous checkpoint intact. It reads checkpoints (for
  ``resume=``) with ``torch.load(weights_only=True)``, so a checkpoint can hold
  tensors and plain containers but never a pickled object that runs code.
* :func:`read_checkpoint` does the same safe read with messages that name the
  file; :func:`check_model_config` checks the parts a checkpoint's config names
  against the registries before anything is built, naming the missing plugin;
  :func:`load_model` combines them and rebuilds an :class:`atlas.model.AtlasModel`.
"""

from __future__ import annotations

import difflib
import os
import pickle
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Union

import torch
from pytorch_lightning.plugins.io import TorchCheckpointIO

from .io import PathLike, _open_for_write, atomic_path
from .registry import RegistryError


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


class ConfigError(CheckpointError):
    """A model config that is malformed (e.g. a head YAML without its ``# @package`` line)."""


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint IO: atomic writes, ``weights_only`` reads."""

    def save_checkpoint(self, checkpoint: Dict[str, Any], path: str, storage_options: Optional[Any] = None) -> None:
        with atomic_path(path) as tmp:
            with _open_for_write(tmp) as f:
                try:
                    torch.save(checkpoint, f)
                except RuntimeError as err:
                    # torch's zip writer turns a failed write (disk full, ...) into a RuntimeError; surface the
                    # OSError so the caller sees the real cause
                    os_err = _os_error_in_chain(err)
                    if os_err is None:
                        raise
                    raise os_err from err
                f.flush()
                os.fsync(f.fileno())

    def load_checkpoint(self, path: Union[str, Path], map_location: Optional[Callable] = lambda storage, loc: storage,
                        weights_only: Optional[bool] = None) -> Dict[str, Any]:
        return read_checkpoint(path, map_location=map_location)


def _os_error_in_chain(err: BaseException) -> Optional[OSError]:
    seen = set()
    cur: Optional[BaseException] = err
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, OSError):
            return cur
        seen.add(id(cur))
        cur = cur.__cause__ or cur.__context__
    return None


def read_checkpoint(path: PathLike, map_location: Any = "cpu") -> Dict[str, Any]:
    """``torch.load(path, weights_only=True)`` with clear errors.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a torch checkpoint (truncated, corrupt), or it
            holds objects that only an unrestricted unpickler could build.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(str(path), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "weights_only" in str(err) or "Unsupported global" in str(err):
            raise CheckpointError(
                f"checkpoint {path} holds Python objects beyond tensors and plain containers, which atlas does not "
                f"unpickle (weights_only loading; such objects can run code): {first}") from err
        raise CheckpointError(f"checkpoint {path} is not a readable torch checkpoint ({first})") from err
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({type(err).__name__}: {err})") from err
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(ckpt).__name__}, expected a dict")
    return ckpt


def _registries() -> Dict[str, Any]:
    from .accumulators import ACCUMULATORS
    from .backbones import BACKBONES
    from .decoders import DECODERS
    from .heads import HEADS

    return {"backbone": BACKBONES, "accumulator": ACCUMULATORS, "decoder": DECODERS, "heads": HEADS}


def _selected_heads() -> Optional[list]:
    """``(name, file)`` of each head the running Hydra job selects with ``heads=[...]`` (None outside a Hydra job).

    ``file`` is the YAML's path when it is found in a folder of the job's
    config search path, else ``heads/<name>.yaml``.
    """
    try:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return None
        hc = HydraConfig.get()
        overrides = [str(o) for o in hc.overrides.task]
        sources = [(str(src.get("schema")), str(src.get("path"))) for src in hc.runtime.config_sources]
    except Exception:  # no Hydra job (a checkpoint, a test), or an unexpected Hydra version
        return None
    names: list = []
    for o in overrides:
        key, _, value = o.lstrip("+~").partition("=")
        if key == "heads":
            names = [h.strip() for h in value.strip().strip("[]").split(",") if h.strip()]
    found = []
    for name in names:
        where = f"heads/{name}.yaml"
        for schema, root in sources:
            if schema == "file" and (Path(root) / "heads" / f"{name}.yaml").is_file():
                where = str(Path(root) / "heads" / f"{name}.yaml")
                break
        found.append((name, where))
    return found


def _check_heads_group(cfg: Mapping[str, Any], source: str) -> None:
    """Every entry of ``cfg["heads"]`` must be one head's config (a mapping, or empty)."""
    heads = cfg["heads"]
    if heads is None:
        return
    if not isinstance(heads, Mapping):
        raise ConfigError(f"{source}: 'heads' is a {type(heads).__name__} ({heads!r}), expected a mapping "
                          f"head name -> head config (heads=[tsdf,...] on the command line)")
    stray = {k: v for k, v in heads.items() if v is not None and not isinstance(v, Mapping)}
    if not stray:
        return
    selected = _selected_heads()
    culprits = [h for h, _ in (selected or []) if h not in heads]
    if culprits:
        files = ", ".join(f for h, f in selected if h in culprits)
        first = f"'# @package heads.{culprits[0]}'"
        where = f"the YAML of the head{'s' if len(culprits) > 1 else ''} selected as {', '.join(culprits)} ({files})"
    else:
        files, first, where = "heads/<name>.yaml", "'# @package heads.<name>'", "the YAML of a selected head"
    keys = ", ".join(f"heads.{k} = {v!r}" for k, v in stray.items())
    raise ConfigError(
        f"{source}: the 'heads' config group is malformed: {keys} is not a head's config. {where[0].upper()}"
        f"{where[1:]} lacks its first line {first}, so its keys were merged into 'heads' itself. "
        f"Start {files} with that line (a head's YAML goes under heads.<name>).")


def _registered_by(parts: Optional[Mapping[str, Any]], key: str) -> str:
    """What a checkpoint's ``atlas_parts`` says about the part at ``key`` ("" when nothing)."""
    entry = (parts or {}).get(key)
    if not isinstance(entry, Mapping) or not entry.get("distribution"):
        return ""
    dist, version = entry["distribution"], entry.get("version")
    return (f"; the checkpoint was written with it from the distribution {dist}"
            f"{' ' + str(version) if version else ''}: pip install '{dist}{'==' + str(version) if version else ''}'")


def check_model_config(cfg: Mapping[str, Any], source: str = "config",
                       parts: Optional[Mapping[str, Any]] = None) -> None:
    """Check that every part named by a model config is registered (plugins included).

    Raises :class:`atlas.registry.RegistryError` naming ``source``, the part
    and its kind, the entry-point group a plugin would register it under, and
    the names that are known; with ``parts`` (a checkpoint's ``atlas_parts``,
    see :func:`atlas.model.part_provenance`), also the distribution that
    provided it; an installed plugin of that kind that failed to import is
    reported with its error. A ``heads`` entry that is not a mapping (a head
    YAML without its ``# @package heads.<name>`` line) raises :class:`ConfigError`.
    """
    missing = []
    for key, registry in _registries().items():
        if key not in cfg:
            raise CheckpointError(f"{source}: the model config has no {key!r} entry (keys: {sorted(cfg)})")
        if key == "heads":
            _check_heads_group(cfg, source)
            wanted = [(f"heads.{h}", dict(c or {}).get("name", h)) for h, c in dict(cfg[key] or {}).items()]
        else:
            if not isinstance(cfg[key], Mapping):
                raise ConfigError(f"{source}: {key!r} is a {type(cfg[key]).__name__} ({cfg[key]!r}), expected the "
                                  f"{key} config group (a mapping with a 'name' key; {key}=<name> on the command line)")
            wanted = [(key, dict(cfg[key]).get("name"))]
        for where, name in wanted:
            if name not in registry:
                missing.append((registry, name, where))
    if missing:
        def describe(reg, name, where) -> str:
            close = difflib.get_close_matches(str(name), reg.names(), n=3)
            hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
            return (f"{reg.singular} {name!r} (entry-point group "
                    f"{reg.entry_point_group}; known: {', '.join(reg.names()) or '(none)'}{hint}"
                    f"{_registered_by(parts, where)})")

        text = "; ".join(describe(reg, name, where) for reg, name, where in missing)
        failures = [note for note in dict.fromkeys(reg.failure_note() for reg, _, _ in missing) if note]
        if failures:
            raise RegistryError(f"{source} needs parts that are not registered: {text}. {' '.join(failures)} "
                                f"Install the plugin package that provides any part those errors do not explain (or check the names).")
        raise RegistryError(f"{source} needs parts that are not registered: {text}. Install the plugin package "
                            f"that provides them (or check the names).")


def load_model(path: PathLike, map_location: Any = "cpu"):
    """Rebuild an :class:`atlas.model.AtlasModel` from a checkpoint, safely.

    Reads with ``weights_only=True``, checks the stored config against the
    registries (a clear message for a missing plugin), builds the model and
    loads the weights strictly. Returns the model in eval mode.
    """
    from .model import AtlasModel

    ckpt = read_checkpoint(path, map_location=map_location)
    cfg = (ckpt.get("hyper_parameters") or {}).get("cfg")
    if not isinstance(cfg, Mapping):
        raise CheckpointError(f"checkpoint {path} has no model config (hyper_parameters.cfg); "
                              f"was it written by atlas training?")
    if "state_dict" not in ckpt:
        raise CheckpointError(f"checkpoint {path} has no state_dict")
    check_model_config(cfg, f"checkpoint {path}", parts=ckpt.get("atlas_parts"))
    model = AtlasModel(cfg)
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model its config describes: {err}") from err
    return model.to(map_location if isinstance(map_location, (str, torch.device)) else "cpu").eval()


#: the entries of a training checkpoint that a shipped weights file keeps
WEIGHTS_KEYS = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "global_step", "epoch", "atlas_parts")


def export_weights(src: PathLike, dst: PathLike, extra: Optional[Mapping[str, Any]] = None) -> Path:
    """Write ``dst``: the weights and resolved config of training checkpoint ``src``, no optimizer state.

    Keeps :data:`WEIGHTS_KEYS` (and ``extra`` under ``"atlas"``), so the file
    loads with :func:`load_model` / ``reconstruct.py ckpt=`` and cannot be
    resumed from. Written atomically; the model is rebuilt from the result
    before returning, so a file that would not load is never left behind.
    """
    ckpt = read_checkpoint(src)
    out = {k: ckpt[k] for k in WEIGHTS_KEYS if k in ckpt}
    if "state_dict" not in out or "hyper_parameters" not in out:
        raise CheckpointError(f"checkpoint {src} lacks a state_dict or hyper_parameters; not an atlas training checkpoint")
    if extra:
        out["atlas"] = dict(extra)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    try:
        torch.save(out, str(tmp))
        load_model(tmp)
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            tmp.unlink()
    return dst
