"""The device layer: Camera, Stage and Bench contracts and their backends.

Imports none of microbench's other packages.
"""

from .errors import (
    BackendError,
    ControllerError,
    DeviceConnectionError,
    DeviceError,
    DeviceTimeout,
    FrameSizeChanged,
    LimitError,
    NotFoundKind,
    NotReferencedError,
    PartNotFound,
)
from .protocols import Bench, Camera, Stage
from .types import N_ACTIONS, N_PUSHERS, Action, Frame, Location, Observation, PushReport

__all__ = [
    "Action", "BackendError", "Bench", "Camera", "ControllerError", "DeviceConnectionError",
    "DeviceError", "DeviceTimeout", "Frame", "FrameSizeChanged", "LimitError", "Location", "N_ACTIONS", "N_PUSHERS",
    "NotFoundKind", "NotReferencedError", "Observation", "PartNotFound", "PushReport", "Stage",
]
