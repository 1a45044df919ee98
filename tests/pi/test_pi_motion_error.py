"""Errors the controller sets on its own during a move (a following error: -1024, servo off)
are read by `wait()` (ERR? on every poll), stop every axis and raise a typed error that
names the stage and the move; a pending error found at open is logged."""

from __future__ import annotations

import logging

import pytest

from drivers.errors import ControllerError, NotReferencedError
from drivers.motion import NS_PER_S
from drivers.pi.codes import ADVICE, MEANINGS, MOTION_ERROR, MOTION_ERRORS, controller_error
from drivers.pi.emulator import PIControllerEmulator
from drivers.pi.stage import PIStage

pytestmark = pytest.mark.timeout(20)


def received_since(server, mark: int) -> list[str]:
    return server.controller().received[mark:]


@pytest.fixture
def moving_axis(server, conn):
    """Axis 1 referenced and in a long, slow move to 14 mm; axis 2 moving too."""
    x, y = PIStage(conn, "1", poll_interval_s=0.002), PIStage(conn, "2")
    x.reference()
    y.reference()
    x.move_to(14.0, velocity_mm_s=0.2)
    y.move_to(14.0, velocity_mm_s=0.2)
    return x, y


def test_the_emulated_motion_error_stops_the_axis_and_switches_its_servo_off():
    now = [0]
    ctl = PIControllerEmulator(1, clock_ns=lambda: now[0])
    ctl.handle_line("SVO 1 1")
    ctl.handle_line("FRF 1")
    now[0] += 5 * NS_PER_S
    ctl.handle_line("MOV 1 12")
    now[0] += 1 * NS_PER_S
    ctl.motion_error("1")
    assert not ctl.is_moving("1") and ctl.position_mm("1") == pytest.approx(9.0)
    assert ctl.handle_line("SVO? 1") == "1=0\n" and ctl.handle_line("FRF? 1") == "1=1\n"
    assert ctl.handle_line("ONT? 1") == "1=1\n"
    assert ctl.handle_line("ERR?") == f"{MOTION_ERROR}\n" and ctl.handle_line("ERR?") == "0\n"
    assert ctl.handle_line("MOV 1 3") is None and ctl.handle_line("ERR?") == "5\n"  # servo off
    ctl.motion_error("1", on_target=False)
    assert ctl.handle_line("ONT? 1") == "1=0\n"  # until the servo is on again
    ctl.handle_line("SVO 1 1")
    assert ctl.handle_line("ONT? 1") == "1=1\n"


def test_wait_raises_the_motion_error_names_the_move_and_stops_every_axis(server, moving_axis):
    x, y = moving_axis
    mark = len(server.controller().received)
    server.motion_error("1")
    with pytest.raises(ControllerError) as info:
        x.wait()
    err = info.value
    assert err.code == MOTION_ERROR and err.meaning == MEANINGS[MOTION_ERROR]
    assert x.name in str(err) and "during the move to 14 mm" in str(err)
    assert "every axis" in str(err) and "reference again" in str(err)
    sent = received_since(server, mark)
    assert "ERR?" in sent and "#24" in sent[sent.index("ERR?"):]  # read, then stop all
    assert not server.any_moving()  # the other axis was stopped too
    with pytest.raises(NotReferencedError):  # servo off: nothing moves until referenced
        x.move_to(9.0)
    x.reference()
    x.move_to(9.0)
    assert x.wait() == pytest.approx(9.0)


def test_the_motion_error_is_seen_even_while_ont_says_not_on_target(server, moving_axis):
    """A controller that keeps ONT? at 0 after the servo went off must not leave the driver
    waiting for `move_timeout_s` (here 60 s: the test's 20 s timeout would fail first)."""
    x, _ = moving_axis
    server.motion_error("1", on_target=False)
    with pytest.raises(ControllerError) as info:
        x.wait(timeout_s=60.0)
    assert info.value.code == MOTION_ERROR
    assert not server.any_moving()


def test_a_stop_by_someone_else_during_a_wait_is_reported(server, conn, moving_axis):
    x, _ = moving_axis
    conn.send("HLT 1")  # not through the stage: nobody reads the error 10 it sets
    with pytest.raises(ControllerError, match="during the move to 14 mm") as info:
        x.wait()
    assert info.value.code == 10


def test_a_pending_error_at_open_is_logged_and_cleared(server, conn, caplog):
    conn.send("FOO 1")  # an unknown command, never checked: error 2 stays pending
    with caplog.at_level(logging.WARNING, logger="drivers.pi.stage"):
        stage = PIStage(conn, "1")
    assert any("error 2 pending at open" in r.getMessage() and "Unknown command" in r.getMessage()
               and stage.name in r.getMessage() for r in caplog.records)
    assert conn.read_error() == 0


def test_a_clean_open_logs_nothing(conn, caplog):
    with caplog.at_level(logging.WARNING, logger="drivers.pi.stage"):
        PIStage(conn, "1")
    assert not caplog.records


def test_motion_error_codes_have_meanings_and_advice():
    for code in MOTION_ERRORS | {506, 1025}:
        assert code in MEANINGS and code in ADVICE
    err = controller_error(MOTION_ERROR, "pusher 0")
    assert "servo is switched off" in str(err) and "free the carriage" in str(err)
