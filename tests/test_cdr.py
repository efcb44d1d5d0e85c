"""ROS 2 CDR codec (drivers/crtk_zenoh/cdr.py): byte-for-byte against rosbags' serializer both ways,
hand-made layouts, every decode-error reason, and a fuzz run in which only DecodeError may escape."""
from __future__ import annotations

import dataclasses
import random
import struct
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from drivers.crtk_zenoh import cdr
from drivers.crtk_zenoh.bench import codec_benchmark, sample_messages
from drivers.crtk_zenoh.cdr import (
    MESSAGE_TYPES,
    Bool,
    DecodeError,
    Empty,
    EncodeError,
    Header,
    JointState,
    Joy,
    OperatingState,
    PoseStamped,
    String,
    StringStamped,
    Time,
    TwistStamped,
    WrenchStamped,
    nonfinite_fields,
)

# crtk_msgs 1.3.0 (github.com/collaborative-robotics/crtk_msgs, msg/*.msg), verbatim.
CRTK_MSGS = {
    "crtk_msgs/msg/OperatingState": (
        "std_msgs/Header header\nstring          state\nbool            is_homed\nbool            is_busy\n"
    ),
    "crtk_msgs/msg/StringStamped": "std_msgs/Header header\nstring\t        string\n",
}


def _typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in CRTK_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


TS = _typestore()
R = TS.types


# --- ours <-> rosbags

def _r_header(h: Header):
    return R["std_msgs/msg/Header"](stamp=R["builtin_interfaces/msg/Time"](sec=h.stamp.sec, nanosec=h.stamp.nanosec),
                                    frame_id=h.frame_id)


def _o_header(h) -> Header:
    return Header(Time(h.stamp.sec, h.stamp.nanosec), h.frame_id)


