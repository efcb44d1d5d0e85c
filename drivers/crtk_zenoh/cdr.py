"""ROS 2 CDR codec for the messages a dVRK speaks over CRTK (REFERENCE.md section 3).

zenoh-bridge-ros2dds carries each ROS 2 sample as its raw serialized bytes: a 4-byte encapsulation
header followed by the XCDR1 ("plain CDR") body that rmw_fastrtps / rmw_cyclonedds write.

Wire format (little-endian only):

- Encapsulation header ``00 01 xx xx``: representation CDR_LE, then two option bytes that are not
  interpreted (RTPS says a receiver must not; XTypes 1.3 puts the final padding count in their low
  bits, and the trailing-bytes rule below already allows that padding). ``00 00`` (CDR_BE) is
  refused as "big-endian"; anything else (PL_CDR, XCDR2, garbage) as "encapsulation".
- Alignment is relative to the first byte after the header: a primitive of size n starts at an
  offset that is a multiple of n (float64: 8). Padding bytes may hold anything and are not read.
- ``string``: uint32 length including the terminating NUL, the UTF-8 bytes, the NUL.
- ``T[]`` (sequence): uint32 count, then the elements, each aligned; an empty sequence of float64
  adds no alignment after its count (elements are aligned, not the sequence: rosbags and
  foxglove's cdr agree).
- A message may be followed by padding up to the next multiple of 4 body bytes, no more.

Decoding never trusts the wire. Every problem raises ``DecodeError`` whose ``reason`` is one of
``DECODE_REASONS`` (a driver counts them); nothing else escapes (no IndexError, struct.error or
UnicodeDecodeError). Sequences are capped at ``MAX_SEQUENCE_LEN`` elements and strings at
``MAX_STRING_BYTES``, and a count is checked against the bytes left before anything is allocated.
Non-finite floats are decoded as sent (the driver decides; ``nonfinite_fields`` names them).

Messages are small slotted dataclasses: ``msg.encode() -> bytes`` and ``Type.decode(payload)``.
Float arrays are numpy arrays (float64, float32 for ``Joy.axes``; ``Joy.buttons`` int32), owned
and writable. Array-carrying messages compare by identity (``eq=False``). Poses keep the ROS
quaternion order (x, y, z, w), hence ``PoseStamped.orientation_xyzw``; ``drivers.base`` uses
(w, x, y, z). The encoder checks its input too (types, ranges, the same caps) and raises
``EncodeError``, so whatever it produces this decoder accepts.

Field lists: std_msgs/Header, sensor_msgs/JointState, geometry_msgs/PoseStamped, TwistStamped and
WrenchStamped, sensor_msgs/Joy, std_msgs/Bool, String and Empty as in ROS 2 Humble (rosbags'
typestore); crtk_msgs/OperatingState ``{header, string state, bool is_homed, bool is_busy}`` and
crtk_msgs/StringStamped ``{header, string string}`` (the field is named ``string``, not ``data``)
from collaborative-robotics/crtk_msgs 1.3.0, msg/*.msg.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import ClassVar, Self

import numpy as np

__all__ = [
    "MAX_SEQUENCE_LEN",
    "MAX_STRING_BYTES",
    "DECODE_REASONS",
    "DecodeError",
    "EncodeError",
    "Time",
    "Header",
    "JointState",
    "PoseStamped",
    "TwistStamped",
    "WrenchStamped",
    "Joy",
    "Bool",
    "String",
    "Empty",
    "OperatingState",
    "StringStamped",
    "MESSAGE_TYPES",
    "nonfinite_fields",
]

MAX_SEQUENCE_LEN = 1024        # elements in any one sequence (a dVRK arm has 6-7 joints)
MAX_STRING_BYTES = 4096        # UTF-8 bytes in one string, NUL not counted

DECODE_REASONS = (
    "truncated",               # the payload ends before the message (or a count claims more)
    "trailing bytes",          # bytes after the message beyond padding to a multiple of 4
    "big-endian",              # encapsulation 00 00 (CDR_BE): not supported
    "encapsulation",           # any other representation identifier
    "string without NUL",      # string length 0, or its last byte is not NUL
    "invalid UTF-8",
    "string too long",         # more than MAX_STRING_BYTES
    "sequence too long",       # more than MAX_SEQUENCE_LEN elements
    "invalid bool",            # a bool byte other than 0 or 1
)

_CDR_LE = b"\x00\x01"
_CDR_BE = b"\x00\x00"
_ENCAPSULATION = b"\x00\x01\x00\x00"
_PAD = bytes(8)

_U32 = struct.Struct("<I")
_HEADER_FIXED = struct.Struct("<iII")      # stamp.sec, stamp.nanosec, frame_id length
_TWO_BOOLS = struct.Struct("<BB")
_F64 = np.dtype("<f8")
_F32 = np.dtype("<f4")
_I32 = np.dtype("<i4")


class DecodeError(ValueError):
    """A payload that is not a valid CDR encoding of the expected type. ``reason`` is one of
    ``DECODE_REASONS`` (short, fixed: for counting); the message adds where it went wrong."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class EncodeError(ValueError):
    """A message that cannot be encoded (wrong type, out of range, over a cap)."""


