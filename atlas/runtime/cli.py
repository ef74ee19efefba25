"""The command line of every atlas tool: Hydra overrides over the tool's defaults, and one way to report errors.

The four entry scripts (``train.py``, ``reconstruct.py``, ``evaluate.py``, ``prepare_data.py``) are Hydra apps
that compose configs from ``conf/``. Every other command -- the demo, the data tools, the checker, the MVS
baseline, the frame-ablation table, ``scripts/`` and ``benchmarks/`` -- has a flat set of arguments with defaults
and calls :func:`tool_args`, which composes them with Hydra's Compose API: the same ``key=value`` override
grammar as ``train.py`` (``null``, ``true``, ``[a,b]``, quoting), checked against a structured config whose
types come from the defaults.
"""

from __future__ import annotations

import os
import re
import sys
import dataclasses
from typing import Any, Callable, Dict, List, Mapping, NoReturn, Optional, Sequence, Tuple, TypeVar

T = TypeVar("T")

#: exceptions meaning bad input (DataError and CheckpointError are ValueErrors): one ``error:`` line, exit status 1
INPUT_ERRORS = (ValueError, FileNotFoundError, NotADirectoryError, PermissionError)


def print_error(err: BaseException) -> None:
    """The one line a command prints for bad input: ``error: <message>`` on stderr."""
    print(f"error: {err}", file=sys.stderr)