def _r_vec3(v):
    return R["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def to_rosbags(msg):
    """The rosbags message equal to ``msg``."""
    t = msg.TYPENAME
    if isinstance(msg, JointState):
        return R[t](header=_r_header(msg.header), name=list(msg.name), position=msg.position,
                    velocity=msg.velocity, effort=msg.effort)
    if isinstance(msg, PoseStamped):
        p, q = msg.position, msg.orientation_xyzw
        pose = R["geometry_msgs/msg/Pose"](
            position=R["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=R["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        return R[t](header=_r_header(msg.header), pose=pose)
    if isinstance(msg, TwistStamped):
        tw = R["geometry_msgs/msg/Twist"](linear=_r_vec3(msg.linear), angular=_r_vec3(msg.angular))
        return R[t](header=_r_header(msg.header), twist=tw)
    if isinstance(msg, WrenchStamped):
        w = R["geometry_msgs/msg/Wrench"](force=_r_vec3(msg.force), torque=_r_vec3(msg.torque))
        return R[t](header=_r_header(msg.header), wrench=w)
    if isinstance(msg, Joy):
        return R[t](header=_r_header(msg.header), axes=msg.axes, buttons=msg.buttons)
    if isinstance(msg, (Bool, String)):
        return R[t](data=msg.data)
    if isinstance(msg, Empty):
        return R[t](structure_needs_at_least_one_member=0)
    if isinstance(msg, OperatingState):
        return R[t](header=_r_header(msg.header), state=msg.state, is_homed=msg.is_homed, is_busy=msg.is_busy)
    if isinstance(msg, StringStamped):
        return R[t](header=_r_header(msg.header), string=msg.string)
    raise AssertionError(type(msg))


def _xyz(v):
    return np.array([v.x, v.y, v.z])


def from_rosbags(r, typename: str):
    """Our message equal to the rosbags message ``r``."""
    if typename == JointState.TYPENAME:
        return JointState(_o_header(r.header), list(r.name), r.position, r.velocity, r.effort)
    if typename == PoseStamped.TYPENAME:
        q = r.pose.orientation
        return PoseStamped(_o_header(r.header), _xyz(r.pose.position), np.array([q.x, q.y, q.z, q.w]))
    if typename == TwistStamped.TYPENAME:
        return TwistStamped(_o_header(r.header), _xyz(r.twist.linear), _xyz(r.twist.angular))
    if typename == WrenchStamped.TYPENAME:
        return WrenchStamped(_o_header(r.header), _xyz(r.wrench.force), _xyz(r.wrench.torque))
    if typename == Joy.TYPENAME:
        return Joy(_o_header(r.header), r.axes, r.buttons)
    if typename == Bool.TYPENAME:
        return Bool(r.data)
    if typename == String.TYPENAME:
        return String(r.data)
    if typename == Empty.TYPENAME:
        return Empty()
    if typename == OperatingState.TYPENAME:
        return OperatingState(_o_header(r.header), r.state, r.is_homed, r.is_busy)
    if typename == StringStamped.TYPENAME:
        return StringStamped(_o_header(r.header), r.string)
    raise AssertionError(typename)


def assert_same(a, b) -> None:
    """Field-by-field equality, arrays bit for bit (dtype, shape and bytes: NaN payloads count)."""
    assert type(a) is type(b), (type(a), type(b))
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape, (f.name, x.dtype, y.dtype, x.shape, y.shape)
            assert x.tobytes() == y.tobytes(), (f.name, x, y)
        else:
            assert type(x) is type(y) and x == y, (f.name, x, y)


# --- hypothesis strategies: every bit pattern of a float (all NaN payloads, infinities, subnormals)
# as well as hypothesis' own float choices; sizes small (a dVRK arm) and long (hundreds).

def _f64_arrays(size):
    bits = hnp.arrays(np.uint64, size).map(lambda a: a.view(np.float64))
    floats = hnp.arrays(np.float64, size, elements=st.floats(allow_nan=True, allow_infinity=True))
    return st.one_of(floats, bits)


def _f32_arrays(size):
    bits = hnp.arrays(np.uint32, size).map(lambda a: a.view(np.float32))
    floats = hnp.arrays(np.float32, size, elements=st.floats(width=32, allow_nan=True, allow_infinity=True))
    return st.one_of(floats, bits)


SIZES = st.one_of(st.integers(0, 8), st.integers(0, 400))
TEXT = st.text(max_size=40)                    # any code point but surrogates, NUL included
HEADERS = st.builds(Header, st.builds(Time, st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1)), TEXT)

STRATEGIES = {
    JointState.TYPENAME: st.builds(JointState, HEADERS, st.lists(TEXT, max_size=12), _f64_arrays(SIZES),
                                   _f64_arrays(SIZES), _f64_arrays(SIZES)),
    PoseStamped.TYPENAME: st.builds(PoseStamped, HEADERS, _f64_arrays(3), _f64_arrays(4)),
    TwistStamped.TYPENAME: st.builds(TwistStamped, HEADERS, _f64_arrays(3), _f64_arrays(3)),
    WrenchStamped.TYPENAME: st.builds(WrenchStamped, HEADERS, _f64_arrays(3), _f64_arrays(3)),
    Joy.TYPENAME: st.builds(Joy, HEADERS, _f32_arrays(SIZES), hnp.arrays(np.int32, SIZES)),
    Bool.TYPENAME: st.builds(Bool, st.booleans()),
    String.TYPENAME: st.builds(String, st.text(max_size=300)),
    Empty.TYPENAME: st.just(Empty()),
    OperatingState.TYPENAME: st.builds(OperatingState, HEADERS,
                                       st.one_of(st.sampled_from(["DISABLED", "ENABLED", "PAUSED", "FAULT"]), TEXT),
                                       st.booleans(), st.booleans()),
    StringStamped.TYPENAME: st.builds(StringStamped, HEADERS, TEXT),
}


def test_every_type_has_a_strategy():
    assert set(STRATEGIES) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("typename", sorted(MESSAGE_TYPES))
@given(data=st.data())
def test_matches_rosbags_both_ways(typename, data):
    msg = data.draw(STRATEGIES[typename])
    ours = msg.encode()
    ref = bytes(TS.serialize_cdr(to_rosbags(msg), typename))
    assert ours == ref
    assert_same(MESSAGE_TYPES[typename].decode(ref), msg)
    assert_same(from_rosbags(TS.deserialize_cdr(ours, typename), typename), msg)


def test_long_sequences_and_unicode_match_rosbags():
    names = ["", "ö", "関節", "\U0001f916", "a\x00b"] * 200 + ["outer_yaw"] * 24      # 1024 names
    pos = np.arange(1024, dtype=np.float64) * -1.5
    msg = JointState(Header(Time(-1, 999_999_999), "PSM1_base"), names, pos, pos[:1023], np.empty(0))
    ref = bytes(TS.serialize_cdr(to_rosbags(msg), msg.TYPENAME))
    assert msg.encode() == ref
    assert_same(JointState.decode(ref), msg)


# --- layouts written out by hand (independent of both implementations)

def test_joint_state_layout_pads_before_float64():
    """frame_id 'abcd' ends at body offset 17; the name count sits at 20, the position count at 24,
    then 4 padding bytes so that the float64 starts at 32 (8-aligned from the byte after the
    encapsulation header, not from the start of the payload)."""
    msg = JointState(Header(Time(-2, 7), "abcd"), [], np.array([1.0]), np.empty(0), np.array([-0.5]))
    expected = bytes.fromhex(
        "00010000"                    # CDR_LE, options 0
        "feffffff" "07000000"         # stamp: sec -2 (int32), nanosec 7
        "05000000" "61626364" "00"    # frame_id 'abcd' + NUL
        "000000"                      # pad to 20
        "00000000"                    # name: 0 strings
        "01000000" "00000000"         # position: 1 element, pad to 32
        "000000000000f03f"            # 1.0
        "00000000"                    # velocity: 0 elements (no alignment)
        "01000000"                    # effort: 1 element at 48, already 8-aligned
        "000000000000e0bf"            # -0.5
    )
    assert msg.encode() == expected
    assert_same(JointState.decode(expected), msg)


def test_operating_state_layout():
    msg = OperatingState(Header(Time(3, 4), ""), "ENABLED", True, False)
    expected = bytes.fromhex(
        "00010000" "03000000" "04000000" "01000000" "00" "000000"
        "08000000" + b"ENABLED\x00".hex() + "01" "00"
    )
    assert msg.encode() == expected
    assert_same(OperatingState.decode(expected), msg)


def test_pose_layout_order_xyz_then_xyzw():
    msg = PoseStamped(Header(Time(0, 0), "x"), np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0, 7.0]))
    body = msg.encode()[4:]
    assert body[:14] == bytes.fromhex("00000000" "00000000" "02000000" "7800")
    assert body[14:16] == b"\x00\x00"                      # pad to 16 (8-aligned)
    assert struct.unpack_from("<7d", body, 16) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    assert len(body) == 16 + 56


