"""A file cut by a crash reads back every complete step before the cut."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from replay import RecordingError, TruncatedRecordingWarning, describe, open_recording
from replay_helpers import assert_same_records, step_chunk_end_offsets, write_session


def cut(src, dst, n):
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def read_steps(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedRecordingWarning)
        return list(open_recording(path).steps())


def cut_offsets(s, size, rng, n_random=60):
    around = []
    for end in s.step_end_offsets:
        around += [end - 1, end, end + 1, end + 9]
    offsets = set(around) | set(int(x) for x in rng.integers(0, size, n_random))
    return sorted(o for o in offsets if 0 <= o < size)


def test_truncated_file_reads_every_complete_step_before_the_cut(tmp_path):
    s = write_session(tmp_path / "run.mcap", episodes=(4, 3))
    data_size = s.path.stat().st_size
    metadata_end = 0
    # A step is whole once its chunk is; the message indexes after the chunk only index it.
    step_ends = step_chunk_end_offsets(s)
    assert all(c < e for c, e in zip(step_ends, s.step_end_offsets))
    offsets = set(cut_offsets(s, data_size, np.random.default_rng(0)))
    offsets |= {e + d for e in step_ends for d in (-1, 0, 1)}
    for n in sorted(offsets):
        path = cut(s.path, tmp_path / "cut.mcap", n)
        expected = sum(1 for end in step_ends if end <= n)
        try:
            steps = read_steps(path)
        except RecordingError as exc:
            # Only a cut inside the header/metadata, before anything was recorded.
            assert expected == 0, (n, exc)
            metadata_end = max(metadata_end, n)
            continue
        assert_same_records(steps, s.steps[:expected])
    assert metadata_end < s.step_end_offsets[0]


def test_truncated_file_yields_every_complete_message(tmp_path):
    s = write_session(tmp_path / "run.mcap", trailing_partial=True, close=False)
    s.recorder._file.flush()
    path = cut(s.path, tmp_path / "cut.mcap", s.path.stat().st_size)  # no summary/footer
    with pytest.warns(TruncatedRecordingWarning, match="recover"):
        records = list(open_recording(path))
    assert_same_records(records, s.records)  # including the push and frame in flight
    s.recorder.close()


def test_truncation_is_reported(tmp_path, session):
    path = cut(session.path, tmp_path / "cut.mcap", session.step_end_offsets[2] + 5)
    with pytest.raises(RecordingError, match=r"cut.mcap.*no MCAP footer.*microbench recover"):
        open_recording(path, allow_truncated=False)
    rec = open_recording(path)
    with pytest.warns(TruncatedRecordingWarning):
        assert len(list(rec.steps())) == 3
    (t,) = rec.truncations
    assert t.offset == session.step_end_offsets[2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedRecordingWarning)
        info = describe(path)
    assert info["steps"] == 3
    assert info["truncated"][0]["offset"] == session.step_end_offsets[2]
    assert info["attachments"] == []  # written at the end, lost with the cut


def test_a_cut_within_the_closing_magic_loses_nothing(tmp_path, session):
    """Every record, the footer included, is on disk: the file reads whole, without warning."""
    data = session.path.read_bytes()
    for missing in range(1, 9):  # the closing magic is 8 bytes
        path = cut(session.path, tmp_path / f"cut{missing}.mcap", len(data) - missing)
        with warnings.catch_warnings():
            warnings.simplefilter("error", TruncatedRecordingWarning)
            assert_same_records(list(open_recording(path).steps()), session.steps)
    path.write_bytes(data[:-8] + b"\x89MCAP0\rX")  # not the magic: damage
    with pytest.raises(RecordingError, match="closing magic"):
        list(open_recording(path).steps())


def test_zero_filled_tail_reads_as_truncated(tmp_path, session):
    # After a power cut a file can end in zeros where the data never reached the disk.
    data = session.path.read_bytes()[: session.step_end_offsets[1]] + bytes(300)
    path = tmp_path / "zeros.mcap"
    path.write_bytes(data)
    assert_same_records(read_steps(path), session.steps[:2])
    path.write_bytes(data + b"\x01")  # not only zeros: damage, not a cut
    with pytest.raises(RecordingError, match=r"zeros.mcap, offset \d+: corrupted.*recover"):
        list(open_recording(path).steps())


def test_a_long_zero_filled_tail_reads_as_truncated(tmp_path, session):
    # A power cut that took a few minutes of a day-long recording (large frames, no fsync
    # between checkpoints) leaves a file whose size covers blocks that were never written:
    # tens of megabytes of zeros, read as a cut like a short tail.
    path = cut(session.path, tmp_path / "zeros.mcap", session.step_end_offsets[1])
    os.truncate(path, path.stat().st_size + 80 * 2**20)  # sparse: zeros, as on the disk
    with pytest.warns(TruncatedRecordingWarning, match="zero bytes"):
        assert_same_records(list(open_recording(path).steps()), session.steps[:2])
    with open(path, "r+b") as f:  # not only zeros: damage, not a cut
        f.seek(path.stat().st_size - 1)
        f.write(b"\x01")
    with pytest.raises(RecordingError, match=r"zeros.mcap, offset \d+: corrupted.*recover"):
        list(open_recording(path).steps())


CRASHING_WRITER = r"""
import os, sys
sys.path[:0] = [{root!r}, {here!r}]
import numpy as np
from drivers.types import Frame
from replay import SessionRecorder, StepRecord
from replay_helpers import make_push
rng = np.random.default_rng(0)
rec = SessionRecorder({path!r}, session_id="crash")
t = 0
rec.write_frame(Frame(np.zeros((8, 8), np.uint8), t, 0))
for i in range({n} + 1):
    report = make_push(rng, 0, i, t)
    t = report.end_time_ns
    rec.write_push(report, episode=0, step=i)
    rec.write_frame(Frame(np.full((8, 8), i, np.uint8), t, i + 1))
    if i == {n}:
        os._exit(3)  # killed in the middle of a step: no close, no flush
    rec.write_step(StepRecord(0, i, i, i, report.action.index, 0.0, i + 1, False,
                              1.0, 2.0, 3.0, 4.0, i, i + 1, t))
"""


def test_a_crash_loses_at_most_the_step_in_flight(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from replay import recover

    here = Path(__file__).resolve().parent
    path = tmp_path / "crash.mcap"
    code = CRASHING_WRITER.format(root=str(here.parents[1]), here=str(here), path=str(path), n=25)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == 3, proc.stderr.decode()
    steps = read_steps(path)
    assert [s.step for s in steps] == list(range(25))
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.steps_kept == 25 and report.ended == "truncated"
    assert len(list(open_recording(tmp_path / "fixed.mcap", allow_truncated=False).steps())) == 25


def test_a_damaged_channel_name_is_an_error_not_a_session_without_steps(tmp_path):
    """No CRC covers a channel record: one flipped bit in the step channel's topic made the
    reader skip every step as another tool's topic, and `info` reported 0 steps without a
    word. It is a RecordingError naming the file and both topics."""
    from replay import RecordingError, describe, open_recording
    from replay import schema as S
    from replay_helpers import write_session
    s = write_session(tmp_path / "run.mcap")
    data = bytearray(s.path.read_bytes())
    at = data.index(S.TOPIC_STEP.encode())
    data[at + len(S.TOPIC_STEP) - 1] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"bad.mcap, offset \d+: no channel for "
                                             rf"{S.TOPIC_STEP}, and messages on"):
        describe(bad)
    with pytest.raises(RecordingError, match="damaged channel record"):
        list(open_recording(bad))
