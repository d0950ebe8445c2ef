"""Named registries of interchangeable parts, as threestudio and nerfstudio do it.

Configs name parts by string (``rasterizer=cpu``, ``segmenter=classical``); code looks them up
here. Five registries exist: rasterizers, segmenters, (scene) initialisers, surfel initialisers
and scene readers.

* Built-in parts register themselves with ``@RASTERIZERS.register("torch")`` in their module;
  each registry knows which built-in modules to import the first time it is asked, so importing
  ``moomins`` stays cheap and nothing imports a heavy backend it does not use.
* Other installed packages add parts without editing moomins through entry points, one group per
  registry (``moomins.rasterizers``, ``moomins.segmenters``, ``moomins.initialisers``,
  ``moomins.surfel_initialisers``, ``moomins.scene_readers``). An entry point may name a module (importing it registers its parts)
  or an object, which is then registered under the entry point's name.
* An alias is a name that stands for another part, chosen when it is looked up
  (``RASTERIZERS.alias("auto", choose_backend)``): :meth:`Registry.resolve` is the one place
  that turns it into a part's name, and :meth:`Registry.get` returns that part.
* Looking up a name nobody registered raises :class:`~moomins.errors.UnknownNameError` listing
  every known name.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from importlib import metadata
from typing import Any, Callable, Iterator, TypeVar

from moomins.errors import ConfigError, UnknownNameError

log = logging.getLogger(__name__)
T = TypeVar("T")


class Registry:
    """A name → object table for one kind of part.

    Args:
        kind: what the parts are, used in messages ("rasterizer").
        group: the entry-point group other packages use to add parts.
        builtin_modules: modules of moomins whose import registers the built-in parts.
    """

    def __init__(self, kind: str, group: str, builtin_modules: tuple[str, ...] = ()) -> None:
        self.kind = kind
        self.group = group
        self._builtin_modules = builtin_modules
        self._table: dict[str, Any] = {}
        self._aliases: dict[str, Callable[[], str]] = {}
        self._loaded = False

    def register(self, name: str) -> Callable[[T], T]:
        """Decorator registering a class or function under ``name``."""

        def decorate(obj: T) -> T:
            self.add(name, obj)
            return obj

        return decorate

    def add(self, name: str, obj: Any) -> None:
        """Register ``obj`` under ``name``; a second, different object under one name is an error."""
        if not isinstance(name, str) or not name:
            raise ConfigError(f"a {self.kind} needs a non-empty string name, got {name!r}")
        if name in self._aliases:
            raise ConfigError(f"{name!r} is an alias of a {self.kind}; it cannot also be a {self.kind}")
        known = self._table.get(name)
        if known is not None and known is not obj:
            raise ConfigError(
                f"two {self.kind}s are registered as {name!r}: {_describe(known)} and {_describe(obj)}"
            )
        self._table[name] = obj

    def alias(self, name: str, resolve: Callable[[], str]) -> None:
        """Let ``name`` stand for the part whose name ``resolve()`` returns at lookup time."""
        if name in self._table:
            raise ConfigError(f"{name!r} is a {self.kind} already; it cannot also be an alias")
        self._aliases[name] = resolve

    def resolve(self, name: str) -> str:
        """The registered name ``name`` stands for: an alias's choice, any other name itself."""
        self._load()
        resolve = self._aliases.get(name)
        return resolve() if resolve is not None else name

    def get(self, name: str) -> Any:
        """The part registered as ``name`` (or chosen by the alias ``name``); unknown names raise
        with the list of known ones."""
        resolved = self.resolve(name)
        try:
            return self._table[resolved]
        except KeyError:
            known = ", ".join(sorted([*self._table, *self._aliases])) or "(none)"
            raise UnknownNameError(
                f"unknown {self.kind} {resolved!r}; known {self.kind}s: {known}"
            ) from None

    def names(self) -> list[str]:
        """Every registered name, sorted (aliases are not parts: see :meth:`aliases`)."""
        self._load()
        return sorted(self._table)

    def aliases(self) -> list[str]:
        """Every alias, sorted."""
        self._load()
        return sorted(self._aliases)

    def __contains__(self, name: object) -> bool:
        self._load()
        return name in self._table or name in self._aliases

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def _load(self) -> None:
        """Import the built-in modules and the entry points once, on first use."""
        if self._loaded:
            return
        self._loaded = True
        for module in self._builtin_modules:
            # Built-in modules arrive one issue at a time; one not in this install is skipped,
            # but an existing module that fails to import is a real error and propagates.
            if _module_exists(module):
                importlib.import_module(module)
        for entry_point in _entry_points(self.group):
            self._load_entry_point(entry_point)

    def _load_entry_point(self, entry_point: metadata.EntryPoint) -> None:
        try:
            obj = entry_point.load()
        except Exception as error:  # a broken plug-in must not break moomins itself
            log.warning("skipping %s %r from entry point %s: %s", self.kind, entry_point.name,
                        entry_point.value, error)
            return
        # An entry point naming a module registers through its decorators; one naming an
        # object (class or function) is registered under the entry point's name.
        if entry_point.name not in self._table and not _is_module(obj):
            self.add(entry_point.name, obj)


def _entry_points(group: str) -> list[metadata.EntryPoint]:
    return list(metadata.entry_points(group=group))


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:  # a parent package is absent
        return False


def _is_module(obj: Any) -> bool:
    return type(obj).__name__ == "module"


def _describe(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


RASTERIZERS = Registry(
    "rasterizer",
    "moomins.rasterizers",
    ("moomins.rasterizers.torch", "moomins.rasterizers.cpu", "moomins.rasterizers.gsplat_backend",
     "moomins.rasterizers.auto"),
)
SEGMENTERS = Registry("segmenter", "moomins.segmenters", ("moomins.init.segmentation.segmenters",))
# Scene initialisers give the starting poses and geometry (gt_noise, sfm, sfm_plain); surfel
# initialisers turn a geometry (a sphere, a coloured point cloud) into canonical surfels.
INITIALISERS = Registry(
    "initialiser",
    "moomins.initialisers",
    ("moomins.init.priors.gt_noise", "moomins.init.sfm.initialiser", "moomins.init.sfm.colmap_baseline"),
)
SURFEL_INITIALISERS = Registry(
    "surfel initialiser", "moomins.surfel_initialisers", ("moomins.models.initialisers",)
)
SCENE_READERS = Registry("scene reader", "moomins.scene_readers", ("moomins.datamodules.readers",))

REGISTRIES: dict[str, Registry] = {
    "rasterizer": RASTERIZERS,
    "segmenter": SEGMENTERS,
    "initialiser": INITIALISERS,
    "surfel_initialiser": SURFEL_INITIALISERS,
    "scene_reader": SCENE_READERS,
}
