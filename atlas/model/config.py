"""The parts a model config names, checked against the registries (below checkpoints and the model).

:func:`check_model_config` is what both :class:`atlas.model.module.AtlasModel` (before
it builds anything) and :func:`atlas.model.checkpoint.load_model` (before it
rebuilds a checkpoint's model) run; it lives here so that :mod:`atlas.model.module`
and :mod:`atlas.model.checkpoint` import it, and each other, at the top without a
cycle. :mod:`atlas.model.checkpoint` re-exports everything public here.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

from atlas.accumulators import ACCUMULATORS
from atlas.backbones import BACKBONES
from atlas.decoders import DECODERS
from atlas.heads import HEADS
from atlas.runtime.registry import RegistryError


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
