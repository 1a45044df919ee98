"""What goes on the wire: topics, schemas, metadata names, protobuf <-> record conversion.

Frames go on `/camera/image` as `foxglove.RawImage` (mono8, step = width) or as lossless
`foxglove.CompressedImage` (format "png"), so that Foxglove and Rerun show them as images; the
other topics carry our own `microbench.*` messages (replay/proto). Each schema is registered
with its full protobuf FileDescriptorSet, which is what viewers decode with.

`SCHEMA_VERSION` is written in the `microbench.session` metadata record of every file; a
reader reads the versions in `READABLE_SCHEMA_VERSIONS` and refuses any other. Bump it when a
message changes; drop a version from the readable ones only when it changed incompatibly.
Version 2 added `Push.lost` (a push whose outcome the learner never got, followed by the frame
the part was found in again, and a bare frame within an episode where a resumed session looked
again); version 1 files read as version 2 files without lost pushes.

Conversion functions raise `ValueError` (or protobuf's DecodeError, a subclass of Exception)
on bad data; the reader turns those into `RecordingError` naming the file, offset and topic.
"""

from __future__ import annotations

import struct
import zlib
from functools import cache

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap_protobuf.schema import build_file_descriptor_set

from drivers.types import Action, Frame, PushReport

from .proto import microbench_recording_pb2 as pb
from .records import EpisodeRecord, PushRecord, SnapshotRecord, StepRecord, q_sha256

SCHEMA_VERSION = 2
#: The session loop's rules a recording was made under (`session_rules` in the session record;
#: absent: 1), which strict replay must follow to take the same steps. 1: a lost push, or a
#: re-observation, that found the part on the goal did not end the episode (the learner acted
#: from the goal); 2: it ends the episode there; 3: a reset by pushes that leaves the part on
#: the goal makes another round of them (`microbench.session.MAX_RESET_ROUNDS` at most), where
#: under 1 and 2 the episode started on the goal and ended with 0 steps; and `stmq-goal`'s
#: initial values are in the task's (calibrated) pixels, not the design's px/mm.
SESSION_RULES = 3
READABLE_SCHEMA_VERSIONS = (1, 2)

TOPIC_FRAME = "/camera/image"
TOPIC_PUSH = "/bench/push"
TOPIC_STEP = "/session/step"
TOPIC_EPISODE = "/session/episode"
TOPIC_SNAPSHOT = "/learner/snapshot"
TOPICS = (TOPIC_FRAME, TOPIC_PUSH, TOPIC_STEP, TOPIC_EPISODE, TOPIC_SNAPSHOT)

FRAME_ID = "camera"
FRAME_FORMATS = ("raw", "png")

# MCAP metadata record names.
META_SESSION = "microbench.session"  # session_id, segment, schema_version, learner, seed, ...
META_CONFIG = "microbench.config"  # {"toml": configuration text}
META_VERSIONS = "microbench.versions"  # {package: version}
META_GEOMETRY = "microbench.geometry"  # {"json": the bench's BenchGeometry.to_dict() as JSON}
# {"json": the damaged records `recover --skip-damaged` skipped, a JSON list (replay/recover.py)}
META_GAPS = "microbench.gaps"
RESERVED_PREFIX = "microbench."

MESSAGE_CLASSES = {
    TOPIC_PUSH: pb.Push,
    TOPIC_STEP: pb.Step,
    TOPIC_EPISODE: pb.Episode,
    TOPIC_SNAPSHOT: pb.LearnerSnapshot,
}


def frame_message_class(frame_format: str):
    """The foxglove message class for frames in `frame_format` ("raw" or "png")."""
    if frame_format == "raw":
        return RawImage
    if frame_format == "png":
        return CompressedImage
    raise ValueError(f"frame_format must be one of {FRAME_FORMATS}, got {frame_format!r}")


def schema_name(topic: str, frame_format: str = "raw") -> str:
    """The protobuf full name of the messages on `topic`."""
    if topic == TOPIC_FRAME:
        return frame_message_class(frame_format).DESCRIPTOR.full_name
    return MESSAGE_CLASSES[topic].DESCRIPTOR.full_name


@cache
def schema_data(message_class) -> bytes:
    """Serialized FileDescriptorSet of `message_class` and its dependencies (MCAP schema data)."""
    return build_file_descriptor_set(message_class).SerializeToString()


# ----------------------------------------------------------------------------------- frames


