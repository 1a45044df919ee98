"""The bench settings a recording was made with, rebuilt from its configuration TOML.

`microbench.config` reads the full configuration, but replay sits below microbench: this
module reads only the device tables ([geometry], [push], [locator], [sim], [hil]) into the
device layer's dataclasses, and the few [session] and [learner] keys a replay needs. A bad
table raises `RecordingError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from drivers.backends import BenchSettings
from drivers.bench import PushConfig
from drivers.geometry import BenchGeometry, GeometryConfig
from drivers.locator import LocatorConfig
from drivers.pi.config import HilConfig
from drivers.sim.config import SimConfig

from .errors import RecordingError

_TABLES = {"geometry": GeometryConfig, "push": PushConfig, "locator": LocatorConfig,
           "sim": SimConfig, "hil": HilConfig}


def parse_config_toml(text: str, path: str | Path | None = None) -> dict:
    """The recording's configuration as a dict; RecordingError if it is missing or not TOML
    (for a file `path` cut before its configuration, naming the cut)."""
    if not text.strip():
        raise _no_configuration(path)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RecordingError(f"its configuration is not valid TOML ({exc}); the file's "
                             "metadata is damaged", path=path) from None


def _no_configuration(path: str | Path | None) -> RecordingError:
    """The error of a recording without configuration: a file cut within its head (the
    session stopped as it started) names the cut; otherwise its writer wrote none."""
    from .reader import head_cut

    cut = None if path is None or not Path(path).is_file() else head_cut(path)
    if cut is not None:
        offset, reason = cut
        return RecordingError(
            f"the file ends before its configuration metadata ({reason}): the session stopped "
            "as it started and recorded no step, nothing to replay; delete it or check the path",
            path=path, offset=offset)
    return RecordingError(
        "the recording holds no configuration (its microbench.config metadata is empty or "
        "missing): it cannot be replayed on its own bench; check the path, a recording of "
        "`microbench learn --record` holds one", path=path)


def bench_settings_from_config(data: dict, path: str | Path | None = None) -> BenchSettings:
    """BenchSettings of a parsed configuration (absent tables and keys keep their defaults)."""
    kwargs = {}
    for name, cls in _TABLES.items():
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise RecordingError(f"configuration key {name!r} is not a table", path=path)
        known = {f.name for f in dataclasses.fields(cls)}
        values = {}
        for key, value in table.items():
            if key not in known:
                raise RecordingError(
                    f"configuration key '{name}.{key}' is unknown to this version of the "
                    "device layer; replay the file with the microbench release that wrote it",
                    path=path)
            values[key] = tuple(value) if isinstance(value, list) else value
        try:
            kwargs[name] = cls(**values)
        except (ValueError, TypeError) as exc:
            raise RecordingError(f"configuration table [{name}] is not valid here ({exc})",
                                 path=path) from None
    return BenchSettings(**kwargs)


def bench_settings_from_toml(text: str, path: str | Path | None = None) -> BenchSettings:
    return bench_settings_from_config(parse_config_toml(text, path), path)


def recording_geometry(recording) -> BenchGeometry:
    """The geometry the recorded bench pushed with, by which its states are numbered: the
    recorded one (a real bench's calibration), or, for a recording made before the geometry
    was recorded, the configuration's design. RecordingError for a malformed one."""
    recorded = recording.geometry_dict
    if recorded is None:
        settings = bench_settings_from_toml(recording.config_toml, recording.paths[0])
        return BenchGeometry.from_design(settings.geometry)
    try:
        return BenchGeometry.from_dict(recorded)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise RecordingError(f"its recorded geometry is not one ({type(exc).__name__}: {exc})",
                             path=recording.paths[0]) from None


PUSH_LENGTH_KEYS = ("short_push_mm", "long_push_mm")


def push_lengths(recording) -> dict[str, float]:
    """{key: mm} of the recorded [push] lengths: what the six actions were on its bench."""
    push = bench_settings_from_toml(recording.config_toml, recording.paths[0]).push
    return {key: getattr(push, key) for key in PUSH_LENGTH_KEYS}


def check_same_push_lengths(recording, first, what: str) -> None:
    """RecordingError naming `recording` if its push lengths are not those of `first`."""
    mine, theirs = push_lengths(recording), push_lengths(first)
    diff = [f"push.{k} {mine[k]!r} here, {theirs[k]!r} there" for k in mine
            if mine[k] != theirs[k]]
    if diff:
        raise RecordingError(
            f"its push lengths differ from those of {first.paths[0]} ({'; '.join(diff)}): "
            f"{what}, and an action of one is not the same push in the other; give only "
            "recordings made with the same [push] lengths", path=recording.paths[0])