# --- decoding helpers: ``body`` is the payload after the encapsulation header, ``pos`` an offset
# into it. Each returns (value, position after the value).

def _body(payload: bytes | bytearray | memoryview) -> bytes:
    """The CDR body after a checked encapsulation header."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"CDR payload must be bytes-like, not {type(payload).__name__}")
    data = payload if type(payload) is bytes else bytes(payload)
    if len(data) < 4:
        raise DecodeError("truncated", f"{len(data)} bytes, no encapsulation header")
    rep = data[:2]
    if rep != _CDR_LE:
        if rep == _CDR_BE:
            raise DecodeError("big-endian", "encapsulation 00 00 (CDR_BE)")
        raise DecodeError("encapsulation", f"representation {rep.hex(' ')}")
    return data[4:]


def _check_end(body: bytes, pos: int) -> None:
    """Only padding to the next multiple of 4 may follow the message."""
    if len(body) > ((pos + 3) & ~3):
        raise DecodeError("trailing bytes", f"{len(body) - pos} bytes after the message at {pos}")


def _truncated(body: bytes, pos: int, n: int, what: str) -> DecodeError:
    """The error for ``what``, ``n`` bytes at ``pos``, running past the end of ``body``."""
    return DecodeError("truncated", f"{what} needs {n} bytes at {pos}, {max(len(body) - pos, 0)} left")


def _string_error(body: bytes, start: int, length: int) -> DecodeError:
    """Why the string of ``length`` bytes (NUL included) at ``start``, found invalid, is so."""
    if length == 0:
        return DecodeError("string without NUL", f"length 0 at {start - 4}")
    if length > MAX_STRING_BYTES + 1:
        return DecodeError("string too long", f"{length - 1} bytes at {start - 4}")
    end = start + length
    if end > len(body):
        return DecodeError("truncated", f"string of {length} bytes at {start}, {len(body) - start} left")
    if body[end - 1] != 0:
        return DecodeError("string without NUL", f"byte {end - 1} is {body[end - 1]:#04x}")
    return DecodeError("invalid UTF-8", f"string of {length} bytes at {start}")


def _string_at(body: bytes, start: int, length: int) -> tuple[str, int]:
    """The string whose uint32 ``length`` (with NUL) has been read; ``start`` is its first byte."""
    end = start + length
    if 0 < length <= MAX_STRING_BYTES + 1 and end <= len(body) and body[end - 1] == 0:
        try:
            return body[start:end - 1].decode(), end
        except UnicodeDecodeError:
            pass
    raise _string_error(body, start, length)


def _read_string(body: bytes, pos: int) -> tuple[str, int]:
    pos = (pos + 3) & ~3
    if pos + 4 > len(body):
        raise _truncated(body, pos, 4, "string length")
    return _string_at(body, pos + 4, _U32.unpack_from(body, pos)[0])


def _read_count(body: bytes, pos: int, min_element_size: int) -> tuple[int, int]:
    """A sequence count, capped and checked against the bytes left."""
    pos = (pos + 3) & ~3
    if pos + 4 > len(body):
        raise _truncated(body, pos, 4, "sequence count")
    n = _U32.unpack_from(body, pos)[0]
    pos += 4
    if n > MAX_SEQUENCE_LEN:
        raise DecodeError("sequence too long", f"{n} elements at {pos - 4}")
    if pos + n * min_element_size > len(body):
        raise DecodeError("truncated", f"{n} elements at {pos - 4}, {len(body) - pos} bytes left")
    return n, pos


def _read_header(body: bytes) -> tuple[Header, int]:
    """std_msgs/Header, always at offset 0 of the messages here."""
    if len(body) < 12:
        raise _truncated(body, 0, 12, "header")
    sec, nanosec, length = _HEADER_FIXED.unpack_from(body, 0)
    frame_id, pos = _string_at(body, 12, length)
    return Header(Time(sec, nanosec), frame_id), pos


def _read_strings(body: bytes, pos: int) -> tuple[list[str], int]:
    n, pos = _read_count(body, pos, 5)         # a string takes at least length + NUL
    out = []
    size = len(body)
    unpack = _U32.unpack_from
    for _ in range(n):                          # _read_string inlined: names are the hot part
        pos = (pos + 3) & ~3
        if pos + 4 > size:
            raise _truncated(body, pos, 4, "string length")
        length = unpack(body, pos)[0]
        start = pos + 4
        pos = start + length
        if 0 < length <= MAX_STRING_BYTES + 1 and pos <= size and body[pos - 1] == 0:
            try:
                out.append(body[start:pos - 1].decode())
                continue
            except UnicodeDecodeError:
                pass
        raise _string_error(body, start, length)
    return out, pos


def _read_array(body: bytes, pos: int, dtype: np.dtype) -> tuple[np.ndarray, int]:
    """A sequence of float64, float32 or int32 as an owned numpy array."""
    size = dtype.itemsize
    n, pos = _read_count(body, pos, size)
    if n == 0:
        return np.empty(0, dtype), pos
    pos = (pos + size - 1) & -size
    if pos + n * size > len(body):
        raise _truncated(body, pos, n * size, "array")
    return np.frombuffer(body, dtype, n, pos).copy(), pos + n * size


def _read_vectors(body: bytes, pos: int, first: int, second: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Two float64 vectors of ``first`` and ``second`` values, back to back from an 8-aligned
    offset (Point + Quaternion, Vector3 + Vector3), as owned arrays."""
    pos = (pos + 7) & ~7
    n = first + second
    if pos + 8 * n > len(body):
        raise _truncated(body, pos, 8 * n, f"{n} float64")
    v = np.frombuffer(body, _F64, n, pos)
    return v[:first].copy(), v[first:].copy(), pos + 8 * n


