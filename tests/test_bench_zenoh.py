"""The end-to-end figures of `bench zenoh` from a fake dVRK's probe (hand-computed numbers)."""

import pytest

import bridge.bench_zenoh as BZ


def _stats(put_s):
    return {"probe": {
        "measured_cp": {"MTML": {"stamp_s": [1.0, 1.001, 1.002], "put_s": put_s}},
        "servo_jp": {"PSM1": {"arrival_s": [1.0020, 1.0040], "source_s": [1.0, 1.002],
                              "delivered": {"arrival_s": [1.0015, 1.0030], "source_s": [1.0, 1.002]}}}}}


def test_end_to_end_splits_each_named_sample_into_the_fakes_delay_and_the_rest():
    out = BZ._end_to_end(_stats([1.0001, 1.0013, 1.0023]))
    assert out["samples"] == 2 and out["lost"] == 1           # 1.001 named by no setpoint
    assert out["end_to_end_us"]["median"] == pytest.approx(1250.0, abs=0.2)
    assert out["end_to_end_us"]["max"] == pytest.approx(1500.0, abs=0.2)
    assert out["end_to_end_polled_us"]["max"] == pytest.approx(2000.0, abs=0.2)
    # the fake's delays are those of the two named samples (100 and 300 us), not of 1.001's
    assert out["fake_stamp_to_put_us"]["median"] == pytest.approx(200.0, abs=0.2)
    assert out["fake_stamp_to_put_us"]["max"] == pytest.approx(300.0, abs=0.2)
    # 1500 - 100 and 1000 - 300
    assert out["put_to_arrival_us"]["median"] == pytest.approx(1050.0, abs=0.2)
    assert out["put_to_arrival_us"]["max"] == pytest.approx(1400.0, abs=0.2)


def test_no_split_without_the_fakes_put_times():
    out = BZ._end_to_end(_stats([]))
    assert out["samples"] == 2 and "fake_stamp_to_put_us" not in out and "put_to_arrival_us" not in out
