"""The device contract, asserted identically on every backend (see conftest.BACKENDS)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.errors import LimitError, PushAborted
from drivers.protocols import Bench, Camera, Stage
from drivers.types import Action, Frame, Observation, PushReport


def test_bench_camera_and_stages_implement_the_protocols(bench):
    assert isinstance(bench, Bench)
    assert isinstance(bench.camera, Camera)
    assert len(bench.stages) == 3 and all(isinstance(s, Stage) for s in bench.stages)


def test_frames_are_mono8_with_increasing_sequence_and_time(bench):
    frames = [bench.camera.grab() for _ in range(5)]
    for frame in frames:
        assert isinstance(frame, Frame)
        assert frame.image.dtype == np.uint8 and frame.image.ndim == 2
        assert frame.image.shape == (bench.camera.height_px, bench.camera.width_px)
    sequences = [f.sequence for f in frames]
    times = [f.time_ns for f in frames]
    assert sequences == list(range(sequences[0], sequences[0] + 5))
    assert all(b > a for a, b in zip(times, times[1:]))


@pytest.mark.parametrize("offset_mm", [-0.5, 0.5, float("nan"), float("inf")])
def test_stage_refuses_targets_outside_its_limits_and_does_not_move(bench, offset_mm):
    stage = bench.stages[0]
    low, high = stage.limits_mm
    before = stage.position_mm
    target = (low + offset_mm) if offset_mm < 0 else (high + offset_mm)
    if offset_mm != offset_mm or offset_mm == float("inf"):
        target = offset_mm
    with pytest.raises(LimitError, match="soft limits"):
        stage.move_to(target)
    bench.camera.grab()  # let time pass
    assert stage.position_mm == pytest.approx(before, abs=1e-6)
    assert stage.on_target


def test_move_and_wait_reach_the_target(bench):
    stage = bench.stages[1]
    stage.move_to(0.3)
    assert stage.wait(10.0) == pytest.approx(0.3, abs=1e-3)
    assert stage.on_target
    stage.move_by(-0.2)
    assert stage.wait(10.0) == pytest.approx(0.1, abs=1e-3)


def test_stop_halts_a_move(bench):
    stage = bench.stages[2]
    start = stage.position_mm
    low, high = stage.limits_mm
    stage.move_to(high, velocity_mm_s=0.5)
    bench.camera.grab()  # some time passes while it moves
    stage.stop()
    halted = stage.position_mm
    bench.camera.grab()
    bench.camera.grab()
    assert stage.on_target
    assert stage.position_mm == pytest.approx(halted, abs=1e-6)
    assert start <= halted < high - 0.1


def test_push_returns_a_report_and_a_new_observation(bench):
    first = bench.observe()
    report, observation = bench.push(Action(0, True))
    assert isinstance(report, PushReport) and isinstance(observation, Observation)
    assert report.action == Action(0, True)
    assert observation.frame.sequence > first.frame.sequence
    assert report.end_time_ns >= report.start_time_ns
    assert report.reached_retract_mm == pytest.approx(bench.push_config.home_mm, abs=1e-3)
    for stage in bench.stages:
        assert stage.on_target


def test_the_observation_after_a_push_is_of_a_frame_taken_after_it_ended(bench):
    bench.observe()
    for action in (Action(0, True), Action(1, False)):
        report, observation = bench.push(action)
        assert observation.frame.time_ns >= report.end_time_ns
        assert bench.last_observation is observation and not bench.observation_stale


def test_stop_does_not_latch_abort_does_until_cleared(bench):
    bench.observe()
    bench.stop()  # the error path (a lost part is looked for again after it): pushes go on
    report, _ = bench.push(Action(0, True))
    assert report.reached_retract_mm == pytest.approx(bench.push_config.home_mm, abs=1e-3)
    positions = [stage.position_mm for stage in bench.stages]
    bench.abort()
    assert bench.aborted
    for _ in range(2):  # refused, every time, before anything moves
        with pytest.raises(PushAborted, match="aborted on request") as caught:
            bench.push(Action(1, True))
        partial = caught.value.report
        assert partial is not None and partial.action == Action(1, True)
        assert np.isnan(partial.reached_approach_mm) and np.isnan(partial.moved_px)
        assert partial.end_time_ns >= partial.start_time_ns
    bench.camera.grab()  # let time pass
    assert [stage.position_mm for stage in bench.stages] == pytest.approx(positions, abs=1e-6)
    assert bench.observation_stale  # after a failed push the next one observes first
    bench.clear_abort()
    report, observation = bench.push(Action(1, True))
    assert not bench.aborted and report.contact in (True, False)
    assert report.reached_retract_mm == pytest.approx(bench.push_config.home_mm, abs=1e-3)


def test_an_axis_that_cannot_be_stopped_does_not_keep_the_others_moving(bench, caplog):
    from drivers.errors import DeviceConnectionError
    stopped = []
    for i, stage in enumerate(bench.stages):
        # PI stages are halted in two halves (every HLT sent before any answer is read)
        which = "send_halt" if hasattr(stage, "send_halt") else "stop"
        stop = getattr(stage, which)

        def watched(stop=stop, i=i):
            stopped.append(i)
            if i == 0:
                raise DeviceConnectionError("pusher 0: the port vanished")
            stop()
        setattr(stage, which, watched)
    with caplog.at_level("WARNING", logger="drivers.bench"):
        bench.stop()
    assert stopped == [0, 1, 2]
    assert "could not stop" in caplog.text and "port vanished" in caplog.text
    # the error that stopped the bench says which axis may still move, and so does the CLI
    from drivers.bench import stop_after_error
    from drivers.errors import DeviceTimeout
    from microbench.exits import axes_stopped_text
    name = str(getattr(bench.stages[0], "name", bench.stages[0]))
    error = DeviceTimeout("no frame")
    stop_after_error(bench, error)
    assert error.unstopped_axes == (name,)
    assert axes_stopped_text(error) == (f"{name} could not be stopped from here: stop it at the "
                                        "controller (its stop button or its power)")
    assert axes_stopped_text(DeviceTimeout("no frame")) == "every axis was stopped"
    interrupt = KeyboardInterrupt()  # Ctrl-C while the stages reference: the same is said
    stop_after_error(bench, interrupt)
    assert axes_stopped_text(interrupt).startswith(f"{name} could not be stopped")


def test_a_push_that_would_end_beyond_the_travel_limit_moves_no_axis(backend_name):
    """The bench computes every target of a push before its first move: a part too far along
    the axis for the push length is refused as a LimitError naming the travel limit, and no
    axis is commanded at all (not an approach first, then a refused push leaving the tip out)."""
    from drivers.backends import BenchSettings, open_bench
    from drivers.bench import PushConfig
    bench = open_bench(backend_name, BenchSettings(push=PushConfig(long_push_mm=5.0)), seed=1)
    try:
        bench.reset_part(0.0, 0.0)  # contact about 2.2 mm along each axis: 7.2 mm > 6 mm
        stage = bench.stages[0]
        contact = bench.geometry.contact_stage_mm(0, *bench.geometry.px_to_mm(
            bench.last_observation.location.x_px, bench.last_observation.location.y_px))
        assert contact is not None and contact + 5.0 > stage.limits_mm[1] > contact
        commanded = []
        for i, s in enumerate(bench.stages):
            original = s.move_to
            s.move_to = (lambda target, *a, i=i, original=original, **k:
                         (commanded.append((i, target)), original(target, *a, **k))[1])
        positions = [s.position_mm for s in bench.stages]
        with pytest.raises(LimitError) as refused:
            bench.push(Action(0, True))
        assert commanded == []
        assert "beyond the travel limit" in str(refused.value)
        bench.camera.grab()  # let time pass
        assert [s.position_mm for s in bench.stages] == pytest.approx(positions, abs=1e-6)
        report, _ = bench.push(Action(0, False))  # a short one fits, and is carried out
        assert report.contact and commanded
    finally:
        bench.close()