def _read_bools(body: bytes, pos: int) -> tuple[bool, bool, int]:
    if pos + 2 > len(body):
        raise _truncated(body, pos, 2, "two bools")
    a, b = _TWO_BOOLS.unpack_from(body, pos)
    if a > 1 or b > 1:
        raise DecodeError("invalid bool", f"bytes {a:#04x} {b:#04x} at {pos}")
    return a == 1, b == 1, pos + 2


# --- encoding helpers: ``out`` is the whole payload, header included, so the body offset of the
# next byte is len(out) - 4.

def _utf8(s: str, what: str) -> bytes:
    if not isinstance(s, str):
        raise EncodeError(f"{what} must be a str, not {type(s).__name__}")
    b = s.encode("utf-8")                      # UnicodeEncodeError (lone surrogates) is wrapped
    if len(b) > MAX_STRING_BYTES:
        raise EncodeError(f"{what}: {len(b)} UTF-8 bytes, more than {MAX_STRING_BYTES}")
    return b


def _put_string(out: bytearray, s: str, what: str) -> None:
    b = _utf8(s, what)
    out += _PAD[:-len(out) & 3]
    out += _U32.pack(len(b) + 1)
    out += b
    out.append(0)


def _put_header(out: bytearray, header: Header) -> None:
    sec, nanosec = header.stamp.sec, header.stamp.nanosec
    if not -2**31 <= sec < 2**31:
        raise EncodeError(f"header.stamp.sec {sec} outside int32")
    if not 0 <= nanosec < 2**32:
        raise EncodeError(f"header.stamp.nanosec {nanosec} outside uint32")
    frame = _utf8(header.frame_id, "header.frame_id")
    out += _HEADER_FIXED.pack(sec, nanosec, len(frame) + 1)
    out += frame
    out.append(0)