# --- every reason

def _reason(cls, payload) -> str:
    with pytest.raises(DecodeError) as info:
        cls.decode(payload)
    assert info.value.reason in cdr.DECODE_REASONS
    return info.value.reason


def test_every_strict_prefix_is_truncated():
    for msg in sample_messages().values():
        full = msg.encode()
        for n in range(len(full)):
            assert _reason(type(msg), full[:n]) == "truncated", (msg.TYPENAME, n)


def test_trailing_bytes_allowed_only_as_padding_to_4():
    for msg in sample_messages().values():
        full = msg.encode()
        body_len = len(full) - 4
        for extra in range(1, 9):
            payload = full + b"\xa5" * extra       # padding content is not read
            if body_len + extra <= (body_len + 3) & ~3:
                assert_same(type(msg).decode(payload), msg)
            else:
                assert _reason(type(msg), payload) == "trailing bytes"


def test_encapsulation_header():
    good = String("hi").encode()
    assert _reason(String, bytes(TS.serialize_cdr(R[String.TYPENAME](data="hi"), String.TYPENAME,
                                                  little_endian=False))) == "big-endian"
    for rep in (b"\x00\x02", b"\x00\x03", b"\x00\x07", b"\x01\x01", b"\xff\xff"):
        assert _reason(String, rep + good[2:]) == "encapsulation"
    # Options are not interpreted: XTypes puts the final padding count (here 1) in their low bits.
    padded = b"\x00\x01\x00\x01" + good[4:] + b"\x00"
    assert String.decode(padded) == String("hi")
    assert String.decode(bytearray(good)) == String.decode(memoryview(good)) == String("hi")


