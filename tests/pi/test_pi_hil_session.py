"""The session loop on the hil bench (the real PI driver over ptys to the emulator): Ctrl-C in
the middle of a push stops every axis and nothing moves after it; the aborted push is neither
learnt nor recorded as a step; the session resumes, its segments follow one another in log
time and its recording replays strictly."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader

from microbench.checkpoint import Checkpoint
from microbench.config import load_config
from microbench.events import PushDone, StatelessSink, StepDone
from microbench.learn import learn
from microbench.replay_cmd import run_replay
from replay import find_segments, open_recording
from replay.script import LostPush, ResetPush, Step, iter_script

from pi_helpers import wait_until

TINY = Path(__file__).resolve().parents[2] / "recordings" / "tiny-capped.toml"
MOTION = {"MOV", "MVR", "FRF", "FNL", "FPL", "SVO", "VEL"}  # commands that move or arm an axis


def _log_times_ns(path: Path) -> list[int]:
    """Every log time in the MCAP file `path`: its messages' and its attachments', as written
    (read with the mcap library, not ours: what Foxglove shows)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        times = [message.log_time for _, _, message in reader.iter_messages(log_time_order=False)]
    with open(path, "rb") as f:
        times += [attachment.log_time for attachment in make_reader(f).iter_attachments()]
    return times


class _CtrlCDuringPush(StatelessSink):
    """Sends SIGINT to the main thread from inside push number `at` (counted from 0, reset
    pushes included), once its approach move has been commanded (in the worker thread's first
    `wait`), and lets the push go on only once the halts have reached the controllers: Ctrl-C
    in the middle of a move. `placing=False` makes the bench reset by pushes, as a physical
    one does."""

    name = "ctrl-c"

    def __init__(self, at: int | None, placing: bool = True) -> None:
        self.at = at
        self.placing = placing
        self.pushes_done = 0
        self.fired = False
        self.sent_before: dict[int, int] = {}  # emulated controller -> commands received before
        self.bench = None

    def hook(self, session) -> None:
        self.bench = session.bench
        if not self.placing:
            self.bench._placer = None
        for stage in self.bench.stages:
            stage.wait = self._wrap(stage.wait)

    def _wrap(self, wait):
        def wrapped(*args, **kwargs):
            if self.pushes_done == self.at and not self.fired:
                self.fired = True
                controllers = self.bench.emulator.controllers
                for c in controllers:
                    self.sent_before[c.address] = len(c.received)
                signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
                # go on once the stop has reached every controller (its HLTs)
                wait_until(lambda: all(
                    any(line.startswith("HLT") for line in c.received[self.sent_before[c.address]:])
                    for c in controllers), timeout_s=30.0)
            return wait(*args, **kwargs)
        return wrapped

    def handle(self, event) -> None:
        if isinstance(event, PushDone):
            self.pushes_done += 1


@pytest.mark.parametrize("placing", [True, False], ids=["placed", "reset-by-pushes"])
def test_ctrl_c_in_a_push_moves_nothing_after_the_abort_and_the_session_resumes(tmp_path, placing):
    config = load_config(TINY).replace(backend="hil", seed=3, session_episodes=2,
                                       session_max_steps_per_episode=8, session_reset_pushes=3)
    rec, ckpt = tmp_path / "run.mcap", tmp_path / "run.ckpt.npz"
    # placed: in the push of step 5; reset by pushes: in the second push of the second reset
    at = 5 if placing else 3 + 8 + 1
    ctrl_c = _CtrlCDuringPush(at, placing)
    first = learn(config, record=str(rec), checkpoint=str(ckpt), progress=False,
                  extra_sinks=[ctrl_c], session_hook=ctrl_c.hook)
    assert ctrl_c.fired
    assert first.result.interrupted
    # the aborted push was not learnt, and the checkpoint is of the steps before it
    steps_before = 5 if placing else 8
    assert first.result.global_step == steps_before
    assert Checkpoint.load(ckpt).meta["progress"]["global_step"] == steps_before
    # no motion command reached any controller after the Ctrl-C, only the halts
    for c in ctrl_c.bench.emulator.controllers:
        after = c.received[ctrl_c.sent_before[c.address]:]
        assert not [line for line in after if line.split()[0] in MOTION], after
        assert any(line.startswith("HLT") for line in after), after
    # recorded: the steps before, and the aborted push as lost (the learner or the reset
    # chose it), not as a step
    recording = open_recording(rec)
    assert [s.global_step for s in recording.steps()] == list(range(steps_before))
    pushes = [(p.episode, p.step, p.lost) for p in recording.pushes()]
    if placing:
        assert pushes == [(0, k, False) for k in range(5)] + [(0, 5, True)]
    else:
        assert pushes[-3:] == [(0, 7, False), (1, -3, False), (1, -2, True)]

    # resumed (a new bench: the part observed again before the first push), to the end
    resumed = _CtrlCDuringPush(None, placing)
    out = learn(config, resume=str(ckpt), progress=False, session_hook=resumed.hook)
    assert not out.result.interrupted and out.result.steps_per_episode == [8, 8]
    segments = find_segments(rec)
    assert len(segments) == 2
    # the resumed segment's log times follow the first's (the clock carried on past the abort)
    assert min(_log_times_ns(segments[1])) >= max(_log_times_ns(segments[0]))
    items = list(iter_script(open_recording(segments)))
    assert [s.record.global_step for s in items if isinstance(s, Step)] == list(range(16))
    lost = [i for i, item in enumerate(items) if isinstance(item, LostPush)]
    assert len(lost) == 1  # closed by the frame the resumed session looked at the part in
    following = items[lost[0] + 1]
    assert isinstance(following, Step if placing else ResetPush)
    if placing:
        assert following.record.frame_sequence == items[lost[0]].frame.sequence
    # the two segments replay strictly: the choice spent on the aborted push included
    out = run_replay([str(rec)], mode="strict")
    assert out["ok"] and out["divergences"] == 0 and out["states_match"] and out["q_match"], out
    assert out["steps"] == 16


