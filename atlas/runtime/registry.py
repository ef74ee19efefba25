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
:func:`plugin_config_search_paths`). atlas's own configs ship inside the
package (:func:`config_dir`).

A registry may name the base class of its kind (``Registry("heads",
base=Head)``). The base class declares the kind's optional capabilities with
their defaults (its ``optional`` tuple) and what every part must have (its
``required`` tuple). A part that inherits from it has everything; a class that
does not is still accepted when it has the required members: the defaults of
the capabilities it lacks are set on its class when it is built, so the model
never probes for them. One that lacks a required member, or is not a
``torch.nn.Module``, is refused with a message saying what to inherit.

Each registered name also knows which distribution provided it
(:meth:`Registry.provenance`), and a plugin whose entry point failed to import
is remembered, so a missing name is explained by the real import error.
"""

from __future__ import annotations

import difflib
import sys
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Tuple

ENTRY_POINT_PREFIX = "atlas."
CONFIG_ENTRY_POINT_GROUP = "atlas.configs"
#: the distribution that ships atlas itself (and its built-in parts)
ATLAS_DISTRIBUTION = "atlas-recon"


class RegistryError(KeyError):
    """Unknown or conflicting registry name."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class Registry:
    """Maps names to classes or factory functions.

    Args:
        kind: plural noun of the part kind, e.g. ``"backbones"``. The
            entry-point group searched for plugins is ``atlas.<kind>``.
        base: the kind's base class (optional). It declares ``required``
            (members every part must have) and ``optional`` (capabilities with
            defaults) as tuples of names; see the module docstring.
    """

    def __init__(self, kind: str, base: Optional[type] = None) -> None:
        self.kind = kind
        self.base = base
        self._objects: Dict[str, Any] = {}
        self._plugins_loaded = False
        self._provided_by: Dict[str, Tuple[str, Optional[str]]] = {}  # name -> (distribution, version)
        self._failed: List[Tuple[Any, BaseException]] = []  # entry points that did not import

    @property
    def singular(self) -> str:
        return self.kind[:-1] if self.kind.endswith("s") else self.kind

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
            failed = self.failure_note(name)
            raise RegistryError(
                f"unknown {self.singular} {name!r}. "
                f"Known {self.kind}: {', '.join(known) or '(none)'}.{hint}{' ' + failed if failed else ''}"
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
            obj = cls(**cfg)
        except TypeError as err:
            raise TypeError(f"{self.kind}: building {name!r} failed: {err}") from err
        if self.base is not None:
            self.conform(obj, name)
        return obj

    # -- contracts --------------------------------------------------------
    def conform(self, obj: Any, name: str = "?") -> Any:
        """Make a built part meet the declared contract of :attr:`base`, or raise :class:`TypeError`.

        An instance of the base class is returned as it is. Any other object
        must be a ``torch.nn.Module`` with the base's ``required`` members;
        the base's defaults of the ``optional`` capabilities its class does
        not define are then set on that class (so ``part.<capability>`` works
        like for a subclass).
        """
        base = self.base
        if base is None or isinstance(obj, base):
            return obj
        import torch.nn as nn  # noqa: PLC0415  (the registry itself is torch-free)

        where = f"{base.__module__.rsplit('.base', 1)[0]}.{base.__qualname__}"
        missing = [m for m in getattr(base, "required", ()) if not hasattr(obj, m)]
        if not isinstance(obj, nn.Module) or missing:
            what = "is not a torch.nn.Module" if not isinstance(obj, nn.Module) else f"lacks {', '.join(missing)}"
            raise TypeError(
                f"{self.kind}: {name!r} ({_describe(type(obj))}) {what}; a {self.singular} must inherit from "
                f"{where} (class {type(obj).__name__}({base.__qualname__}): ...), which declares the contract "
                f"and the defaults of the optional capabilities")
        cls = type(obj)
        for member in getattr(base, "optional", ()):
            if not hasattr(cls, member):
                setattr(cls, member, base.__dict__[member] if member in base.__dict__ else getattr(base, member))
        return obj

    def provenance(self, name: str) -> Dict[str, Optional[str]]:
        """``{"distribution": ..., "version": ...}`` of the installed distribution that provides ``name``.

        A part registered while its entry point loaded is that entry point's
        distribution; otherwise the distribution that installed the top-level
        package of the part's module (atlas's built-in parts: atlas itself).
        ``None`` values for a part defined outside any distribution (a test,
        a script).
        """
        obj = self.get(name)
        if name in self._provided_by:
            dist, version = self._provided_by[name]
            return {"distribution": dist, "version": version}
        return _module_distribution(getattr(obj, "__module__", None) or "")

    def failure_note(self, name: Optional[str] = None) -> str:
        """Text about entry points of this kind that failed to import ("" when none did).

        With ``name``, an entry point of that name is reported alone when there is one.
        """
        self.load_plugins()
        failed = [(ep, err) for ep, err in self._failed if name is None or ep.name == name] or self._failed
        if not failed:
            return ""
        items = "; ".join(
            f"{ep.name!r} ({ep.value}) from {_ep_dist(ep)} raised {type(err).__name__}: {err}" for ep, err in failed)
        return (f"Installed plugins of {self.entry_point_group} failed to import, so their parts are not "
                f"registered: {items}. Fix that error (the plugin package is installed).")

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
            before = set(self._objects)
            try:
                ep.load()
            except RegistryError:
                raise
            except Exception as err:  # a broken plugin must not break the built-ins
                self._failed.append((ep, err))
                warnings.warn(
                    f"atlas: plugin {ep.name!r} ({ep.value}) from {_ep_dist(ep)} failed to load and is "
                    f"ignored: {type(err).__name__}: {err}",
                    RuntimeWarning,
                    stacklevel=2,
                )
                continue
            dist = getattr(ep, "dist", None)
            dist_name = getattr(dist, "name", None)
            if dist_name:
                for new in set(self._objects) - before:
                    self._provided_by[new] = (str(dist_name), getattr(dist, "version", None))

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {sorted(self._objects)})"


