"""Learners from other packages: the entry-point group `microbench.learners`.

A package that provides a learner declares in its pyproject.toml

    [project.entry-points."microbench.learners"]
    mine = "mylab.learner:MyLearner"

and, once installed (`pip install -e .`), `mine` is a learner name everywhere a built-in one is
(`learn --learner`, `[learner] name`, checkpoints and recordings). The object is a subclass of
`learners.base.Learner`, not abstract, whose class attribute `name` is the entry point's name
(checkpoints and recordings store a learner by that name): `problem` says what is wrong with
any other.

This package imports nothing of ours, so it does not read entry points itself: `microbench`,
when imported, gives it its loader (`set_loader`: `drivers.plugins.EntryPointGroup` of `GROUP`
with `problem`, read lazily, each plugin imported once). Until then no plugin is seen: `find`
is None and `all_plugins` empty, and only the built-in learners are known.

A plugin's class that fails as it is built or saves or loads its state (`failure_named`, used
by `registry` and `base.Learner`) raises `LearnerPluginError` naming its entry point and
distribution, in the words `drivers.plugins.Plugin.failure` gives a backend's failure too; its
constructor's own ValueError is a `LearnerConfigError` of its words after the entry point
(`refusal`, as `Plugin.refusal` for a backend's).
"""

from __future__ import annotations

import contextlib
import inspect
from typing import Any, Iterator

from .errors import LearnerConfigError, LearnerPluginError

GROUP = "microbench.learners"

_loader = None  # the EntryPointGroup microbench gives (set_loader)


def set_loader(loader) -> None:
    """Read the plugins with `loader` (an object with `find(name)`, `all()` and
    `warn_once(key, message)`, as `drivers.plugins.EntryPointGroup`, whose plugins have
    `where()`, `failure(doing, exc)` and `refusal(exc)`, as `drivers.plugins.Plugin`)."""
    global _loader
    _loader = loader


def has_loader() -> bool:
    """Whether `microbench` has given the loader (`set_loader`): plugins can be seen."""
    return _loader is not None


def find(name: str):
    """The plugin declared as `name` (with `obj` the learner's class, or `error`), or None
    when none is (or no loader was given)."""
    return None if _loader is None else _loader.find(name)


def all_plugins() -> dict:
    """Every plugin of the group, by name (empty when no loader was given)."""
    return {} if _loader is None else _loader.all()


def warn_once(key: str, message: str) -> None:
    """The loader's warning, once per `key` (nothing without a loader: it lists nothing)."""
    if _loader is not None:
        _loader.warn_once(key, message)


def plugin_of(cls: type):
    """The usable plugin whose learner class is `cls` or a base of it; None for a class of this
    package (no plugin is read) or of no plugin."""
    if cls.__module__.split(".")[0] == __name__.split(".")[0]:
        return None
    plugin = find(getattr(cls, "name", ""))
    if plugin is None or plugin.obj is None or not issubclass(cls, plugin.obj):
        return None
    return plugin


def who(cls: type) -> str:
    """How errors name a learner of class `cls`: its plugin's entry point and distribution
    (`where()`) for a plugin's class, else its name."""
    plugin = plugin_of(cls)
    return cls.name if plugin is None else plugin.where()


@contextlib.contextmanager
def failure_named(cls: type, doing: str,
                  passes: tuple[type[BaseException], ...] = ()) -> Iterator[None]:
    """Run the body, code of the learner class `cls` `doing` something ("saving its state").
    When `cls` is a plugin's (`plugin_of`), an exception other than `passes` is a
    `LearnerPluginError` naming its entry point, distribution and what to do
    (`Plugin.failure`), not a traceback from inside the plugin; else it passes as it is."""
    try:
        yield
    except passes:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure of another package's code
        plugin = plugin_of(cls)
        if plugin is None:
            raise
        raise LearnerPluginError(plugin.failure(doing, exc), learner=plugin.name,
                                 parameter="name", value=plugin.name,
                                 allowed="a learner whose plugin can be used") from exc


def refusal(cls: type, exc: ValueError) -> ValueError:
    """The error for a plugin class `cls`'s own ValueError `exc` (its refusal of a value): a
    `LearnerConfigError` of its words after the entry point (`Plugin.refusal`); `exc` itself
    when `cls` is no plugin's."""
    plugin = plugin_of(cls)
    if plugin is None:
        return exc
    return LearnerConfigError(plugin.refusal(exc), learner=plugin.name)


def problem(name: str, obj: Any) -> str | None:
    """What makes `obj`, imported for the entry point `name`, no learner plugin (module doc),
    as the rest of a sentence that begins with the plugin's entry point; None when it is one."""
    from .base import Learner  # imported here: `base` names its plugins' errors with this module
    if not (isinstance(obj, type) and issubclass(obj, Learner)):
        return (f"is {type(obj).__name__} {obj!r}, not a subclass of learners.base.Learner; "
                "point the entry point at the learner's class")
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(obj.__abstractmethods__))
        return f"names {obj.__name__}, which is abstract: it lacks {missing}; implement them"
    if obj.name != name:
        return (f"names {obj.__name__}, whose name is {obj.name!r}, but checkpoints and "
                f"recordings store a learner by its name; set name = {name!r} in the class, or "
                "give the entry point the class's name")
    return None
