"""CiA 402 (IEC 61800-7-201) as the ``cia402`` profile and its stand-in use it: the standard
objects, the drive state machine, and a minimal object dictionary. Pure, no I/O.

Objects (CiA 402 and CiA 301; every drive has them at these indices):

=======  =========================  =====  ===================================================
index    object                     type   use
=======  =========================  =====  ===================================================
0x6040   controlword                u16    state machine commands (RPDO1)
0x6041   statusword                 u16    drive state (TPDO1)
0x6060   modes of operation         i8     3 = profile velocity (written by SDO at start)
0x6061   modes of operation display i8     what the drive runs
0x6064   position actual value      i32    position units (encoder counts) (TPDO1)
0x606C   velocity actual value      i32    velocity units (counts/s by default) (TPDO2)
0x60FF   target velocity            i32    velocity units (RPDO1)
0x603F   error code                 u16    the drive's last fault
0x605A   quick stop option code     i16    reaction to quick stop (written at start, below)
0x6083   profile acceleration       u32    velocity units/s (the stand-in's ramp up)
0x6084   profile deceleration       u32    velocity units/s (the stand-in's ramp down)
0x6085   quick stop deceleration    u32    velocity units/s (the stand-in's quick-stop ramp)
0x1017   producer heartbeat time    u16    ms (written at start)
=======  =========================  =====  ===================================================

The statusword's low bits name the state (CiA 402, "statusword" table):

=========================  ======  =====
state                      mask    value
=========================  ======  =====
NOT READY TO SWITCH ON     0x4F    0x00
SWITCH ON DISABLED         0x4F    0x40
READY TO SWITCH ON         0x6F    0x21
SWITCHED ON                0x6F    0x23
OPERATION ENABLED          0x6F    0x27
QUICK STOP ACTIVE          0x6F    0x07
FAULT REACTION ACTIVE      0x4F    0x0F
FAULT                      0x4F    0x08
=========================  ======  =====

and the controlword commands drive it: shutdown ``0x06`` (to READY TO SWITCH ON), switch on
``0x07`` (SWITCHED ON), enable operation ``0x0F`` (OPERATION ENABLED), disable voltage
``0x00`` (SWITCH ON DISABLED), quick stop ``0x02``, fault reset: bit 7 rising (FAULT to
SWITCH ON DISABLED).

The quick stop option code (0x605A) says what QUICK STOP ACTIVE does: 0 disables the drive
function at once (the motor coasts); 1-4 brake (1 on the slow-down ramp 0x6084, 2 on the
quick-stop ramp 0x6085, 3 at the current limit, 4 at the voltage limit) and then go to SWITCH
ON DISABLED by themselves, where enable operation does nothing; 5-8 brake the same ways and
stay in QUICK STOP ACTIVE, from which enable operation ``0x0F`` returns to OPERATION ENABLED
(transition 16). CiA 402's default is 2; negative codes are the manufacturer's.
"""

from __future__ import annotations

from canopen import objectdictionary as od

CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_VELOCITY = 0x60FF
ERROR_CODE = 0x603F
QUICK_STOP_OPTION_CODE = 0x605A
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
HEARTBEAT_TIME = 0x1017
PROFILE_VELOCITY = 3

CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

QS_STAY = (5, 6, 7, 8)
"""Quick stop option codes that stay in QUICK STOP ACTIVE (0x0F re-enables the drive)."""
QS_DEFAULT = 2
"""CiA 402's default quick stop option code: the quick-stop ramp, then SWITCH ON DISABLED."""

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

_STATES = (
    (0x4F, 0x00, NOT_READY),
    (0x4F, 0x40, SWITCH_ON_DISABLED),
    (0x6F, 0x21, READY),
    (0x6F, 0x23, SWITCHED_ON),
    (0x6F, 0x27, OPERATION_ENABLED),
    (0x6F, 0x07, QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, FAULT_REACTION),
    (0x4F, 0x08, FAULT),
)

_STATUSWORDS = {
    NOT_READY: 0x0200,
    SWITCH_ON_DISABLED: 0x0240,
    READY: 0x0231,
    SWITCHED_ON: 0x0233,
    OPERATION_ENABLED: 0x0237,
    QUICK_STOP_ACTIVE: 0x0217,
    FAULT_REACTION: 0x021F,
    FAULT: 0x0218,
}
"""A drive's statusword in each state: the state bits, 'voltage enabled' (bit 4) where power
is on, 'quick stop' (bit 5, active low) and 'remote' (bit 9, controlled over the bus)."""


def drive_state(statusword: int) -> str:
    """The CiA 402 state a statusword shows (``"UNKNOWN"`` for an impossible one)."""
    for mask, value, name in _STATES:
        if statusword & mask == value:
            return name
    return "UNKNOWN"


def statusword_of(state: str) -> int:
    """The statusword a drive in ``state`` reports (the stand-in's)."""
    return _STATUSWORDS[state]


def enable_step(state: str, last_controlword: int) -> int | None:
    """The controlword that takes a drive in ``state`` one transition towards OPERATION
    ENABLED (``None``: there already, or wait: the drive moves on by itself)."""
    if state == FAULT:  # fault reset acts on the rising edge of bit 7
        return CW_DISABLE_VOLTAGE if last_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    return {
        SWITCH_ON_DISABLED: CW_SHUTDOWN,
        READY: CW_SWITCH_ON,
        SWITCHED_ON: CW_ENABLE_OPERATION,
        QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,
    }.get(state)