def test_padding_content_is_not_read():
    msg = JointState(Header(Time(1, 2), "abcd"), ["j"], np.array([0.25]), np.array([-1.0]), np.empty(0))
    raw = bytearray(msg.encode())
    # payload offsets: frame_id NUL at 20, pad 21-23; 'j' NUL at 33, pad 34-35; position count at
    # 36, pad 40-43 before its float64
    for i in (21, 22, 23, 34, 35, 40, 41, 42, 43):
        assert raw[i] == 0, i
        raw[i] = 0xEE
    assert_same(JointState.decode(bytes(raw)), msg)
    assert_same(from_rosbags(TS.deserialize_cdr(bytes(raw), msg.TYPENAME), msg.TYPENAME), msg)


def test_strings():
    good = bytearray(String("abc").encode())
    no_nul = bytearray(good)
    no_nul[-1] = ord("d")
    assert _reason(String, bytes(no_nul)) == "string without NUL"
    assert _reason(String, b"\x00\x01\x00\x00" + bytes(4)) == "string without NUL"      # length 0
    bad_utf8 = bytearray(good)
    bad_utf8[8] = 0xFF
    assert _reason(String, bytes(bad_utf8)) == "invalid UTF-8"
    surrogate = b"\x00\x01\x00\x00" + struct.pack("<I", 4) + b"\xed\xa0\x80\x00"      # U+D800
    assert _reason(String, surrogate) == "invalid UTF-8"
    n = cdr.MAX_STRING_BYTES
    assert String.decode(String("x" * n).encode()).data == "x" * n
    too_long = b"\x00\x01\x00\x00" + struct.pack("<I", n + 2) + b"x" * (n + 1) + b"\x00"
    assert _reason(String, too_long) == "string too long"
    assert _reason(String, b"\x00\x01\x00\x00" + struct.pack("<I", 0xFFFFFFFF)) == "string too long"
    assert _reason(String, b"\x00\x01\x00\x00" + struct.pack("<I", 100) + b"abc\x00") == "truncated"


def test_sequence_caps_checked_before_allocation():
    cap = cdr.MAX_SEQUENCE_LEN
    full = JointState(position=np.zeros(cap)).encode()
    assert JointState.decode(full).position.shape == (cap,)
    count_at = 4 + 12 + 4 + 4                      # header (frame '' + pad), name count, position count
    assert struct.unpack_from("<I", full, count_at)[0] == cap
    for count, reason in ((cap + 1, "sequence too long"), (0xFFFFFFFF, "sequence too long"),
                          (cap - 1, "trailing bytes")):
        raw = bytearray(full)
        struct.pack_into("<I", raw, count_at, count)
        assert _reason(JointState, bytes(raw)) == reason
    short = JointState(position=np.zeros(2)).encode()
    raw = bytearray(short)
    struct.pack_into("<I", raw, count_at, 1000)
    assert _reason(JointState, bytes(raw)) == "truncated"
    names = bytearray(JointState(name=["a"]).encode())
    struct.pack_into("<I", names, 20, 1000)        # 1000 names claimed, 12 bytes left
    assert _reason(JointState, bytes(names)) == "truncated"


def test_bools_must_be_0_or_1():
    for value in (2, 0x80, 0xFF):
        assert _reason(Bool, b"\x00\x01\x00\x00" + bytes([value])) == "invalid bool"
    raw = bytearray(OperatingState(state="ENABLED", is_homed=True).encode())
    for i in (-2, -1):
        for value in (2, 0x80, 0xFF):
            bad = bytearray(raw)
            bad[i] = value
            assert _reason(OperatingState, bytes(bad)) == "invalid bool"
    assert Bool.decode(b"\x00\x01\x00\x00\x01") == Bool(True)


