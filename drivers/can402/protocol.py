"""CANopen (CiA 301) and CiA 402 on the wire: COB-IDs, NMT, expedited SDO frames, the PDO codec,
the statusword states and controlword commands, EMCY decoding. Pure functions, no bus; shared by
the driver and the simulated drives (``sim_backends.sim_can``)."""
from __future__ import annotations

import enum
import struct

# ----------------------------------------------------------------------------- COB-IDs
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080           # + node
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_TX_BASE = 0x580         # server -> client (the drive answers)
SDO_RX_BASE = 0x600         # client -> server (we ask)
HEARTBEAT_BASE = 0x700

# NMT commands and heartbeat states
NMT_START, NMT_STOP, NMT_PRE_OP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OP = 0x00, 0x04, 0x05, 0x7F
EMCY_HEARTBEAT = 0x8130      # life guard or heartbeat error (a consumer's timeout)
HB_NAMES = {HB_BOOTUP: "boot-up", HB_STOPPED: "stopped", HB_OPERATIONAL: "operational", HB_PRE_OP: "pre-operational"}

# objects
CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, VELOCITY_ACTUAL, TARGET_POSITION = 0x6064, 0x606C, 0x607A
HEARTBEAT_PRODUCER = 0x1017
HEARTBEAT_CONSUMER = 0x1016      # sub 1: node id << 16 | consumer time (ms); 0 = not watched
ERROR_BEHAVIOUR = 0x1029         # sub 1: on a communication error, 0 pre-operational, 1 no change, 2 stopped
ERROR_BEHAVIOUR_KEEP = 1
ABORT_CONNECTION = 0x6007        # CiA 402 reaction to a lost connection: 0 none, 1 fault, 2 disable voltage, 3 quick stop
ABORT_FAULT = 1
RPDO1_COMM, RPDO1_MAP = 0x1400, 0x1600
TPDO1_COMM, TPDO2_COMM, TPDO1_MAP, TPDO2_MAP = 0x1800, 0x1801, 0x1A00, 0x1A01
MODE_CSP = 8
PDO_INVALID = 0x8000_0000   # bit 31 of a PDO COB-ID entry: disabled
SYNC_EVERY = 1              # transmission type: on every SYNC (synchronous, cyclic)

# controlword commands
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080

# statusword bits
SW_FAULT = 1 << 3
SW_WARNING = 1 << 7
SW_FOLLOWING_ERROR = 1 << 13    # CSP: following error


class State(enum.Enum):
    """The CiA 402 power state machine, as the statusword shows it."""

    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# (mask, value) -> state; the statusword bits 0-3, 5, 6 (CiA 402 table 30)
_STATES = ((0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON), (0x4F, 0x40, State.SWITCH_ON_DISABLED),
           (0x6F, 0x21, State.READY_TO_SWITCH_ON), (0x6F, 0x23, State.SWITCHED_ON),
           (0x6F, 0x27, State.OPERATION_ENABLED), (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
           (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE), (0x4F, 0x08, State.FAULT))
STATUSWORD_OF = {State.NOT_READY_TO_SWITCH_ON: 0x0000, State.SWITCH_ON_DISABLED: 0x0040,
                 State.READY_TO_SWITCH_ON: 0x0021, State.SWITCHED_ON: 0x0023, State.OPERATION_ENABLED: 0x0027,
                 State.QUICK_STOP_ACTIVE: 0x0007, State.FAULT_REACTION_ACTIVE: 0x000F, State.FAULT: 0x0008}


def state_of(statusword: int) -> State | None:
    """The 402 state a statusword shows, or None for a pattern no state has (garbage)."""
    for mask, value, st in _STATES:
        if statusword & mask == value:
            return st
    return None


def next_controlword(st: State, reset_edge: bool = False) -> int | None:
    """The controlword that moves a drive in ``st`` one step towards OPERATION ENABLED; None when
    it is there or must wait (NOT READY, FAULT REACTION). In FAULT: 0x00 then the rising edge 0x80
    (``reset_edge``)."""
    if st is State.FAULT:
        return CW_FAULT_RESET if reset_edge else CW_DISABLE_VOLTAGE
    return {State.SWITCH_ON_DISABLED: CW_SHUTDOWN, State.READY_TO_SWITCH_ON: CW_SWITCH_ON,
            State.SWITCHED_ON: CW_ENABLE_OPERATION, State.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE}.get(st)


# ----------------------------------------------------------------------------- PDO codec
_RPDO = struct.Struct("<Hi")       # controlword, target position (counts)
_TPDO1 = struct.Struct("<Hi")      # statusword, position actual (counts)
_TPDO2 = struct.Struct("<i")       # velocity actual (counts/s)
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


def encode_rpdo(controlword: int, target: int) -> bytes:
    return _RPDO.pack(controlword, target)


def decode_rpdo(data: bytes) -> tuple[int, int]:
    return _RPDO.unpack(data)


def encode_tpdo1(statusword: int, position: int) -> bytes:
    return _TPDO1.pack(statusword, position)


def decode_tpdo1(data: bytes) -> tuple[int, int]:
    return _TPDO1.unpack(data)


def encode_tpdo2(velocity: int) -> bytes:
    return _TPDO2.pack(velocity)


def decode_tpdo2(data: bytes) -> int:
    return _TPDO2.unpack(data)[0]


def mapping_entry(index: int, sub: int, bits: int) -> int:
    """A PDO mapping entry (0x1600:n, 0x1A00:n): index, subindex, length in bits."""
    return (index << 16) | (sub << 8) | bits


# ----------------------------------------------------------------------------- SDO (expedited)
SDO_ABORT = 0x80
_DOWNLOAD_CS = {1: 0x2F, 2: 0x2B, 3: 0x27, 4: 0x23}
SDO_ABORTS = {0x05040000: "SDO protocol timed out", 0x05040001: "command specifier not valid",
              0x06010000: "unsupported access to an object", 0x06010002: "attempt to write a read-only object",
              0x06020000: "object does not exist", 0x06040041: "object cannot be mapped to the PDO",
              0x06040042: "the mapped objects exceed the PDO length", 0x06070010: "data type does not match",
              0x06090011: "sub-index does not exist", 0x06090030: "value range of parameter exceeded",
              0x08000020: "data cannot be stored in the present state",
              0x08000022: "data cannot be stored in the present device state"}


def sdo_download(index: int, sub: int, value: int, size: int) -> bytes:
    """An expedited SDO download (write) request of ``size`` bytes (1-4), little endian."""
    return bytes([_DOWNLOAD_CS[size], index & 0xFF, index >> 8, sub]) + (value & ((1 << (8 * size)) - 1)).to_bytes(
        4, "little")


def sdo_upload(index: int, sub: int) -> bytes:
    """An SDO upload (read) request."""
    return bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0])


