"""The model's own config (:class:`ModelConfig`) and its check against the registries (below checkpoints and the model).

:class:`ModelConfig` is what :class:`atlas.model.module.AtlasModel` is built from: the
sample geometry the network is made for (``voxel_size_m``, ``grid_dims``, ``image_size``,
``num_frames``), the configs of its parts (``backbone``, ``accumulator``, ``decoder``,
``heads``) and its optimiser (``optim``). The rest of a training config (trainer,
data, loggers, callbacks, the non-finite step policy, threads) is the run's, not the
model's. :meth:`ModelConfig.from_mapping` takes the model's keys out of a larger mapping:
a composed training config, or the ``hyper_parameters.cfg`` of a checkpoint, which held the
whole training config before the model had its own (those load unchanged); parts of older
configs are upgraded on the way (:func:`upgrade_optim_config`,
:func:`atlas.accumulators.ray_cue.upgrade_config`). :meth:`ModelConfig.to_dict` is the plain
dict checkpoints store.

:func:`check_model_config` is what both :class:`atlas.model.module.AtlasModel` (before
it builds anything) and :func:`atlas.model.checkpoint.load_model` (before it
rebuilds a checkpoint's model) run; it lives here so that :mod:`atlas.model.module`
and :mod:`atlas.model.checkpoint` import it, and each other, at the top without a
cycle. :mod:`atlas.model.checkpoint` re-exports everything public here.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.ray_cue import upgrade_config as upgrade_accumulator_config
from atlas.backbones import BACKBONES
from atlas.decoders import DECODERS
from atlas.heads import HEADS
from atlas.runtime.registry import RegistryError

#: the keys of a model config; a training config's other keys are the run's
MODEL_KEYS = ("voxel_size_m", "grid_dims", "image_size", "num_frames", "backbone", "accumulator", "decoder", "heads",
              "optim")
#: the model config keys without a default
REQUIRED_KEYS = ("backbone", "accumulator", "decoder", "heads", "voxel_size_m")

#: ``optim.name`` of configs written before the optimiser was a Hydra ``_target_`` -> that target
_OPTIMIZER_TARGETS = {"adam": "torch.optim.Adam", "adamw": "torch.optim.AdamW"}
#: the learning-rate schedule of a cosine decay to ``min_ratio`` x the optimiser's learning rate
COSINE_DECAY_TARGET = "atlas.model.optim.cosine_decay"


def upgrade_optim_config(cfg: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    """An optimiser config as this atlas instantiates it (``_target_``, ``_partial_``), from any earlier form.

    Configs before the Hydra targets named the optimiser (``name: adam | adamw``, default adam)
    with ``lr`` (default 5e-4), ``weight_decay`` (0) and ``fused`` (false) and an optional
    ``scheduler`` (``name: step`` with ``step_size`` and ``gamma`` (0.1); ``name: cosine`` with
    ``total_steps`` and ``min_ratio`` (0.05)); they become the same optimiser and schedule, with the
    same arguments (so an old checkpoint's model builds the optimiser it trained with). A config with
    a ``_target_`` is returned as a copy (its ``scheduler`` upgraded the same way). None: the default
    (Adam, 5e-4, as the old default). Unknown names raise :class:`ValueError`.
    """
    old = dict(copy.deepcopy(dict(cfg or {})))
    if "_target_" in old:
        old["scheduler"] = _upgrade_scheduler(old.get("scheduler"))
        return old
    name = str(old.get("name", "adam")).lower()
    if name not in _OPTIMIZER_TARGETS:
        raise ValueError(f"unknown optimizer {name!r}; known: {', '.join(_OPTIMIZER_TARGETS)}")
    return {"_target_": _OPTIMIZER_TARGETS[name], "_partial_": True, "lr": float(old.get("lr", 5e-4)),
            "weight_decay": float(old.get("weight_decay", 0.0)), "fused": bool(old.get("fused", False)),
            "scheduler": _upgrade_scheduler(old.get("scheduler"))}


def _upgrade_scheduler(sched: Optional[Mapping[str, Any]]) -> Optional[Dict[str, Any]]:
    if not sched:
        return None
    sched = dict(sched)
    if "_target_" in sched:
        return sched
    name = sched.get("name")
    if name == "step":
        return {"_target_": "torch.optim.lr_scheduler.StepLR", "_partial_": True,
                "step_size": int(sched["step_size"]), "gamma": float(sched.get("gamma", 0.1))}
    if name == "cosine":
        return {"_target_": COSINE_DECAY_TARGET, "_partial_": True, "total_steps": int(sched["total_steps"]),
                "min_ratio": float(sched.get("min_ratio", 0.05))}
    raise ValueError(f"unknown scheduler {name!r}; known: step, cosine")


def _plain(value: Any) -> Any:
    """A deep copy of ``value`` in plain containers (an OmegaConf node resolved)."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(value, (DictConfig, ListConfig)):
            return OmegaConf.to_container(value, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return copy.deepcopy(value)


def _ints(value: Any, n: int, key: str) -> Optional[Tuple[int, ...]]:
    if value is None:
        return None
    out = tuple(int(v) for v in value)
    if len(out) != n:
        raise ValueError(f"the model config's {key} must have {n} entries, got {list(value)}")
    return out


@dataclass(frozen=True)
class ModelConfig:
    """What the network and its loss are built from (see the module docstring).

    ``voxel_size_m``: the finest voxel size (metres); ``grid_dims`` (X, Y, Z), ``image_size``
    (width, height) and ``num_frames``: the training sample the model is made for (None when not
    known: reconstruction then uses its own defaults); ``backbone``, ``accumulator``, ``decoder``:
    each part's config (a ``name`` and its options); ``heads``: head key -> its config;
    ``optim``: the optimiser, a Hydra ``_target_`` config (``_partial_``: the model passes its
    parameters), with an optional ``scheduler`` (``_partial_``, called with the optimiser).
    """

    voxel_size_m: float
    backbone: Dict[str, Any]
    accumulator: Dict[str, Any]
    decoder: Dict[str, Any]
    heads: Dict[str, Any]
    optim: Dict[str, Any] = field(default_factory=lambda: upgrade_optim_config(None))
    grid_dims: Optional[Tuple[int, int, int]] = None
    image_size: Optional[Tuple[int, int]] = None
    num_frames: Optional[int] = None

    @classmethod
    def from_mapping(cls, cfg: Any) -> "ModelConfig":
        """The model config in ``cfg``: a :class:`ModelConfig` (returned as it is), a training config
        (an OmegaConf node, resolved) or a plain mapping such as a checkpoint's ``hyper_parameters.cfg``.

        Keys beyond :data:`MODEL_KEYS` are ignored (an older checkpoint's training keys); a missing
        required one raises :class:`KeyError` listing the keys there are.
        """
        if isinstance(cfg, ModelConfig):
            return cfg
        if not isinstance(cfg, Mapping) and not hasattr(cfg, "keys"):
            raise TypeError(f"a model config must be a mapping or a ModelConfig, got {type(cfg).__name__}")
        keys = list(cfg.keys())
        missing = [k for k in REQUIRED_KEYS if k not in keys]
        if missing:
            raise KeyError(f"AtlasModel config lacks {missing}; it has {sorted(keys)}")
        got = {k: _plain(cfg[k]) for k in MODEL_KEYS if k in keys}
        if isinstance(got["accumulator"], Mapping):
            got["accumulator"] = upgrade_accumulator_config(got["accumulator"])  # an older checkpoint's config
        got["optim"] = upgrade_optim_config(got.get("optim"))
        num_frames = got.get("num_frames")
        return cls(voxel_size_m=float(got["voxel_size_m"]), backbone=got["backbone"], accumulator=got["accumulator"],
                   decoder=got["decoder"], heads=got["heads"], optim=got["optim"],
                   grid_dims=_ints(got.get("grid_dims"), 3, "grid_dims"),
                   image_size=_ints(got.get("image_size"), 2, "image_size"),
                   num_frames=None if num_frames is None else int(num_frames))

    def to_dict(self) -> Dict[str, Any]:
        """The plain dict a checkpoint stores (``hyper_parameters.cfg``; tuples as lists, a deep copy);
        :meth:`from_mapping` of it gives this config back."""
        out = {f.name: copy.deepcopy(getattr(self, f.name)) for f in dataclasses.fields(self)}
        for key in ("grid_dims", "image_size"):
            out[key] = None if out[key] is None else list(out[key])
        return out


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


class ConfigError(CheckpointError):
    """A model config that is malformed (e.g. a head YAML without its ``# @package`` line)."""


def _registries() -> Dict[str, Any]:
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

    Raises :class:`atlas.runtime.registry.RegistryError` naming ``source``, the part
    and its kind, the entry-point group a plugin would register it under, and
    the names that are known; with ``parts`` (a checkpoint's ``atlas_parts``,
    see :func:`atlas.model.module.part_provenance`), also the distribution that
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
