"""recover() turns a cut or damaged recording into a valid, indexed one with every complete step."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

from replay import RecordingError, TruncatedRecordingWarning, open_recording, recover
from replay import schema as S
from replay_helpers import assert_same_records, step_chunk_end_offsets, write_session
from test_roundtrip import plain_mcap_records


def summary_counts(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes
        topics = {c.id: c.topic for c in summary.channels.values()}
        return {topics[c]: n for c, n in summary.statistics.channel_message_counts.items()}


def test_recover_a_cut_file_keeps_every_complete_step(tmp_path):
    s = write_session(tmp_path / "run.mcap", episodes=(4, 3), trailing_partial=True, close=False)
    s.recorder._file.flush()
    data = s.path.read_bytes()
    s.recorder.close()
    # A step is whole once its chunk is (its message indexes follow the chunk).
    step_ends = step_chunk_end_offsets(s)
    rng = np.random.default_rng(1)
    offsets = sorted(set(s.step_end_offsets[1:] + [e + 7 for e in s.step_end_offsets[1:]]
                         + [e + d for e in step_ends[1:] for d in (-1, 0, 1)]
                         + [len(data)] + [int(x) for x in rng.integers(s.step_end_offsets[0], len(data), 15)]))
    for n in offsets:
        src = tmp_path / "cut.mcap"
        src.write_bytes(data[:n])
        dst = tmp_path / "fixed.mcap"
        report = recover(src, dst, overwrite=True)
        expected_steps = sum(1 for e in step_ends if e <= n)
        assert report.ended == "truncated" and report.steps_kept == expected_steps
        # the plain mcap reader reads it with its summary
        plain = plain_mcap_records(dst)
        ours = list(open_recording(dst, allow_truncated=False))
        assert_same_records(plain, ours)
        steps = [r for r in ours if type(r).__name__ == "StepRecord"]
        assert_same_records(steps, s.steps[:expected_steps])
        # no push or frame of the step in flight survives
        last_step = steps[-1]
        after = ours[ours.index(last_step) + 1:]
        assert all(type(r).__name__ in ("EpisodeRecord", "SnapshotRecord") for r in after), after
        counts = summary_counts(dst)
        assert counts.get(S.TOPIC_STEP, 0) == expected_steps == counts.get(S.TOPIC_PUSH, 0)


def test_recover_keeps_metadata_and_attachments(tmp_path, session):
    report = recover(session.path, tmp_path / "fixed.mcap")
    assert report.ended == "complete" and report.steps_dropped == 0
    assert report.attachments_kept == 1
    a, b = open_recording(session.path), open_recording(tmp_path / "fixed.mcap")
    assert a.metadata == b.metadata
    assert [(x.name, x.data) for x in a.attachments] == [(x.name, x.data) for x in b.attachments]
    assert_same_records(b, session.records)


def test_recover_a_corrupted_file_keeps_what_precedes_the_damage(tmp_path, session):
    data = bytearray(session.path.read_bytes())
    e0, e1 = session.step_end_offsets[:2]
    damage = (e0 + e1) // 2  # inside the chunk of step 1 (push, frame, step)
    data[damage] ^= 0xFF
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"bad.mcap, offset \d+: corrupted.*microbench recover"):
        list(open_recording(src))
    report = recover(src, tmp_path / "fixed.mcap")
    assert report.ended == "corrupt" and report.offset == e0
    assert report.steps_kept == 1
    assert_same_records(open_recording(tmp_path / "fixed.mcap").steps(), session.steps[:1])


def test_recover_refuses_foreign_files_and_overwrites(tmp_path, session):
    other = tmp_path / "notes.mcap"
    other.write_text("hello")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover(other, tmp_path / "x.mcap")
    with pytest.raises(FileExistsError):
        recover(session.path, other)
    with pytest.raises(ValueError):
        recover(session.path, session.path)
    assert not (tmp_path / "x.mcap").exists()
    assert not list(tmp_path.glob("*.recovering"))


def test_recovered_file_reads_without_warning(tmp_path, session):
    src = tmp_path / "cut.mcap"
    src.write_bytes(session.path.read_bytes()[: session.step_end_offsets[3] + 3])
    recover(src, tmp_path / "fixed.mcap")
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedRecordingWarning)
        assert len(list(open_recording(tmp_path / "fixed.mcap").steps())) == 4


def _garble_message(path, topic, nth):
    """Overwrite the protobuf bytes of the `nth` message on `topic` with 0xFF (not a protobuf),
    in place, and recompute its chunk's CRC: every MCAP record stays valid (as after a writer
    bug, or in a chunk written without CRC), only the message does not decode. Returns the
    chunk's offset. The file's chunks must be uncompressed."""
    import struct
    import zlib

    with open(path, "rb") as f:
        channel = next(c.id for c in make_reader(f).get_summary().channels.values()
                       if c.topic == topic)
    data = bytearray(path.read_bytes())
    pos, seen = 8, 0
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:  # Chunk: start, end, size, crc, compression "" , records length
            assert struct.unpack_from("<I", data, pos + 9 + 28)[0] == 0, "compressed chunk"
            records = pos + 9 + 28 + 4 + 8
            usize = struct.unpack_from("<Q", data, pos + 9 + 16)[0]
            r = records
            while r < records + usize:
                op, n = struct.unpack_from("<BQ", data, r)
                if op == 0x05 and struct.unpack_from("<H", data, r + 9)[0] == channel:
                    if seen == nth:
                        data[r + 9 + 22 : r + 9 + n] = b"\xff" * (n - 22)
                        crc = zlib.crc32(bytes(data[records : records + usize]))
                        struct.pack_into("<I", data, pos + 9 + 24, crc)
                        path.write_bytes(bytes(data))
                        return pos
                    seen += 1
                r += 9 + n
        pos += 9 + length
    raise LookupError(f"no message {nth} on {topic}")


@pytest.mark.parametrize("topic, nth", [(S.TOPIC_STEP, 4), (S.TOPIC_FRAME, 6),
                                         (S.TOPIC_EPISODE, 0), (S.TOPIC_SNAPSHOT, 0)])
def test_recover_stops_at_a_message_that_does_not_decode(tmp_path, topic, nth):
    # A message that does not decode in chunks that do is damage like any other: recover
    # keeps what precedes it and nothing after it (as the CLI says: the bytes from there on
    # are not read), and its output reads, where it used to copy the bad message (the output
    # then failed as its source did, advising recover again) or everything after it (episode
    # ends and snapshots of steps it had dropped).
    s = write_session(tmp_path / "run.mcap", episodes=(3, 4, 3))
    src = s.path
    damaged_chunk = _garble_message(src, topic, nth)
    with pytest.raises(RecordingError, match="does not decode"):
        list(open_recording(src))
    report = recover(src, tmp_path / "fixed.mcap")
    assert report.ended == "corrupt" and report.offset == damaged_chunk
    assert "microbench recover" not in report.reason
    fixed = list(open_recording(tmp_path / "fixed.mcap", allow_truncated=False))
    # the same records as the source up to the damage, less the step in flight there
    good = [r for r in s.records[: len(fixed)]]
    assert_same_records(fixed, good)
    steps = [r for r in fixed if type(r).__name__ == "StepRecord"]
    ends = [r for r in fixed if type(r).__name__ == "EpisodeRecord"]
    assert all(any(st.episode == e.index for st in steps) for e in ends)
    assert report.steps_kept == len(steps)


@pytest.mark.parametrize("ending", ["lost push", "second look"])
def test_recover_keeps_what_ends_an_episode_after_its_last_step(tmp_path, ending):
    # Under session rules 2 an episode may end after its last step: on a lost push whose part
    # is found again on the goal (the push and that frame), or on a second look (a bare
    # frame) that finds it there; its episode end, snapshot and checkpoint follow. Killed
    # before the next episode's first step, the file was recovered without that push and
    # frame (taken for the step in flight), though the episode they ended was kept: the
    # recovered episode no longer replays as recorded, and it holds fewer messages than
    # the checkpoint counted (a session resumed from it reads a short segment 0).
    from replay import EpisodeRecord, SessionRecorder, SnapshotRecord
    from replay.script import iter_script
    from replay_helpers import HandSession

    path = tmp_path / "run.mcap"
    rec = SessionRecorder(path, session_id="x")
    hand = HandSession(rec, np.random.default_rng(4))
    before = hand.frame(0)
    for s in range(2):
        hand.push(0, s)
        after = hand.frame(s + 1)
        hand.step(0, s, before, after)
        before = after
    if ending == "lost push":
        hand.push(0, 2, lost=True)  # the part not found after it ...
    hand.frame(4)  # ... found again (or looked at again) on the goal: the episode ends
    hand.time_ns += 1
    rec.write_episode(EpisodeRecord(index=0, steps=2, discounted_return=0.0, gamma=0.9,
                                    start_state=1, reached_goal=True, time_ns=hand.time_ns))
    rec.write_snapshot(SnapshotRecord(episode=0, global_step=2, q=np.zeros((3, 6)),
                                      time_ns=hand.time_ns))
    checkpoint = rec.position()  # the checkpoint at the episode's end
    hand.frame(5)  # the next episode's first frame, then a kill before its first step
    rec._file.flush()
    src = tmp_path / "cut.mcap"
    src.write_bytes(path.read_bytes())
    rec.close()

    with pytest.warns(TruncatedRecordingWarning):
        read = [type(i).__name__ for i in iter_script(open_recording(src))]
    report = recover(src, tmp_path / "fixed.mcap")
    fixed = open_recording(tmp_path / "fixed.mcap", allow_truncated=False)
    counts, _, _ = fixed.count_messages()
    assert counts == checkpoint.message_counts  # all the checkpoint counted, no more
    assert [type(i).__name__ for i in iter_script(fixed)] == read  # as the cut file reads
    assert report.steps_kept == 2


def test_a_recovery_that_fails_midway_leaves_the_previous_destination_whole(tmp_path, session,
                                                                            monkeypatch):
    """`dst` is written under another name and renamed: a recovery cut by an error (or
    Ctrl-C) while it writes leaves the file that was there, and no temporary file."""
    from mcap.writer import Writer
    out = tmp_path / "out"
    out.mkdir()
    dst = out / "fixed.mcap"
    recover(session.path, dst)
    before = dst.read_bytes()
    cut = out / "cut.mcap"
    cut.write_bytes(session.path.read_bytes()[: session.step_end_offsets[3] + 3])
    written = []
    add_message = Writer.add_message

    def failing(self, *args, **kwargs):
        written.append(1)
        if len(written) == 5:
            raise KeyboardInterrupt
        return add_message(self, *args, **kwargs)
    monkeypatch.setattr(Writer, "add_message", failing)
    with pytest.raises(KeyboardInterrupt):
        recover(cut, dst, overwrite=True)
    assert dst.read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["cut.mcap", "fixed.mcap"]
    monkeypatch.setattr(Writer, "add_message", add_message)
    assert recover(cut, dst, overwrite=True).steps_kept == 4  # and then replaced
    assert dst.read_bytes() != before


def test_a_recovered_file_and_its_rename_are_on_the_disk_when_recover_returns(tmp_path,
                                                                              session,
                                                                              monkeypatch):
    """The file is synced before the rename and its folder after: a power cut right after
    the recovery finds the recovered file, not the old one or none."""
    import os
    import stat
    synced = []
    fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)),
                                                 fsync(fd)))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(session.path.read_bytes()[: session.step_end_offsets[2] + 3])
    recover(cut, tmp_path / "fixed.mcap")
    assert synced == [False, True]  # the file, then the folder that holds its new name



def test_recover_refuses_a_file_whose_step_channel_lost_its_name(tmp_path, session):
    """A channel record has no CRC: a flipped bit in the step channel's topic hid every step
    record under another name, and recover wrote a file without steps or pushes, reporting
    'dropped 0'. It refuses, naming both topics, and writes nothing."""
    data = bytearray(session.path.read_bytes())
    name = S.TOPIC_STEP.encode()
    at = data.index(name)
    data[at + len(name) - 1] ^= 0x01
    damaged = bytes(data[at:at + len(name)]).decode()
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"bad.mcap: no channel for {S.TOPIC_STEP}.*"
                       rf"{damaged} \({len(session.steps)} messages\).*nothing was written"):
        recover(src, tmp_path / "fixed.mcap")
    assert not (tmp_path / "fixed.mcap").exists()


def test_recover_keeps_the_messages_of_another_tools_topic(tmp_path, session):
    """Every message but those of incomplete steps is kept, a topic we do not read too."""
    from mcap.writer import Writer

    from replay import _scan
    src = tmp_path / "extra.mcap"
    with open(src, "wb") as f:
        w = Writer(f)
        ids, schemas, extra = {}, {}, None
        for event in _scan.scan(session.path):
            kind = event[0]
            if kind == "header":
                w.start(profile=event[2].profile, library=event[2].library)
            elif kind == "metadata":
                w.add_metadata(event[2], event[3])
            elif kind == "schema":
                schemas[event[2].id] = w.register_schema(event[2].name, event[2].encoding,
                                                         event[2].data)
            elif kind == "channel":
                ch = event[2]
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                schemas[ch.schema_id])
            elif kind == "message":
                if extra is None:
                    extra = w.register_channel("/operator/notes", "json", 0)
                    w.add_message(extra, event[3], b'{"note": "lamp changed"}', event[4])
                w.add_message(ids[event[2]], event[3], event[6], event[4], event[5])
        w.finish()
    report = recover(src, tmp_path / "fixed.mcap")
    assert report.kept.get("/operator/notes") == 1
    assert report.steps_kept == len(session.steps)
    assert summary_counts(tmp_path / "fixed.mcap").get("/operator/notes") == 1
