"""`recover(src, dst) -> RecoveryReport`: rewrite a cut or damaged recording as a valid one.

Contract
--------
- `src` is one segment file of ours (else RecordingError, as open_recording). It is read with
  the streaming scan up to its end, its cut (a crash), or its first corrupted record: a
  malformed record, or a message of ours that does not decode (every one is decoded, so that
  `dst` reads); nothing from there on is kept.
- `dst` receives a valid, indexed MCAP file (summary, chunk/message/attachment/metadata
  indexes, footer) that any MCAP reader opens: the same metadata records (so segment
  and resume information are kept), schemas and channels, every attachment read, and every
  message except those of incomplete steps. A step is complete when its step record, its push
  (same episode and step) and its frame (sequence = next_frame_sequence) are all present.
  Pushes that belong to no step are kept with their frames when they precede the last complete
  step or episode end: reset pushes (negative step) and lost pushes (`Push.lost`), so that a
  recovered recording of a bench reset by pushes still replays strictly, and an episode that
  ended after its last step (a lost push, or a second look, that found the part on the goal)
  keeps what ended it, as the checkpoint at its end counted.
  Dropped: incomplete step records, step pushes of no complete step, and pushes and frames
  logged after the last complete step and the last episode end (the step in flight).
  Episode and snapshot records are kept, and so are messages on topics this version does not
  read (another tool's; copied as they are, counted in `kept` under their topic). No CRC
  covers a channel record: a file where one of our topics has no channel and messages come
  on a topic we do not read (a flipped bit in a topic name) raises RecordingError and nothing
  is written, rather than dropping those messages. The same rules apply to a file that was
  closed properly (e.g. on Ctrl-C in the middle of a step).
- Log times, publish times and sequences are copied unchanged. `dst` is written to a
  temporary file beside it, synced, and renamed (the folder synced after), so it never holds
  half a file and survives a power cut once `recover` returns; `dst` may not be `src`.
  Existing `dst` is replaced only with `overwrite=True` (FileExistsError otherwise).
- Memory stays small: two passes over `src`, keeping only step keys and frame sequences.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from . import _scan
from . import schema as S
from .durable import fsync_folder
from .errors import RecordingError
from .reader import (_read_head, check_channel, check_recording_path,
                     damaged_channel_error, decode_message)


@dataclass
class RecoveryReport:
    """What `recover` did. `ended` is how src ended: "complete", "truncated" or "corrupt";
    `offset` and `reason` say where and why for the last two."""

    src: str
    dst: str
    ended: str
    offset: int | None
    reason: str
    steps_kept: int
    steps_dropped: int
    kept: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    attachments_kept: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _messages(path: Path):
    """(ordinal, topic, msg_class, event) for each message of ours, plus other events."""
    schemas, channels = {}, {}
    ordinal = 0
    for event in _scan.scan(path):
        kind = event[0]
        if kind == "schema":
            schemas[event[2].id] = event[2]
        elif kind == "channel":
            channels[event[2].id] = check_channel(path, event[1], event[2], schemas)
        elif kind == "message":
            entry = channels.get(event[2])
            if entry is None:
                # A message on a channel never defined: treat as corruption, stop here.
                yield ("end", "corrupt", event[1], f"message on unknown channel {event[2]}")
                return
            yield ("message", ordinal, entry[0], entry[1], event)
            ordinal += 1
            continue
        if kind in ("complete", "truncated", "corrupt", "foreign"):
            yield ("end", kind, event[1], event[2] if len(event) > 2 else "")
            return
        yield ("other", event)


def recover(src: str | Path, dst: str | Path, *, overwrite: bool = False) -> RecoveryReport:
    """Rewrite `src` into a valid, indexed `dst` keeping every complete step (module doc)."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"recover needs another destination than its source {src}")
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists; pass overwrite=True to replace it")
    check_recording_path(src)
    _read_head(src)  # identity and schema version, RecordingError if not ours

    # Pass 1: which steps are complete, and where the file stops being readable: its end, or
    # the first message of ours that does not decode (pass 2 copies nothing from there on).
    steps = []  # (ordinal, (episode, step), next_frame_sequence)
    push_keys: set[tuple[int, int]] = set()
    stepless_pushes: set[int] = set()  # ordinals of reset and lost pushes
    frame_seqs: set[int] = set()
    ended = ("complete", None, "")
    stop = None  # the ordinal of the message that does not decode
    last_episode_end = -1  # the ordinal of the last episode end or snapshot
    ours: set[str] = set()  # our topics that have a channel
    others: dict[str, int] = {}  # messages on topics we do not read
    try:
        for item in _messages(src):
            if item[0] == "end":
                ended = item[1:]
                break
            if item[0] == "other" and item[1][0] == "channel" and item[1][2].topic in S.TOPICS:
                ours.add(item[1][2].topic)
            if item[0] != "message":
                continue
            _, ordinal, topic, cls, event = item
            if cls is None:
                others[topic] = others.get(topic, 0) + 1
                continue
            try:
                rec = decode_message(src, event[1], topic, cls, event[6], event[5],
                                     hint="nothing from this message on is kept")
            except RecordingError as exc:
                ended = ("corrupt", event[1], str(exc))
                stop = ordinal
                break
            if topic == S.TOPIC_FRAME:
                frame_seqs.add(event[5])
            elif topic in (S.TOPIC_EPISODE, S.TOPIC_SNAPSHOT):
                last_episode_end = ordinal
            elif topic in (S.TOPIC_PUSH, S.TOPIC_STEP):
                if topic == S.TOPIC_PUSH:
                    push_keys.add((rec.episode, rec.step))
                    if rec.step < 0 or rec.lost:
                        stepless_pushes.add(ordinal)
                else:
                    steps.append((ordinal, (rec.episode, rec.step), rec.next_frame_sequence))
    except OSError as exc:
        raise RecordingError(f"cannot read the file ({exc})", path=src) from None
    if ended[0] == "foreign":
        raise RecordingError(f"{ended[2]}; not a microbench recording", path=src, offset=ended[1])
    missing = [t for t in S.TOPICS if t not in ours]
    if missing and others:
        listed = ", ".join(f"{t} ({n} messages)" for t, n in sorted(others.items()))
        raise damaged_channel_error(src, missing, listed,
                                    "recovering would drop them: nothing was written")
    complete = {
        ordinal for ordinal, key, nxt in steps if key in push_keys and nxt in frame_seqs
    }
    complete_keys = {key for ordinal, key, _ in steps if ordinal in complete}
    referenced_frames = {nxt for ordinal, _, nxt in steps if ordinal in complete}
    # What follows both the last complete step and the last episode end is the step in flight.
    settled = max(max(complete) if complete else -1, last_episode_end)

    # Pass 2: copy what is kept.
    kept = {t: 0 for t in S.TOPICS}
    dropped = {t: 0 for t in S.TOPICS}
    attachments = 0
    tmp = dst.with_name(dst.name + ".recovering")
    with open(tmp, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        schemas: dict[int, object] = {}
        started = False
        try:
            for item in _messages(src):
                if item[0] == "end":
                    break
                if item[0] == "other":
                    event = item[1]
                    kind = event[0]
                    if kind == "header":
                        writer.start(profile=event[2].profile, library=event[2].library)
                        started = True
                    elif kind == "metadata":
                        writer.add_metadata(event[2], event[3])
                    elif kind == "attachment":
                        a = event[2]
                        writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
                        attachments += 1
                    elif kind == "schema":
                        schemas[event[2].id] = event[2]
                    elif kind == "channel":
                        ch = event[2]
                        schema = schemas.get(ch.schema_id)
                        if ch.schema_id not in schema_ids and schema is not None:
                            schema_ids[ch.schema_id] = writer.register_schema(
                                schema.name, schema.encoding, schema.data
                            )
                        channel_ids[ch.id] = writer.register_channel(
                            ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                            dict(ch.metadata),
                        )
                    continue
                _, ordinal, topic, cls, event = item
                if stop is not None and ordinal >= stop:
                    break  # the message that does not decode: pass 1 read no further
                if ordinal > settled and topic in (S.TOPIC_FRAME, S.TOPIC_PUSH, S.TOPIC_STEP):
                    keep = False  # the step in flight
                elif cls is None:
                    keep = True  # a topic we do not read: copied as it is
                elif topic == S.TOPIC_STEP:
                    keep = ordinal in complete
                elif topic == S.TOPIC_PUSH:
                    keep = ordinal in stepless_pushes or _push_key(src, event, cls) in complete_keys
                elif topic == S.TOPIC_FRAME:
                    keep = ordinal < settled or event[5] in referenced_frames
                else:
                    keep = True
                counts = kept if keep else dropped
                counts[topic] = counts.get(topic, 0) + 1
                if keep:
                    _, _, channel_id, log_time, publish_time, sequence, data = event
                    writer.add_message(channel_ids[channel_id], log_time, data, publish_time, sequence)
            if not started:  # pragma: no cover - _read_head saw a header
                writer.start()
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        except BaseException:
            f.close()
            tmp.unlink(missing_ok=True)
            raise
    os.replace(tmp, dst)
    fsync_folder(Path(dst).parent)  # the rename too: a power cut finds the recovered file
    return RecoveryReport(
        src=str(src), dst=str(dst), ended=ended[0], offset=ended[1], reason=ended[2],
        steps_kept=len(complete), steps_dropped=len(steps) - len(complete),
        kept=kept, dropped=dropped, attachments_kept=attachments,
    )


def _push_key(path, event, cls):
    rec = decode_message(path, event[1], S.TOPIC_PUSH, cls, event[6], event[5])
    return (rec.episode, rec.step)