class _StopAfterStep(StatelessSink):
    """Asks the session to stop once global step `at` - 1 is done (between two pushes)."""

    name = "stop-after-step"

    def __init__(self, at: int) -> None:
        self.at = at
        self.session = None

    def hook(self, session) -> None:
        self.session = session

    def handle(self, event) -> None:
        if isinstance(event, StepDone) and event.record.global_step + 1 == self.at:
            self.session.request_stop()


def test_a_resumed_session_carries_its_log_times_on_after_the_last_segment(tmp_path):
    """Each time a hil session resumes, the emulator's clock (and with it the world's time,
    the frames and the pushes) goes on from the time the checkpoint was taken instead of from
    0: every log time of a segment is at or after the last log time of the segment before,
    so the segments follow one another in Foxglove, and the session still replays strictly."""
    config = load_config(TINY).replace(backend="hil", seed=4, session_episodes=2,
                                       session_max_steps_per_episode=8, hil_time_scale=100.0)
    rec, ckpt = tmp_path / "run.mcap", tmp_path / "run.ckpt.npz"
    stop = _StopAfterStep(5)
    first = learn(config, record=str(rec), checkpoint=str(ckpt), progress=False,
                  extra_sinks=[stop], session_hook=stop.hook)
    assert first.result.interrupted and first.result.global_step == 5
    stop = _StopAfterStep(11)
    second = learn(config, resume=str(ckpt), progress=False, extra_sinks=[stop],
                   session_hook=stop.hook)
    assert second.result.interrupted and second.result.global_step == 11
    third = learn(config, resume=str(ckpt), progress=False)
    assert not third.result.interrupted and third.result.steps_per_episode == [8, 8]

    segments = find_segments(rec)
    assert len(segments) == 3
    times = [_log_times_ns(path) for path in segments]
    assert all(times)
    for k in range(1, len(segments)):
        assert min(times[k]) >= max(times[k - 1]), (k, min(times[k]), max(times[k - 1]))
    # and the frames, as our reader gives them, are in time order across the segments
    recording = open_recording(segments)
    frame_times = [frame.time_ns for frame in recording.frames()]
    assert frame_times == sorted(frame_times)
    out = run_replay([str(rec)], mode="strict")
    assert out["ok"] and out["divergences"] == 0 and out["states_match"] and out["q_match"], out
    assert out["steps"] == 16


def test_a_ctrl_c_before_the_sessions_handlers_are_in_place_stops_it_as_it_starts(
        tmp_path, monkeypatch):
    """Ctrl-C once the bench is referenced and the session prepared, before the session has put
    its handlers in place (asyncio's loop being made): Python's own handler raised a bare
    KeyboardInterrupt out of `learn` (the command's 'interrupted', no checkpoint, no resume
    line; a SIGTERM there killed the process). It is now the session's stop: nothing moves, a
    checkpoint of step 0 is kept and the session resumes to its end."""
    import asyncio

    config = load_config(TINY).replace(backend="hil", seed=3, session_episodes=1,
                                       session_max_steps_per_episode=4)
    ckpt = tmp_path / "run.ckpt.npz"
    run, seen = asyncio.run, {}

    def ctrl_c_first(main, **kwargs):
        seen["sent"] = {c.address: len(c.received) for c in seen["bench"].emulator.controllers}
        signal.raise_signal(signal.SIGINT)
        return run(main, **kwargs)
    monkeypatch.setattr(asyncio, "run", ctrl_c_first)
    try:
        out = learn(config, record=str(tmp_path / "run.mcap"), checkpoint=str(ckpt),
                    progress=False, session_hook=lambda s: seen.update(bench=s.bench))
    except KeyboardInterrupt:
        pytest.fail("the Ctrl-C escaped as a KeyboardInterrupt")
    monkeypatch.undo()
    assert out.result.interrupted and out.signal == signal.SIGINT
    assert out.result.global_step == 0
    assert Checkpoint.load(ckpt).meta["progress"]["global_step"] == 0
    for c in seen["bench"].emulator.controllers:
        after = c.received[seen["sent"][c.address]:]
        assert not [line for line in after if line.split()[0] in MOTION], after
    resumed = learn(None, resume=str(ckpt), progress=False)
    assert not resumed.result.interrupted and resumed.result.steps_per_episode == [4]
