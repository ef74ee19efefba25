"""``key=value`` command-line arguments for the package's small module CLIs (Hydra-style, no Hydra)."""

from __future__ import annotations

import ast
import os
import sys
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, TypeVar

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


def parse_kv(argv: Optional[Sequence[str]], defaults: Mapping[str, Any], usage: str) -> Dict[str, Any]:
    """Parse ``key=value`` pairs over ``defaults``; values are Python literals when they parse as one.

    ``--help`` prints ``usage`` and the defaults and exits; an unknown key or a
    missing required value (default ``...``) exits with a message.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        print(usage.strip())
        print("\narguments (key=value):")
        for k, v in defaults.items():
            print(f"  {k}={'<required>' if v is ... else v!r}")
        raise SystemExit(0)
    out = dict(defaults)
    for arg in argv:
        if "=" not in arg:
            raise SystemExit(f"expected key=value, got {arg!r} (see --help)")
        key, value = arg.split("=", 1)
        if key not in defaults:
            raise SystemExit(f"unknown argument {key!r}; known: {', '.join(defaults)}")
        out[key] = _literal(value)
    missing = [k for k, v in out.items() if v is ...]
    if missing:
        raise SystemExit(f"missing required argument(s): {', '.join(missing)} (see --help)")
    return out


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
