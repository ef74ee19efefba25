"""Checkpoint files: written atomically, read without running code, checked against the registries.

* :class:`AtomicCheckpointIO` (the Lightning checkpoint plugin used for
  training) writes to a temporary file in the same folder, ``fsync``-s it and
  renames it into place: a process killed during a save, or a disk that fills
  up, leaves the previous checkpoint intact. It reads checkpoints (for
  ``resume=``) with ``torch.load(weights_only=True)``, so a checkpoint can hold
  tensors and plain containers but never a pickled object that runs code.
* :func:`read_checkpoint` does the same safe read with messages that name the
  file; :func:`check_model_config` (from :mod:`atlas.model.config`, re-exported
  here) checks the parts a checkpoint's config names against the registries
  before anything is built, naming the missing plugin; :func:`load_model`
  combines them and rebuilds an :class:`atlas.model.module.AtlasModel`.

A training checkpoint holds the model's config as ``hyper_parameters.cfg``
(:class:`atlas.model.config.ModelConfig`'s plain dict; checkpoints written before the
model had a config of its own hold the whole training config there, which loads the
same) and the training run's whole resolved config under :data:`RUN_KEY`.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Union

import torch
from pytorch_lightning.plugins.io import TorchCheckpointIO

from atlas.runtime.io import PathLike, _open_for_write, atomic_path
from atlas.model.module import AtlasModel
from atlas.model.config import CheckpointError, ConfigError, check_model_config
from atlas.runtime.registry import RegistryError  # noqa: F401  (re-exported: the error of a missing part)

__all__ = ["AtomicCheckpointIO", "CheckpointError", "ConfigError", "RUN_KEY", "WEIGHTS_KEYS", "check_model_config",
           "export_weights", "load_initial_weights", "load_model", "read_checkpoint"]

#: checkpoint entry with the training run's resolved config (trainer, data, precision, ...; written by
#: :func:`atlas.training.run.run_training`); the model's own config is ``hyper_parameters.cfg``
RUN_KEY = "atlas_run"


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


def load_model(path: PathLike, map_location: Any = "cpu"):
    """Rebuild an :class:`atlas.model.module.AtlasModel` from a checkpoint, safely.

    Reads with ``weights_only=True``, checks the stored config against the
    registries (a clear message for a missing plugin), builds the model and
    loads the weights strictly. Returns the model in eval mode.
    """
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


def load_initial_weights(model: AtlasModel, path: PathLike) -> AtlasModel:
    """Load the weights of checkpoint ``path`` (a training checkpoint or a shipped weights file) into ``model``.

    For fine-tuning (``train.py init_weights=PATH``): the weights only, strictly, with no optimiser state, step
    or schedule, so training starts at step 0 from them. The model's own config must describe the same network
    (the same parts and channels); the data, the loss weights and the optimiser may differ.

    Raises:
        CheckpointError: unreadable, no ``state_dict``, or weights that do not fit the model (the message names
            the file and the first keys or shapes that differ).
    """
    ckpt = read_checkpoint(path)
    state = ckpt.get("state_dict")
    if not isinstance(state, Mapping):
        raise CheckpointError(f"init_weights: checkpoint {path} has no state_dict")
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} (the model's {tuple(own[k].shape)})" for k in own
              if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        for label, keys in (("missing from it", missing), ("not in the model", unexpected), ("other shapes", shapes)):
            if keys:
                parts.append(f"{label}: {', '.join(keys[:4])}{' ...' if len(keys) > 4 else ''} ({len(keys)})")
        raise CheckpointError(f"init_weights: checkpoint {path} does not fit the model this config describes "
                              f"(train with the config it was trained with; {'; '.join(parts)})")
    model.load_state_dict(state, strict=True)
    return model


#: the entries of a training checkpoint that a shipped weights file keeps
WEIGHTS_KEYS = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "global_step", "epoch", "atlas_parts",
                RUN_KEY)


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