def _describe(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _ep_dist(ep: Any) -> str:
    dist = getattr(ep, "dist", None)
    name = getattr(dist, "name", None)
    if not name:
        return "unknown distribution"
    version = getattr(dist, "version", None)
    return f"{name} {version}" if isinstance(version, str) else str(name)


def _distribution_version(dist: str) -> Optional[str]:
    try:
        return metadata.version(dist)
    except Exception:  # not installed (run from a source tree)
        return None


def _module_distribution(module: str) -> Dict[str, Optional[str]]:
    """The installed distribution whose files include the top-level package of ``module``."""
    top = module.split(".", 1)[0]
    if top == "atlas":
        return {"distribution": ATLAS_DISTRIBUTION, "version": _distribution_version(ATLAS_DISTRIBUTION)}
    if not top or top == "__main__" or top not in sys.modules:
        return {"distribution": None, "version": None}
    try:
        dists = metadata.packages_distributions().get(top) or []
    except Exception:  # pragma: no cover - broken metadata of some distribution
        dists = []
    if not dists:
        return {"distribution": None, "version": None}
    return {"distribution": dists[0], "version": _distribution_version(dists[0])}


def config_dir() -> Path:
    """The folder of atlas's own Hydra configs (``train.yaml``, ``reconstruct.yaml``, the groups).

    It is ``atlas/conf`` inside the installed package (a wheel ships the YAML
    as package data); in a source checkout ``atlas/conf`` links to the
    repository's ``conf/``, which the scripts read directly.
    """
    here = Path(__file__).resolve().parents[1]  # the atlas package folder
    for path in (here / "conf", here.parent / "conf"):
        if (path / "train.yaml").is_file():
            return path
    raise FileNotFoundError(f"atlas: no train.yaml in {here / 'conf'} (the configs shipped with the package); "
                            f"reinstall atlas-recon or pass the repository's conf/ folder explicitly")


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
