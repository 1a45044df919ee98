"""Helpers of the replay tests: a small synthetic session, written and remembered."""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from drivers.types import Action, Frame, PushReport
from replay import EpisodeRecord, SessionRecorder, SnapshotRecord, StepRecord
from replay.records import PushRecord


@dataclass
class Session:
    """What a synthetic session wrote, in order, and the file size after each step's flush."""

    path: Path
    records: list = field(default_factory=list)  # Frame, PushRecord, StepRecord, ...
    step_end_offsets: list[int] = field(default_factory=list)
    attachments: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    position: object = None

    @property
    def steps(self):
        return [r for r in self.records if isinstance(r, StepRecord)]

    @property
    def frames(self):
        return [r for r in self.records if isinstance(r, Frame)]


def make_push(rng, episode, step, t_ns) -> PushReport:
    action = Action.from_index(int(rng.integers(6)))
    return PushReport(
        action=action, contact=bool(rng.integers(2)),
        commanded_approach_mm=float(rng.normal()), commanded_push_mm=float(rng.normal()),
        commanded_retract_mm=float(rng.normal()), reached_approach_mm=float(rng.normal()),
        reached_push_mm=float(rng.normal()), reached_retract_mm=float(rng.normal()),
        approach_s=float(rng.random()), push_s=float(rng.random()), retract_s=float(rng.random()),
        start_time_ns=t_ns, end_time_ns=t_ns + int(rng.integers(1, 10**9)),
        moved_px=float(rng.random() * 3),
    )


class HandSession:
    """Writes a hand-made session's records to `rec` one at a time, on a clock that only grows:
    random 4 x 5 frames, random pushes (`make_push`), steps between two frames."""

    def __init__(self, rec: SessionRecorder, rng, t0_ns: int = 100) -> None:
        self.rec, self.rng, self.time_ns = rec, rng, t0_ns

    def frame(self, sequence: int) -> Frame:
        self.time_ns += 10
        f = Frame(self.rng.integers(0, 256, (4, 5), dtype=np.uint8), time_ns=self.time_ns,
                  sequence=sequence)
        self.rec.write_frame(f)
        return f

    def push(self, episode: int, step: int, lost: bool = False) -> PushReport:
        report = make_push(self.rng, episode, step, self.time_ns)
        self.time_ns = report.end_time_ns
        self.rec.write_push(report, episode=episode, step=step, lost=lost)
        return report

    def step(self, episode: int, step: int, before: Frame, after: Frame) -> None:
        self.rec.write_step(StepRecord(
            episode=episode, step=step, global_step=step, state=1, action=0, reward=0.0,
            next_state=2, terminal=False, x_px=1.0, y_px=2.0, next_x_px=3.0, next_y_px=4.0,
            frame_sequence=before.sequence, next_frame_sequence=after.sequence,
            time_ns=self.time_ns))