def sdo_abort(index: int, sub: int, code: int) -> bytes:
    return bytes([SDO_ABORT, index & 0xFF, index >> 8, sub]) + code.to_bytes(4, "little")


def abort_text(code: int) -> str:
    return f"0x{code:08X} ({SDO_ABORTS.get(code, 'abort')})"


# ----------------------------------------------------------------------------- EMCY
_EMCY_CLASSES = ((0xFF00, 0xFF00, "device specific"), (0xFFFF, 0x8611, "following error"),
                 (0xFFFF, 0x8130, "life guard or heartbeat error"), (0xFFFF, 0x8110, "CAN overrun"),
                 (0xFFFF, 0x8120, "CAN in error passive mode"), (0xFFFF, 0x8140, "recovered from bus-off"),
                 (0xFFFF, 0x8210, "PDO not processed: length error"), (0xFF00, 0x2300, "output current"),
                 (0xF000, 0x2000, "current"), (0xFF00, 0x3200, "voltage inside the device"),
                 (0xF000, 0x3000, "voltage"), (0xF000, 0x4000, "temperature"), (0xF000, 0x5000, "device hardware"),
                 (0xF000, 0x6000, "device software"), (0xFF00, 0x7300, "sensor"), (0xF000, 0x7000, "additional modules"),
                 (0xFF00, 0x8600, "positioning controller"), (0xF000, 0x8000, "monitoring"),
                 (0xF000, 0x9000, "external error"), (0xFF00, 0x1000, "generic error"))
_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication", "device profile", "reserved",
                  "manufacturer")


def emcy_text(code: int, register: int) -> str:
    """An EMCY error code and error register (0x1001) in words: ``0x8611 following error,
    register 0x21 (generic, device profile)``."""
    what = next((t for mask, val, t in _EMCY_CLASSES if code & mask == val), "unknown error code")
    bits = [n for i, n in enumerate(_REGISTER_BITS) if register >> i & 1]
    return f"0x{code:04X} {what}, error register 0x{register:02X}" + (f" ({', '.join(bits)})" if bits else "")


# ----------------------------------------------------------------------------- SocketCAN error frames
CAN_ERR_CRTL = 0x004        # controller problem; data[1] says which
CAN_ERR_BUSOFF = 0x040
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20


def error_frame_problem(arbitration_id: int, data: bytes) -> str | None:
    """What a SocketCAN error frame reports that stops the bus from carrying our frames reliably
    (bus-off, error passive), or None for the rest (warnings, lost arbitration, ...)."""
    if arbitration_id & CAN_ERR_BUSOFF:
        return "bus-off"
    if arbitration_id & CAN_ERR_CRTL and len(data) > 1 and data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
        return "error passive"
    return None