def _put_count(out: bytearray, n: int, what: str) -> None:
    if n > MAX_SEQUENCE_LEN:
        raise EncodeError(f"{what}: {n} elements, more than {MAX_SEQUENCE_LEN}")
    out += _PAD[:-len(out) & 3]
    out += _U32.pack(n)


def _put_strings(out: bytearray, items: list[str], what: str) -> None:
    if isinstance(items, str):
        raise EncodeError(f"{what} must be a sequence of str, not a str")
    _put_count(out, len(items), what)
    for s in items:                             # _put_string inlined: names are the hot part
        b = _utf8(s, what)
        out += _PAD[:-len(out) & 3]
        out += _U32.pack(len(b) + 1)
        out += b
        out.append(0)


def _as_vector(values, dtype: np.dtype, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise EncodeError(f"{what}: not convertible to {dtype.name}: {exc}") from None
    if a.ndim != 1:
        raise EncodeError(f"{what}: expected a 1-D array, got shape {a.shape}")
    return a


def _put_array(out: bytearray, values, dtype: np.dtype, what: str) -> None:
    a = _as_vector(values, dtype, what)
    _put_count(out, a.size, what)
    if a.size:
        out += _PAD[:(4 - len(out)) & (dtype.itemsize - 1)]
        out += a.tobytes()


def _put_int32_array(out: bytearray, values, what: str) -> None:
    a = np.asarray(values)
    if a.size and a.dtype != _I32:             # range-checked unless already int32
        if a.dtype.kind not in "biu":
            raise EncodeError(f"{what}: expected integers, got {a.dtype}")
        if a.min() < -(2**31) or a.max() >= 2**31:
            raise EncodeError(f"{what}: value outside int32")
    _put_array(out, a, _I32, what)


def _put_fixed_vector(out: bytearray, values, n: int, what: str) -> None:
    a = _as_vector(values, _F64, what)
    if a.size != n:
        raise EncodeError(f"{what}: expected {n} values, got {a.size}")
    out += _PAD[:(4 - len(out)) & 7]
    out += a.tobytes()


def _put_bool(out: bytearray, value: bool, what: str) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise EncodeError(f"{what} must be a bool, not {type(value).__name__}")
    out.append(1 if value else 0)


# --- messages

@dataclass(slots=True)
class Time:
    """builtin_interfaces/Time: int32 ``sec``, uint32 ``nanosec`` (decoded as sent, not normalized)."""

    sec: int = 0
    nanosec: int = 0


@dataclass(slots=True)
class Header:
    """std_msgs/Header. A zero stamp means invalid data (CRTK)."""

    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


class _Message:
    """What every top-level message shares: ``encode``, ``decode`` and the type names."""

    __slots__ = ()
    TYPENAME: ClassVar[str]                    # ROS 2 name, e.g. "sensor_msgs/msg/JointState"
    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ()

    def encode(self) -> bytes:
        """The CDR payload (header 00 01 00 00, no final padding, as rosbags writes it)."""
        out = bytearray(_ENCAPSULATION)
        try:
            self._put(out)
        except (struct.error, UnicodeEncodeError, TypeError) as exc:
            raise EncodeError(f"{self.TYPENAME}: {exc}") from exc
        return bytes(out)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        """The message in ``payload``; ``DecodeError`` if it is not a valid encoding of this type."""
        body = _body(payload)
        msg, pos = cls._take(body)
        _check_end(body, pos)
        return msg

    def _put(self, out: bytearray) -> None:
        """Append the CDR body of this message to ``out``."""
        raise NotImplementedError

    @classmethod
    def _take(cls, body: bytes) -> tuple[Self, int]:
        """The message at the start of ``body`` and the offset just after it."""
        raise NotImplementedError


def _empty_f64() -> np.ndarray:
    return np.empty(0)


@dataclass(slots=True, eq=False)
class JointState(_Message):
    """sensor_msgs/JointState (CRTK ``measured_js``, ``setpoint_js``, ``servo_jp``). The arrays are
    independent: any may be empty, and their lengths need not match ``name``'s."""

    TYPENAME: ClassVar[str] = "sensor_msgs/msg/JointState"
    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ("position", "velocity", "effort")

    header: Header = field(default_factory=Header)
    name: list[str] = field(default_factory=list)
    position: np.ndarray = field(default_factory=_empty_f64)
    velocity: np.ndarray = field(default_factory=_empty_f64)
    effort: np.ndarray = field(default_factory=_empty_f64)

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_strings(out, self.name, "name")
        _put_array(out, self.position, _F64, "position")
        _put_array(out, self.velocity, _F64, "velocity")
        _put_array(out, self.effort, _F64, "effort")

    @classmethod
    def _take(cls, body: bytes) -> tuple[JointState, int]:
        header, pos = _read_header(body)
        name, pos = _read_strings(body, pos)
        position, pos = _read_array(body, pos, _F64)
        velocity, pos = _read_array(body, pos, _F64)
        effort, pos = _read_array(body, pos, _F64)
        return cls(header, name, position, velocity, effort), pos


def _zeros3() -> np.ndarray:
    return np.zeros(3)


def _identity_xyzw() -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, 1.0])


