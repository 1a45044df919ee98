"""Round trips: every record type through our reader and through the plain mcap reader."""

from __future__ import annotations

import os

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from drivers.types import Frame
from replay import SessionRecorder, open_recording, describe
from replay import schema as S
from replay.records import EpisodeRecord, PushRecord, SnapshotRecord, StepRecord
from replay_helpers import assert_same_records, write_session


def plain_mcap_records(path):
    """Our records, decoded by the mcap library alone (summary, indexes, file's schemas)."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        for _, channel, message, proto in reader.iter_decoded_messages(log_time_order=True):
            topic = channel.topic
            if topic == S.TOPIC_FRAME:
                if type(proto).DESCRIPTOR.full_name == "foxglove.RawImage":
                    out.append(S.raw_image_to_frame(proto, message.sequence))
                else:
                    out.append(S.compressed_image_to_frame(proto, message.sequence))
            elif topic == S.TOPIC_PUSH:
                out.append(S.message_to_push(proto))
            elif topic == S.TOPIC_STEP:
                out.append(S.message_to_step(proto))
            elif topic == S.TOPIC_EPISODE:
                out.append(S.message_to_episode(proto))
            elif topic == S.TOPIC_SNAPSHOT:
                out.append(S.message_to_snapshot(proto))
    return out


@pytest.mark.parametrize("frame_format", ["raw", "png"])
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_record_round_trips_through_both_readers(tmp_path, frame_format, compression):
    s = write_session(tmp_path / "run.mcap", frame_format=frame_format, compression=compression)
    kinds = {type(r) for r in s.records}
    assert kinds == {Frame, PushRecord, StepRecord, EpisodeRecord, SnapshotRecord}
    assert_same_records(open_recording(s.path), s.records)
    assert_same_records(plain_mcap_records(s.path), s.records)


def test_typed_accessors(session):
    rec = open_recording(session.path)
    assert_same_records(rec.steps(), session.steps)
    assert_same_records(rec.frames(), session.frames)
    assert_same_records(rec.pushes(), [r for r in session.records if isinstance(r, PushRecord)])
    assert_same_records(rec.episodes(), [r for r in session.records if isinstance(r, EpisodeRecord)])
    snaps = [r for r in session.records if isinstance(r, SnapshotRecord)]
    assert rec.last_snapshot() == snaps[-1]
    assert rec.last_snapshot().q.dtype == np.float64
    logged = list(rec.iter_logged())
    times = [t for t, _, _ in logged]
    assert times == sorted(times)


def test_frames_are_pixel_exact_at_full_size(tmp_path):
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, size=(128, 128), dtype=np.uint8)
    for fmt in ("raw", "png"):
        path = tmp_path / f"{fmt}.mcap"
        with SessionRecorder(path, session_id="x", frame_format=fmt) as rec:
            rec.write_frame(Frame(image=image, time_ns=5, sequence=9), log_time_ns=7)
        (frame,) = open_recording(path).frames()
        assert frame.image.dtype == np.uint8 and frame.image.shape == (128, 128)
        assert np.array_equal(frame.image, image)
        assert (frame.time_ns, frame.sequence) == (5, 9)
        ((log_time, topic, _),) = open_recording(path).iter_logged()
        assert (log_time, topic) == (7, S.TOPIC_FRAME)


def test_metadata_and_attachments_round_trip(session):
    rec = open_recording(session.path)
    assert rec.session_id == "sess-1"
    assert rec.learner == "stmq"
    assert rec.seed == 0
    assert rec.config_toml.startswith("[learner]")
    assert rec.metadata["calibration"] == {"px_per_mm": "25.0"}
    assert rec.metadata[S.META_SESSION]["schema_version"] == str(S.SCHEMA_VERSION)
    assert rec.versions["mcap"]
    assert [(a.name, a.media_type, a.data) for a in rec.attachments] == [
        (n, m, d) for n, (m, d) in session.attachments.items()
    ]
    assert rec.attachment("checkpoint.npz").data == session.attachments["checkpoint.npz"][1]
    assert rec.attachment("nope") is None
    with open(session.path, "rb") as f:
        reader = make_reader(f)
        assert {m.name: m.metadata for m in reader.iter_metadata()}["calibration"] == {
            "px_per_mm": "25.0"
        }
        assert [a.name for a in reader.iter_attachments()] == ["checkpoint.npz"]


@pytest.mark.parametrize("fmt,cls", [("raw", RawImage), ("png", CompressedImage)])
def test_frame_topic_carries_the_foxglove_schema(tmp_path, fmt, cls):
    s = write_session(tmp_path / "run.mcap", frame_format=fmt)
    with open(s.path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(by_topic) == set(S.TOPICS)
    frame_schema = by_topic[S.TOPIC_FRAME]
    assert frame_schema.name == cls.DESCRIPTOR.full_name  # foxglove.RawImage / CompressedImage
    assert frame_schema.encoding == "protobuf"
    fds = FileDescriptorSet.FromString(frame_schema.data)
    assert fds == build_file_descriptor_set(cls)
    assert {fd.name for fd in fds.file} >= {"google/protobuf/timestamp.proto"}
    for topic in (S.TOPIC_PUSH, S.TOPIC_STEP, S.TOPIC_EPISODE, S.TOPIC_SNAPSHOT):
        assert by_topic[topic].name.startswith("microbench.")
    channels = {c.topic: c for c in summary.channels.values()}
    assert all(c.message_encoding == "protobuf" for c in channels.values())


def test_frames_are_mono8_with_step_equal_to_width(session):
    with open(session.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = [p for _, _, _, p in reader.iter_decoded_messages(topics=[S.TOPIC_FRAME])]
    assert msgs and all(m.encoding == "mono8" and m.step == m.width == 12 and m.height == 10
                        for m in msgs)


def test_position_counts_messages_per_topic(tmp_path):
    s = write_session(tmp_path / "run.mcap", close=False)
    pos = s.recorder.position()
    assert pos.segment == 0
    assert pos.message_counts == {
        S.TOPIC_FRAME: 7, S.TOPIC_PUSH: 5, S.TOPIC_STEP: 5, S.TOPIC_EPISODE: 2,
        S.TOPIC_SNAPSHOT: 2,
    }
    assert pos.last_log_time_ns == s.records[-1].time_ns
    assert type(pos).from_dict(pos.to_dict()) == pos
    s.recorder.close()


def test_writer_contract(tmp_path, session):
    rec = SessionRecorder(tmp_path / "a.mcap", session_id="x")
    rec.write_frame(Frame(np.zeros((2, 2), np.uint8), time_ns=100, sequence=0))
    with pytest.raises(ValueError, match="earlier than the last"):
        rec.write_frame(Frame(np.zeros((2, 2), np.uint8), time_ns=99, sequence=1))
    with pytest.raises(ValueError, match="mono8"):
        rec.write_frame(Frame(np.zeros((2, 2), np.float32), time_ns=200, sequence=1))
    with pytest.raises(ValueError, match="reserved"):
        SessionRecorder(tmp_path / "b.mcap", session_id="x", metadata={"microbench.x": {}})
    rec.close()
    rec.close()  # idempotent
    assert rec.closed
    with pytest.raises(ValueError, match="closed"):
        rec.write_frame(Frame(np.zeros((2, 2), np.uint8), time_ns=300, sequence=2))
    with pytest.raises(ValueError, match="closed"):
        rec.attach("x", b"")
    with pytest.raises(FileExistsError):
        SessionRecorder(session.path, session_id="x")
    assert len(list(open_recording(tmp_path / "a.mcap").frames())) == 1


def test_context_manager_closes_on_exception(tmp_path):
    path = tmp_path / "a.mcap"
    with pytest.raises(RuntimeError):
        with SessionRecorder(path, session_id="x") as rec:
            rec.write_frame(Frame(np.zeros((2, 2), np.uint8), time_ns=1, sequence=0))
            raise RuntimeError("Ctrl-C")
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_steps_per_chunk_still_round_trips(tmp_path):
    s = write_session(tmp_path / "run.mcap", steps_per_chunk=4)
    assert_same_records(open_recording(s.path), s.records)


def test_describe(session):
    info = describe(session.path)
    import json

    json.dumps(info)
    assert info["steps"] == 5 and info["episodes"] == 2 and info["frames"] == 7
    assert info["pushes"] == 5 and info["snapshots"] == 2
    assert info["learner"] == "stmq" and info["seed"] == 0
    assert info["configuration"].startswith("[learner]")
    assert info["topics"][S.TOPIC_STEP] == 5
    first = session.records[0].time_ns
    last = session.records[-1].time_ns
    assert info["duration_s"] == pytest.approx((last - first) / 1e9)
    assert info["attachments"] == [
        {"name": "checkpoint.npz", "media_type": "application/x-npz", "bytes": 19}
    ]
    assert info["truncated"] == []


def test_checkpoint_attachment_loads_as_npz_without_pickle(tmp_path):
    import io

    buf = io.BytesIO()
    np.savez(buf, q=np.arange(6.0).reshape(2, 3), counts=np.array([1, 2]))
    objects = io.BytesIO()
    np.savez(objects, bad=np.array([{"a": 1}], dtype=object))
    path = tmp_path / "a.mcap"
    with SessionRecorder(path, session_id="x", fsync=True) as rec:
        rec.write_frame(Frame(np.zeros((2, 2), np.uint8), time_ns=1, sequence=0))
        rec.attach("checkpoint.npz", buf.getvalue(), "application/x-npz")
        rec.attach("pickled.npz", objects.getvalue(), "application/x-npz")
        rec.attach("calibration.toml", b"px_per_mm = 25.0\n", "application/toml")
    recording = open_recording(path)
    arrays = recording.attachment("checkpoint.npz").npz()
    assert np.array_equal(arrays["q"], np.arange(6.0).reshape(2, 3))
    with pytest.raises(__import__("replay").RecordingError, match="pickled.npz.*not an npz of plain arrays"):
        recording.attachment("pickled.npz").npz()
    assert recording.attachment("calibration.toml").data == b"px_per_mm = 25.0\n"


def test_a_lost_push_and_a_second_look_round_trip_and_read_as_their_script_items(tmp_path):
    from replay.script import EpisodeEnd, LostPush, Reobserved, ResetFrame, Step, iter_script
    from replay_helpers import HandSession

    path = tmp_path / "lost.mcap"
    rec = SessionRecorder(path, session_id="x")
    hand = HandSession(rec, np.random.default_rng(3))

    first = hand.frame(0)  # the part placed
    hand.push(0, 0, lost=True)  # the part not found after it ...
    found = hand.frame(2)  # ... and found again (frame 1 showed no part: not recorded)
    position = rec.position()  # a checkpoint here: the file holds what it counts
    assert position.message_counts[S.TOPIC_PUSH] == 1
    with pytest.warns(UserWarning, match="cut at offset"):
        assert [p.lost for p in open_recording(path).pushes()] == [True]
    hand.push(0, 0)
    after = hand.frame(3)
    hand.step(0, 0, found, after)
    look = hand.frame(4)  # a resumed session looks again before its first push
    hand.push(0, 1)
    hand.step(0, 1, look, hand.frame(5))
    rec.write_episode(EpisodeRecord(index=0, steps=2, discounted_return=0.0, gamma=0.9,
                                    start_state=1, reached_goal=False, time_ns=hand.time_ns))
    rec.close()
    recording = open_recording(path)
    assert [(p.step, p.lost) for p in recording.pushes()] == [(0, True), (0, False), (1, False)]
    assert [p.lost for p in plain_mcap_records(path) if isinstance(p, PushRecord)] == \
        [True, False, False]
    items = list(iter_script(recording))
    assert [type(i) for i in items] == [ResetFrame, LostPush, Step, Reobserved, Step, EpisodeEnd]
    assert items[0].frame.sequence == first.sequence
    assert items[1].frame.sequence == found.sequence and items[1].push.lost
    assert items[3].frame.sequence == look.sequence


def test_a_write_that_fails_part_way_leaves_no_torn_record(tmp_path, monkeypatch):
    """A full disk mid-chunk, then space freed: the file goes on whole, summary and all, and
    the chunk that failed is written with the next one."""
    import errno

    from replay import writer
    path = tmp_path / "full.mcap"
    image = np.random.default_rng(0).integers(0, 256, size=(16, 16), dtype=np.uint8)

    def episode_end(rec, t):
        rec.write_frame(Frame(image=image, time_ns=t, sequence=t), log_time_ns=t)
        rec.write_episode(EpisodeRecord(index=t, steps=1, discounted_return=1.0, gamma=0.9,
                                        start_state=0, reached_goal=True, time_ns=t))
    with SessionRecorder(path, session_id="x") as rec:
        episode_end(rec, 1)
        real_writev = writer._writev

        def disk_full_half_way(fd, parts):
            data = b"".join(parts)
            os.write(fd, data[:len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        monkeypatch.setattr(writer, "_writev", disk_full_half_way)
        size = os.path.getsize(path)
        with pytest.raises(OSError, match="No space"):
            episode_end(rec, 2)
        assert os.path.getsize(path) == size  # the half chunk was cut back off
        monkeypatch.setattr(writer, "_writev", real_writev)  # space freed
        episode_end(rec, 3)
    with open(path, "rb") as f:  # the mcap library reads it through its summary
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 6
        assert [m.log_time for _, _, m in reader.iter_messages()] == [1, 1, 2, 2, 3, 3]
    assert [fr.sequence for fr in open_recording(path).frames()] == [1, 2, 3]


def test_a_recorder_that_fails_to_start_leaves_no_file(tmp_path, monkeypatch):
    """A disk full while the header and metadata are written, or metadata that do not
    serialise: the error propagates and the file the recorder created is gone, so the same
    command can run again (the session removes the files of a session that never started,
    but it never got this recorder to remove), and the old file `overwrite` was to replace
    is not left half written either."""
    import errno

    from replay import writer
    path = tmp_path / "run.mcap"
    with pytest.raises(TypeError, match="JSON serializable"):
        SessionRecorder(path, session_id="x", geometry={"px_per_mm": np.float32(5.0)})
    assert not path.exists()

    calls = [0]
    real_write = SessionRecorder._write

    def full_after_the_header(self, parts, total):
        calls[0] += 1
        if calls[0] > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write(self, parts, total)
    monkeypatch.setattr(writer.SessionRecorder, "_write", full_after_the_header)
    for overwrite in (False, True):
        if overwrite:
            path.write_bytes(b"an older recording")
        calls[0] = 0
        with pytest.raises(OSError, match="No space"):
            SessionRecorder(path, session_id="x", overwrite=overwrite)
        assert not path.exists()
    monkeypatch.undo()
    with SessionRecorder(path, session_id="x"):  # the same path, once space is freed
        pass
    assert open_recording(path).session_id == "x"
