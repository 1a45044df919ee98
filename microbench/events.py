"""What the session loop announces, and the sink protocol of those who listen.

The loop knows only this interface: it hands every event to every sink in the order they were
attached. A sink that keeps state needed to resume (the recorder's position) returns it from
`checkpoint_state()`; the loop stores it in the checkpoint and hands it back on resume.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from drivers.types import Frame, Observation, PushReport
from replay.records import EpisodeRecord, SnapshotRecord, StepRecord


@dataclass(frozen=True)
class SessionStarted:
    session_id: str
    learner: str
    n_states: int
    n_actions: int
    episodes: int
    start_episode: int
    resumed: bool
    config_toml: str
    seed: int
    geometry: dict | None = None  # BenchGeometry.to_dict() of the bench (None: the design's)
    frames_before: int = 0  # frames the session observed before this run (a resumed one's)
    global_step: int = 0  # the global step the next push belongs to (a resumed one's)


@dataclass(frozen=True)
class FrameObserved:
    """Every observation: episode resets, the frame after each push, the frame a lost part
    was found in again (`step` that of the lost push) and, on a session resumed on a bench
    without virtual time, the part observed again before the first push (`step` the next
    step's)."""

    frame: Frame
    observation: Observation
    episode: int
    step: int


@dataclass(frozen=True)
class PushDone:
    """A push; `step` is negative for the pushes of a reset (-n .. -1).

    `lost`: the learner never got its outcome (the part was not found after it, or a stop
    request aborted it); the learner chose it, so a step of the same number follows. The
    frame the part was found in again follows as a `FrameObserved` of the same step (for an
    aborted push: when the session is resumed)."""

    report: PushReport
    episode: int
    step: int
    lost: bool = False


@dataclass(frozen=True)
class StepDone:
    record: StepRecord
    report: PushReport
    before: Observation
    after: Observation


@dataclass(frozen=True)
class EpisodeEnded:
    record: EpisodeRecord
    snapshot: SnapshotRecord


@dataclass(frozen=True)
class CheckpointWritten:
    path: str
    episode: int
    global_step: int


@dataclass(frozen=True)
class SessionEnded:
    """The session finished (or was interrupted: `interrupted`)."""

    steps_per_episode: list[int]
    q: np.ndarray = field(repr=False)
    interrupted: bool
    checkpoint_npz: bytes = field(repr=False)
    time_ns: int


Event = (SessionStarted | FrameObserved | PushDone | StepDone | EpisodeEnded | CheckpointWritten
         | SessionEnded)


@runtime_checkable
class Sink(Protocol):
    """Listens to a session. `handle` must not raise for events it does not care about."""

    name: str

    def handle(self, event: Event) -> None: ...

    def checkpoint_state(self) -> dict | None:
        """JSON-able state to store in a checkpoint (None if there is nothing)."""
        ...

    def close(self) -> None: ...


class StatelessSink:
    """Base of a sink that keeps nothing in a checkpoint and holds nothing to release: it
    supplies `checkpoint_state` (None) and `close` (nothing to do); a subclass sets `name`
    and writes `handle`."""

    name = "sink"

    def handle(self, event: Event) -> None:
        """Ignore every event (override)."""

    def checkpoint_state(self) -> None:
        return None

    def close(self) -> None:
        """Nothing to release."""
