"""PI GCS 2.0 controller error codes and their meanings.

The meanings are the texts of PI's manuals (the same as PIPython's `gcserror` table), so
an error raised here reads as the controller's documentation does; `ADVICE` adds what to do
for the codes a bench meets (referencing on a switch the stage lacks: 31, 32). `ERR?`
returns the code of the last error and resets it to 0.
"""

from __future__ import annotations

from ..errors import ControllerError

NO_ERROR = 0
PARAM_SYNTAX = 1
UNKNOWN_COMMAND = 2
COMMAND_TOO_LONG = 3
MOVE_WITHOUT_REF_OR_NO_SERVO = 5
POS_OUT_OF_LIMITS = 7
VEL_OUT_OF_LIMITS = 8
STOPPED_BY_COMMAND = 10
INVALID_AXIS_IDENTIFIER = 15
PARAM_OUT_OF_RANGE = 17
ILLEGAL_AXIS = 23
WRONG_PARAM_COUNT = 24
#: `FRF` on a stage without a reference switch.
AXIS_HAS_NO_REFERENCE = 31
#: `FNL` / `FPL` on a stage without limit switches.
STAGE_HAS_NO_LIMIT_SWITCH = 32
REFERENCING_FAILED = 45
MOVE_TO_LIMIT_SWITCH_FAILED = 49
#: A following (position) error: the controller stopped the axis and switched its servo off.
#: Listed as -1024 in PIPython's table (which also lists 1024 with the same meaning).
MOTION_ERROR = -1024
#: Position (following) errors that stop an axis during a move (PIPython's `gcserror` texts).
MOTION_ERRORS = frozenset({MOTION_ERROR, 1024, 504, 604})

MEANINGS: dict[int, str] = {
    NO_ERROR: "No error",
    PARAM_SYNTAX: "Parameter syntax error",
    UNKNOWN_COMMAND: "Unknown command",
    COMMAND_TOO_LONG: "Command length out of limits or command buffer overrun",
    MOVE_WITHOUT_REF_OR_NO_SERVO: (
        "Unallowable move attempted on unreferenced axis, or move attempted with servo off"
    ),
    POS_OUT_OF_LIMITS: "Position out of limits",
    VEL_OUT_OF_LIMITS: "Velocity out of limits",
    STOPPED_BY_COMMAND: "Controller was stopped by command",
    INVALID_AXIS_IDENTIFIER: "Invalid axis identifier",
    PARAM_OUT_OF_RANGE: "Parameter out of range",
    22: "Axis identifier specified more than once",
    ILLEGAL_AXIS: "Illegal axis or channel",
    WRONG_PARAM_COUNT: "Incorrect number of parameters",
    25: "Invalid floating point number",
    26: "Parameter missing",
    AXIS_HAS_NO_REFERENCE: "Axis has no reference sensor",
    STAGE_HAS_NO_LIMIT_SWITCH: "Axis has no limit switch",
    REFERENCING_FAILED: "Referencing failed",
    MOVE_TO_LIMIT_SWITCH_FAILED: "Move to limit switch failed",
    50: "Attempt to reference axis with referencing disabled",
    53: "MOV! motion still in progress",
    93: "This command is not allowed while the affected axis or its master is in motion.",
    200: "No stage connected to axis",
    215: "The connection between controller and stage may be broken",
    216: "The connected stage has driven into a limit switch, some controllers need CLR to "
         "resume operation",
    504: "Strut following error occurred, e.g. caused by overload or encoder failure",
    506: "Servo loop was unstable due to wrong parameter setting and switched off to avoid damage.",
    604: "Position error of any axis in the system is too high",
    MOTION_ERROR: "Motion error: position error too large, servo is switched off automatically",
    1024: "Motion error: position error too large, servo is switched off automatically",
    1025: "Maximum motor output reached",
}

_MOTION_ADVICE = (
    "the axis stopped on a position (following) error, usually a blocked or overloaded "
    "carriage; free the carriage, then reference again (`microbench calibrate`, or "
    "reference_on_start = true) before moving"
)

#: What a user can do about the common codes; appended to the error's context.
ADVICE: dict[int, str] = {
    MOVE_WITHOUT_REF_OR_NO_SERVO: "switch the servo on and reference the axis first",
    POS_OUT_OF_LIMITS: "keep the target within TMN?/TMX? (the stage's limits_mm)",
    VEL_OUT_OF_LIMITS: "use a velocity between 0 and the stage's maximum",
    STOPPED_BY_COMMAND: "a stop (STP/HLT/#24) ended the move; move again if intended",
    INVALID_AXIS_IDENTIFIER: "use an axis listed by SAI?",
    AXIS_HAS_NO_REFERENCE: "this stage has no reference switch: reference it on the limit switch "
                           "of the retract side, reference_mode = \"FNL\" (\"FPL\" when "
                           "reversed = true)",
    STAGE_HAS_NO_LIMIT_SWITCH: "this stage has no limit switches: reference it on its reference "
                               "switch, reference_mode = \"FRF\" (check first where the switch "
                               "lies: FRF drives the tip there, maybe into the barrier)",
    MOVE_TO_LIMIT_SWITCH_FAILED: "the limit switch was not found: check the stage's cable and "
                                 "that the carriage moves freely, then reference again",
    200: "connect the stage to this axis of the controller (or configure the axis it is on)",
    215: "check the cable between the controller and the stage, then reference again",
    **{code: _MOTION_ADVICE for code in MOTION_ERRORS},
    506: "the servo loop was switched off as unstable: check the controller's servo parameters "
         "for this stage type, then reference again",
    1025: "the motor is at its maximum output: check for a blocked carriage or a too high "
          "velocity or load",
}


def meaning(code: int) -> str:
    """The manual's text for `code`, or a generic text for codes not listed here."""
    return MEANINGS.get(int(code), f"PI controller error {int(code)} (see the controller manual)")


def controller_error(code: int, context: str = "",
                     cls: type[ControllerError] = ControllerError) -> ControllerError:
    """A `cls` (a `ControllerError`) for `code` with its meaning and, where known, what to do."""
    advice = ADVICE.get(int(code))
    if advice:
        context = f"{context}; {advice}" if context else advice
    return cls(int(code), meaning(code), context)
