"""Calibration under a fault or Ctrl-C (hil: the PI driver over ptys): every axis is stopped,
no retract (or any other move) is commanded afterwards, and the original error propagates."""

from __future__ import annotations

import pytest

from drivers.backends import BenchSettings, open_bench
from drivers.bench import PushConfig
from drivers.calibration import calibrate
from drivers.errors import DeviceTimeout
from drivers.geometry import BenchGeometry

pytestmark = pytest.mark.timeout(60)
SETTINGS = BenchSettings(push=PushConfig(move_timeout_s=0.3))
MOTION = ("MOV", "HLT", "STP", "#24", "FRF", "FNL", "FPL")


@pytest.fixture
def hil():
    bench = open_bench("hil", SETTINGS, seed=1)
    try:
        yield bench
    finally:
        bench.close()


def motion_commands(bench, mark: int) -> list[str]:
    return [c for c in bench.emulator.controller(1).received[mark:] if c.split(" ")[0] in MOTION]


def test_a_blocked_carriage_stops_every_axis_and_commands_no_retract(hil):
    hil.emulator.stall("1")  # pusher 0's carriage is blocked: its first move never ends
    mark = len(hil.emulator.controller(1).received)
    with pytest.raises(DeviceTimeout, match="hil stage 0: not on target") as info:
        calibrate(hil, BenchGeometry.from_design(SETTINGS.geometry), passes=1)
    assert info.value.__context__ is None  # the move's own timeout, not a retract's
    sent = motion_commands(hil, mark)
    assert sent[0].startswith("MOV 1 ") and sent[1:] == ["#24", "HLT 1", "HLT 2", "HLT 3"], sent


def test_ctrl_c_during_a_probe_stops_every_axis_and_commands_nothing_more(hil, monkeypatch):
    stage = hil.stages[0]

    def interrupted(timeout_s=None):
        raise KeyboardInterrupt  # Ctrl-C while the approach runs

    monkeypatch.setattr(stage, "wait", interrupted)
    mark = len(hil.emulator.controller(1).received)
    with pytest.raises(KeyboardInterrupt):
        calibrate(hil, BenchGeometry.from_design(SETTINGS.geometry), passes=1)
    sent = motion_commands(hil, mark)
    assert sent[0].startswith("MOV 1 ") and sent[1:] == ["HLT 1", "HLT 2", "HLT 3"], sent
    assert not hil.emulator.any_moving()