def _timestamp_parts(time_ns: int) -> tuple[int, int]:
    seconds, nanos = divmod(int(time_ns), 1_000_000_000)
    return seconds, nanos


def check_frame_image(image: np.ndarray) -> np.ndarray:
    """The image as a C-contiguous 2-D uint8 array; ValueError if it is not mono8."""
    if image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError(
            f"a frame must be a 2-D uint8 (mono8) image, got dtype {image.dtype} shape {image.shape}"
        )
    return np.ascontiguousarray(image)


def frame_to_raw_image(frame: Frame) -> RawImage:
    image = check_frame_image(frame.image)
    seconds, nanos = _timestamp_parts(frame.time_ns)
    msg = RawImage(
        frame_id=FRAME_ID,
        width=image.shape[1],
        height=image.shape[0],
        encoding="mono8",
        step=image.shape[1],
        data=image.tobytes(),
    )
    msg.timestamp.seconds = seconds
    msg.timestamp.nanos = nanos
    return msg


def raw_image_to_frame(msg: RawImage, sequence: int) -> Frame:
    if msg.encoding != "mono8":
        raise ValueError(f"expected a mono8 RawImage, got encoding {msg.encoding!r}")
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    if step < width or len(msg.data) != step * height:
        raise ValueError(
            f"RawImage of {width}x{height}, step {step}, holds {len(msg.data)} bytes "
            f"(expected {step * height})"
        )
    image = np.frombuffer(msg.data, dtype=np.uint8).reshape(height, step)[:, :width]
    time_ns = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    return Frame(image=image, time_ns=int(time_ns), sequence=int(sequence))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_png(image: np.ndarray, level: int = 1) -> bytes:
    """A lossless 8-bit greyscale PNG of `image` (filter type 0 on every row)."""
    image = check_frame_image(image)
    height, width = image.shape
    rows = np.zeros((height, width + 1), dtype=np.uint8)
    rows[:, 1:] = image
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
        + _png_chunk(b"IEND", b"")
    )


def decode_png(data: bytes) -> np.ndarray:
    """The image of an 8-bit greyscale, non-interlaced PNG whose rows use filter type 0
    (what `encode_png` writes). ValueError for anything else."""
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError("not a PNG (bad signature)")
    pos, idat, header = len(_PNG_SIGNATURE), [], None
    while pos + 12 <= len(data):
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            raise ValueError("PNG chunk runs past the end of the data")
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if crc != zlib.crc32(kind + body):
            raise ValueError(f"PNG chunk {kind!r} fails its CRC")
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None:
        raise ValueError("PNG without IHDR")
    width, height, depth, colour, _, _, interlace = header
    if (depth, colour, interlace) != (8, 0, 0):
        raise ValueError(
            f"only 8-bit greyscale non-interlaced PNG is supported, got depth {depth}, "
            f"colour type {colour}, interlace {interlace}"
        )
    expected = height * (width + 1)
    dec = zlib.decompressobj()
    raw = dec.decompress(b"".join(idat), expected)
    if len(raw) != expected:
        raise ValueError(f"PNG data holds {len(raw)} bytes, expected {expected}")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, width + 1)
    if rows[:, 0].any():
        raise ValueError("PNG rows use filters other than type 0 (not written by microbench)")
    return rows[:, 1:].copy()


def frame_to_compressed_image(frame: Frame) -> CompressedImage:
    seconds, nanos = _timestamp_parts(frame.time_ns)
    msg = CompressedImage(frame_id=FRAME_ID, format="png", data=encode_png(frame.image))
    msg.timestamp.seconds = seconds
    msg.timestamp.nanos = nanos
    return msg


def compressed_image_to_frame(msg: CompressedImage, sequence: int) -> Frame:
    if msg.format.lower() != "png":
        raise ValueError(f"expected a png CompressedImage, got format {msg.format!r}")
    time_ns = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    return Frame(image=decode_png(msg.data), time_ns=int(time_ns), sequence=int(sequence))


# --------------------------------------------------------------------------- our messages


def push_to_message(report: PushReport, episode: int, step: int, lost: bool = False) -> pb.Push:
    a = report.action
    return pb.Push(
        episode=int(episode),
        step=int(step),
        action_index=a.index,
        stage=int(a.stage),
        long=bool(a.long),
        contact=bool(report.contact),
        commanded_approach_mm=report.commanded_approach_mm,
        commanded_push_mm=report.commanded_push_mm,
        commanded_retract_mm=report.commanded_retract_mm,
        reached_approach_mm=report.reached_approach_mm,
        reached_push_mm=report.reached_push_mm,
        reached_retract_mm=report.reached_retract_mm,
        approach_s=report.approach_s,
        push_s=report.push_s,
        retract_s=report.retract_s,
        start_time_ns=int(report.start_time_ns),
        end_time_ns=int(report.end_time_ns),
        moved_px=report.moved_px,
        lost=bool(lost),
    )


