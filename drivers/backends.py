"""Backends by name: one registry, so no if/elif chain on backend names anywhere else.

A backend is a factory `(settings: BenchSettings, seed: int, argument: str | None) ->
GenericBench`. The names the device layer provides are listed here as import paths and
loaded on first use; packages above it (replay) register theirs with `register_backend`.
A spec is `NAME` or `NAME:ARGUMENT` (for example `replay:run.mcap`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable

from .bench import GenericBench, PushConfig
from .errors import BackendError
from .geometry import GeometryConfig
from .locator import LocatorConfig
from .pi.config import HilConfig
from .real_config import RealConfig
from .sim.config import SimConfig


@dataclass(frozen=True)
class BenchSettings:
    """Everything a backend may need to build a bench; each backend reads its part."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    push: PushConfig = field(default_factory=PushConfig)
    locator: LocatorConfig = field(default_factory=LocatorConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    hil: HilConfig = field(default_factory=HilConfig)
    real: RealConfig = field(default_factory=RealConfig)


BackendFactory = Callable[[BenchSettings, int, "str | None"], GenericBench]
#: Raises BackendError for an argument its backend does not take, without opening anything.
ArgumentCheck = Callable[["str | None"], object]

_BUILTIN: dict[str, tuple[str, str]] = {
    "sim": ("drivers.sim.backend:build_sim_bench", "pymunk simulation with a rendered camera"),
    "hil": ("drivers.pi.hil:build_hil_bench",
            "the PI GCS driver over pseudo-terminals to the PI emulator, whose axes move the "
            "simulated world (hil:daisy for a daisy chain)"),
    "real": ("drivers.real:build_real_bench",
             "PI stages on serial ports and an OpenCV camera, from the [real] table "
             "(real:FILE to use another calibration file)"),
}
#: The built-in backends' argument checks (`check_spec`), as "module:function".
_BUILTIN_CHECKS = {"sim": "drivers.sim.backend:check_sim_argument",
                   "hil": "drivers.pi.hil:check_hil_argument"}
_REGISTERED: dict[str, tuple[BackendFactory, str]] = {}
_REGISTERED_CHECKS: dict[str, ArgumentCheck] = {}


def register_backend(name: str, factory: BackendFactory, description: str,
                     check_argument: ArgumentCheck | None = None) -> None:
    """Make `name` available to `open_bench`; a later registration replaces an earlier one.
    `check_argument`, if given, is what `check_spec` asks of the spec's argument."""
    _REGISTERED[name] = (factory, description)
    _REGISTERED_CHECKS.pop(name, None)
    if check_argument is not None:
        _REGISTERED_CHECKS[name] = check_argument


def backend_names() -> dict[str, str]:
    """Name -> one-line description of every backend known so far."""
    names = {name: desc for name, (_, desc) in _BUILTIN.items()}
    names.update({name: desc for name, (_, desc) in _REGISTERED.items()})
    return names


def parse_spec(spec: str) -> tuple[str, str | None]:
    name, sep, argument = spec.partition(":")
    return name.strip(), (argument if sep else None)


def _factory(name: str) -> BackendFactory:
    if name in _REGISTERED:
        return _REGISTERED[name][0]
    if name in _BUILTIN:
        module, _, attr = _BUILTIN[name][0].partition(":")
        return getattr(importlib.import_module(module), attr)
    known = ", ".join(sorted(backend_names()))
    raise BackendError(f"unknown backend {name!r}; known backends: {known}")


def check_spec(spec: str) -> None:
    """BackendError for an unknown backend or an argument its backend does not take, checked
    without opening anything (the files a spec names are looked for when the bench opens)."""
    name, argument = parse_spec(spec)
    _factory(name)  # an unknown name
    if name in _REGISTERED:
        check = _REGISTERED_CHECKS.get(name)
    elif name in _BUILTIN_CHECKS:
        module, _, attr = _BUILTIN_CHECKS[name].partition(":")
        check = getattr(importlib.import_module(module), attr)
    else:
        check = None
    if check is not None:
        check(argument)


def open_bench(spec: str, settings: BenchSettings | None = None, seed: int = 0) -> GenericBench:
    """Build the bench named by `spec` (`sim`, `hil`, `real`, `replay:PATH`, ...)."""
    name, argument = parse_spec(spec)
    return _factory(name)(settings or BenchSettings(), int(seed), argument)