def exit_on_input_error(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)``; bad input (:data:`INPUT_ERRORS`) becomes one ``error:`` line and exit status 1.

    For the Hydra entry points (``reconstruct.py``, ``evaluate.py``), whose errors would otherwise
    arrive inside Hydra's "Error executing job" with a traceback. With the environment variable
    ``HYDRA_FULL_ERROR=1`` the exception propagates unchanged (Hydra then prints the full traceback).
    """
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        return fn(*args, **kwargs)
    try:
        return fn(*args, **kwargs)
    except INPUT_ERRORS as err:
        print_error(err)
        raise SystemExit(1) from None


#: exit status of a command given arguments it cannot use (unknown key, malformed value, missing value)
USAGE_ERROR = 2


def _usage_error(message: str) -> NoReturn:
    print_error(ValueError(message))
    raise SystemExit(USAGE_ERROR)


#: the ConfigStore name under which :func:`tool_args` registers a tool's arguments
_NODE = "atlas_tool_args"


def _field_type(value: Any) -> Any:
    """The structured-config type of an argument from its default (bool before int: a bool is an int)."""
    if value is ... or value is None:
        return Optional[Any]
    for kind in (bool, int, float, str):
        if isinstance(value, kind):
            return kind
    if isinstance(value, (list, tuple)):
        return List[Any]
    return Any


def _is_list_type(kind: Any) -> bool:
    return getattr(kind, "__origin__", None) in (list, List)


def _quoted(text: str) -> str:
    """``text`` as one quoted string of the override grammar (quotes escaped, and the backslashes before them)."""
    out, run = [], 0
    for ch in text:
        if ch == "\\":
            run += 1
            continue
        out.append("\\" * (run * 2 if ch == "'" else run))
        run = 0
        out.append("\\'" if ch == "'" else ch)
    out.append("\\" * (run * 2))  # backslashes before the closing quote
    return "'" + "".join(out) + "'"


def _readable(override: str) -> bool:
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        OverridesParser.create().parse_overrides([override])
    except HydraException:
        return False
    return True


def _one_run(key: str, value: str, kind: Any) -> str:
    """The override for ``key=value``. A text argument takes the value as it is typed (a path, or another command's
    overrides: ``out=~/runs``, ``overrides="a=1 b=2"``). A tool runs once, so top-level commas are never a sweep:
    for a list argument they make the list (``voxel_sizes_m=0.04,0.08``). Any other value is read by the override
    grammar, and taken as text when the grammar cannot read it."""
    if kind is str:
        return f"{key}={value}" if value[:1] in "'\"" and value[-1:] == value[:1] and len(value) > 1 \
            else f"{key}={_quoted(value)}"
    if "," in value and value[:1] not in "[{'\"" and _is_list_type(kind):
        return f"{key}=[{value}]"
    override = f"{key}={value}"
    if "," in value and value[:1] not in "[{'\"" or not _readable(override):
        return f"{key}={_quoted(value)}"
    return override


def _tool_config(defaults: Mapping[str, Any], types: Mapping[str, Any]) -> Any:
    """A dataclass with one field per argument: its type (``types`` or from the default) and default (``???`` if
    required)."""
    from omegaconf import MISSING

    fields: List[Tuple[str, Any, Any]] = []
    for key, value in defaults.items():
        kind = types.get(key, _field_type(value))
        if value is ...:
            default = dataclasses.field(default=MISSING)
        elif isinstance(value, (list, tuple, dict)):
            default = dataclasses.field(default_factory=lambda v=value: list(v) if not isinstance(v, dict) else dict(v))
        else:
            default = dataclasses.field(default=value)
        fields.append((key, kind, default))
    return dataclasses.make_dataclass("ToolArgs", fields)


def _compose(node: Any, overrides: List[str]) -> Any:
    from hydra import compose, initialize
    from hydra.core.config_store import ConfigStore
    from hydra.core.global_hydra import GlobalHydra

    ConfigStore.instance().store(name=_NODE, node=node)
    if GlobalHydra.instance().is_initialized():  # inside a Hydra app or a test's initialize(): its search path
        return compose(config_name=_NODE, overrides=overrides)
    with initialize(version_base="1.3", config_path=None):
        return compose(config_name=_NODE, overrides=overrides)


def _hydra_message(err: BaseException) -> str:
    """The useful line of a Hydra / OmegaConf error (its first line, and the cause's when it has one)."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    cause = err.__cause__
    if cause is not None and str(cause).strip():
        lines.append(str(cause).splitlines()[0].strip())
    return "; ".join(dict.fromkeys(ln for ln in lines if not ln.startswith(("full_key", "object_type",
                                                                                "reference_type"))))


def tool_args(argv: Optional[Sequence[str]], defaults: Mapping[str, Any], usage: str, *,
              positional: Optional[str] = None, types: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """A tool's arguments: Hydra overrides (``key=value``) composed over ``defaults``; returns a plain dict.

    ``defaults`` maps each argument to its default (``...``: required). Each argument is typed from its default
    (bool, int, float, str, list; ``None`` or ``...``: any) unless ``types`` names its type (e.g.
    ``Optional[int]``), and a value that does not convert is an error. ``--help`` (``-h``, ``help``) prints
    ``usage`` and the arguments with their defaults and exits with status 0. Bad arguments -- an unknown key, a
    malformed value, a missing required value, a sweep -- print one ``error:`` line naming the key and exit with
    :data:`USAGE_ERROR`.

    Args:
        positional: the key under which the arguments without ``=`` are returned, in order, as a list of strings
            (e.g. scene folders); without it such an argument is an error.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    types = dict(types or {})
    unknown_types = sorted(set(types) - set(defaults))
    if unknown_types:
        raise ValueError(f"tool_args: types for unknown arguments {unknown_types}")
    if any(a in ("-h", "--help", "help") for a in argv):
        print(usage.strip())
        print("\narguments (key=value, Hydra override syntax):")
        if positional is not None:
            print(f"  {positional.upper()}...")
        for k, v in defaults.items():
            print(f"  {k}=" + ('<required>' if v is ... else repr(v)))
        raise SystemExit(0)
    kinds = {k: types.get(k, _field_type(v)) for k, v in defaults.items()}
    overrides: List[str] = []
    bare: List[str] = []
    for arg in argv:
        if "=" not in arg:
            if positional is None:
                _usage_error(f"expected key=value, got {arg!r} (see --help)")
            bare.append(arg)
            continue
        key, value = arg.split("=", 1)
        if key not in defaults:
            _usage_error(f"unknown argument {key!r}; known: {', '.join(defaults)}")
        overrides.append(_one_run(key, value, kinds[key]))

    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        cfg = _compose(_tool_config(defaults, types), overrides)
    except (HydraException, OmegaConfBaseException) as err:
        message = _hydra_message(err)
        named = re.search(r"override (\w+)=", message)
        if named:  # "Error merging override k=v; <why>": name the key first
            _usage_error(f"bad value for {named.group(1)}: {message.split('; ', 1)[-1]}")
        _usage_error(f"bad argument: {message}")
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        _usage_error(f"missing required argument(s): {', '.join(missing)} (see --help)")
    out = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(out, dict)
    if positional is not None:
        out[positional] = bare
    return out
