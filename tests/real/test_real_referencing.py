"""Referencing the real bench on emulated C-863 chains: one stage at a time, each retracted
before the next one moves (never two tips inside the barrier); a reference switch inside the
barrier is reported; the shipped example references on the retract side; `microbench
calibrate` references once; closing halts the configured axes only."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import pytest

from drivers.backends import BenchSettings, open_bench
from drivers.bench import PushConfig
from drivers.real import reference_bench

from real_helpers import real_config, write_video

pytestmark = pytest.mark.timeout(60)
PUSH = PushConfig(fast_velocity_mm_s=4.0, push_velocity_mm_s=2.0, move_timeout_s=10.0)
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "real_bench.toml"
ZERO_MM = 4.0  # real_config's zero_mm: the retracted position, in controller (physical) mm
REFERENCE_COMMANDS = ("FRF", "FNL", "FPL")


@pytest.fixture
def video(tmp_path):
    return str(write_video(tmp_path / "still.avi", [(64.0, 80.0)] * 50))


def record_motions(server) -> list:
    """Every motion the emulated axes start, in order: (controller address, Motion)."""
    events: list = []
    for controller in server.controllers:
        controller.listener = lambda address, _axis, motion: events.append((address, motion))
    return events


def references(server) -> list[list[str]]:
    return [[line for line in c.received if line.split(" ")[0] in REFERENCE_COMMANDS]
            for c in server.controllers]


def reference_and_retract(chain, video, caplog, **real) -> None:
    """Open the real bench on `chain`, reference it (warnings captured) and check that every
    stage ends referenced at the retracted position."""
    bench = open_bench("real", BenchSettings(push=PUSH, real=real_config(chain.port(1), video,
                                                                         **real)))
    try:
        with caplog.at_level(logging.WARNING, logger="drivers.real"):
            reference_bench(bench)
        assert bench.referenced
        assert [s.position_mm for s in bench.stages] == pytest.approx([0.0] * 3, abs=1e-3)
    finally:
        bench.close()


def test_each_stage_is_retracted_before_the_next_is_referenced(chain, video, caplog):
    events = record_motions(chain)
    reference_and_retract(chain, video, caplog)
    moves = [(address, m) for address, m in events if m.target_mm != m.start_mm]
    # FRF to the switch at 7.5 mm (3.5 mm into the barrier), then back to 4.0 mm, per stage
    assert [(a, round(m.target_mm, 3)) for a, m in moves] == [
        (1, 7.5), (1, ZERO_MM), (2, 7.5), (2, ZERO_MM), (3, 7.5), (3, ZERO_MM)]
    for (_, retract), (_, next_reference) in zip(moves[1::2], moves[2::2]):
        assert retract.end_ns <= next_reference.start_ns  # back out before the next one moves
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for pusher in range(3):
        message = next(m for m in warnings if m.startswith(f"pusher {pusher} "))
        assert "(FRF)" in message and "+3.500 mm" in message and 'reference_mode = "FNL"' in message


def test_the_retract_side_limit_switch_never_enters_the_barrier(chain, video, caplog):
    events = record_motions(chain)
    reference_and_retract(chain, video, caplog, reference_mode="FNL")
    assert max(m.target_mm for _, m in events) <= ZERO_MM + 1e-9
    assert not [r for r in caplog.records if "referencing" in r.getMessage()]
    assert references(chain) == [["FNL 1"]] * 3


def test_the_example_configuration_references_on_the_retract_side(chain, tmp_path, caplog):
    from microbench.config import load_config
    config = load_config(EXAMPLE)
    assert {p.reference_mode for p in config.real.pushers if not p.reversed} == {"FNL"}
    assert {p.reference_mode for p in config.real.pushers if p.reversed} <= {"FPL"}
    video = str(write_video(tmp_path / "v.avi", [(64.0, 64.0)] * 5))
    real = dataclasses.replace(
        config.real, calibration="",
        ports=tuple(dataclasses.replace(p, port=chain.port(1)) for p in config.real.ports),
        pushers=tuple(dataclasses.replace(p, port=chain.port(1)) for p in config.real.pushers),
        camera=dataclasses.replace(config.real.camera, source=video, width_px=0, height_px=0, roi=()))
    events = record_motions(chain)
    with caplog.at_level(logging.WARNING, logger="drivers.real"):
        bench = open_bench("real", dataclasses.replace(config.bench, real=real))  # reference_on_start
    try:
        assert bench.referenced
    finally:
        bench.close()
    zero = {i + 1: p.zero_mm for i, p in enumerate(config.real.pushers)}
    assert all(m.target_mm <= zero[address] + 1e-9 for address, m in events)  # no tip ever went in
    assert not [r for r in caplog.records if "referencing" in r.getMessage()]


@pytest.mark.parametrize("on_start", [True, False])
def test_calibrate_references_each_stage_once(chain, video, on_start):
    from microbench.calibrate import open_for_calibration
    from microbench.config import Config
    config = Config(backend="real", push=PUSH,
                    real=real_config(chain.port(1), video, reference_on_start=on_start))
    bench, _ = open_for_calibration(config, "real", 0)
    try:
        assert bench.referenced
    finally:
        bench.close()
    assert references(chain) == [["FRF 1"]] * 3


def test_close_halts_each_configured_axis_and_sends_no_stop_all(chain, video):
    bench = open_bench("real", BenchSettings(push=PUSH, real=real_config(chain.port(1), video)))
    marks = [len(c.received) for c in chain.controllers]
    bench.close()
    for controller, mark in zip(chain.controllers, marks):
        sent = controller.received[mark:]
        assert "HLT 1" in sent and set(sent) <= {"HLT 1", "ERR?"}, sent


def test_a_limit_switch_the_stages_lack_is_refused_naming_the_pusher_and_what_to_set(video):
    """Stages without limit switches and reference_mode = "FNL" (what the example sets): the
    controller refuses FNL (error 32); the error names the pusher and says to use FRF, and no
    stage moved."""
    from drivers.errors import ControllerError
    from drivers.pi.emulator import AxisConfig, EmulatorServer, scaled_clock
    from real_helpers import TIME_SCALE
    axis = AxisConfig(min_mm=0.0, max_mm=15.0, reference_mm=7.5, power_on_mm=3.0,
                      velocity_mm_s=2.0, max_velocity_mm_s=5.0, reference_velocity_mm_s=5.0,
                      has_limit_switches=False)
    with EmulatorServer.create(3, daisy_chain=True, clock_ns=scaled_clock(TIME_SCALE),
                               axis_config=axis) as server:
        events = record_motions(server)
        bench = open_bench("real", BenchSettings(push=PUSH, real=real_config(
            server.port(1), video, reference_mode="FNL")))
        try:
            with pytest.raises(ControllerError) as info:
                reference_bench(bench)
        finally:
            bench.close()
    assert info.value.code == 32
    assert str(info.value).count("pusher 0 ") == 1 and 'reference_mode = "FRF"' in str(info.value)
    assert not [m for _, m in events if m.target_mm != m.start_mm]