@dataclass(slots=True, eq=False)
class PoseStamped(_Message):
    """geometry_msgs/PoseStamped (CRTK ``measured_cp``, ``setpoint_cp``, ``servo_cp`` on the dVRK):
    ``position`` (3,) m and ``orientation_xyzw`` (4,) in ROS order x, y, z, w."""

    TYPENAME: ClassVar[str] = "geometry_msgs/msg/PoseStamped"
    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ("position", "orientation_xyzw")

    header: Header = field(default_factory=Header)
    position: np.ndarray = field(default_factory=_zeros3)
    orientation_xyzw: np.ndarray = field(default_factory=_identity_xyzw)

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_fixed_vector(out, self.position, 3, "position")
        _put_fixed_vector(out, self.orientation_xyzw, 4, "orientation_xyzw")

    @classmethod
    def _take(cls, body: bytes) -> tuple[PoseStamped, int]:
        header, pos = _read_header(body)
        position, orientation_xyzw, pos = _read_vectors(body, pos, 3, 4)
        return cls(header, position, orientation_xyzw), pos


@dataclass(slots=True, eq=False)
class TwistStamped(_Message):
    """geometry_msgs/TwistStamped (CRTK ``measured_cv``): ``linear`` m/s, ``angular`` rad/s, (3,) each."""

    TYPENAME: ClassVar[str] = "geometry_msgs/msg/TwistStamped"
    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ("linear", "angular")

    header: Header = field(default_factory=Header)
    linear: np.ndarray = field(default_factory=_zeros3)
    angular: np.ndarray = field(default_factory=_zeros3)

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_fixed_vector(out, self.linear, 3, "linear")
        _put_fixed_vector(out, self.angular, 3, "angular")

    @classmethod
    def _take(cls, body: bytes) -> tuple[TwistStamped, int]:
        header, pos = _read_header(body)
        linear, angular, pos = _read_vectors(body, pos, 3, 3)
        return cls(header, linear, angular), pos


@dataclass(slots=True, eq=False)
class WrenchStamped(_Message):
    """geometry_msgs/WrenchStamped (CRTK ``body/servo_cf``, ``spatial/servo_cf``): ``force`` N and
    ``torque`` N m, (3,) each."""

    TYPENAME: ClassVar[str] = "geometry_msgs/msg/WrenchStamped"
    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ("force", "torque")

    header: Header = field(default_factory=Header)
    force: np.ndarray = field(default_factory=_zeros3)
    torque: np.ndarray = field(default_factory=_zeros3)

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_fixed_vector(out, self.force, 3, "force")
        _put_fixed_vector(out, self.torque, 3, "torque")

    @classmethod
    def _take(cls, body: bytes) -> tuple[WrenchStamped, int]:
        header, pos = _read_header(body)
        force, torque, pos = _read_vectors(body, pos, 3, 3)
        return cls(header, force, torque), pos


def _empty_f32() -> np.ndarray:
    return np.empty(0, np.float32)


def _empty_i32() -> np.ndarray:
    return np.empty(0, np.int32)


@dataclass(slots=True, eq=False)
class Joy(_Message):
    """sensor_msgs/Joy (dVRK console ``operator_present``, ``clutch``): ``axes`` float32 and
    ``buttons`` int32 arrays."""

    TYPENAME: ClassVar[str] = "sensor_msgs/msg/Joy"
    FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ("axes",)

    header: Header = field(default_factory=Header)
    axes: np.ndarray = field(default_factory=_empty_f32)
    buttons: np.ndarray = field(default_factory=_empty_i32)

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_array(out, self.axes, _F32, "axes")
        _put_int32_array(out, self.buttons, "buttons")

    @classmethod
    def _take(cls, body: bytes) -> tuple[Joy, int]:
        header, pos = _read_header(body)
        axes, pos = _read_array(body, pos, _F32)
        buttons, pos = _read_array(body, pos, _I32)
        return cls(header, axes, buttons), pos


