"""Backends from other packages: the entry-point group `microbench.backends`.

A package that provides a bench (another camera, other stages) declares in its pyproject.toml

    [project.entry-points."microbench.backends"]
    mycam = "mylab.bench:build_mycam_bench"

and, once installed (`pip install -e .`), `mycam` and `mycam:ARGUMENT` are backend specs
everywhere a built-in one is (`learn --backend`, `backend =` in the configuration). The object
is a factory `(settings: BenchSettings, seed: int, argument: str | None) -> GenericBench`, as
the built-ins (`drivers.sim.backend.build_sim_bench`); the first paragraph of its docstring is
its description in listings. It may carry an attribute `check_argument`, a callable that raises
`BackendError` for an argument the backend does not take, without opening anything
(`check_spec` calls it when the configuration is checked).

The group is read when a name is not a built-in one, or when every backend is listed, and each
entry point is imported at most once per process (`clear_cache` forgets them: for tests, and
for a package installed since). A plugin that cannot be used (it fails to import, its object
is not callable, two distributions declare its name) is a `BackendPlugin` with an `error` that
names the entry point, its distribution, its value and what to do; naming it is an error, and
listings leave it out with that warning.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable

log = logging.getLogger(__name__)

GROUP = "microbench.backends"


@dataclass(frozen=True)
class BackendPlugin:
    """One entry point of the group: `factory` (and its `check`) when usable, else `error`."""

    name: str
    value: str  # "module:attr", as the entry point declares it
    distribution: str  # "name version" of the package that declares it
    factory: Callable[..., Any] | None = None
    check: Callable[[str | None], object] | None = None
    description: str = ""
    error: str | None = None


_discovered: dict[str, list[metadata.EntryPoint]] | None = None
_loaded: dict[str, BackendPlugin] = {}
_warned: set[str] = set()


def clear_cache() -> None:
    """Forget the entry points read and the plugins imported (they are read again next time)."""
    global _discovered
    _discovered = None
    _loaded.clear()
    _warned.clear()


def distribution_text(entry_point: metadata.EntryPoint) -> str:
    """`name version` of the distribution that declares `entry_point`."""
    dist = getattr(entry_point, "dist", None)
    if dist is None:
        return "an unknown distribution"
    return f"{dist.metadata['Name'] or dist.name} {dist.version}"


def _entry_points() -> dict[str, list[metadata.EntryPoint]]:
    """The group's entry points by name, read once."""
    global _discovered
    if _discovered is None:
        found: dict[str, list[metadata.EntryPoint]] = {}
        for ep in metadata.entry_points(group=GROUP):
            found.setdefault(ep.name, []).append(ep)
        _discovered = found
    return _discovered


def plugin_names() -> list[str]:
    """The names the group declares (nothing is imported), sorted."""
    return sorted(_entry_points())


def find(name: str) -> BackendPlugin | None:
    """The plugin declared as `name` (imported on first use), or None when none is."""
    if name not in _loaded:
        eps = _entry_points().get(name)
        if not eps:
            return None
        _loaded[name] = _load(name, eps)
    return _loaded[name]


def all_plugins() -> dict[str, BackendPlugin]:
    """Every plugin of the group, by name (each imported on first use)."""
    return {name: find(name) for name in plugin_names()}


def warn_once(key: str, message: str) -> None:
    """Log `message` as a warning, once per `key` until `clear_cache`."""
    if key not in _warned:
        _warned.add(key)
        log.warning("%s", message)


def _load(name: str, eps: list[metadata.EntryPoint]) -> BackendPlugin:
    ep = eps[0]
    dist = distribution_text(ep)
    where = (f"backend plugin {name!r} (entry point '{name} = {ep.value}' of {dist}, "
             f"group {GROUP})")
    broken = lambda error: BackendPlugin(name, ep.value, dist, error=error)  # noqa: E731
    if len({(distribution_text(e), e.value) for e in eps}) > 1:
        declared = "; ".join(f"{distribution_text(e)} ({e.value})" for e in eps)
        return broken(f"backend plugin {name!r} is declared by several distributions: "
                      f"{declared}; uninstall all but one of them")
    try:
        obj = ep.load()
    except Exception as exc:  # noqa: BLE001 - any failure of a plugin's import is reported
        return broken(f"{where} cannot be imported: {type(exc).__name__}: {exc}; fix the "
                      f"package or uninstall it (pip uninstall {dist.split(' ')[0]})")
    if not callable(obj):
        return broken(f"{where} is {type(obj).__name__} {obj!r}, not a factory; point the entry "
                      "point at a function (settings, seed, argument) -> GenericBench")
    check = getattr(obj, "check_argument", None)
    if check is not None and not callable(check):
        return broken(f"{where}: its check_argument is {type(check).__name__}, not callable; "
                      "make it a function (argument) -> None that raises BackendError, or "
                      "remove it")
    doc = inspect.getdoc(obj) or ""
    description = " ".join(doc.split("\n\n")[0].split()) or f"from {ep.value}"
    return BackendPlugin(name, ep.value, dist, factory=obj, check=check,
                         description=description)
