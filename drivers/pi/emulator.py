"""An emulator of PI GCS 2.0 motion controllers on pseudo-terminals.

`PIControllerEmulator` is one controller's logic (no I/O): N axes, each a constant-velocity
`drivers.motion.Motion` on an injectable clock, with servo state, referencing, travel
range, velocity, on-target, the moving mask and the error register. It answers the
commands the PI driver uses, in the framing of `drivers.pi.gcs` (see there for what was
checked against PIPython). `EmulatorServer` puts controllers on pseudo-terminals: one pty
per controller, or one pty for a daisy chain of controllers addressed 1..N, served by one
daemon thread per pty, with fault injection for tests.

What it does emulate:

- motion in time (no acceleration), `ONT?`, `#5`, `#7` (busy while referencing);
- referencing by `FRF` (to the reference switch), `FNL` / `FPL` (to a limit switch), each
  refused (error 31 / 32) on a stage configured without that switch (`AxisConfig`); before
  referencing `POS?` counts from the power-on position (0), afterwards it is absolute;
  moving requires servo on and a referenced axis (error 5);
- `TMN?` / `TMX?` and targets outside them (error 7), `VEL` beyond the maximum (error 8);
- `STP`, `HLT`, `#24` (error 10; after a stop the target is the position where it stopped);
- the error register: the last error, returned and cleared by `ERR?`; a line with any invalid
  part is not executed; an invalid query sets the error and is not answered;
- injected faults (`EmulatorServer` and the controller's methods): a stalled axis (`stall`:
  stops but reports moving), a following error (`motion_error`: the axis stops, its servo
  goes off and the error register is set to -1024, as a DC-motor controller does on a
  blocked carriage), dropped or garbled answers, a hung or vanished line.

What it does not emulate (so do not test the driver's handling of these against it):
acceleration / jerk, servo-loop settling, following errors arising from the motion itself
(only the injected `motion_error`), parameters (`SPA?`),
macros, data recorder, wave generator, limit-switch *signals* while moving, baud rates (a
pty has none), and the exact wording of a real controller's `HLP?`. Its error choices for
malformed lines (1, 2, 15, 17, 24) follow the GCS manual's meanings; a real controller may
pick a different one of these codes for the same malformed line.

Entry point: `python -m drivers.pi.emulator --axes 3 [--daisy-chain] [--time-scale 10]`.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TextIO

from ..motion import Motion
from . import codes

ClockNs = Callable[[], int]
#: Called as listener(controller_address, axis_id, motion) whenever an axis's motion changes.
MotionListener = Callable[[int, str, Motion], None]

_SINGLE_BYTES = (0x04, 0x05, 0x07, 0x18)
_READY, _BUSY = "\xb1", "\xb0"
DEFAULT_GARBAGE = b"\xfe\x81\x00\xc3garbage\xff\n"


def scaled_clock(scale: float, base: ClockNs = time.monotonic_ns) -> ClockNs:
    """A clock in ns that runs `scale` times faster than `base` from now on (for hil)."""
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"time scale {scale!r} must be positive")
    origin = base()
    return lambda: origin + int((base() - origin) * scale)


@dataclass(frozen=True)
class AxisConfig:
    """One emulated axis (defaults: a 15 mm DC-motor micro-translation stage).

    Positions are the controller's, in mm, after referencing. `power_on_mm` is where the
    carriage physically is when the controller starts (unknown to it until referenced).
    """

    min_mm: float = 0.0
    max_mm: float = 15.0
    reference_mm: float = 7.5
    power_on_mm: float = 3.0
    velocity_mm_s: float = 1.5
    max_velocity_mm_s: float = 2.5
    reference_velocity_mm_s: float = 1.5
    #: How long (emulated s) after a reference move ends `FRF?` still answers 0 while the
    #: controller is ready (`#7`): PI's own library polls `FRF?` after ready for this reason.
    reference_result_delay_s: float = 0.0
    #: Whether the stage has a reference switch (`FRF` is refused with error 31 without one)
    #: and limit switches (`FNL` / `FPL` are refused with error 32 without them), as a real
    #: controller refuses a referencing mode its stage lacks the switch for.
    has_reference_switch: bool = True
    has_limit_switches: bool = True

    def __post_init__(self) -> None:
        if not self.min_mm < self.max_mm:
            raise ValueError(f"axis travel [{self.min_mm}, {self.max_mm}] mm is empty")
        for name in ("reference_mm", "power_on_mm"):
            if not self.min_mm <= getattr(self, name) <= self.max_mm:
                raise ValueError(f"{name} {getattr(self, name)} mm lies outside the travel")
        if not 0 < self.velocity_mm_s <= self.max_velocity_mm_s:
            raise ValueError("velocity_mm_s must be in (0, max_velocity_mm_s]")
        if not self.reference_velocity_mm_s > 0:
            raise ValueError("reference_velocity_mm_s must be positive")
        if not self.reference_result_delay_s >= 0:
            raise ValueError("reference_result_delay_s must not be negative")


class _Axis:
    def __init__(self, axis_id: str, cfg: AxisConfig, now_ns: int) -> None:
        self.id = axis_id
        self.cfg = cfg
        self.motion = Motion.still(cfg.power_on_mm, now_ns)  # physical position
        self.offset_mm = cfg.power_on_mm  # reported = physical - offset (0 once referenced)
        self.servo = False
        self.referenced = False
        self.referencing = False
        self.referenced_from_ns = 0  # when FRF? starts answering 1 (reference_result_delay_s)
        self.velocity_mm_s = cfg.velocity_mm_s
        self.target_mm = 0.0  # commanded target, in reported coordinates
        self.stalled = False
        self.off_target = False  # after motion_error(on_target=False): ONT? 0 until servo on
        self.pending_mm: float | None = None  # physical target of a move a stall holds up
        self.pending_velocity_mm_s = cfg.velocity_mm_s

    def position_mm(self, now_ns: int) -> float:
        return self.motion.position_mm(now_ns) - self.offset_mm

    def is_moving(self, now_ns: int) -> bool:
        return self.motion.is_moving(now_ns) or self.pending_mm is not None


#: How many of its last commands an emulated controller keeps in `received` (about 6 MB).
COMMANDS_KEPT = 100_000


class CommandLog(Sequence):
    """The commands a controller received, in order, of which the last `kept` are held:
    indexed as if every one were (`len` counts them all, `log[mark:]` is what came since
    `len` was `mark`), so that a session of days (the driver polls `ONT?` and `ERR?` every
    10 ms of a move: about 200 commands a second) does not grow the emulator without bound.
    Asking for a command no longer held raises IndexError naming how many are. Safe to read
    from one thread while the emulator appends from another."""

    def __init__(self, kept: int = COMMANDS_KEPT) -> None:
        if kept < 1:
            raise ValueError(f"kept {kept!r} must be at least 1")
        self.kept = int(kept)
        self._items: list[str] = []
        self._dropped = 0  # commands received before the first one held
        self._lock = threading.Lock()

    def append(self, command: str) -> None:
        with self._lock:
            self._items.append(command)
            if len(self._items) >= 2 * self.kept:  # trimmed in batches: appends stay O(1)
                excess = len(self._items) - self.kept
                del self._items[:excess]
                self._dropped += excess

    def __len__(self) -> int:
        with self._lock:
            return self._dropped + len(self._items)

    def __iter__(self):
        with self._lock:
            return iter(self._items[:])

    def __getitem__(self, index):
        with self._lock:
            total = self._dropped + len(self._items)
            if isinstance(index, slice):
                start, stop, step = index.indices(total)
                if step != 1:
                    raise ValueError("a command log slices with step 1 only")
                if start < self._dropped and start < stop:
                    raise IndexError(self._lost(start))
                return self._items[max(start - self._dropped, 0):max(stop - self._dropped, 0)]
            position = index + total if index < 0 else index
            if not 0 <= position < total:
                raise IndexError(f"command {index} of {total}")
            if position < self._dropped:
                raise IndexError(self._lost(position))
            return self._items[position - self._dropped]

    def _lost(self, position: int) -> str:
        return (f"command {position} is no longer held: the log keeps the last {self.kept} "
                f"(commands {self._dropped} to {self._dropped + len(self._items) - 1})")


class PIControllerEmulator:
    """One PI GCS 2.0 controller with `n_axes` axes named "1".."N".

    Thread-safe. `handle_line` / `handle_byte` take one command (without address or LF) and
    return the answer text, LF-terminated, or None when the command has no answer (or is
    invalid, which sets the error register). `axis_motion` gives each axis's physical
    motion on `clock_ns`, and `listener` hears of every change, so a simulated world can
    move pushers with the axes.
    """

    def __init__(
        self,
        n_axes: int = 1,
        *,
        address: int = 1,
        model: str | None = None,
        serial_number: str = "0000000001",
        axis_config: AxisConfig | Sequence[AxisConfig] = AxisConfig(),
        clock_ns: ClockNs = time.monotonic_ns,
        listener: MotionListener | None = None,
    ) -> None:
        if not 1 <= int(n_axes) <= 16:
            raise ValueError(f"n_axes {n_axes!r} must be 1..16")
        if not 1 <= int(address) <= 16:
            raise ValueError(f"address {address!r} must be 1..16")
        configs = [axis_config] * n_axes if isinstance(axis_config, AxisConfig) else list(axis_config)
        if len(configs) != n_axes:
            raise ValueError(f"{len(configs)} axis configs for {n_axes} axes")
        self.address = int(address)
        self.model = model or ("C-863.11" if n_axes == 1 else "C-884.4DC")
        self.serial_number = serial_number
        self.clock_ns = clock_ns
        self.listener = listener
        now = clock_ns()
        self._axes = {str(i + 1): _Axis(str(i + 1), cfg, now) for i, cfg in enumerate(configs)}
        self._error = 0
        self._lock = threading.RLock()
        self._notify: list[tuple[str, Motion]] = []
        #: The commands received, in order (lines as text, single bytes as "#<n>"): the last
        #: `COMMANDS_KEPT` of them, indexed from the first (`CommandLog`).
        self.received = CommandLog()

    # ------------------------------------------------------------------ inspection (hil, tests)
    @property
    def axis_ids(self) -> list[str]:
        return list(self._axes)

    def axis_motion(self, axis_id: str) -> Motion:
        """The axis's current motion in physical mm on `clock_ns` (stalled: still)."""
        with self._lock:
            return self._axis(axis_id).motion

    def position_mm(self, axis_id: str) -> float:
        """What `POS?` would answer now."""
        with self._lock:
            now = self._update()
            return self._axis(axis_id).position_mm(now)

    def is_moving(self, axis_id: str | None = None) -> bool:
        """Whether the axis (any axis if None) reports moving, as `#5` would."""
        with self._lock:
            now = self._update()
            axes = self._axes.values() if axis_id is None else [self._axis(axis_id)]
            return any(a.is_moving(now) for a in axes)

    @property
    def error(self) -> int:
        """The error register, without clearing it."""
        return self._error

    def stall(self, axis_id: str, stalled: bool = True) -> None:
        """Fault: the axis stops moving (blocked carriage) but keeps reporting moving and
        never on target, until a stop command or `stall(axis_id, False)`."""
        with self._lock:
            now = self._update()
            axis = self._axis(axis_id)
            if stalled and not axis.stalled:
                axis.stalled = True
                if axis.motion.is_moving(now):
                    axis.pending_mm = axis.motion.target_mm
                    axis.pending_velocity_mm_s = axis.motion.velocity_mm_s
                    self._set_motion(axis, axis.motion.stopped_at(now))
            elif not stalled and axis.stalled:
                axis.stalled = False
                if axis.pending_mm is not None:
                    target, axis.pending_mm = axis.pending_mm, None
                    self._set_motion(axis, Motion(axis.motion.position_mm(now), now, target,
                                                  axis.pending_velocity_mm_s))
        self._fire()

    def motion_error(self, axis_id: str, on_target: bool = True) -> None:
        """Fault: a following error (blocked carriage) on a moving or still axis. The axis
        stops where it is, its servo is switched off (it stays referenced, but moving needs
        `SVO 1` again: error 5) and the error register is set to -1024
        (`codes.MOTION_ERROR`). `on_target=False`: `ONT?` keeps answering 0 until the servo
        is switched on again, so a driver that only polls `ONT?` would wait for ever."""
        with self._lock:
            now = self._update()
            axis = self._axis(axis_id)
            self._stop([axis], now)
            axis.servo = False
            axis.off_target = not on_target
            self._error = codes.MOTION_ERROR
        self._fire()

    # ------------------------------------------------------------------ commands
    def handle_byte(self, code: int) -> str | None:
        """A single-byte command: 0x04, 0x05, 0x07 or 0x18."""
        with self._lock:
            self.received.append(f"#{code}")
            now = self._update()
            if code == 0x05:
                mask = sum(1 << i for i, a in enumerate(self._axes.values()) if a.is_moving(now))
                answer: str | None = f"{mask:X}\n"
            elif code == 0x07:
                busy = any(a.referencing for a in self._axes.values())
                answer = (_BUSY if busy else _READY) + "\n"
            elif code == 0x04:
                answer = _lines([f"0x{self._status_word(a, now):04X}" for a in self._axes.values()])
            elif code == 0x18:
                self._stop(list(self._axes.values()), now)
                answer = None
            else:
                answer = None
        self._fire()
        return answer

    def handle_line(self, line: str) -> str | None:
        """One command line without address and LF; returns the answer or None."""
        with self._lock:
            self.received.append(line)
            now = self._update()
            tokens = line.split()
            try:
                answer = self._dispatch(tokens, now) if tokens else None
            except _GCSFault as fault:
                self._error = fault.code
                answer = None
        self._fire()
        return answer

    # ------------------------------------------------------------------ internals
    def _axis(self, axis_id: str) -> _Axis:
        try:
            return self._axes[str(axis_id)]
        except KeyError:
            raise KeyError(f"no axis {axis_id!r}; the axes are {self.axis_ids}") from None

    def _set_motion(self, axis: _Axis, motion: Motion) -> None:
        axis.motion = motion
        self._notify.append((axis.id, motion))

    def _fire(self) -> None:
        with self._lock:
            pending, self._notify = self._notify, []
        if self.listener is not None:
            for axis_id, motion in pending:
                self.listener(self.address, axis_id, motion)

    def _update(self) -> int:
        """Advance lazily to now: finish referencing moves that have ended."""
        now = self.clock_ns()
        for axis in self._axes.values():
            if axis.referencing and not axis.is_moving(now):
                axis.referencing = False
                axis.referenced = True
                axis.referenced_from_ns = now + round(axis.cfg.reference_result_delay_s * 1e9)
                axis.offset_mm = 0.0
                axis.target_mm = axis.position_mm(now)
        return now

    def _start(self, axis: _Axis, physical_target_mm: float, velocity_mm_s: float, now: int) -> None:
        start = axis.motion.position_mm(now)
        if axis.stalled:
            axis.pending_mm = physical_target_mm
            axis.pending_velocity_mm_s = velocity_mm_s
            self._set_motion(axis, Motion.still(start, now))
        else:
            self._set_motion(axis, Motion(start, now, physical_target_mm, velocity_mm_s))

    def _stop(self, axes: list[_Axis], now: int) -> None:
        for axis in axes:
            axis.pending_mm = None
            axis.referencing = False
            if axis.motion.is_moving(now):
                self._set_motion(axis, axis.motion.stopped_at(now))
            if axis.referenced:
                axis.target_mm = axis.position_mm(now)
        self._error = codes.STOPPED_BY_COMMAND

    def _status_word(self, axis: _Axis, now: int) -> int:
        """An approximation of a Mercury status register: bit 0 negative limit, bit 1
        reference signal, bit 2 positive limit, bit 12 servo on, bit 13 in motion,
        bit 15 on target."""
        physical = axis.motion.position_mm(now)
        word = 0
        word |= int(physical <= axis.cfg.min_mm) << 0
        word |= int(physical > axis.cfg.reference_mm) << 1
        word |= int(physical >= axis.cfg.max_mm) << 2
        word |= int(axis.servo) << 12
        word |= int(axis.is_moving(now)) << 13
        word |= int(not axis.is_moving(now)) << 15
        return word

    def _query_axes(self, args: list[str]) -> list[_Axis]:
        if not args:
            return list(self._axes.values())
        for arg in args:
            if arg not in self._axes:
                raise _GCSFault(codes.INVALID_AXIS_IDENTIFIER)
        return [self._axes[a] for a in args]

    def _pairs(self, args: list[str]) -> list[tuple[_Axis, float]]:
        if not args or len(args) % 2:
            raise _GCSFault(codes.WRONG_PARAM_COUNT)
        pairs = []
        for axis_id, value in zip(args[0::2], args[1::2]):
            if axis_id not in self._axes:
                raise _GCSFault(codes.INVALID_AXIS_IDENTIFIER)
            try:
                number = float(value)
            except ValueError:
                raise _GCSFault(codes.PARAM_SYNTAX) from None
            if not math.isfinite(number):
                raise _GCSFault(codes.PARAM_SYNTAX)
            pairs.append((self._axes[axis_id], number))
        return pairs

    def _dispatch(self, tokens: list[str], now: int) -> str | None:
        cmd, args = tokens[0], tokens[1:]
        handler = _COMMANDS.get(cmd)
        if handler is None:
            raise _GCSFault(codes.UNKNOWN_COMMAND)
        return handler(self, args, now)

    # --- identification and help
    def _idn(self, args: list[str], now: int) -> str:
        _no_args(args)
        return f"(c)2024 Physik Instrumente (PI) GmbH & Co. KG, {self.model}, {self.serial_number}, 01.000\n"

    def _csv(self, args: list[str], now: int) -> str:
        _no_args(args)
        return "2.0\n"

    def _hlp(self, args: list[str], now: int) -> str:
        _no_args(args)
        return _lines(["The following commands are available:", *_HELP, "end of help"])

    def _sai(self, args: list[str], now: int) -> str:
        if args not in ([], ["ALL"]):
            raise _GCSFault(codes.PARAM_SYNTAX)
        return _lines(self.axis_ids)

    def _err(self, args: list[str], now: int) -> str:
        _no_args(args)
        code, self._error = self._error, 0
        return f"{code}\n"

    # --- servo and referencing
    def _svo(self, args: list[str], now: int) -> None:
        pairs = self._pairs(args)
        if any(value not in (0.0, 1.0) for _, value in pairs):
            raise _GCSFault(codes.PARAM_OUT_OF_RANGE)
        for axis, value in pairs:
            axis.servo = bool(value)
            axis.off_target = axis.off_target and not axis.servo
            if not axis.servo and axis.is_moving(now):
                axis.pending_mm = None
                axis.referencing = False
                self._set_motion(axis, axis.motion.stopped_at(now))

    def _qsvo(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={int(a.servo)}" for a in self._query_axes(args)])

    def _reference(self, args: list[str], now: int, where: str) -> None:
        axes = self._query_axes(args)
        if where == "ref" and any(not a.cfg.has_reference_switch for a in axes):
            raise _GCSFault(codes.AXIS_HAS_NO_REFERENCE)
        if where != "ref" and any(not a.cfg.has_limit_switches for a in axes):
            raise _GCSFault(codes.STAGE_HAS_NO_LIMIT_SWITCH)
        if any(not a.servo for a in axes):
            raise _GCSFault(codes.MOVE_WITHOUT_REF_OR_NO_SERVO)
        for axis in axes:
            target = {"ref": axis.cfg.reference_mm, "neg": axis.cfg.min_mm, "pos": axis.cfg.max_mm}[where]
            axis.referenced = False
            axis.referencing = True
            self._start(axis, target, axis.cfg.reference_velocity_mm_s, now)

    def _frf(self, args: list[str], now: int) -> None:
        self._reference(args, now, "ref")

    def _fnl(self, args: list[str], now: int) -> None:
        self._reference(args, now, "neg")

    def _fpl(self, args: list[str], now: int) -> None:
        self._reference(args, now, "pos")

    def _qfrf(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={int(a.referenced and now >= a.referenced_from_ns)}"
                       for a in self._query_axes(args)])

    # --- motion
    def _move(self, pairs: list[tuple[_Axis, float]], now: int) -> None:
        for axis, target in pairs:
            if not (axis.servo and axis.referenced):
                raise _GCSFault(codes.MOVE_WITHOUT_REF_OR_NO_SERVO)
            if not axis.cfg.min_mm <= target <= axis.cfg.max_mm:
                raise _GCSFault(codes.POS_OUT_OF_LIMITS)
        for axis, target in pairs:
            axis.target_mm = target
            self._start(axis, target + axis.offset_mm, axis.velocity_mm_s, now)

    def _mov(self, args: list[str], now: int) -> None:
        self._move(self._pairs(args), now)

    def _mvr(self, args: list[str], now: int) -> None:
        self._move([(a, a.target_mm + d) for a, d in self._pairs(args)], now)

    def _qmov(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={a.target_mm:.7f}" for a in self._query_axes(args)])

    def _qpos(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={a.position_mm(now):.7f}" for a in self._query_axes(args)])

    def _qont(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={int(not a.is_moving(now) and not a.off_target)}"
                       for a in self._query_axes(args)])

    def _vel(self, args: list[str], now: int) -> None:
        pairs = self._pairs(args)
        for axis, value in pairs:
            if not 0 < value <= axis.cfg.max_velocity_mm_s:
                raise _GCSFault(codes.VEL_OUT_OF_LIMITS)
        for axis, value in pairs:
            axis.velocity_mm_s = value
            if axis.motion.is_moving(now) and not axis.referencing:  # VEL acts on a running move
                self._set_motion(axis, Motion(axis.motion.position_mm(now), now,
                                              axis.motion.target_mm, value))
            elif axis.pending_mm is not None and not axis.referencing:
                axis.pending_velocity_mm_s = value

    def _qvel(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={a.velocity_mm_s:.7f}" for a in self._query_axes(args)])

    def _tmn(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={a.cfg.min_mm:.7f}" for a in self._query_axes(args)])

    def _tmx(self, args: list[str], now: int) -> str:
        return _lines([f"{a.id}={a.cfg.max_mm:.7f}" for a in self._query_axes(args)])

    def _stp(self, args: list[str], now: int) -> None:
        _no_args(args)
        self._stop(list(self._axes.values()), now)

    def _hlt(self, args: list[str], now: int) -> None:
        self._stop(self._query_axes(args), now)


class _GCSFault(Exception):
    def __init__(self, code: int) -> None:
        self.code = code


def _no_args(args: list[str]) -> None:
    if args:
        raise _GCSFault(codes.WRONG_PARAM_COUNT)


def _lines(lines: list[str]) -> str:
    """A multi-line GCS answer: every line but the last ends with space-LF."""
    return " \n".join(lines) + "\n"


_E = PIControllerEmulator
_COMMANDS: dict[str, Callable[[PIControllerEmulator, list[str], int], str | None]] = {
    "*IDN?": _E._idn, "CSV?": _E._csv, "HLP?": _E._hlp, "SAI?": _E._sai, "ERR?": _E._err,
    "SVO": _E._svo, "SVO?": _E._qsvo, "FRF": _E._frf, "FNL": _E._fnl, "FPL": _E._fpl,
    "FRF?": _E._qfrf, "MOV": _E._mov, "MVR": _E._mvr, "MOV?": _E._qmov, "POS?": _E._qpos,
    "ONT?": _E._qont, "VEL": _E._vel, "VEL?": _E._qvel, "TMN?": _E._tmn, "TMX?": _E._tmx,
    "STP": _E._stp, "HLT": _E._hlt,
}
_HELP = [
    "#4 Request Status Register",
    "#5 Request Motion Status",
    "#7 Request Controller Ready Status",
    "#24 Stop All Axes",
    "*IDN? Get Device Identification",
    "CSV? Get Current Syntax Version",
    "ERR? Get Error Number",
    "FNL [{<AxisID>}] Fast Reference Move To Negative Limit",
    "FPL [{<AxisID>}] Fast Reference Move To Positive Limit",
    "FRF [{<AxisID>}] Fast Reference Move To Reference Switch",
    "FRF? [{<AxisID>}] Get Referencing Result",
    "HLP? Get List Of Available Commands",
    "HLT [{<AxisID>}] Halt Motion Smoothly",
    "MOV {<AxisID> <Position>} Set Target Position",
    "MOV? [{<AxisID>}] Get Target Position",
    "MVR {<AxisID> <Distance>} Set Target Relative To Current Position",
    "ONT? [{<AxisID>}] Get On-Target State",
    "POS? [{<AxisID>}] Get Real Position",
    "SAI? [ALL] Get List Of Current Axis Identifiers",
    "STP Stop All Axes",
    "SVO {<AxisID> <ServoState>} Set Servo Mode",
    "SVO? [{<AxisID>}] Get Servo Mode",
    "TMN? [{<AxisID>}] Get Minimum Commandable Position",
    "TMX? [{<AxisID>}] Get Maximum Commandable Position",
    "VEL {<AxisID> <Velocity>} Set Closed-Loop Velocity",
    "VEL? [{<AxisID>}] Get Closed-Loop Velocity",
]


# ---------------------------------------------------------------------- the pty server
class _Link:
    """One pseudo-terminal with the controllers behind it, and its injected faults."""

    def __init__(self, controllers: list[PIControllerEmulator], daisy_chain: bool) -> None:
        self.controllers = {c.address: c for c in controllers}
        if len(self.controllers) != len(controllers):
            raise ValueError("controllers on one line need distinct addresses")
        self.daisy_chain = daisy_chain
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)  # bytes pass unchanged (no echo, no CR/LF mapping)
        tty.setraw(self.master_fd)
        self.path = os.ttyname(self.slave_fd)
        self.lock = threading.Lock()
        self.drop_n = 0
        self.garbage_n = 0
        self.garbage = DEFAULT_GARBAGE
        self.hung = threading.Event()
        self.paused = threading.Event()  # set by the serving thread once it honours `hung`
        self.disconnected = False
        self._buf = bytearray()

    def feed(self, data: bytes) -> None:
        for byte in data:
            if not self._buf and byte in _SINGLE_BYTES:
                self._single(byte, None, None)
            elif byte == 0x0A:
                line = bytes(self._buf).decode("latin-1").rstrip("\r")
                self._buf.clear()
                self._line(line)
            else:
                self._buf.append(byte)

    def _route(self, target: int | None) -> PIControllerEmulator | None:
        if target is None:
            return self.controllers.get(min(self.controllers))  # unaddressed: the first
        return self.controllers.get(target)  # unknown address: nobody answers

    def _single(self, code: int, target: int | None, sender: int | None) -> None:
        if code == 0x18 and target is None:  # unaddressed stop: every controller on the line
            for controller in self.controllers.values():
                controller.handle_byte(code)
            return
        controller = self._route(target)
        if controller is not None:
            self._answer(controller.handle_byte(code), controller, target, sender)

    def _line(self, line: str) -> None:
        tokens = line.split(" ")
        target = sender = None
        if tokens and tokens[0].isdigit():
            target = int(tokens.pop(0))
            if tokens and tokens[0].isdigit():
                sender = int(tokens.pop(0))
        rest = " ".join(tokens)
        if len(rest) == 1 and ord(rest) in _SINGLE_BYTES:
            self._single(ord(rest), target, sender)
            return
        controller = self._route(target)
        if controller is not None:
            self._answer(controller.handle_line(rest), controller, target, sender)

    def _answer(self, answer: str | None, controller: PIControllerEmulator,
                target: int | None, sender: int | None) -> None:
        if answer is None:
            return
        if target is not None:
            answer = f"{sender or 0} {controller.address} {answer}"
        with self.lock:
            if self.drop_n > 0:
                self.drop_n -= 1
                return
            if self.garbage_n > 0:
                self.garbage_n -= 1
                data = self.garbage
            else:
                data = answer.encode("latin-1")
        self.write(data)

    def write(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # nobody listening or disconnected: the bytes
            os.write(self.master_fd, data)  # are lost, as on a real line

    def close_fds(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


class EmulatorServer:
    """PI controllers on pseudo-terminals, served by daemon threads.

    `EmulatorServer.create(axes=3)` is one 3-axis controller (C-884-like) on one pty;
    `create(axes=3, daisy_chain=True)` is three single-axis controllers (C-863-like)
    addressed 1..3 on one pty. `port(address)` is the device path to pass to the driver.
    Use as a context manager, or `start()` / `close()`; `close()` joins the threads.
    """

    def __init__(self, controllers: Sequence[PIControllerEmulator], *, daisy_chain: bool = False) -> None:
        if not controllers:
            raise ValueError("an emulator needs at least one controller")
        self.controllers = list(controllers)
        self.daisy_chain = daisy_chain
        addresses = [c.address for c in self.controllers]
        for address in addresses:
            if addresses.count(address) > 1:  # checked before any pty is opened
                raise ValueError(f"two controllers have address {address}")
        self._links: list[_Link] = []
        try:
            if daisy_chain:
                self._links.append(_Link(self.controllers, True))
            else:
                for c in self.controllers:
                    self._links.append(_Link([c], False))
        except BaseException:
            for link in self._links:
                link.close_fds()
            raise
        self._by_address = {address: link for link in self._links for address in link.controllers}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False

    @classmethod
    def create(
        cls,
        axes: int = 1,
        daisy_chain: bool = False,
        *,
        clock_ns: ClockNs = time.monotonic_ns,
        listener: MotionListener | None = None,
        axis_config: AxisConfig = AxisConfig(),
    ) -> "EmulatorServer":
        """`axes` axes: on one controller, or one per daisy-chained controller."""
        if daisy_chain:
            controllers = [
                PIControllerEmulator(1, address=i + 1, serial_number=f"{i + 1:010d}",
                                     axis_config=axis_config, clock_ns=clock_ns, listener=listener)
                for i in range(axes)
            ]
        else:
            controllers = [PIControllerEmulator(axes, axis_config=axis_config, clock_ns=clock_ns,
                                                listener=listener)]
        return cls(controllers, daisy_chain=daisy_chain)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "EmulatorServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> "EmulatorServer":
        if self._closed:
            raise RuntimeError("this emulator was closed; create a new one")
        if not self._threads:
            for i, link in enumerate(self._links):
                thread = threading.Thread(target=self._serve, args=(link,), daemon=True,
                                          name=f"pi-emulator-{i}")
                thread.start()
                self._threads.append(thread)
        return self

    def close(self) -> None:
        """Stop serving and close every pty. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for link in self._links:
            link.hung.clear()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for link in self._links:
            link.close_fds()

    def _serve(self, link: _Link) -> None:
        while not self._stop.is_set() and not link.disconnected:
            if link.hung.is_set():
                link.paused.set()
                self._stop.wait(0.01)
                continue
            link.paused.clear()
            try:
                readable, _, _ = select.select([link.master_fd], [], [], 0.02)
            except (OSError, ValueError):
                return  # fd closed (disconnect)
            if not readable:
                continue
            try:
                data = os.read(link.master_fd, 4096)
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):
                    if link.disconnected or self._stop.is_set():
                        return
                    self._stop.wait(0.01)  # no slave open: wait for one
                    continue
                raise
            if data:
                link.feed(data)

    # ------------------------------------------------------------------ access
    @property
    def ports(self) -> list[str]:
        """The device path of each controller, in address order (equal on a daisy chain)."""
        return [self._by_address[c.address].path for c in self.controllers]

    def port(self, address: int = 1) -> str:
        return self._link(address).path

    def controller(self, address: int = 1) -> PIControllerEmulator:
        for controller in self.controllers:
            if controller.address == address:
                return controller
        raise KeyError(f"no controller at address {address}")

    def axis_motion(self, axis_id: str = "1", address: int = 1) -> Motion:
        return self.controller(address).axis_motion(axis_id)

    def any_moving(self) -> bool:
        return any(c.is_moving() for c in self.controllers)

    def _link(self, address: int) -> _Link:
        try:
            return self._by_address[address]
        except KeyError:
            raise KeyError(f"no controller at address {address}") from None

    # ------------------------------------------------------------------ fault injection
    def drop_answers(self, count: int = 1, controller: int = 1) -> None:
        """The next `count` answers on the controller's line are not sent (commands still act)."""
        link = self._link(controller)
        with link.lock:
            link.drop_n = int(count)

    def send_garbage(self, count: int = 1, data: bytes = DEFAULT_GARBAGE, controller: int = 1) -> None:
        """The next `count` answers are replaced by `data`."""
        link = self._link(controller)
        with link.lock:
            link.garbage_n = int(count)
            link.garbage = bytes(data)

    def hang(self, controller: int = 1) -> None:
        """The line's controllers stop reading and answering (commands queue up) until `resume`."""
        link = self._link(controller)
        link.paused.clear()
        link.hung.set()
        if self._threads and not link.disconnected:
            link.paused.wait(timeout=1.0)  # once this returns, nothing more is read

    def resume(self, controller: int = 1) -> None:
        """End a `hang`: the queued commands are processed (a queued stop then acts)."""
        self._link(controller).hung.clear()

    def disconnect(self, controller: int = 1) -> None:
        """Close the line's pty master, as a pulled USB cable: the driver's port vanishes."""
        link = self._link(controller)
        link.disconnected = True
        with contextlib.suppress(OSError):
            os.close(link.master_fd)
        link.master_fd = os.open(os.devnull, os.O_RDONLY)  # keeps close_fds harmless

    def stall(self, axis_id: str = "1", controller: int = 1, stalled: bool = True) -> None:
        """The axis stops moving but reports moving (see `PIControllerEmulator.stall`)."""
        self.controller(controller).stall(axis_id, stalled)

    def motion_error(self, axis_id: str = "1", controller: int = 1, on_target: bool = True) -> None:
        """A following error: axis stopped, servo off, error -1024 (see
        `PIControllerEmulator.motion_error`)."""
        self.controller(controller).motion_error(axis_id, on_target)


# ---------------------------------------------------------------------- command line
def run_emulator(
    axes: int,
    daisy_chain: bool = False,
    *,
    time_scale: float = 1.0,
    out: TextIO = sys.stdout,
    stop: threading.Event | None = None,
) -> int:
    """Serve emulated controllers until SIGINT/SIGTERM (or `stop` is set); returns 0.

    Prints one line per controller, `controller <n>: <device path>`, the paths to pass
    to `--port` (one path for every controller of a daisy chain; address them 1..N).
    """
    clock = time.monotonic_ns if time_scale == 1.0 else scaled_clock(time_scale)
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():  # before printing: a caller
        for sig in (signal.SIGINT, signal.SIGTERM):  # may signal as soon as it reads a path
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        with EmulatorServer.create(axes, daisy_chain, clock_ns=clock) as server:
            for controller in server.controllers:
                print(f"controller {controller.address}: {server.port(controller.address)}", file=out)
            out.flush()
            while not stop.wait(0.2):
                pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drivers.pi.emulator",
        description="Emulate PI GCS controllers on pseudo-terminals (Ctrl-C to stop).",
    )
    parser.add_argument("--axes", type=int, default=3, help="number of axes (default 3)")
    parser.add_argument("--daisy-chain", action="store_true",
                        help="one single-axis controller per axis, addressed 1..N on one port")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="emulated time runs this many times faster than wall time")
    args = parser.parse_args(argv)
    if not 1 <= args.axes <= 16:
        parser.error("--axes must be 1..16")
    if not (math.isfinite(args.time_scale) and args.time_scale > 0):
        parser.error("--time-scale must be a positive number (emulated seconds per wall second)")
    return run_emulator(args.axes, args.daisy_chain, time_scale=args.time_scale)


if __name__ == "__main__":
    sys.exit(main())