def message_to_push(msg: pb.Push) -> PushRecord:
    action = Action.from_index(msg.action_index)
    if (action.stage, action.long) != (msg.stage, msg.long):
        raise ValueError(
            f"push action index {msg.action_index} disagrees with stage {msg.stage} long {msg.long}"
        )
    report = PushReport(
        action=action,
        contact=msg.contact,
        commanded_approach_mm=msg.commanded_approach_mm,
        commanded_push_mm=msg.commanded_push_mm,
        commanded_retract_mm=msg.commanded_retract_mm,
        reached_approach_mm=msg.reached_approach_mm,
        reached_push_mm=msg.reached_push_mm,
        reached_retract_mm=msg.reached_retract_mm,
        approach_s=msg.approach_s,
        push_s=msg.push_s,
        retract_s=msg.retract_s,
        start_time_ns=msg.start_time_ns,
        end_time_ns=msg.end_time_ns,
        moved_px=msg.moved_px,
    )
    return PushRecord(episode=msg.episode, step=msg.step, report=report, lost=bool(msg.lost))


_STEP_FIELDS = tuple(StepRecord.__dataclass_fields__)
_EPISODE_FIELDS = tuple(EpisodeRecord.__dataclass_fields__)


def step_to_message(rec: StepRecord) -> pb.Step:
    return pb.Step(
        episode=int(rec.episode),
        step=int(rec.step),
        global_step=int(rec.global_step),
        state=int(rec.state),
        action=int(rec.action),
        reward=float(rec.reward),
        next_state=int(rec.next_state),
        terminal=bool(rec.terminal),
        x_px=float(rec.x_px),
        y_px=float(rec.y_px),
        next_x_px=float(rec.next_x_px),
        next_y_px=float(rec.next_y_px),
        frame_sequence=int(rec.frame_sequence),
        next_frame_sequence=int(rec.next_frame_sequence),
        time_ns=int(rec.time_ns),
    )


def message_to_step(msg: pb.Step) -> StepRecord:
    return StepRecord(**{name: getattr(msg, name) for name in _STEP_FIELDS})


def episode_to_message(rec: EpisodeRecord) -> pb.Episode:
    return pb.Episode(
        index=int(rec.index),
        steps=int(rec.steps),
        discounted_return=float(rec.discounted_return),
        gamma=float(rec.gamma),
        start_state=int(rec.start_state),
        reached_goal=bool(rec.reached_goal),
        time_ns=int(rec.time_ns),
    )


def message_to_episode(msg: pb.Episode) -> EpisodeRecord:
    return EpisodeRecord(**{name: getattr(msg, name) for name in _EPISODE_FIELDS})


def snapshot_to_message(rec: SnapshotRecord) -> pb.LearnerSnapshot:
    data = np.ascontiguousarray(rec.q, dtype="<f8").tobytes()
    return pb.LearnerSnapshot(
        episode=int(rec.episode),
        global_step=int(rec.global_step),
        n_states=rec.n_states,
        n_actions=rec.n_actions,
        q_float64=data,
        q_sha256=q_sha256(rec.q),
        time_ns=int(rec.time_ns),
    )


def message_to_snapshot(msg: pb.LearnerSnapshot) -> SnapshotRecord:
    n_states, n_actions = int(msg.n_states), int(msg.n_actions)
    if n_states < 0 or n_actions < 0 or len(msg.q_float64) != 8 * n_states * n_actions:
        raise ValueError(
            f"snapshot of {n_states}x{n_actions} holds {len(msg.q_float64)} bytes of Q "
            f"(expected {8 * n_states * n_actions})"
        )
    q = np.frombuffer(msg.q_float64, dtype="<f8").reshape(n_states, n_actions)
    rec = SnapshotRecord(
        episode=msg.episode, global_step=msg.global_step, q=q, time_ns=msg.time_ns
    )
    if rec.q_sha256 != msg.q_sha256:
        raise ValueError(f"snapshot Q sha256 {rec.q_sha256} differs from recorded {msg.q_sha256}")
    return rec