def test_empty_placeholder_value_not_read():
    assert Empty().encode() == b"\x00\x01\x00\x00\x00"
    assert Empty.decode(b"\x00\x01\x00\x00\x07") == Empty()
    assert _reason(Empty, b"\x00\x01\x00\x00") == "truncated"


def test_decode_error_is_a_value_error_with_reason():
    with pytest.raises(ValueError, match="^truncated: ") as info:
        JointState.decode(b"\x00\x01\x00\x00\x01")
    assert info.value.reason == "truncated"
    with pytest.raises(TypeError):
        String.decode("not bytes")


def test_nonfinite_values_decoded_faithfully_and_named():
    msg = JointState(position=np.array([np.nan, 1.0]), velocity=np.array([0.0]), effort=np.array([-np.inf]))
    out = JointState.decode(msg.encode())
    assert np.isnan(out.position[0]) and out.effort[0] == -np.inf
    assert nonfinite_fields(out) == ("position", "effort")
    assert nonfinite_fields(PoseStamped()) == ()
    assert nonfinite_fields(PoseStamped(orientation_xyzw=np.array([0, 0, 0, np.inf]))) == ("orientation_xyzw",)
    assert nonfinite_fields(Joy(axes=np.array([np.nan], np.float32))) == ("axes",)
    assert nonfinite_fields(OperatingState()) == ()


def test_decoded_arrays_are_owned_and_writable():
    out = JointState.decode(JointState(position=np.ones(6)).encode())
    assert out.position.flags.writeable and out.position.flags.owndata and out.position.dtype == np.float64
    out.position[0] = 2.0


@pytest.mark.parametrize("msg, match", [
    (JointState(Header(Time(2**31, 0))), "sec 2147483648 outside int32"),
    (JointState(Header(Time(0, -1))), "nanosec -1 outside uint32"),
    (JointState(Header(Time(0.5, 0))), "integer"),
    (JointState(name="abc"), "not a str"),
    (JointState(name=[1]), "must be a str"),
    (JointState(name=[""] * (cdr.MAX_SEQUENCE_LEN + 1)), "more than"),
    (JointState(position=np.zeros((2, 3))), "1-D"),
    (JointState(position=["a"]), "float64"),
    (PoseStamped(position=np.zeros(4)), "expected 3"),
    (String("\ud800"), "surrogate"),
    (String("x" * (cdr.MAX_STRING_BYTES + 1)), "more than"),
    (OperatingState(is_homed=1), "must be a bool"),
    (Joy(buttons=np.array([2**31])), "int32"),
    (Joy(buttons=np.array([0.5])), "integers"),
])
def test_encoder_refuses_bad_input(msg, match):
    with pytest.raises(EncodeError, match=match):
        msg.encode()


# --- fuzz: mutated payloads through every decoder

def _seeds(rng: random.Random) -> list[bytes]:
    """Valid payloads of every type: the benchmark's dVRK-like messages and random ones."""
    out = [m.encode() for m in sample_messages().values()]

    def v(k):
        return np.array([rng.uniform(-5, 5) for _ in range(k)])

    for _ in range(6):
        frame = "".join(rng.choices("ab_é1", k=rng.randrange(9)))
        h = Header(Time(rng.randrange(-2**31, 2**31), rng.randrange(2**32)), frame)
        n = rng.randrange(9)
        names = [f"j{i}" * rng.randrange(3) for i in range(n)]
        out += [
            JointState(h, names, v(n), v(rng.randrange(n + 1)), v(0)).encode(),
            PoseStamped(h, v(3), v(4)).encode(),
            TwistStamped(h, v(3), v(3)).encode(),
            WrenchStamped(h, v(3), v(3)).encode(),
            Joy(h, v(n).astype(np.float32), np.arange(n, dtype=np.int32) - 2).encode(),
            Bool(rng.random() < 0.5).encode(),
            String("x" * rng.randrange(12)).encode(),
            OperatingState(h, rng.choice(["ENABLED", "FAULT", ""]), rng.random() < 0.5, rng.random() < 0.5).encode(),
            StringStamped(h, rng.choice(["enable", "home", ""])).encode(),
        ]
    return out


