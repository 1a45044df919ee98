"""A session resumed after a crash continues in a new segment file; both read as one."""

from __future__ import annotations

import warnings

import pytest

from replay import (
    RecordingError, TruncatedRecordingWarning, describe, find_segments, open_recording,
    segment_path,
)
from replay import schema as S
from replay.records import RecorderPosition
from replay_helpers import assert_same_records, write_session


def test_segment_paths(tmp_path):
    first = tmp_path / "run.mcap"
    assert segment_path(first, 0) == first
    assert segment_path(first, 2) == tmp_path / "run.seg2.mcap"
    for k in (2, 1, 10):
        segment_path(first, k).write_bytes(b"")
    (tmp_path / "runx.seg1.mcap").write_bytes(b"")
    assert find_segments(first) == [first] + [segment_path(first, k) for k in (1, 2, 10)]


def test_two_segments_read_as_one_session(tmp_path):
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2, 2), seed=1)
    b = write_session(segment_path(first, 1), episodes=(3,), seed=2, segment=1,
                      resume_from=a.position, start=a.end)
    for order in ([first, segment_path(first, 1)], [segment_path(first, 1), first]):
        rec = open_recording(order)
        assert rec.paths == [first, segment_path(first, 1)]
        assert_same_records(rec, a.records + b.records)
    assert [x.global_step for x in open_recording(find_segments(first)).steps()] == list(range(7))
    assert describe(find_segments(first))["steps"] == 7
    assert len(open_recording(find_segments(first)).attachments) == 2


def test_resume_drops_what_the_crashed_segment_wrote_after_its_checkpoint(tmp_path):
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2, 3), seed=1, close=False)
    # the checkpoint was taken after the first episode: 2 steps, 3 frames, 1 episode, 1 snapshot
    checkpoint = RecorderPosition(segment=0, message_counts={
        S.TOPIC_FRAME: 3, S.TOPIC_PUSH: 2, S.TOPIC_STEP: 2, S.TOPIC_EPISODE: 1,
        S.TOPIC_SNAPSHOT: 1}, last_log_time_ns=a.records[8].time_ns)
    data = first.read_bytes()
    a.recorder.close()
    first.write_bytes(data[: a.step_end_offsets[3] + 11])  # crash during step 4
    kept = a.records[:9]  # frame, (push, frame, step) x2, episode, snapshot
    b = write_session(segment_path(first, 1), episodes=(3,), seed=2, segment=1,
                      resume_from=checkpoint, start=(a.records[8].time_ns, 2, 3, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedRecordingWarning)
        rec = open_recording(find_segments(first))
        assert_same_records(rec, kept + b.records)
        assert describe(find_segments(first))["steps"] == 5


def test_a_resume_that_crashed_before_its_checkpoint_is_superseded(tmp_path):
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2,), seed=1)
    write_session(segment_path(first, 1), episodes=(1,), seed=2, segment=1,
                  resume_from=a.position, start=a.end)
    c = write_session(segment_path(first, 2), episodes=(1,), seed=3, segment=2,
                      resume_from=a.position, start=a.end)
    rec = open_recording(find_segments(first))
    assert rec.paths == [first, segment_path(first, 2)]
    assert [s.path for s in rec.superseded] == [segment_path(first, 1)]
    assert_same_records(rec, a.records + c.records)


def test_segments_must_belong_to_one_session(tmp_path):
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(1,))
    other = write_session(tmp_path / "other.mcap", episodes=(1,), session_id="sess-2", segment=1,
                          resume_from=a.position)
    with pytest.raises(RecordingError, match=r"other.mcap.*session id 'sess-2'"):
        open_recording([first, other.path])
    # a later segment alone: its first file may well be beside it, only not given
    with pytest.raises(RecordingError, match="segment 0 .* is not among the files given"):
        open_recording([write_session(tmp_path / "s1.mcap", episodes=(1,), segment=1).path])
    dup = write_session(tmp_path / "dup.mcap", episodes=(1,))
    with pytest.raises(RecordingError, match="segment 0 is also"):
        open_recording([first, dup.path])
    gap = write_session(tmp_path / "s3.mcap", episodes=(1,), segment=3)
    with pytest.raises(RecordingError, match="continues segment 2, which is missing"):
        open_recording([first, gap.path])


def _killed_then_resumed(tmp_path, tail: bytes = b""):
    """run.mcap killed (no footer) after its checkpoint, then resumed into run.seg1.mcap."""
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2, 2), seed=1, close=False)
    data = first.read_bytes()
    a.recorder.close()
    first.write_bytes(data + tail)  # a kill -9: no summary, no footer (tail: what followed)
    b = write_session(segment_path(first, 1), episodes=(2,), seed=2, segment=1,
                      resume_from=a.position, start=a.end)
    return first, a, b


