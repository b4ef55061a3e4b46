"""FlowWatch (the recorder's per-topic flow check): analytic timings, no ROS."""
import pytest

from validation.flow_watch import FlowWatch


def feed(w, topic, t0, t1, period):
    t = t0
    while t < t1 - 1e-12:
        w.seen(topic, t)
        t += period
    return t - period   # the last arrival


def test_a_stopped_stream_is_stalled_after_its_periods_and_back_at_its_next_message():
    w = FlowWatch(stall_periods=25, min_stall_s=0.1)
    last = feed(w, "/joint_angles", 0.0, 2.0, 0.01)
    w.check(last)
    assert w.topics["/joint_angles"].period_s == pytest.approx(0.01)
    assert w.check(last + 0.249) == []                 # 25 periods = 0.25 s not yet exceeded
    stalled = w.check(last + 0.26)
    assert [s[0] for s in stalled] == ["/joint_angles"] and stalled[0][1] == pytest.approx(0.26)
    assert w.check(last + 1.0) == []                   # reported once, still stalled
    assert w.describe(last + 0.74) == "stopped: /joint_angles (was 100 Hz)"
    assert w.stalled(last + 0.74)[0][1] == pytest.approx(0.74)
    assert w.flowing() == 0 and w.stalls == 1
    assert w.seen("/joint_angles", last + 3.0) is True    # back
    assert w.describe(last + 3.0) == "" and w.flowing() == 1 and w.returns == 1
    # the silence is no rate sample: after a window of flow the period is the stream's again
    last = feed(w, "/joint_angles", last + 3.01, last + 4.5, 0.01)
    w.check(last)
    assert w.topics["/joint_angles"].period_s == pytest.approx(0.01, rel=0.02)


def test_bursty_arrivals_do_not_bias_the_period():
    """Messages read in bursts of 10 every 0.1 s (a busy executor): still 100 Hz."""
    w = FlowWatch()
    for k in range(300):
        w.seen("/thigh_r/imu/data_raw", (k // 10) * 0.1 + (k % 10) * 1e-5)
        if k % 10 == 9:
            w.check((k // 10) * 0.1 + 1e-4)
    assert 1.0 / w.topics["/thigh_r/imu/data_raw"].period_s == pytest.approx(100.0, rel=0.05)


def test_slow_streams_use_their_own_period_and_fast_ones_the_floor():
    w = FlowWatch(stall_periods=10, min_stall_s=0.5)
    last_fast = feed(w, "/fast", 0.0, 1.2, 0.005)      # 200 Hz: 10 periods = 0.05 s < floor 0.5 s
    w.check(last_fast)
    assert w.check(last_fast + 0.45) == []
    assert [s[0] for s in w.check(last_fast + 0.55)] == ["/fast"]
    w = FlowWatch(stall_periods=10, min_stall_s=0.5)
    last_slow = feed(w, "/slow", 0.0, 30.0, 1.0)       # 1 Hz: 10 s
    w.check(last_slow)
    assert w.check(last_slow + 9.5) == []
    assert [s[0] for s in w.check(last_slow + 10.5)] == ["/slow"]


def test_latched_or_few_messages_never_count_as_flowing():
    w = FlowWatch(min_messages=20)
    w.seen("/pelvis/calibration", 1.0)
    last = feed(w, "/calibration/status", 0.0, 0.19, 0.01)   # 19 messages
    w.check(last)
    assert w.check(100.0) == [] and w.flowing() == 0


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        FlowWatch(stall_periods=0)
    with pytest.raises(ValueError):
        FlowWatch(min_messages=1)
