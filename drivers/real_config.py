"""Settings of the `real` backend: the `[real]` table of the configuration.

    [real]
    reference_on_start = true
    calibration = "calibration.json"

    [[real.ports]]                   # one per serial port
    port = "/dev/ttyUSB0"
    daisy_chain = true

    [[real.pushers]]                 # exactly three, pusher 0, 1, 2 in order
    port = "/dev/ttyUSB0"
    address = 1                      # daisy-chain address (0: a controller on its own)
    axis = "1"
    low_mm = 0.0
    high_mm = 6.0

    [real.camera]
    source = "0"
    timeout_s = 1.0

Nested tables are validated here (the loader maps only a table's top-level keys): an
unknown key, a value of the wrong kind or out of range raises `SettingError` naming the full
key, e.g. `real.pushers[1].address`. The nested dataclasses print themselves as TOML inline
tables, so `config_to_toml` (which the recordings and checkpoints keep) round-trips them.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any

from .settings import SettingError, allowed_text, check_ranges, setting, toml_value
from .types import N_PUSHERS


def _toml_inline(obj: Any) -> str:
    return "{ " + ", ".join(f"{f.name} = {toml_value(getattr(obj, f.name))}"
                            for f in dataclasses.fields(obj)) + " }"


def _build(cls: type, raw: Any, key: str) -> Any:
    """An instance of `cls` from a TOML table (dict) or an instance, keys named `key.field`."""
    if isinstance(raw, cls):
        return raw
    if not isinstance(raw, dict):
        raise SettingError(key, raw, f"a table of {', '.join(f.name for f in dataclasses.fields(cls))}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, v in raw.items():
        f = known.get(name)
        if f is None:
            raise SettingError(f"{key}.{name}", v, "one of the keys " + ", ".join(known))
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        bad = SettingError(f"{key}.{name}", v, allowed_text(f))
        if kind == "bool" and not isinstance(v, bool):
            raise bad
        if kind == "int" and (isinstance(v, bool) or not isinstance(v, int)):
            raise bad
        if kind == "float":
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise bad
            v = float(v)
        if kind == "str" and not isinstance(v, str):
            raise bad
        if kind.startswith("tuple"):
            if not isinstance(v, (list, tuple)) or any(isinstance(x, bool) or not isinstance(x, int) for x in v):
                raise bad
            v = tuple(v)
        kwargs[name] = v
    try:
        return cls(**kwargs)
    except SettingError as exc:
        raise SettingError(f"{key}.{exc.key}", exc.value, exc.allowed) from None
    except TypeError as exc:  # a required key is missing
        raise SettingError(key, raw, f"a table with the keys {', '.join(known)} ({exc})") from None


@dataclass(frozen=True)
class PortConfig:
    """One serial port with one PI controller, or a daisy chain of them."""

    port: str = setting("", doc="serial device (/dev/ttyUSB0, or an emulator's pty)")
    baud: int = setting(115200, 300, 1_000_000, "baud rate (the controllers' DIP switches / BDR)")
    daisy_chain: bool = setting(False, doc="several controllers on this port, addressed 1..16")
    timeout_s: float = setting(1.0, 0.01, 60.0, "longest wait for one answer")

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.port:
            raise SettingError("port", self.port, "a serial device path")

    def __repr__(self) -> str:
        return _toml_inline(self)


@dataclass(frozen=True)
class PusherConfig:
    """The stage that drives one pusher. Positions in the controller's mm; the bench's
    stage coordinate is `(controller - zero_mm)`, negated when `reversed`, so that 0 is the
    retracted position and positive travel moves the tip into the barrier."""

    port: str = setting("", doc="the serial port of its controller (one of real.ports)")
    address: int = setting(0, 0, 16, "daisy-chain address of its controller; 0: alone on the port")
    axis: str = setting("1", doc="axis identifier on the controller (SAI?)")
    low_mm: float = setting(0.0, -1000.0, 1000.0, "soft limit, low end (controller mm)")
    high_mm: float = setting(6.0, -1000.0, 1000.0, "soft limit, high end (controller mm)")
    zero_mm: float = setting(0.0, -1000.0, 1000.0, "controller position the bench calls 0 mm")
    reversed: bool = setting(False, doc="positive controller travel retracts the tip")
    reference_mode: str = setting(
        "FRF", doc="how to reference: FRF drives to the reference switch wherever it lies (often "
                   "mid-travel, inside the barrier); FNL/FPL to the negative/positive limit switch - "
                   "use the retract side's (FNL, or FPL when reversed)",
        choices=("FRF", "FNL", "FPL"))

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.port:
            raise SettingError("port", self.port, "the serial port of this pusher's controller")
        if not self.axis:
            raise SettingError("axis", self.axis, "an axis identifier such as \"1\"")
        if not self.low_mm < self.high_mm:
            raise SettingError("high_mm", self.high_mm, f"more than low_mm ({self.low_mm:g})")
        if not self.low_mm <= self.zero_mm <= self.high_mm:
            raise SettingError("zero_mm", self.zero_mm,
                               f"within [low_mm, high_mm] = [{self.low_mm:g}, {self.high_mm:g}]")

    def __repr__(self) -> str:
        return _toml_inline(self)


#: What a real camera's part cut by the frame's edge needs (`drivers.locator.PartLocator`).
EDGE_ADVICE = "move it into the field of view, or move or widen real.camera.roi"


@dataclass(frozen=True)
class CameraConfig:
    """The OpenCV camera (see drivers.opencv_camera)."""

    source: str = setting("0", doc="device index, video file, frames/%04d.png, image folder or URL "
                                   "(a relative path is taken beside the configuration file)")
    mode: str = setting("auto", doc="frame delivery", choices=("auto", "every", "latest"))
    width_px: int = setting(0, 0, 16384, "resolution asked of the source; 0 keeps its own")
    height_px: int = setting(0, 0, 16384, "resolution asked of the source; 0 keeps its own")
    exposure: float = setting(0.0, -1e6, 1e6, "driver exposure value (V4L2: 100 us units); 0 keeps the source's")
    gain: float = setting(-1.0, -1.0, 1e6, "driver gain value; -1 keeps the source's")
    fps: float = setting(0.0, 0.0, 10_000.0, "frame rate asked of the source; 0 keeps its own")
    roi: tuple[int, ...] = setting((), 0, 16384, "region of interest [x, y, width, height] in source px; [] for all")
    timeout_s: float = setting(1.0, 0.01, 600.0, "longest a grab waits for a frame (then DeviceTimeout)")
    open_timeout_s: float = setting(5.0, 0.01, 600.0, "longest the first frame may take on opening")
    bit_depth: int = setting(16, 9, 16, "significant bits of a 16-bit source's pixels (10, 12, "
                                        "14 for data in the low bits); 8-bit sources ignore it")

    def __post_init__(self) -> None:
        check_ranges(self)
        if len(self.roi) not in (0, 4):
            raise SettingError("roi", list(self.roi), "[] or [x, y, width, height]")
        if self.roi and (self.roi[2] < 1 or self.roi[3] < 1):
            raise SettingError("roi", list(self.roi), "a width and height of at least 1 px")

    def __repr__(self) -> str:
        return _toml_inline(self)

    def camera_kwargs(self) -> dict:
        """Keyword arguments of `OpenCVCamera` (its source apart)."""
        return dict(width_px=self.width_px or None, height_px=self.height_px or None,
                    exposure=self.exposure if self.exposure != 0 else None,
                    gain=self.gain if self.gain >= 0 else None, fps=self.fps or None,
                    roi=tuple(self.roi) or None, timeout_s=self.timeout_s,
                    open_timeout_s=self.open_timeout_s, mode=self.mode,
                    bit_depth=self.bit_depth)


@dataclass(frozen=True)
class RealConfig:
    """The real bench: PI stages on serial ports and an OpenCV camera."""

    ports: tuple[PortConfig, ...] = field(
        default_factory=tuple, metadata={"doc": "serial ports ([[real.ports]] tables)"})
    pushers: tuple[PusherConfig, ...] = field(
        default_factory=tuple, metadata={"doc": "the stages of pushers 0, 1, 2 ([[real.pushers]] tables)"})
    camera: CameraConfig = field(default_factory=CameraConfig,
                                 metadata={"doc": "[real.camera] table", "allowed": "a [real.camera] table"})
    calibration: str = setting(
        "", doc="calibration file from `microbench calibrate` (relative to the configuration "
                "file); empty: the [geometry] design, uncalibrated")
    reference_on_start: bool = setting(
        False, doc="reference (and retract) every stage when the bench is opened; otherwise a move "
                   "before referencing is refused")
    reference_timeout_s: float = setting(120.0, 1.0, 3600.0, "longest a referencing may take")
    poll_interval_s: float = setting(0.005, 0.0005, 1.0, "interval of on-target polls")

    def __post_init__(self) -> None:
        check_ranges(self, "real.")
        try:
            ports = tuple(_build(PortConfig, p, f"real.ports[{i}]")
                          for i, p in enumerate(_as_list(self.ports, "real.ports")))
            pushers = tuple(_build(PusherConfig, p, f"real.pushers[{i}]")
                            for i, p in enumerate(_as_list(self.pushers, "real.pushers")))
            camera = _build(CameraConfig, self.camera, "real.camera")
        except SettingError as exc:
            if exc.key.startswith("real."):
                raise
            raise SettingError("real." + exc.key, exc.value, exc.allowed) from None
        object.__setattr__(self, "ports", ports)
        object.__setattr__(self, "pushers", pushers)
        object.__setattr__(self, "camera", camera)
        names = [p.port for p in ports]
        devices = [os.path.realpath(name) for name in names]  # /dev/serial/by-id/... links
        for i, name in enumerate(names):
            if name in names[:i]:
                raise SettingError(f"real.ports[{i}].port", name, "a port listed once")
            if devices[i] in devices[:i]:
                other = names[devices.index(devices[i])]
                raise SettingError(f"real.ports[{i}].port", name,
                                   f"a port listed once ({name} and {other} are both "
                                   f"{devices[i]}; list it once and name it so in the pushers)")
        if pushers and len(pushers) != N_PUSHERS:
            raise SettingError("real.pushers", f"{len(pushers)} tables", f"{N_PUSHERS} [[real.pushers]] tables")
        seen = set()
        for i, p in enumerate(pushers):
            if p.port not in names:
                raise SettingError(f"real.pushers[{i}].port", p.port,
                                   "one of the [[real.ports]]: " + (", ".join(names) or "(none listed)"))
            chained = ports[names.index(p.port)].daisy_chain
            if chained and p.address == 0:
                raise SettingError(f"real.pushers[{i}].address", 0,
                                   f"a daisy-chain address 1..16 ({p.port} is a daisy chain)")
            if not chained and p.address != 0:
                raise SettingError(f"real.pushers[{i}].address", p.address,
                                   f"0 ({p.port} is not a daisy chain; set daisy_chain = true)")
            which = (p.port, p.address, p.axis)
            if which in seen:
                raise SettingError(f"real.pushers[{i}]", repr(p), "an axis no other pusher uses")
            seen.add(which)
        if not math.isfinite(self.reference_timeout_s):
            raise SettingError("real.reference_timeout_s", self.reference_timeout_s, "a finite number")


def _as_list(value: Any, key: str) -> list:
    if isinstance(value, (list, tuple)):
        return list(value)
    raise SettingError(key, value, "an array of tables ([[...]])")