def write_session(
    path: Path,
    *,
    episodes=(3, 2),
    size_px=(12, 10),
    seed=0,
    session_id="sess-1",
    segment=0,
    resume_from=None,
    start=None,
    close=True,
    trailing_partial=False,
    full_steps=False,
    **kwargs,
) -> Session:
    """Write a session of `episodes` (steps per episode) with random values.

    `start` = (t_ns, global_step, frame_sequence, first episode index) to continue a session.
    `trailing_partial` writes the push and frame of one more step without its step record.
    `full_steps` writes each step's push, frame and step with one `write_full_step` call
    instead of `write_push`, `write_frame`, `write_step` (the same records).
    """
    rng = np.random.default_rng(seed)
    out = Session(path=path)
    t_ns, g, seq, ep0 = start or (1_000, 0, 0, 0)
    rec = SessionRecorder(
        path, session_id=session_id, segment=segment, resume_from=resume_from,
        config_toml='[learner]\nname = "stmq"\ngamma = 0.9\n', seed=seed, learner="stmq",
        metadata={"calibration": {"px_per_mm": "25.0"}}, **kwargs,
    )

    def frame(write=True):
        nonlocal seq, t_ns
        t_ns += int(rng.integers(1, 1000))
        f = Frame(image=rng.integers(0, 256, size=size_px[::-1], dtype=np.uint8), time_ns=t_ns,
                  sequence=seq)
        seq += 1
        if write:
            rec.write_frame(f, log_time_ns=t_ns)
        out.records.append(f)
        return f

    for e, n_steps in enumerate(episodes):
        episode = ep0 + e
        before = frame()
        for s in range(n_steps):
            report = make_push(rng, episode, s, t_ns)
            t_ns = report.end_time_ns
            if not full_steps:
                rec.write_push(report, episode=episode, step=s)
            out.records.append(PushRecord(episode, s, report))
            after = frame(write=not full_steps)
            step = StepRecord(
                episode=episode, step=s, global_step=g, state=int(rng.integers(3000)),
                action=report.action.index, reward=float(s == n_steps - 1),
                next_state=int(rng.integers(3000)), terminal=s == n_steps - 1,
                x_px=float(rng.random() * 100), y_px=float(rng.random() * 100),
                next_x_px=float(rng.random() * 100), next_y_px=float(rng.random() * 100),
                frame_sequence=before.sequence, next_frame_sequence=after.sequence, time_ns=t_ns,
            )
            if full_steps:
                rec.write_full_step(report, after, step, episode=episode, step=s)
            else:
                rec.write_step(step)
            out.records.append(step)
            out.step_end_offsets.append(os.path.getsize(path))
            g += 1
            before = after
        t_ns += 1
        ep = EpisodeRecord(index=episode, steps=n_steps, discounted_return=0.9 ** (n_steps - 1),
                           gamma=0.9, start_state=3, reached_goal=True, time_ns=t_ns)
        rec.write_episode(ep)
        out.records.append(ep)
        snap = SnapshotRecord(episode=episode, global_step=g,
                              q=rng.normal(size=(7, 6)), time_ns=t_ns)
        rec.write_snapshot(snap)
        out.records.append(snap)
    if trailing_partial:
        report = make_push(rng, ep0 + len(episodes), 0, t_ns)
        rec.write_push(report, episode=ep0 + len(episodes), step=0)
        out.records.append(PushRecord(ep0 + len(episodes), 0, report))
        t_ns = report.end_time_ns
        frame()
    out.position = rec.position()
    out.end = (t_ns, g, seq, ep0 + len(episodes))
    checkpoint = b"PK-not-really-a-zip"
    rec.attach("checkpoint.npz", checkpoint, "application/x-npz")
    out.attachments["checkpoint.npz"] = ("application/x-npz", checkpoint)
    if close:
        rec.close()
    else:
        rec._file.flush()
        out.recorder = rec
    return out


def chunk_end_offsets(path: Path) -> list[int]:
    """The offset just after each top-level Chunk record of a file (its message indexes
    follow: a cut among them loses nothing of the chunk)."""
    data = Path(path).read_bytes()
    ends, pos = [], 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > len(data):
            break
        pos += 9 + length
        if opcode == 0x06:
            ends.append(pos)
    return ends


def step_chunk_end_offsets(s: Session) -> list[int]:
    """For each step of `s` (closed), where the chunk holding its step record ends: the
    smallest cut that keeps the step whole."""
    ends = chunk_end_offsets(s.path)
    return [max(e for e in ends if e <= end) for end in s.step_end_offsets]


def same_record(a, b) -> bool:
    """Equality of recorded values, frames compared pixel for pixel."""
    if isinstance(a, Frame) or isinstance(b, Frame):
        return (
            isinstance(a, Frame) and isinstance(b, Frame)
            and a.time_ns == b.time_ns and a.sequence == b.sequence
            and a.image.dtype == b.image.dtype and np.array_equal(a.image, b.image)
        )
    return type(a) is type(b) and a == b


def assert_same_records(got, expected) -> None:
    got, expected = list(got), list(expected)
    assert len(got) == len(expected), (len(got), len(expected))
    for i, (a, b) in enumerate(zip(got, expected)):
        assert same_record(a, b), (i, a, b)