def test_a_killed_segment_that_was_resumed_reads_without_a_truncation_warning(tmp_path):
    # What the first segment lacks (its footer) or holds after the checkpoint the next
    # segment resumed from is dropped anyway: neither is worth a warning that sends the user
    # to `microbench recover` (which would write a file the session's segments no longer
    # chain to), nor an error.
    for k, tail in enumerate((b"", b"\x06garbage", bytes(100), b"\x05" + bytes(8))):
        (tmp_path / str(k)).mkdir()
        first, a, b = _killed_then_resumed(tmp_path / str(k), tail)
        with warnings.catch_warnings():
            warnings.simplefilter("error", TruncatedRecordingWarning)
            rec = open_recording(find_segments(first))
            assert_same_records(rec, a.records + b.records)
            assert rec.truncations == []
            assert describe(find_segments(first))["truncated"] == []
            assert_same_records(open_recording(find_segments(first), allow_truncated=False),
                                a.records + b.records)


def test_a_segment_cut_before_the_checkpoint_its_resume_counted_is_reported(tmp_path):
    first, a, b = _killed_then_resumed(tmp_path)
    first.write_bytes(first.read_bytes()[: a.step_end_offsets[1]])  # lost steps it counted
    with pytest.warns(TruncatedRecordingWarning, match=r"run.mcap.*segment 1 resumed"):
        list(open_recording(find_segments(first)))
    with pytest.raises(RecordingError, match=r"run.mcap.*cut short.*segment 1 resumed"):
        list(open_recording(find_segments(first), allow_truncated=False))


def test_the_advice_for_a_damaged_segment_gives_back_a_readable_session(tmp_path):
    # `microbench recover` writes another file; a segment's recovered file must go back in
    # its place, where the session's other segments are found: the message says so, and
    # following it reads the session's every complete step.
    from replay import recover
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2, 2), seed=1)
    second = segment_path(first, 1)
    b = write_session(second, episodes=(3,), seed=2, segment=1, resume_from=a.position,
                      start=a.end)
    data = bytearray(second.read_bytes())
    data[b.step_end_offsets[1] + 100] ^= 0xFF  # damage within the third step's chunk
    second.write_bytes(bytes(data))
    with pytest.raises(RecordingError) as caught:
        list(open_recording(find_segments(first)))
    message = str(caught.value)
    assert f"microbench recover {second} -o FIXED.mcap" in message
    assert f"move FIXED.mcap to {second}" in message
    fixed = tmp_path / "FIXED.mcap"
    recover(second, fixed)
    fixed.replace(second)
    steps = list(open_recording(find_segments(first)).steps())
    assert_same_records(steps, a.steps + b.steps[:2])


def test_a_recovered_segment_short_of_the_checkpoint_its_resume_counted_is_reported(tmp_path):
    # Damage in a first segment before the checkpoint the second one resumed from: following
    # the advice (recover it, move the result in its place) gives a complete file that holds
    # fewer steps than the checkpoint counted. It read quietly, as if whole, where the same
    # file cut short is reported (replay diverges where the steps are missing).
    from replay import recover
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2, 2), seed=1)
    second = segment_path(first, 1)
    write_session(second, episodes=(3,), seed=2, segment=1, resume_from=a.position,
                  start=a.end)
    data = bytearray(first.read_bytes())
    data[a.step_end_offsets[1] + 100] ^= 0xFF  # damage within the third step's chunk
    first.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"move FIXED.mcap to {first}"):
        list(open_recording(find_segments(first)))
    recover(first, tmp_path / "FIXED.mcap")
    (tmp_path / "FIXED.mcap").replace(first)
    with pytest.warns(TruncatedRecordingWarning, match=r"run.mcap.*fewer.*segment 1 resumed"):
        rec = open_recording(find_segments(first))
        assert len(list(rec.steps())) == 2 + 3
    assert [t.path for t in rec.truncations] == [str(first)]
    with pytest.raises(RecordingError, match=r"run.mcap.*fewer.*segment 1 resumed"):
        list(open_recording(find_segments(first), allow_truncated=False))


def test_a_summary_from_a_readers_tally_equals_describes_own_read(tmp_path):
    """`info` counts the messages while the calibration fit reads the steps, and describes
    the recording from that tally: a resumed session's counts and its duration (each
    segment's clock span, summed) must be those of describe's own read; a read stopped early
    leaves its tally incomplete, and describe then reads the file itself."""
    from replay.reader import MessageTally
    first = tmp_path / "run.mcap"
    a = write_session(first, episodes=(2, 2), seed=1)
    write_session(segment_path(first, 1), episodes=(3,), seed=2, segment=1,
                  resume_from=a.position, start=a.end)
    rec = open_recording(find_segments(first))
    times: dict[int, list[int]] = {}
    for position, log_time, _, _ in rec.iter_by_segment():
        times.setdefault(position, []).append(log_time)
    own = describe(find_segments(first))
    assert own["steps"] == 7 and sorted(times) == [0, 1]
    assert own["duration_s"] == sum(max(t) - min(t) for t in times.values()) / 1e9

    whole = MessageTally()
    steps = list(rec.iter_logged([S.TOPIC_STEP], tally=whole))
    assert len(steps) == 7 and whole.complete
    assert describe(rec, whole) == own

    stopped = MessageTally()
    next(rec.iter_logged([S.TOPIC_STEP], tally=stopped))
    assert not stopped.complete
    assert describe(rec, stopped) == own
