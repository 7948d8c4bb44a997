"""Typed plugin registries.

Every swappable part of trellis2 (sparse-conv backends, rasterizers, datamodules, systems, models,
callbacks, metrics) is looked up by name in one of the registries below. Built-in plugins register
themselves with ``@REGISTRY.register("name")`` when their module is imported; the registry imports the
built-in modules lazily on the first lookup, so lower layers never need to import upper ones.

Third-party packages add plugins through the entry-point group ``trellis2.plugins``: each entry point
names a module (or a callable) that is imported (or called) once; importing it runs its ``register``
decorators. Example ``pyproject.toml`` of a plugin package::

    [project.entry-points."trellis2.plugins"]
    my_backend = "my_package.trellis2_plugin"
"""

from __future__ import annotations

import importlib
import logging
import threading
from importlib import metadata
from typing import Callable, Generic, Iterator, TypeVar

__all__ = [
    "Registry",
    "UnknownPluginError",
    "ENTRY_POINT_GROUP",
    "load_entry_point_plugins",
    "all_registries",
    "get_registry",
]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "trellis2.plugins"

T = TypeVar("T")

_REGISTRIES: dict[str, "Registry"] = {}
_entry_points_loaded = False
_entry_points_lock = threading.Lock()


class UnknownPluginError(KeyError):
    """Raised when a name is not registered; the message lists the known names."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class Registry(Generic[T]):
    """A named table of plugins of one kind.

    ``builtin_modules`` are imported on first lookup so that their ``register`` decorators run.
    """

    def __init__(self, kind: str, builtin_modules: tuple[str, ...] = ()):
        if kind in _REGISTRIES:
            raise ValueError(f"a registry of kind {kind!r} already exists")
        self.kind = kind
        self._builtin_modules = builtin_modules
        self._builtins_loaded = False
        self._unavailable: dict[str, str] = {}  # built-in module -> the optional dependency it lacks
        self._items: dict[str, T] = {}
        _REGISTRIES[kind] = self

    def register(self, name: str, *, override: bool = False) -> Callable[[T], T]:
        """Decorator: ``@REGISTRY.register("name")`` on a class or function."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.kind}: plugin name must be a non-empty string, got {name!r}")

        def decorator(obj: T) -> T:
            existing = self._items.get(name)
            if existing is not None and existing is not obj and not override:
                raise ValueError(
                    f"{self.kind}: name {name!r} is already registered to {existing!r}; "
                    "pass override=True to replace it"
                )
            self._items[name] = obj
            return obj

        return decorator

    def add(self, name: str, obj: T, *, override: bool = False) -> T:
        """Non-decorator form of :meth:`register`."""
        return self.register(name, override=override)(obj)

    def _load(self) -> None:
        if not self._builtins_loaded:
            self._builtins_loaded = True
            for module in self._builtin_modules:
                try:
                    importlib.import_module(module)
                except ModuleNotFoundError as exc:
                    missing = exc.name or ""
                    if missing == module or module.startswith(missing + "."):
                        continue  # this built-in module is not part of this installation
                    if missing.split(".")[0] == "trellis2":
                        raise  # our own code is broken: show the real error, not "unknown name"
                    # an optional third-party dependency of one plugin must not hide the others
                    self._unavailable[module] = missing
                    log.info("%s: built-in module %s needs the optional package %r (not installed)",
                             self.kind, module, missing)
        load_entry_point_plugins()

    def get(self, name: str) -> T:
        """Return the plugin registered as ``name`` or raise :class:`UnknownPluginError`."""
        if name not in self._items:
            self._load()
        try:
            return self._items[name]
        except KeyError:
            known = ", ".join(sorted(self._items)) or "(none)"
            missing = "".join(
                f"; {module} was not loaded: it needs the optional package {package!r} (pip install {package.split('.')[0]})"
                for module, package in sorted(self._unavailable.items())
            )
            raise UnknownPluginError(
                f"unknown {self.kind} {name!r}; known {self.kind} names: {known}{missing}"
            ) from None

    def names(self) -> list[str]:
        self._load()
        return sorted(self._items)

    def __contains__(self, name: object) -> bool:
        if name not in self._items:
            self._load()
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {sorted(self._items)})"


def load_entry_point_plugins(force: bool = False) -> list[str]:
    """Import every plugin advertised in the ``trellis2.plugins`` entry-point group (once).

    Returns the names of the entry points loaded by this call. A plugin that fails to load is logged
    and skipped, so one broken third-party package cannot break training.
    """
    global _entry_points_loaded
    with _entry_points_lock:
        if _entry_points_loaded and not force:
            return []
        _entry_points_loaded = True
        loaded = []
        for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
            try:
                obj = ep.load()
                if callable(obj) and not isinstance(obj, type):
                    obj()
                loaded.append(ep.name)
            except Exception as exc:  # noqa: BLE001 - a plugin's failure is reported, not fatal
                log.warning("trellis2 plugin %r (%s) failed to load: %s", ep.name, ep.value, exc)
        return loaded


def get_registry(kind: str) -> Registry:
    try:
        return _REGISTRIES[kind]
    except KeyError:
        raise UnknownPluginError(
            f"unknown registry kind {kind!r}; known kinds: {', '.join(sorted(_REGISTRIES))}"
        ) from None


def all_registries() -> dict[str, Registry]:
    return dict(_REGISTRIES)


# --- The registries. Built-in modules listed here are imported lazily on first lookup. ---------------
SPARSE_CONV_BACKENDS: Registry = Registry("sparse_conv_backend", ("trellis2.sparse.backends",))
RASTERIZERS: Registry = Registry("rasterizer", ("trellis2.render.rasterize",))
MODELS: Registry = Registry("model", ("trellis2.models.scvae", "trellis2.models.ss_vae", "trellis2.models.dit",
                                      "trellis2.recipes.toy_mlp"))
DATAMODULES: Registry = Registry("datamodule", ("trellis2.data.datamodules", "trellis2.data.latents",
                                                 "trellis2.data.occupancy", "trellis2.data.occupancy_views",
                                                 "trellis2.recipes.synthetic_vectors"))
SYSTEMS: Registry = Registry("system", ("trellis2.systems", "trellis2.recipes.toy_regression"))
CALLBACKS: Registry = Registry("callback", ("trellis2.callbacks",))
METRICS: Registry = Registry("metric", ("trellis2.metrics",))
OPTIMIZERS: Registry = Registry("optimizer", ("trellis2.systems.optim",))
LR_SCHEDULERS: Registry = Registry("lr_scheduler", ("trellis2.systems.optim",))
ATTENTION_BACKENDS: Registry = Registry("attention_backend", ("trellis2.models.attention",))
OFFICIAL_MODELS: Registry = Registry("official_model", ("trellis2.models.scvae", "trellis2.models.ss_vae",
                                                         "trellis2.models.dit"))
IMAGE_CONDITIONERS: Registry = Registry("image_conditioner", ("trellis2.models.conditioners",))
TIMESTEP_SAMPLERS: Registry = Registry("timestep_sampler", ("trellis2.flow",))
FLOW_SAMPLERS: Registry = Registry("flow_sampler", ("trellis2.flow",))
BACKGROUND_REMOVERS: Registry = Registry("background_remover", ("trellis2.pipelines",))
