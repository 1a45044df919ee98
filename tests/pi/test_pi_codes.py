"""Every controller error code the driver meets, raised as ControllerError with its number."""

from __future__ import annotations

import pytest

from drivers.errors import ControllerError
from drivers.pi.codes import controller_error, meaning
from drivers.pi.stage import PIStage
from pi_helpers import wait_until

pytestmark = pytest.mark.timeout(20)


def referenced(conn, axes="1"):
    conn.command("SVO " + " ".join(f"{a} 1" for a in axes))
    conn.command("FRF " + " ".join(axes))
    assert wait_until(lambda: conn.is_ready())


@pytest.mark.parametrize(
    ("line", "code", "needs_reference"),
    [
        ("MOV 1 abc", 1, True),  # parameter syntax
        ("FOO 1", 2, False),  # unknown command
        ("MOV 1 2.0", 5, False),  # move on an unreferenced axis
        ("MOV 1 15.5", 7, True),  # position out of limits (TMX? 15)
        ("VEL 1 100", 8, True),  # velocity out of limits
        ("MOV 9 1.0", 15, True),  # invalid axis identifier
        ("SVO 1 2", 17, False),  # parameter out of range
        ("MOV 1", 24, True),  # wrong number of parameters
    ],
)
def test_each_error_code_is_raised_with_its_number(conn, line, code, needs_reference):
    if needs_reference:
        referenced(conn)
    with pytest.raises(ControllerError) as info:
        conn.command(line)
    assert info.value.code == code
    assert info.value.meaning == meaning(code)
    assert str(code) in str(info.value) and line in str(info.value)
    assert conn.read_error() == 0  # the check read (and so cleared) it


def test_move_with_servo_off_is_error_5(conn):
    referenced(conn)
    conn.command("SVO 1 0")
    with pytest.raises(ControllerError) as info:
        conn.command("MOV 1 3")
    assert info.value.code == 5


def test_error_10_after_a_stop_by_command(server, conn):
    referenced(conn)
    conn.send("STP")  # someone else stopped the controller; nobody read ERR?
    with pytest.raises(ControllerError) as info:
        conn.command("MOV 1 3")  # executes, but the register still holds 10
    assert info.value.code == 10
    assert "stop" in str(info.value)


def test_a_line_with_any_invalid_part_is_not_executed(server, conn):
    referenced(conn, "12")
    with pytest.raises(ControllerError) as info:
        conn.command("MOV 1 5.0 2 99")
    assert info.value.code == 7
    assert conn.query("MOV? 1 2") == ["1=7.5000000", "2=7.5000000"]  # neither target changed
    assert conn.moving_mask() == 0


def test_stage_motion_commands_raise_controller_errors(server, conn):
    stage = PIStage(conn, "1")
    stage.reference()
    with pytest.raises(ControllerError) as info:
        stage.move_to(5.0, velocity_mm_s=100.0)  # beyond the controller's maximum
    assert info.value.code == 8
    assert stage.on_target and stage.position_mm == pytest.approx(7.5)


def test_unknown_codes_still_have_a_meaning():
    err = controller_error(999, "ctx")
    assert err.code == 999 and "999" in err.meaning and "ctx" in str(err)
    assert "reference" in str(controller_error(5))  # advice is attached


def test_meanings_are_pi_s_texts_for_their_codes():
    """53 is PI's "MOV! motion still in progress" (PIPython's E53_PI_CNTR_DYNAMIC_MOVE_IN_PROCESS),
    not "not allowed while in motion", which is 93 (E93_..._CMD_NOT_ALLOWED_WHILE_AXIS_IN_MOTION)."""
    assert meaning(53) == "MOV! motion still in progress"
    assert meaning(93).startswith("This command is not allowed while the affected axis")
    assert meaning(32) == "Axis has no limit switch"
    assert meaning(215) == "The connection between controller and stage may be broken"
