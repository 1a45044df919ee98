"""One axis of a PI GCS 2.0 controller behind the `Stage` contract.

    conn = open_shared("/dev/ttyUSB0")                  # one controller, e.g. a C-884
    x = PIStage(conn, axis="1", soft_limits_mm=(1, 14))
    x.reference(); x.move_to(5.0); x.wait()

    # three C-863 daisy-chained on one port, addressed 1..3, axis "1" each
    stages = [PIStage.open("/dev/ttyUSB0", axis="1", target=t) for t in (1, 2, 3)]

Every motion command is checked with `ERR?` in the same locked exchange, so a rejected
line raises `ControllerError(code, meaning)` and nothing of it was executed. `wait()` reads
`ERR?` on every poll too, so an error the controller sets on its own during a move (-1024:
a following error switched the servo off) stops every axis on the port and raises a
`ControllerError` naming the stage and the move. Line faults (timeouts, garbage) stop every
axis on the port before they propagate (see `gcs`); a move or referencing that does not
finish in time stops every axis on the port and raises `DeviceTimeout`.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

from ..errors import DeviceError, DeviceTimeout, StageSettingError
from ..protocols import Stage
from .codes import STOPPED_BY_COMMAND, controller_error, meaning
from .gcs import DEFAULT_BAUD, DEFAULT_TIMEOUT_S, GCSConnection, GCSProtocolError, open_shared

log = logging.getLogger(__name__)

REFERENCE_MODES = ("FRF", "FNL", "FPL")
#: How long (wall s) `reference` waits, once the controller is ready with no error, for
#: `FRF?` to say the axis is referenced before it calls the referencing failed.
REFERENCE_RESULT_WAIT_S = 2.0


class ReferencingFailed(DeviceError):
    """The controller finished a reference move without the axis being referenced."""


class PIStage(Stage):
    """Axis `axis` of the controller at daisy-chain address `target` (None: unaddressed)
    on a shared `GCSConnection`.

    On construction it identifies the controller (`*IDN?`), checks the axis exists
    (`SAI?`), clears a pending error (logging it as a warning) and reads the travel range:
    `limits_mm` is the intersection of `TMN?`/`TMX?` and `soft_limits_mm`. Raises
    `StageSettingError` when the axis does not exist or the intersection is empty, and the
    connection's errors otherwise.

    Timeouts: each exchange `connection.timeout_s`; `wait()` `move_timeout_s`;
    `reference()` `reference_timeout_s`. Polls every `poll_interval_s`.
    """

    def __init__(
        self,
        connection: GCSConnection,
        axis: str = "1",
        target: int | None = None,
        *,
        name: str | None = None,
        soft_limits_mm: tuple[float, float] | None = None,
        velocity_mm_s: float | None = None,
        move_timeout_s: float = 30.0,
        reference_timeout_s: float = 60.0,
        reference_mode: str = "FRF",
        poll_interval_s: float = 0.01,
        owns_connection: bool = False,
    ) -> None:
        if reference_mode not in REFERENCE_MODES:
            raise ValueError(f"reference_mode {reference_mode!r} must be one of {REFERENCE_MODES}")
        self.connection = connection
        self.axis = str(axis)
        self.target = None if target is None else int(target)
        where = "" if self.target is None else f"@{self.target}"
        self.name = name or f"pi:{connection.port}{where}:{self.axis}"
        self.move_timeout_s = float(move_timeout_s)
        self.reference_timeout_s = float(reference_timeout_s)
        self.reference_mode = reference_mode
        self.poll_interval_s = float(poll_interval_s)
        self._owns_connection = owns_connection
        self._closed = False
        self._move_target_mm: float | None = None  # the last commanded target (messages)
        #: How messages give a controller position; a `drivers.real.BenchStage` adds its own.
        self.describe_mm: Callable[[float], str] = lambda mm: f"{mm:g} mm"
        connection.register_target(self.target)
        try:
            self.idn = connection.query_one("*IDN?", self.target)
            axes = [a.strip() for a in connection.query("SAI?", self.target)]
            if self.axis not in axes:
                raise StageSettingError(
                    f"{self.name}: controller {self.idn!r} has no axis {self.axis!r}; its axes "
                    f"are {axes} (SAI?)", "axis")
            pending = connection.read_error(self.target)  # start from a clean error register
            if pending:
                log.warning("%s: the controller had error %d pending at open (%s); cleared it",
                            self.name, pending, meaning(pending))
            low = self._value("TMN?")
            high = self._value("TMX?")
            travel = (low, high)
            if soft_limits_mm is not None:
                soft_low, soft_high = (float(v) for v in soft_limits_mm)
                if not soft_low <= soft_high:
                    raise StageSettingError(f"{self.name}: soft limits {soft_limits_mm} are "
                                            "reversed", "soft_limits")
                low, high = max(low, soft_low), min(high, soft_high)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise StageSettingError(
                    f"{self.name}: soft limits {soft_limits_mm} do not overlap the controller's "
                    f"travel range [{travel[0]:g}, {travel[1]:g}] mm (TMN?/TMX?)", "soft_limits")
            self._limits_mm = (low, high)
            if velocity_mm_s is not None:
                self.set_velocity(velocity_mm_s)
        except BaseException:
            if owns_connection:
                connection.release()
            raise

    @classmethod
    def open(
        cls,
        port: str,
        axis: str = "1",
        target: int | None = None,
        *,
        baud: int = DEFAULT_BAUD,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        daisy_chain: bool | None = None,
        **kwargs: object,
    ) -> "PIStage":
        """A stage on the process-wide shared connection of `port` (see `gcs.open_shared`).

        `daisy_chain` defaults to True when a `target` address is given. The stage holds a
        share of the connection and gives it back on `close()`.
        """
        chained = target is not None if daisy_chain is None else daisy_chain
        conn = open_shared(port, baud, timeout_s, daisy_chain=chained)
        return cls(conn, axis, target, owns_connection=True, **kwargs)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return f"PIStage({self.name!r}, limits_mm={self._limits_mm})"

    # ------------------------------------------------------------------ Stage contract
    @property
    def limits_mm(self) -> tuple[float, float]:
        return self._limits_mm

    @property
    def position_mm(self) -> float:
        """`POS?` of the axis."""
        return self._value("POS?")

    @property
    def target_mm(self) -> float:
        """`MOV?`: the commanded target."""
        return self._value("MOV?")

    @property
    def is_referenced(self) -> bool:
        """`FRF?` and `SVO?` both 1."""
        return bool(self._value("FRF?")) and bool(self._value("SVO?"))

    @property
    def on_target(self) -> bool:
        """`ONT?` of the axis."""
        return bool(self._value("ONT?"))

    @property
    def velocity_mm_s(self) -> float:
        """`VEL?`: the velocity of the next moves."""
        return self._value("VEL?")

    def set_velocity(self, velocity_mm_s: float) -> None:
        """`VEL`; the controller refuses a velocity beyond its maximum (error 8)."""
        if not (math.isfinite(velocity_mm_s) and velocity_mm_s > 0):
            raise ValueError(f"{self.name}: velocity {velocity_mm_s!r} mm/s must be positive")
        self._command(f"VEL {self.axis} {velocity_mm_s:.6f}")

    def reference(self) -> None:
        """Servo on, start `reference_mode` (FRF, FNL or FPL) and block until referenced.

        Polls `#7` (busy while referencing) and `FRF?`. Raises `DeviceTimeout` after
        `reference_timeout_s` (every axis on the port stopped), `ControllerError` if refused,
        and `ReferencingFailed` if the controller is ready but the axis not referenced: at
        once when `ERR?` then holds an error (the move was stopped, a switch not found), or
        when `FRF?` still says 0 `REFERENCE_RESULT_WAIT_S` later (it may lag `#7`: PI's own
        library polls it after ready).
        """
        self._command(f"SVO {self.axis} 1")
        self._command(f"{self.reference_mode} {self.axis}")
        deadline = time.monotonic() + self.reference_timeout_s
        ready_since = None
        while True:
            if self.connection.is_ready(self.target):
                if self._value("FRF?"):
                    return
                code = 0
                if ready_since is None:
                    ready_since = time.monotonic()
                    code = self.connection.read_error(self.target)
                if code != 0 or time.monotonic() - ready_since >= REFERENCE_RESULT_WAIT_S:
                    raise ReferencingFailed(
                        f"{self.name}: {self.reference_mode} ended but the axis is not "
                        f"referenced (ERR? {code}: {meaning(code)}); check the stage's "
                        "reference/limit switch and cabling")
            else:
                # Busy (again): a ready seen before the controller took up the referencing
                # does not start the wait for `FRF?`, which counts from the ready that ends it.
                ready_since = None
            if time.monotonic() >= deadline:
                self._stop_every_axis()
                raise DeviceTimeout(
                    f"{self.name}: referencing ({self.reference_mode}) did not finish within "
                    f"{self.reference_timeout_s:g} s; every axis on {self.connection.port} was "
                    "stopped. Check that the stage moves freely, then reference again"
                )
            time.sleep(self.poll_interval_s)

    def _start_move(self, target_mm: float, velocity_mm_s: float | None) -> None:
        with self.connection.lock:
            if velocity_mm_s is not None:
                self.set_velocity(velocity_mm_s)
            self._command(f"MOV {self.axis} {target_mm:.6f}")
            self._move_target_mm = float(target_mm)

    def wait(self, timeout_s: float | None = None) -> float:
        """Poll `ONT?` and then `ERR?` until on target; return `POS?`.

        Raises `ControllerError` at the first poll whose `ERR?` is not 0 (e.g. -1024, a
        following error: the controller stopped the axis and switched its servo off; or 10,
        someone else stopped it), having stopped every axis on the port; its message names
        the stage, the move and the position. The error register is the controller's, so on
        a multi-axis controller the error may belong to another of its axes. Raises
        `DeviceTimeout` after `timeout_s` (default `move_timeout_s`), having stopped every
        axis on the port.
        """
        timeout = self.move_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        while True:
            arrived = self.on_target
            self._check_error_while_moving()  # after ONT?: an error before arrival is seen
            if arrived:
                break
            if time.monotonic() >= deadline:
                self._stop_every_axis()
                raise DeviceTimeout(
                    f"{self.name}: not on target within {timeout:g} s (position "
                    f"{self._safe_position()}); every axis on {self.connection.port} was stopped. "
                    "Check for a blocked carriage or a too low velocity"
                )
            time.sleep(self.poll_interval_s)
        return self.position_mm

    def stop(self) -> None:
        """`HLT` the axis and clear the error 10 it sets.

        Raises `ControllerError` for any other error code, and the connection's errors when
        the line fails (then the axis could not be stopped from here).
        """
        with self.connection.lock:
            self.send_halt()
            self.check_halt()

    def send_halt(self) -> None:
        """The first half of `stop`: send `HLT` and wait for nothing, so that a bench stops
        all its axes before it waits for any controller's answer (a silent one would
        otherwise hold up the stop of the others by a timeout)."""
        self.connection.send(f"HLT {self.axis}", self.target)

    def check_halt(self) -> None:
        """The second half of `stop`: read `ERR?` after `send_halt` (see `stop`)."""
        code = self.connection.read_error(self.target)
        if code not in (0, STOPPED_BY_COMMAND):
            raise controller_error(code, f"{self.name}: after HLT")

    def close(self) -> None:
        """Stop the axis (best effort) and give back the connection share. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.connection.is_open:
                self.stop()
        except DeviceError as exc:
            log.warning("%s: could not stop on close: %s", self.name, exc)
        finally:
            if self._owns_connection:
                self.connection.release()

    # ------------------------------------------------------------------ helpers
    def _command(self, cmd: str) -> None:
        self.connection.command(cmd, self.target, context=f"{self.name}: {cmd!r}")

    def _value(self, query: str) -> float:
        """The value of `<query> <axis>`, answered as `<axis>=<value>`."""
        line = self.connection.query_one(f"{query} {self.axis}", self.target)
        key, sep, value = line.partition("=")
        try:
            if not sep or key.strip() != self.axis:
                raise ValueError
            return float(value)
        except ValueError:
            self.connection.emergency_stop()
            raise GCSProtocolError(
                f"{self.name}: {query} answered {line!r}, expected '{self.axis}=<number>'"
            ) from None

    def _check_error_while_moving(self) -> None:
        code = self.connection.read_error(self.target)
        if not code:
            return
        self._stop_every_axis()
        move = ("the wait for on-target" if self._move_target_mm is None
                else f"the move to {self.describe_mm(self._move_target_mm)}")
        raise controller_error(
            code, f"{self.name}: during {move}, at position {self._safe_position()}; every axis "
                  f"on {self.connection.port} was stopped")

    def _stop_every_axis(self) -> None:
        try:
            self.connection.stop_all()
        except DeviceError as exc:
            log.error("%s: stopping every axis failed: %s", self.name, exc)

    def _safe_position(self) -> str:
        try:
            return self.describe_mm(self.position_mm)
        except DeviceError:
            return "unknown"
