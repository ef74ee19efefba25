"""``key=value`` command-line arguments for the package's small module CLIs (Hydra-style, no Hydra)."""

from __future__ import annotations

import ast
import os
import sys
from typing import Any, Callable, Dict, List, Mapping, NoReturn, Optional, Sequence, TypeVar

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


def parse_kv(argv: Optional[Sequence[str]], defaults: Mapping[str, Any], usage: str, *,
             positional: Optional[str] = None,
             parsers: Optional[Mapping[str, Callable[[str], Any]]] = None) -> Dict[str, Any]:
    """Parse ``key=value`` pairs over ``defaults``; values are Python literals when they parse as one.

    ``--help`` prints ``usage`` and the defaults and exits. Bad arguments -- an unknown key, a
    malformed value, a missing required value (default ``...``) -- print one ``error:`` line
    naming the key on stderr and exit with status :data:`USAGE_ERROR`.

    Args:
        positional: the key under which the arguments without ``=`` are returned, in order, as a
            list of strings (e.g. scene folders); without it such an argument is an error.
        parsers: per key, a function from the value's text to the value, used instead of the
            literal rule; a ``ValueError`` or ``TypeError`` it raises is a malformed value.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parsers = dict(parsers or {})
    if any(a in ("-h", "--help") for a in argv):
        print(usage.strip())
        print("\narguments (key=value):")
        if positional is not None:
            print(f"  {positional.upper()}...")
        for k, v in defaults.items():
            print(f"  {k}={'<required>' if v is ... else v!r}")
        raise SystemExit(0)
    out = dict(defaults)
    bare = []
    for arg in argv:
        if "=" not in arg:
            if positional is None:
                _usage_error(f"expected key=value, got {arg!r} (see --help)")
            bare.append(arg)
            continue
        key, value = arg.split("=", 1)
        if key not in defaults:
            _usage_error(f"unknown argument {key!r}; known: {', '.join(defaults)}")
        if key in parsers:
            try:
                out[key] = parsers[key](value)
            except (ValueError, TypeError) as err:
                _usage_error(f"bad value for {key}: {value!r} ({err})")
        else:
            out[key] = _literal(value)
    missing = [k for k, v in out.items() if v is ...]
    if missing:
        _usage_error(f"missing required argument(s): {', '.join(missing)} (see --help)")
    if positional is not None:
        out[positional] = bare
    return out


def as_bool(text: str) -> bool:
    """A ``parse_kv`` parser: true/false, yes/no, on/off or 1/0 (any case)."""
    low = text.strip().lower()
    if low in ("true", "yes", "on", "1"):
        return True
    if low in ("false", "no", "off", "0"):
        return False
    raise ValueError("expected true or false")


def as_floats(text: str) -> List[float]:
    """A ``parse_kv`` parser: comma-separated numbers, optionally in brackets (``0.04,0.08``, ``[0.04,0.08]``);
    ``none``, ``null``, ``[]`` or nothing give an empty list."""
    low = text.strip().lower()
    if low in ("", "none", "null", "[]", "()"):
        return []
    return [float(v) for v in low.strip("[]()").split(",") if v.strip()]


def optional(parse: Callable[[str], T]) -> Callable[[str], Optional[T]]:
    """A ``parse_kv`` parser: ``none``/``null`` give None, anything else goes through ``parse``."""
    def parse_optional(text: str) -> Optional[T]:
        return None if text.strip().lower() in ("none", "null") else parse(text)
    return parse_optional


def _literal(text: str) -> Any:
    if text.lower() in ("null", "none"):
        return None
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if text.startswith("[") and text.endswith("]") and "'" not in text and '"' not in text:
        inner = [t.strip() for t in text[1:-1].split(",") if t.strip()]
        return [_literal(t) for t in inner]
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text
