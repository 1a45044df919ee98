"""RecorderSink holds a step's push and frame until its StepDone and writes the three with one
call: the file must be the one that writing each event as it comes makes, byte for byte."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.types import Action, Frame, Location, Observation, PushReport
from microbench.events import (EpisodeEnded, FrameObserved, PushDone, SessionEnded,
                               SessionStarted, StepDone)
from microbench.sinks import RecorderSink
from replay import open_recording
from replay.records import EpisodeRecord, SnapshotRecord, StepRecord


class ImmediateRecorderSink(RecorderSink):
    """The sink as it was: every event written when it comes, one recorder call each."""

    def handle(self, event) -> None:
        self.write(event)


class Script:
    """Events of a made-up session, in the loop's order, with deliberate oddities."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.t = 1_000
        self.seq = 0
        self.g = 0

    def observation(self) -> Observation:
        self.t += int(self.rng.integers(1, 1000))
        frame = Frame(self.rng.integers(0, 256, size=(16, 20), dtype=np.uint8), self.t, self.seq)
        self.seq += 1
        x, y = (float(v) for v in self.rng.random(2) * 20)
        return Observation(frame, Location(x, y, x / 25, y / 25, 50.0))

    def report(self) -> PushReport:
        start = self.t
        self.t += int(self.rng.integers(1, 10**6))
        return PushReport(
            action=Action.from_index(int(self.rng.integers(6))), contact=bool(self.rng.integers(2)),
            commanded_approach_mm=1.0, commanded_push_mm=float(self.rng.normal()),
            commanded_retract_mm=0.0, reached_approach_mm=1.0, reached_push_mm=1.2,
            reached_retract_mm=0.0, approach_s=0.1, push_s=0.05, retract_s=0.1,
            start_time_ns=start, end_time_ns=self.t, moved_px=float(self.rng.random()))

    def step_events(self, episode: int, step: int, before: Observation):
        report = self.report()
        after = self.observation()
        record = StepRecord(
            episode=episode, step=step, global_step=self.g, state=int(self.rng.integers(3000)),
            action=report.action.index, reward=0.0, next_state=int(self.rng.integers(3000)),
            terminal=False, x_px=before.location.x_px, y_px=before.location.y_px,
            next_x_px=after.location.x_px, next_y_px=after.location.y_px,
            frame_sequence=before.frame.sequence, next_frame_sequence=after.frame.sequence,
            time_ns=after.frame.time_ns)
        self.g += 1
        return report, after, [PushDone(report, episode, step),
                               FrameObserved(after.frame, after, episode, step),
                               StepDone(record, report, before, after)]

    def events(self, episodes=3, steps=4):
        yield SessionStarted("s", "stmq", 3000, 6, episodes, 0, False, "", 0)
        for e in range(episodes):
            for k in range(-2, 0):  # reset pushes (negative steps), each with its frame
                report = self.report()
                obs = self.observation()
                yield PushDone(report, e, k)
                yield FrameObserved(obs.frame, obs, e, k)
            before = self.observation()
            yield FrameObserved(before.frame, before, e, -1)
            for s in range(steps):
                report, after, step = self.step_events(e, s, before)
                if e == 1 and s == 1:
                    # a StepDone whose push and frame are not the ones held
                    step[2] = StepDone(step[2].record, self.report(), before, self.observation())
                if e == 1 and s == 2:
                    step = step[:2] + ["checkpoint"] + step[2:]  # a checkpoint mid-step
                if e == 2 and s == 1:
                    step = step[1:]  # a frame with no push before it
                yield from step
                before = after
            self.t += 1
            q = self.rng.normal(size=(5, 6))
            yield EpisodeEnded(
                EpisodeRecord(index=e, steps=steps, discounted_return=0.5, gamma=0.9,
                              start_state=1, reached_goal=True, time_ns=self.t),
                SnapshotRecord(episode=e, global_step=self.g, q=q, time_ns=self.t))


def run(sink_class, path, *, end="session", seed=0):
    sink = sink_class(path, session_id="sess", config_toml="", seed=0, learner="stmq")
    script = Script(seed)
    positions = []
    for event in script.events():
        if event == "checkpoint":
            positions.append(sink.checkpoint_state()["position"])
        else:
            sink.handle(event)
    if end == "session":
        sink.handle(SessionEnded([4, 4, 4], np.zeros((5, 6)), False, b"npz", script.t))
    elif end == "mid-step":  # the loop fails between a push and its step
        report, after, step = script.step_events(3, 0, script.observation())
        sink.handle(step[0])
        sink.handle(step[1])
        positions.append(sink.checkpoint_state()["position"])
    sink.close()
    return positions


@pytest.mark.parametrize("end", ["session", "mid-step", "none"])
def test_held_events_make_the_file_that_immediate_writes_make(tmp_path, end):
    expected = run(ImmediateRecorderSink, tmp_path / "immediate.mcap", end=end)
    got = run(RecorderSink, tmp_path / "held.mcap", end=end)
    assert got == expected  # checkpoint positions
    assert (tmp_path / "held.mcap").read_bytes() == (tmp_path / "immediate.mcap").read_bytes()
    assert len(list(open_recording(tmp_path / "held.mcap").steps())) == 3 * 4


def test_a_learnt_session_records_every_step_through_one_call(tmp_path, monkeypatch):
    from microbench.config import Config
    from microbench.learn import learn
    from replay.writer import SessionRecorder

    calls = {"full": 0, "step": 0}
    full, step = SessionRecorder.write_full_step, SessionRecorder.write_step

    def count_full(self, *args, **kwargs):
        calls["full"] += 1
        return full(self, *args, **kwargs)

    def count_step(self, *args, **kwargs):
        calls["step"] += 1
        return step(self, *args, **kwargs)

    monkeypatch.setattr(SessionRecorder, "write_full_step", count_full)
    monkeypatch.setattr(SessionRecorder, "write_step", count_step)
    outcome = learn(Config().replace(seed=2, session_episodes=1, session_max_steps_per_episode=50),
                    record=str(tmp_path / "run.mcap"), progress=False)
    # each episode's first step shares its chunk with the reset frame: the three calls
    assert calls["full"] == outcome.result.global_step and calls["step"] == 1
    steps = list(open_recording(tmp_path / "run.mcap").steps())
    assert len(steps) == outcome.result.global_step
