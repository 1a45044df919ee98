"""The recording format: one MCAP file per session segment (protobuf encoding).

    from replay import SessionRecorder, open_recording, recover, describe

Modules, one job each: records (the values recorded), schema (topics, protobuf conversion,
SCHEMA_VERSION), writer (SessionRecorder), reader (open_recording), recover, describe,
benchmark (write cost per step), errors (RecordingError, ReplayError, ReplayDivergence,
UnrecordedTransition).

Replay: script (a recording as resets, steps and episode ends), settings (the recorded
bench settings), strict (StrictReplayBench), model (EmpiricalModel),
counterfactual (CounterfactualBench), backend (the `replay:PATH` backend, registered with
drivers.backends when this package is imported). Strict replay's throughput is measured by
`microbench.replay_cmd.run_replay_benchmark`.
"""

from .describe import describe
from .backend import build_replay_bench
from .counterfactual import CounterfactualBench
from .errors import (RecordingError, ReplayDivergence, ReplayError, ReplaySpecError,
                     UnrecordedTransition)
from .model import EmpiricalModel
from .reader import Attachment, Recording, TruncatedRecordingWarning, find_segments, open_recording
from .records import EpisodeRecord, PushRecord, RecorderPosition, SnapshotRecord, StepRecord
from .recover import RecoveryReport, recover
from .schema import SCHEMA_VERSION
from .strict import StrictReplayBench
from .writer import SessionRecorder, segment_path

__all__ = [
    "SCHEMA_VERSION",
    "Attachment",
    "CounterfactualBench",
    "EmpiricalModel",
    "EpisodeRecord",
    "PushRecord",
    "RecorderPosition",
    "Recording",
    "RecordingError",
    "RecoveryReport",
    "ReplayDivergence",
    "ReplayError",
    "ReplaySpecError",
    "SessionRecorder",
    "SnapshotRecord",
    "StrictReplayBench",
    "StepRecord",
    "TruncatedRecordingWarning",
    "UnrecordedTransition",
    "build_replay_bench",
    "describe",
    "find_segments",
    "open_recording",
    "recover",
    "segment_path",
]
