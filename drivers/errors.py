"""Typed errors of the device layer.

Every message says what happened and what to do about it. Callers catch the base
`DeviceError` to stop a bench safely, or a subclass to handle one condition.
"""

from __future__ import annotations

from enum import Enum
from typing import Any


def _rebuilt(cls: type, args: tuple, state: dict[str, Any]) -> BaseException:
    """An exception of `cls` with `args` and the attributes `state`, made without calling its
    `__init__` (`PicklesByState`)."""
    error = cls.__new__(cls, *args)
    error.args = args
    error.__dict__.update(state)
    return error


class PicklesByState:
    """Mixin for an exception whose `__init__` takes other arguments than its message.

    Python pickles an exception as `cls(*args)`, its message, which such an `__init__`
    refuses (or wraps once more): an error raised in a worker process (an experiment's run,
    a Dask task) then reached the parent as "a worker process died". With this mixin first
    among its bases, an exception pickles as its `args` and attributes, and unpickles as
    itself, its message and every attribute the same."""

    def __reduce__(self):
        return (_rebuilt, (type(self), self.args, dict(self.__dict__)))


class DeviceError(PicklesByState, Exception):
    """Base class of every error raised by a camera, a stage or a bench.

    `unstopped_axes`: the stages a bench could not stop after this error (their port failed
    or hung), by name; empty when every axis was stopped (`drivers.bench.stop_after_error`).
    """

    unstopped_axes: tuple[str, ...] = ()


class DeviceTimeout(DeviceError, TimeoutError):
    """A device did not answer, or a move did not finish, within the configured time."""


class DeviceConnectionError(DeviceError, ConnectionError):
    """A port or camera could not be opened, or vanished while in use."""


class FrameSizeChanged(DeviceConnectionError):
    """A camera source delivered a frame of another size than its first: a camera that
    changed resolution, or an image of a folder, sequence or video that does not fit the
    others. Nothing after it is read (a ROI and a calibration hold for one size only)."""


class ControllerError(DeviceError):
    """A motion controller reported an error code.

    `code` is the controller's number (for PI GCS, the value read with ERR?), and
    `meaning` its description from the controller's manual.
    """

    def __init__(self, code: int, meaning: str, context: str = "") -> None:
        self.code = int(code)
        self.meaning = meaning
        self.context = context
        where = f" ({context})" if context else ""
        super().__init__(f"controller error {self.code}: {meaning}{where}")


class LimitError(DeviceError, ValueError):
    """A target lies outside a stage's soft limits; nothing was moved."""


class NotReferencedError(DeviceError):
    """A stage was asked to move before it was referenced and servoed."""


class NotFoundKind(str, Enum):
    """Why the part was not located, as `PartNotFound.kind`: the locator's tests, in the order
    it makes them (`drivers.locator.PartLocator.locate`), and the causes that are not the
    locator's."""

    NOT_MONO8 = "not-mono8"  # the frame is not 8-bit grey
    NO_CONTRAST = "no-contrast"  # its grey levels span less than locator.min_contrast
    NO_BLOB = "no-blob"  # no dark blob larger than locator.speck_area_px
    SEVERAL_BLOBS = "several-blobs"  # more than one blob of the part's area
    CUT_BY_EDGE = "cut-by-edge"  # the part's blob touches the frame's edge
    TOO_SMALL = "too-small"  # the largest blob's area is under locator.min_area_fraction's
    TOO_LARGE = "too-large"  # every blob's area is over locator.max_area_fraction's
    NO_DARKNESS = "no-darkness"  # the blob holds no grey level below the threshold
    RECORDED = "recorded"  # a replayed recording lost the part there
    OTHER = "other"  # a backend's own reason (a plugin's)


class PartNotFound(DeviceError):
    """The part could not be located in a frame; `reason` says why, in words (with what to
    do), and `kind` which case it is (`NotFoundKind`), for a caller that acts on it.

    Raised by a push, `report` is that push's `PushReport` (its `moved_px` NaN): after it, the
    part not found in the frame and the stages did move; before it (the bench looking again
    after retracting a tip), a report of no push (`contact` False, its positions NaN, no
    duration) and nothing moved. None when raised by `observe` alone.
    """

    def __init__(self, reason: str, report=None, kind: NotFoundKind = NotFoundKind.OTHER) -> None:
        self.reason = reason
        self.report = report
        self.kind = NotFoundKind(kind)
        super().__init__(f"part not found: {reason}")


class PushAborted(DeviceError):
    """A push was stopped on request (`GenericBench.abort()`: Ctrl-C, SIGTERM): every axis
    was halted and no further move is commanded until `clear_abort()`.

    `report` is the `PushReport` of what was done: the phases not reached have NaN positions
    and zero durations, `end_time_ns` is when the push stopped, `moved_px` is NaN.
    """

    def __init__(self, message: str, report=None) -> None:
        self.report = report
        super().__init__(message)


class BackendError(DeviceError, LookupError):
    """An unknown backend name, or a backend that cannot be built from its configuration."""


class BackendRefusal(BackendError, ValueError):
    """A plugin backend's own refusal of a value (its factory's or `check_argument`'s
    ValueError), named with its entry point: a `BackendError`, and still the `ValueError` the
    plugin raised, for code that catches that."""


class StageSettingError(BackendError):
    """A stage setting its controller cannot take: `setting` is "axis" (an axis the
    controller lacks) or "soft_limits" (reversed, or off the controller's travel). The message
    says what the controller has; the caller that read the setting names its key."""

    def __init__(self, message: str, setting: str) -> None:
        super().__init__(message)
        self.setting = setting