_INTERESTING_U32 = (0, 1, 2, 3, 4, 7, 8, 255, 1023, 1024, 1025, 4096, 4097, 2**31, 2**32 - 1)


def _mutate(rng: random.Random, seed: bytes, seeds: list[bytes]) -> bytes:
    """One mutant: bit flips, byte sets, truncation, extension, count/length tampering, slices
    inserted or cut, splices of two seeds, or random bytes."""
    b = bytearray(seed)
    kind = rng.randrange(8)
    if kind == 0:
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b) * 8)
            b[i >> 3] ^= 1 << (i & 7)
    elif kind == 1:
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind == 2:
        del b[rng.randrange(len(b)):]
    elif kind == 3:
        b += bytes(rng.randrange(1, 9)) if rng.random() < 0.5 else rng.randbytes(rng.randrange(1, 17))
    elif kind == 4:                                # a 4-aligned uint32: counts and lengths live there
        i = 4 + 4 * rng.randrange(max((len(b) - 4) // 4, 1))
        value = rng.choice(_INTERESTING_U32) if rng.random() < 0.7 else rng.randrange(2**32)
        b[i:i + 4] = struct.pack("<I", value)
    elif kind == 5:
        i = rng.randrange(len(b) + 1)
        if rng.random() < 0.5:
            b[i:i] = rng.randbytes(rng.randrange(1, 9))
        else:
            del b[i:i + rng.randrange(1, 9)]
    elif kind == 6:
        other = rng.choice(seeds)
        b = b[:rng.randrange(len(b) + 1)] + other[rng.randrange(4, len(other) + 1):]
    else:
        b = bytearray(rng.randbytes(rng.randrange(0, 80)))
        if rng.random() < 0.7:
            b[:4] = b"\x00\x01\x00\x00"
    return bytes(b)


def _check_reencodes(cls, payload: bytes, msg) -> None:
    """A payload that decodes re-encodes to the same message, byte-equal to it except for bytes the
    decoder does not read (options, padding, the Empty placeholder); rosbags reads the same message."""
    again = msg.encode()
    assert_same(cls.decode(again), msg)
    assert again[:2] == payload[:2]
    body, body_again = len(payload) - 4, len(again) - 4
    assert body_again <= body <= (body_again + 3) & ~3
    for i in range(4, len(again)):
        if again[i] != payload[i]:
            changed = bytearray(again)
            changed[i] = payload[i]
            assert_same(cls.decode(bytes(changed)), msg)
    assert_same(from_rosbags(TS.deserialize_cdr(payload, cls.TYPENAME), cls.TYPENAME), msg)


FUZZ_PAYLOADS = 100_000


def test_fuzz_only_decode_errors_escape():
    rng = random.Random(20261214)
    seeds = _seeds(rng)
    decoders = list(MESSAGE_TYPES.values())
    reasons: dict[str, int] = {}
    decoded = 0
    t0 = time.perf_counter()
    for _ in range(FUZZ_PAYLOADS):
        payload = _mutate(rng, rng.choice(seeds), seeds)
        for cls in decoders:
            try:
                msg = cls.decode(payload)
            except DecodeError as exc:
                reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
                continue
            decoded += 1
            _check_reencodes(cls, payload, msg)
    elapsed = time.perf_counter() - t0
    assert set(reasons) == set(cdr.DECODE_REASONS), reasons
    assert decoded > 1000
    print(f"fuzz: {FUZZ_PAYLOADS} payloads x {len(decoders)} decoders in {elapsed:.1f} s, "
          f"{decoded} decoded, reasons {reasons}")


def test_codec_benchmark_reports_every_type():
    out = codec_benchmark(0.05)
    assert set(out) == set(sample_messages())
    for figures in out.values():
        assert set(figures) == {"encode", "decode"} and all(0 < v < 10_000 for v in figures.values())
