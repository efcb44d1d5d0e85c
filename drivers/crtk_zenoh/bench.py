"""Timing of the CDR codec (``drivers.crtk_zenoh.cdr``) on dVRK-sized messages, for
``teleop-bridge bench zenoh``.

Measured on a 2-core lab VM shared with other jobs (load average 3.3-3.7; Python 3.11, numpy 2.4,
rosbags 0.11.9), ``sample_messages()``, ours against rosbags' ``Typestore.serialize_cdr`` and
``deserialize_cdr``, interleaved, median of 5 rounds of medians, us per message:

    type                       ours encode  decode   rosbags encode  decode
    sensor_msgs/JointState (7)        15.6    24.2             17.0    29.1
    geometry_msgs/PoseStamped          3.4     5.9              6.3     9.8
    geometry_msgs/TwistStamped         3.6     5.7              6.0     9.5
    geometry_msgs/WrenchStamped        3.7     5.9              6.1     9.3
    sensor_msgs/Joy                    4.5     6.6              6.7     9.1
    std_msgs/Bool                      0.9     1.4              1.9     1.9
    std_msgs/String                    1.5     2.0              2.7     3.1
    std_msgs/Empty                     0.7     1.2              1.8     1.9
    crtk_msgs/OperatingState           3.4     5.0              5.4     7.2
    crtk_msgs/StringStamped            2.6     4.3              5.0     7.0

Figures on this VM move by a factor of 2 with the other jobs' load; compare within one run. Much
of JointState's time goes to its seven name strings.
"""
from __future__ import annotations

import gc
import statistics
import time

import numpy as np

from .cdr import (
    Bool,
    Empty,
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
)

MTM_JOINTS = ("outer_yaw", "shoulder_pitch", "elbow_pitch", "wrist_platform", "wrist_pitch",
              "wrist_yaw", "wrist_roll")


def sample_messages() -> dict[str, object]:
    """One message of each type as a dVRK sends it, by ROS 2 type name (JointState: an MTM's 7
    joints with position, velocity and effort)."""
    header = Header(Time(1_765_700_000, 123_456_789), "MTMR_base")
    q = np.linspace(-0.5, 0.6, len(MTM_JOINTS))
    msgs = [
        JointState(header, list(MTM_JOINTS), q, 0.1 * q, 0.01 * q),
        PoseStamped(header, np.array([0.01, -0.02, -0.15]), np.array([0.0, 0.7071, 0.0, 0.7071])),
        TwistStamped(header, np.array([0.001, 0.0, -0.002]), np.array([0.0, 0.01, 0.0])),
        WrenchStamped(header, np.array([0.5, -1.0, 2.0]), np.zeros(3)),
        Joy(header, np.empty(0, np.float32), np.array([1], np.int32)),
        Bool(True),
        String("ENABLED"),
        Empty(),
        OperatingState(header, "ENABLED", True, False),
        StringStamped(header, "enable"),
    ]
    return {m.TYPENAME: m for m in msgs}


def _median_us(fn, arg, seconds: float, batch: int = 200) -> float:
    """Median over batches of the mean time of one call, in microseconds, for about ``seconds``."""
    per_call = []
    deadline = time.perf_counter() + seconds
    while True:
        t = time.perf_counter_ns()
        for _ in range(batch):
            fn(arg)
        per_call.append((time.perf_counter_ns() - t) / batch / 1000.0)
        if time.perf_counter() >= deadline and len(per_call) >= 3:
            return round(statistics.median(per_call), 2)


def codec_benchmark(seconds: float = 2.0) -> dict[str, dict[str, float]]:
    """``{type name: {"encode": us, "decode": us}}``: median microseconds per message for each of
    ``sample_messages()``, ``seconds`` in all (split evenly), with the garbage collector off."""
    msgs = sample_messages()
    share = seconds / (2 * len(msgs))
    out = {}
    gc.collect()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for name, msg in msgs.items():
            payload = msg.encode()
            out[name] = {
                "encode": _median_us(type(msg).encode, msg, share),
                "decode": _median_us(type(msg).decode, payload, share),
            }
    finally:
        if was_enabled:
            gc.enable()
    return out


def publish_benchmark(cycles: int = 2000, streams: int = 4, size: int = 200) -> dict:
    """The cost, in the calling thread, of one cycle's puts (``streams`` publishers of ``size``
    bytes at REAL_TIME priority, congestion control DROP, one cycle a millisecond) and the one-way
    latency to a subscriber in another session of this process, on loopback, express against
    batched. Two sessions, multicast scouting off, explicit ``tcp/127.0.0.1`` endpoints."""
    import json
    import socket
    import struct

    import zenoh

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    def config(key: str, endpoint: str):
        c = zenoh.Config()
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5(key, json.dumps([endpoint]))
        return c

    endpoint = f"tcp/127.0.0.1:{port}"
    rx = zenoh.open(config("listen/endpoints", endpoint))
    tx = zenoh.open(config("connect/endpoints", endpoint))
    arrivals: list[float] = []

    def on_sample(sample) -> None:   # the subscriber side only: not the bridge's pattern
        t = time.perf_counter_ns()
        arrivals.append((t - struct.unpack_from("<q", bytes(sample.payload))[0]) / 1e3)

    out = {}
    try:
        sub = rx.declare_subscriber("bench/put/**", on_sample)
        time.sleep(0.3)
        for express in (False, True):
            pubs = [tx.declare_publisher(f"bench/put/{int(express)}/{i}", express=express,
                                         priority=zenoh.Priority.REAL_TIME,
                                         congestion_control=zenoh.CongestionControl.DROP)
                    for i in range(streams)]
            arrivals.clear()
            cost = []
            pad = bytes(max(0, size - 8))
            for _ in range(cycles):
                t0 = time.perf_counter_ns()
                for p in pubs:
                    p.put(struct.pack("<q", time.perf_counter_ns()) + pad)
                cost.append((time.perf_counter_ns() - t0) / 1e3)
                time.sleep(0.001)
            time.sleep(0.2)
            for p in pubs:
                p.undeclare()
            lat = sorted(arrivals)
            out["express" if express else "batched"] = {
                "cycle_puts_us": {"median": round(statistics.median(cost), 1),
                                  "p99": round(float(np.percentile(cost, 99)), 1)},
                "latency_us": ({"median": round(statistics.median(lat), 1),
                                "p99": round(float(np.percentile(lat, 99)), 1)} if lat else None),
                "received": len(lat), "sent": cycles * streams}
        sub.undeclare()
    finally:
        tx.close()
        rx.close()
    return {"streams": streams, "bytes": size, "cycles": cycles, **out}
