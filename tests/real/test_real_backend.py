"""The real backend on emulated C-863 daisy chains (ptys) and a video camera: building,
referencing, refusing to move before it, bench coordinates, and a camera that stops
delivering during a session (every axis stopped, then a checkpoint)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.backends import BenchSettings, open_bench
from drivers.bench import PushConfig
from drivers.errors import BackendError, DeviceTimeout, NotReferencedError, StageSettingError
from drivers.protocols import Bench, Camera, Stage
from drivers.real import reference_bench
from drivers.types import Action

from real_helpers import StallingCapture, real_config, write_video

PUSH = PushConfig(fast_velocity_mm_s=4.0, push_velocity_mm_s=2.0, move_timeout_s=10.0)


@pytest.fixture
def video(tmp_path):
    # the part sits still at (64, 80) px: 0.8 mm below the barrier centre
    return str(write_video(tmp_path / "still.avi", [(64.0, 80.0)] * 200))


def settings_for(chain, video, **kw) -> BenchSettings:
    return BenchSettings(push=PUSH, real=real_config(chain.port(1), video, **kw))


def moves(server) -> list[str]:
    return [line for c in server.controllers for line in c.received if line.startswith("MOV")]


def test_refuses_to_move_before_referencing(chain, video):
    bench = open_bench("real", settings_for(chain, video))
    try:
        assert isinstance(bench, Bench) and isinstance(bench.camera, Camera)
        assert all(isinstance(s, Stage) for s in bench.stages)
        assert not bench.referenced
        before = [s.position_mm for s in bench.stages]
        with pytest.raises(NotReferencedError, match="not referenced"):
            bench.push(Action(0, True))
        with pytest.raises(NotReferencedError):
            bench.stages[1].move_to(1.0)
        assert moves(chain) == []
        assert [s.position_mm for s in bench.stages] == pytest.approx(before)
    finally:
        bench.close()


def test_reference_then_push_in_bench_coordinates(chain, video):
    bench = open_bench("real", settings_for(chain, video))
    try:
        reference_bench(bench)
        assert bench.referenced
        for i, stage in enumerate(bench.stages):
            assert stage.limits_mm == pytest.approx((-0.5, 6.5))
            assert stage.position_mm == pytest.approx(0.0, abs=1e-3)  # retracted to home
            assert chain.controller(i + 1).position_mm("1") == pytest.approx(4.0, abs=1e-3)
        report, obs = bench.push(Action(0, False))
        assert obs.location.y_px == pytest.approx(80.0, abs=0.1)
        assert report.reached_retract_mm == pytest.approx(0.0, abs=1e-3)
        # a pusher whose axis misses the part runs only to its travel limit
        miss = next(i for i in range(3) if bench.geometry.contact_stage_mm(
            i, obs.location.x_mm, obs.location.y_mm) is None)
        report, _ = bench.push(Action(miss, True))
        assert not report.contact and report.reached_push_mm == pytest.approx(6.5, abs=1e-3)
    finally:
        bench.close()


def test_pushes_and_frames_are_stamped_with_the_time_of_day_on_one_clock(chain, video):
    """A real bench's recording shows when the bench worked (Foxglove and Rerun read its
    log times as dates), and a frame is known to come after the push it follows."""
    bench = open_bench("real", settings_for(chain, video))
    try:
        reference_bench(bench)
        before_ns = time.time_ns()
        report, obs = bench.push(Action(0, False))
        after_ns = time.time_ns()
        slack_ns = 1_000_000_000  # the wall clock may be slewed meanwhile; the bench's is not
        assert before_ns - slack_ns <= report.start_time_ns < report.end_time_ns
        assert report.end_time_ns <= obs.frame.time_ns <= after_ns + slack_ns
    finally:
        bench.close()


def test_a_stage_error_gives_the_position_in_bench_and_controller_mm(chain, video):
    """LimitError speaks bench mm; a timeout or controller error on the same stage must not
    give a controller position that reads as a bench one (4.9 mm for bench 0.9 mm)."""
    from drivers.errors import DeviceTimeout
    bench = open_bench("real", settings_for(chain, video))
    try:
        reference_bench(bench)
        stage = bench.stages[0]
        stage.move_to(1.0)
        chain.stall("1", controller=1)
        with pytest.raises(DeviceTimeout, match=r"\(position controller [\d.]+ mm = bench "
                                                r"[\d.]+ mm\)") as caught:
            stage.wait(0.3)
        text = str(caught.value)
        controller_mm = float(text.split("position controller ")[1].split(" ")[0])
        bench_mm = float(text.split("= bench ")[1].split(" ")[0])
        assert bench_mm == pytest.approx(stage.sign * (controller_mm - stage.zero_mm), abs=1e-4)
    finally:
        chain.stall("1", controller=1, stalled=False)
        bench.close()


def test_reference_on_start(chain, video):
    bench = open_bench("real", settings_for(chain, video, reference_on_start=True))
    try:
        assert bench.referenced
        assert all(s.position_mm == pytest.approx(0.0, abs=1e-3) for s in bench.stages)
    finally:
        bench.close()


def test_frame_size_must_match_the_geometry(chain, tmp_path):
    small = str(write_video(tmp_path / "small.avi", [(30.0, 30.0)] * 3, size=96))
    with pytest.raises(BackendError, match="96x96 px frames but the geometry expects 128x128"):
        open_bench("real", settings_for(chain, small))
    # the ports were given back: the bench can be built again on the same pty
    with pytest.raises(BackendError):
        open_bench("real", settings_for(chain, small))


@pytest.mark.parametrize("key", ["push_velocity_mm_s", "fast_velocity_mm_s"])
def test_a_velocity_the_controller_refuses_is_found_before_anything_moves(chain, video, key):
    """The emulated stages go at most 5 mm/s; 6 is refused when the bench is built (naming
    the key), not in the middle of the first push with its tip inside the barrier."""
    import dataclasses
    settings = dataclasses.replace(settings_for(chain, video, reference_on_start=True),
                                   push=dataclasses.replace(PUSH, **{key: 6.0}))
    with pytest.raises(BackendError, match=f"refuses push.{key} = 6 mm/s"):
        open_bench("real", settings)
    assert moves(chain) == [] and not chain.any_moving()
    assert not any(line.startswith("FRF") for c in chain.controllers for line in c.received)
    open_bench("real", settings_for(chain, video)).close()  # the ports were given back


def test_a_controller_that_does_not_answer_names_its_pusher_and_address(chain, video):
    import dataclasses
    settings = settings_for(chain, video)
    pushers = list(settings.real.pushers)
    pushers[2] = dataclasses.replace(pushers[2], address=4)  # no controller 4 on the chain
    settings = dataclasses.replace(settings, real=dataclasses.replace(settings.real,
                                                                      pushers=tuple(pushers)))
    with pytest.raises(DeviceTimeout, match=r"pusher 2 \(real.pushers\[2\], address 4 on .*"
                                            r"real.pushers\[2\].address"):
        open_bench("real", settings)


def test_missing_calibration_file_says_what_to_run_and_where_it_was_named(chain, video,
                                                                         tmp_path):
    missing = str(tmp_path / "none.json")
    with pytest.raises(BackendError, match=r"^real.calibration: .*microbench calibrate"):
        open_bench("real", settings_for(chain, video, calibration=missing))
    # given as the backend's argument, the file is named there, not as real.calibration
    with pytest.raises(BackendError, match=rf"^backend real:{missing}: .*microbench calibrate"):
        open_bench(f"real:{missing}", settings_for(chain, video))


def test_unconfigured_real_backend_points_to_the_example():
    with pytest.raises(BackendError, match="examples/real_bench.toml"):
        open_bench("real", BenchSettings())


def test_lost_camera_during_a_session_stops_every_axis_then_checkpoints(chain, tmp_path, monkeypatch):
    import drivers.opencv_camera as oc
    from microbench.checkpoint import Checkpoint
    from microbench.config import Config, SessionConfig
    from microbench.learn import learn

    video = str(write_video(tmp_path / "still.avi", [(64.0, 80.0)] * 200))
    release = threading.Event()
    captures = []
    real_open = oc.open_capture

    def stalling(source, **kw):
        captures.append(StallingCapture(real_open(source, **kw), 12, release))
        return captures[-1]

    monkeypatch.setattr(oc, "open_capture", stalling)
    settings = settings_for(chain, video, reference_on_start=True, timeout_s=0.3)
    config = Config(backend="real", push=PUSH, real=settings.real,
                    session=SessionConfig(episodes=3, reset_pushes=2, checkpoint_every_steps=1))
    ckpt = tmp_path / "session.ckpt.npz"
    try:
        with pytest.raises(DeviceTimeout, match="no frame within 0.3 s"):
            learn(config, checkpoint=str(ckpt), progress=False)
    finally:
        release.set()
    assert captures and captures[0].reads == 12
    # every axis was stopped (HLT on each controller after its last MOV) and is still
    for controller in chain.controllers:
        lines = controller.received
        last_move = max(i for i, line in enumerate(lines) if line.startswith("MOV"))
        assert any(line.startswith("HLT") for line in lines[last_move:]), lines[-8:]
        assert not controller.is_moving()
    # ... and the session was checkpointed: it can be resumed
    checkpoint = Checkpoint.load(str(ckpt))
    assert "[real]" in checkpoint.meta["config_toml"]
    assert checkpoint.meta["progress"]["global_step"] >= 0
    assert np.asarray(checkpoint.last_frame).shape == (128, 128)


def test_a_camera_that_does_not_open_is_an_input_error_before_anything_moves(chain, tmp_path):
    """README: a camera lost mid-run is a device error (exit 3); one that does not open is a
    mistake in the input (exit 2), naming real.camera.source, before any stage moves."""
    from click.testing import CliRunner

    from microbench.cli import main
    from microbench.config import Config, config_to_toml
    missing = str(tmp_path / "no-such-camera.avi")
    settings = settings_for(chain, missing, reference_on_start=True)
    with pytest.raises(BackendError, match=r"real.camera.source.*no-such-camera.avi"):
        open_bench("real", settings)
    config = tmp_path / "bench.toml"
    config.write_text(config_to_toml(Config(backend="real", push=PUSH, real=settings.real)))
    for command in (["learn", "--episodes", "1", "--record", str(tmp_path / "run.mcap")],
                    ["calibrate", "--out", str(tmp_path / "cal.json")]):
        result = CliRunner().invoke(main, [*command, "--config", str(config)])
        assert result.exit_code == 2, result.output
        assert result.stderr.strip().splitlines()[-1].startswith("error: real.camera.source")
    assert moves(chain) == []
    assert not any(line.startswith(("FRF", "FNL", "FPL")) for c in chain.controllers
                   for line in c.received)


@pytest.mark.parametrize(("change", "message"), [
    ({"axis": "A"}, r"has no axis 'A'; its axes are \['1'\] \(SAI\?\); fix real.pushers\[1\].axis in the "
     r"configuration$"),
    ({"low_mm": 16.0, "high_mm": 25.0, "zero_mm": 16.5},
     r"soft limits \(16.0, 25.0\) do not overlap the controller's travel range \[0, 15\] mm "
     r"\(TMN\?/TMX\?\); fix real.pushers\[1\].low_mm / high_mm in the configuration$"),
])
def test_a_pusher_that_does_not_fit_its_controller_names_its_key(chain, video, change, message):
    """An axis the controller lacks, or soft limits outside its travel, is a mistake in the
    configuration: the error names the pusher's key (and the travel to fit), not 'the
    configuration', and nothing moves."""
    import dataclasses
    settings = settings_for(chain, video)
    pushers = list(settings.real.pushers)
    pushers[1] = dataclasses.replace(pushers[1], **change)
    settings = dataclasses.replace(settings, real=dataclasses.replace(settings.real,
                                                                      pushers=tuple(pushers)))
    with pytest.raises(StageSettingError, match=message):
        open_bench("real", settings)
    assert moves(chain) == [] and not chain.any_moving()
    open_bench("real", settings_for(chain, video)).close()  # the ports were given back


def test_a_query_the_controller_refuses_at_opening_names_the_pusher_and_the_code(
        chain, video, monkeypatch):
    """A controller that answers but refuses a query (here a model without TMN?, error 2) is
    at the right address, baud rate and cable: the error names the pusher, the code and its
    meaning, not the advice to check the address that a silent controller gets."""
    from drivers.pi import emulator
    from drivers.pi.gcs import QueryRefused
    commands = dict(emulator._COMMANDS)
    del commands["TMN?"]
    monkeypatch.setattr(emulator, "_COMMANDS", commands)
    with pytest.raises(QueryRefused) as info:
        open_bench("real", settings_for(chain, video))
    assert info.value.code == 2
    message = str(info.value)
    assert message.startswith("controller error 2: Unknown command (pusher 0 (real.pushers[0], ")
    assert "did not answer" in message and "TMN?" in message
    assert "check the controller's address" not in message
    assert moves(chain) == []
