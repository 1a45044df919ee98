"""Learners from other packages: the entry-point group `microbench.learners`.

A package that provides a learner declares in its pyproject.toml

    [project.entry-points."microbench.learners"]
    mine = "mylab.learner:MyLearner"

and, once installed (`pip install -e .`), `mine` is a learner name everywhere a built-in one is
(`learn --learner`, `[learner] name`, checkpoints and recordings). The object is a subclass of
`learners.base.Learner`, not abstract, whose class attribute `name` is the entry point's name
(checkpoints and recordings store a learner by that name).

The group is read when a name is not a built-in one, or when every learner is listed, and each
entry point is imported at most once per process (`clear_cache` forgets them: for tests, and
for a package installed since). A plugin that cannot be used (it fails to import, its object is
not such a class, two distributions declare its name) is a `LearnerPlugin` with an `error` that
names the entry point, its distribution, its value and what to do; naming it is an error, and
listings leave it out with that warning.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass
from importlib import metadata

from .base import Learner

log = logging.getLogger(__name__)

GROUP = "microbench.learners"


@dataclass(frozen=True)
class LearnerPlugin:
    """One entry point of the group: `cls` when usable, else `error`."""

    name: str
    value: str  # "module:attr", as the entry point declares it
    distribution: str  # "name version" of the package that declares it
    cls: type[Learner] | None = None
    error: str | None = None


_discovered: dict[str, list[metadata.EntryPoint]] | None = None
_loaded: dict[str, LearnerPlugin] = {}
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


def find(name: str) -> LearnerPlugin | None:
    """The plugin declared as `name` (imported on first use), or None when none is."""
    if name not in _loaded:
        eps = _entry_points().get(name)
        if not eps:
            return None
        _loaded[name] = _load(name, eps)
    return _loaded[name]


def all_plugins() -> dict[str, LearnerPlugin]:
    """Every plugin of the group, by name (each imported on first use)."""
    return {name: find(name) for name in plugin_names()}


def warn_once(key: str, message: str) -> None:
    """Log `message` as a warning, once per `key` until `clear_cache`."""
    if key not in _warned:
        _warned.add(key)
        log.warning("%s", message)


def _load(name: str, eps: list[metadata.EntryPoint]) -> LearnerPlugin:
    ep = eps[0]
    dist = distribution_text(ep)
    where = (f"learner plugin {name!r} (entry point '{name} = {ep.value}' of {dist}, "
             f"group {GROUP})")
    broken = lambda error: LearnerPlugin(name, ep.value, dist, error=error)  # noqa: E731
    if len({(distribution_text(e), e.value) for e in eps}) > 1:
        declared = "; ".join(f"{distribution_text(e)} ({e.value})" for e in eps)
        return broken(f"learner plugin {name!r} is declared by several distributions: "
                      f"{declared}; uninstall all but one of them")
    try:
        obj = ep.load()
    except Exception as exc:  # noqa: BLE001 - any failure of a plugin's import is reported
        return broken(f"{where} cannot be imported: {type(exc).__name__}: {exc}; fix the "
                      f"package or uninstall it (pip uninstall {dist.split(' ')[0]})")
    if not (isinstance(obj, type) and issubclass(obj, Learner)):
        return broken(f"{where} is {type(obj).__name__} {obj!r}, not a subclass of "
                      "learners.base.Learner; point the entry point at the learner's class")
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(obj.__abstractmethods__))
        return broken(f"{where}: {obj.__name__} is abstract, it lacks {missing}; implement them")
    if obj.name != name:
        return broken(f"{where}: {obj.__name__}.name is {obj.name!r}, but checkpoints and "
                      f"recordings store a learner by its name; set name = {name!r} in the "
                      "class, or give the entry point the class's name")
    return LearnerPlugin(name, ep.value, dist, cls=obj)