def apply_controlword(
    state: str, controlword: int, previous: int, *, quick_stop_option_code: int = QS_DEFAULT
) -> str:
    """The state a drive in ``state`` goes to on ``controlword`` (CiA 402 device control
    commands and transitions 2-12, 15, 16; ``previous``: the controlword before, for the
    fault-reset edge). Transition 16 (QUICK STOP ACTIVE to OPERATION ENABLED on enable
    operation) exists only for the ``quick_stop_option_code`` values in :data:`QS_STAY`; the
    automatic transition 12 (QUICK STOP ACTIVE to SWITCH ON DISABLED once stopped) is the
    drive's, not a command's."""
    if state in (FAULT, FAULT_REACTION):
        rising = controlword & CW_FAULT_RESET and not previous & CW_FAULT_RESET
        return SWITCH_ON_DISABLED if state == FAULT and rising else state
    if state == NOT_READY or controlword & CW_FAULT_RESET:
        return state
    if controlword & 0x02 == 0:  # disable voltage: 7, 9, 10, 12
        return SWITCH_ON_DISABLED
    if controlword & 0x04 == 0:  # quick stop: 7, 10 (11 from OPERATION ENABLED)
        if state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE):
            return QUICK_STOP_ACTIVE
        return SWITCH_ON_DISABLED
    if controlword & 0x01 == 0:  # shutdown: 2, 6, 8
        return READY if state != QUICK_STOP_ACTIVE else state
    if controlword & 0x08 == 0:  # switch on / disable operation: 3, 5
        return SWITCHED_ON if state in (READY, SWITCHED_ON, OPERATION_ENABLED) else state
    # switch on + enable operation: 3+4, 4, 16
    if state in (READY, SWITCHED_ON, OPERATION_ENABLED):
        return OPERATION_ENABLED
    if state == QUICK_STOP_ACTIVE and quick_stop_option_code in QS_STAY:
        return OPERATION_ENABLED
    return state


def _variable(
    name: str, index: int, subindex: int, kind: int, access: str, default: int = 0
) -> od.ODVariable:
    var = od.ODVariable(name, index, subindex)
    var.data_type = kind
    var.access_type = access
    var.default = default
    return var


def _pdo_records(
    dictionary: od.ObjectDictionary, comm: int, mapping: int, cob_base: int, node_id: int
) -> None:
    for n in range(2):
        rec = od.ODRecord(f"PDO communication 0x{comm + n:04X}", comm + n)
        for sub, name, kind, default in (
            (0, "Highest sub-index", od.UNSIGNED8, 6),
            (1, "COB-ID", od.UNSIGNED32, cob_base + 0x100 * n + node_id),
            (2, "Transmission type", od.UNSIGNED8, 255),
            (3, "Inhibit time", od.UNSIGNED16, 0),
            (5, "Event timer", od.UNSIGNED16, 0),
            (6, "SYNC start value", od.UNSIGNED8, 0),
        ):
            rec.add_member(
                _variable(name, comm + n, sub, kind, "ro" if sub == 0 else "rw", default)
            )
        dictionary.add_object(rec)
        arr = od.ODRecord(f"PDO mapping 0x{mapping + n:04X}", mapping + n)
        arr.add_member(_variable("Number of entries", mapping + n, 0, od.UNSIGNED8, "rw"))
        for sub in range(1, 9):
            arr.add_member(_variable(f"Entry {sub}", mapping + n, sub, od.UNSIGNED32, "rw"))
        dictionary.add_object(arr)


def object_dictionary(node_id: int) -> od.ObjectDictionary:
    """The objects the profile uses (the table above, and two RPDOs and two TPDOs), as a
    drive's EDS would declare them; the profile writes only standard objects, so it fits any
    CiA 402 drive."""
    d = od.ObjectDictionary()  # type: ignore[no-untyped-call]
    d.node_id = node_id
    for name, index, kind, access, default in (
        ("Device type", 0x1000, od.UNSIGNED32, "ro", 0x00020192),
        ("Error register", 0x1001, od.UNSIGNED8, "ro", 0),
        ("Producer heartbeat time", HEARTBEAT_TIME, od.UNSIGNED16, "rw", 0),
        ("Error code", ERROR_CODE, od.UNSIGNED16, "ro", 0),
        ("Quick stop option code", QUICK_STOP_OPTION_CODE, od.INTEGER16, "rw", QS_DEFAULT),
        ("Profile acceleration", PROFILE_ACCELERATION, od.UNSIGNED32, "rw", 0),
        ("Profile deceleration", PROFILE_DECELERATION, od.UNSIGNED32, "rw", 0),
        ("Quick stop deceleration", QUICK_STOP_DECELERATION, od.UNSIGNED32, "rw", 0),
        ("Controlword", CONTROLWORD, od.UNSIGNED16, "rw", 0),
        ("Statusword", STATUSWORD, od.UNSIGNED16, "ro", 0),
        ("Modes of operation", MODES_OF_OPERATION, od.INTEGER8, "rw", 0),
        ("Modes of operation display", MODES_DISPLAY, od.INTEGER8, "ro", 0),
        ("Position actual value", POSITION_ACTUAL, od.INTEGER32, "ro", 0),
        ("Velocity actual value", VELOCITY_ACTUAL, od.INTEGER32, "ro", 0),
        ("Target velocity", TARGET_VELOCITY, od.INTEGER32, "rw", 0),
    ):
        d.add_object(_variable(name, index, 0, kind, access, default))
    _pdo_records(d, 0x1400, 0x1600, 0x200, node_id)
    _pdo_records(d, 0x1800, 0x1A00, 0x180, node_id)
    return d