@dataclass(slots=True)
class Bool(_Message):
    """std_msgs/Bool (``use_gravity_compensation``). A byte other than 0 or 1 is refused ("invalid
    bool"; rosbags would read any nonzero byte as True)."""

    TYPENAME: ClassVar[str] = "std_msgs/msg/Bool"

    data: bool = False

    def _put(self, out: bytearray) -> None:
        _put_bool(out, self.data, "data")

    @classmethod
    def _take(cls, body: bytes) -> tuple[Bool, int]:
        if not body:
            raise _truncated(body, 0, 1, "bool")
        if body[0] > 1:
            raise DecodeError("invalid bool", f"byte {body[0]:#04x} at 0")
        return cls(body[0] == 1), 1


@dataclass(slots=True)
class String(_Message):
    """std_msgs/String."""

    TYPENAME: ClassVar[str] = "std_msgs/msg/String"

    data: str = ""

    def _put(self, out: bytearray) -> None:
        _put_string(out, self.data, "data")

    @classmethod
    def _take(cls, body: bytes) -> tuple[String, int]:
        data, pos = _read_string(body, 0)
        return cls(data), pos


@dataclass(slots=True)
class Empty(_Message):
    """std_msgs/Empty (``hold``, ``free``). On the wire it is the one uint8 that ROS 2's IDL adds
    (``structure_needs_at_least_one_member``), written as 0; its value is not read."""

    TYPENAME: ClassVar[str] = "std_msgs/msg/Empty"

    def _put(self, out: bytearray) -> None:
        out.append(0)

    @classmethod
    def _take(cls, body: bytes) -> tuple[Empty, int]:
        if not body:
            raise _truncated(body, 0, 1, "placeholder byte")
        return cls(), 1


@dataclass(slots=True)
class OperatingState(_Message):
    """crtk_msgs/OperatingState: ``state`` is DISABLED, ENABLED, PAUSED or FAULT on a dVRK, but any
    string is decoded (the driver maps it); ``is_homed``, ``is_busy``."""

    TYPENAME: ClassVar[str] = "crtk_msgs/msg/OperatingState"

    header: Header = field(default_factory=Header)
    state: str = ""
    is_homed: bool = False
    is_busy: bool = False

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_string(out, self.state, "state")
        _put_bool(out, self.is_homed, "is_homed")
        _put_bool(out, self.is_busy, "is_busy")

    @classmethod
    def _take(cls, body: bytes) -> tuple[OperatingState, int]:
        header, pos = _read_header(body)
        state, pos = _read_string(body, pos)
        is_homed, is_busy, pos = _read_bools(body, pos)
        return cls(header, state, is_homed, is_busy), pos


@dataclass(slots=True)
class StringStamped(_Message):
    """crtk_msgs/StringStamped (``state_command``: enable, disable, pause, resume, home, unhome).
    The field is called ``string`` in crtk_msgs (renamed from ``data`` in 2019)."""

    TYPENAME: ClassVar[str] = "crtk_msgs/msg/StringStamped"

    header: Header = field(default_factory=Header)
    string: str = ""

    def _put(self, out: bytearray) -> None:
        _put_header(out, self.header)
        _put_string(out, self.string, "string")

    @classmethod
    def _take(cls, body: bytes) -> tuple[StringStamped, int]:
        header, pos = _read_header(body)
        string, pos = _read_string(body, pos)
        return cls(header, string), pos


MESSAGE_TYPES: dict[str, type[_Message]] = {
    cls.TYPENAME: cls
    for cls in (JointState, PoseStamped, TwistStamped, WrenchStamped, Joy, Bool, String, Empty,
                OperatingState, StringStamped)
}


def nonfinite_fields(msg: _Message) -> tuple[str, ...]:
    """Names of ``msg``'s float fields holding a NaN or an infinity (empty tuple: all finite)."""
    return tuple(f for f in msg.FLOAT_FIELDS if not np.isfinite(getattr(msg, f)).all())
