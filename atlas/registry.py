"""A small generic name -> object registry with entry-point plugin discovery.

Every part kind of the model (backbones, accumulators, decoders, heads,
datasets) has one :class:`Registry`, defined next to that kind's base class
together with the contract the registered objects must satisfy.

Third-party packages add parts through Python entry points in the groups
``atlas.backbones``, ``atlas.accumulators``, ``atlas.decoders``,
``atlas.heads`` and ``atlas.datasets``. Each entry point names a module (or an
object inside one); loading it is enough, since the module registers its parts
with the decorator on import. A plugin that fails to import produces a warning
naming its distribution and never breaks the built-in parts.

Plugins ship their Hydra YAML through the ``atlas.configs`` entry-point group:
the value is a Hydra search path such as ``pkg://my_plugin.conf`` (see
:func:`plugin_config_search_paths`).
"""

from __future__ import annotations

import difflib
import warnings
from importlib import metadata
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional

ENTRY_POINT_PREFIX = "atlas."
CONFIG_ENTRY_POINT_GROUP = "atlas.configs"


class RegistryError(KeyError):
    """Unknown or conflicting registry name."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class Registry:
    """Maps names to classes or factory functions.

    Args:
        kind: plural noun of the part kind, e.g. ``"backbones"``. The
            entry-point group searched for plugins is ``atlas.<kind>``.
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._objects: Dict[str, Any] = {}
        self._plugins_loaded = False

    # -- registration -----------------------------------------------------
    def register(self, name: Optional[str] = None) -> Callable[[Any], Any]:
        """Decorator: ``@REGISTRY.register("name")`` (default: the object's ``__name__``)."""

        def deco(obj: Any) -> Any:
            self.add(name or obj.__name__, obj)
            return obj

        return deco

    def add(self, name: str, obj: Any) -> None:
        """Register ``obj`` under ``name``; a second, different object for one name is an error."""
        existing = self._objects.get(name)
        if existing is not None and existing is not obj:
            # The same class re-imported under another module path (e.g. a
            # script run as __main__) is still the same part.
            same = getattr(existing, "__qualname__", None) == getattr(obj, "__qualname__", object()) and getattr(
                existing, "__module__", None
            ) == getattr(obj, "__module__", object())
            if not same:
                raise RegistryError(
                    f"{self.kind}: the name {name!r} is already registered to "
                    f"{_describe(existing)}; {_describe(obj)} cannot take it too"
                )
        self._objects[name] = obj

    # -- look-up ----------------------------------------------------------
    def names(self) -> List[str]:
        """Sorted list of registered names (plugins included)."""
        self.load_plugins()
        return sorted(self._objects)

    def __contains__(self, name: str) -> bool:
        self.load_plugins()
        return name in self._objects

    def get(self, name: str) -> Any:
        """Return the object registered as ``name`` or raise a helpful :class:`RegistryError`."""
        self.load_plugins()
        try:
            return self._objects[name]
        except KeyError:
            known = sorted(self._objects)
            close = difflib.get_close_matches(str(name), known, n=3)
            hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
            raise RegistryError(
                f"unknown {self.kind[:-1] if self.kind.endswith('s') else self.kind} {name!r}. "
                f"Known {self.kind}: {', '.join(known) or '(none)'}.{hint}"
            ) from None

    def build(self, cfg: Mapping[str, Any], **extra: Any) -> Any:
        """Instantiate from a config mapping with a ``name`` key; other keys are keyword arguments.

        ``extra`` keyword arguments (e.g. channel counts known only at run
        time) are passed too and take precedence over the config.
        """
        cfg = dict(cfg)
        if "name" not in cfg:
            raise RegistryError(f"{self.kind}: config has no 'name' key: {sorted(cfg)}")
        name = cfg.pop("name")
        cls = self.get(name)
        cfg.update(extra)
        try:
            return cls(**cfg)
        except TypeError as err:
            raise TypeError(f"{self.kind}: building {name!r} failed: {err}") from err

    # -- plugins ----------------------------------------------------------
    @property
    def entry_point_group(self) -> str:
        return ENTRY_POINT_PREFIX + self.kind

    def load_plugins(self, entry_points: Optional[Iterable[Any]] = None) -> None:
        """Import every entry point of this registry's group once.

        ``entry_points`` lets tests pass fake entry points; by default they
        come from the installed distributions.
        """
        if entry_points is None:
            if self._plugins_loaded:
                return
            self._plugins_loaded = True
            entry_points = _entry_points(self.entry_point_group)
        for ep in entry_points:
            try:
                ep.load()
            except RegistryError:
                raise
            except Exception as err:  # a broken plugin must not break the built-ins
                dist = getattr(getattr(ep, "dist", None), "name", None) or "unknown distribution"
                warnings.warn(
                    f"atlas: plugin {ep.name!r} ({ep.value}) from {dist} failed to load and is "
                    f"ignored: {type(err).__name__}: {err}",
                    RuntimeWarning,
                    stacklevel=2,
                )

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {sorted(self._objects)})"


def _describe(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _entry_points(group: str) -> List[Any]:
    try:
        return list(metadata.entry_points(group=group))
    except Exception:  # pragma: no cover - broken metadata of some distribution
        return []


def plugin_config_search_paths() -> List[str]:
    """Hydra search-path entries that plugins declare in the ``atlas.configs`` entry-point group.

    A value with a scheme (``pkg://...``, ``file://...``) is used as it is; a
    bare dotted package name (``my_plugin.conf``, the form setuptools accepts
    in ``pyproject.toml``) means ``pkg://my_plugin.conf``.
    """
    paths = []
    for ep in _entry_points(CONFIG_ENTRY_POINT_GROUP):
        value = ep.value.strip()
        paths.append(value if "://" in value else f"pkg://{value}")
    return paths
