"""JointAngleNode over real DDS: pairing, stamps, NaN input, missing sensor, controller QoS."""
import gc
import math
import re
import time

import numpy as np
import pytest

from rclpy.parameter import Parameter
from std_msgs.msg import Header

from marcha_common.contract import RIGHT_LEG_SEGMENTS, angles_to_joint_rotation, joint_names
from marcha_common.qos import CONTROLLER_QOS, MISSED_SAMPLE_QOS
from marcha_common.parameters import ParameterError
from marcha_common.messages import ns_to_stamp, stamp_to_ns
from marcha_common.rotations import Rotation
from joint_angles.joint_angle_node import JointAngleNode

PERIOD_NS = 10_000_000  # 100 Hz
T0_NS = 1_700_000_000_000_000_000


def posture(k):
    """Right-leg segment orientations for instant k (zero hip rotation: no heading correction acts)."""
    hip = [0.3 * math.sin(0.05 * k), 0.0, 0.0]
    knee = [0.6 + 0.3 * math.sin(0.07 * k), 0.0, 0.0]
    ankle = [0.1 * math.cos(0.05 * k), 0.0, 0.0]
    pelvis = Rotation.from_euler("z", 0.4)
    thigh = pelvis * angles_to_joint_rotation("hip", "r", np.array(hip))
    shank = thigh * angles_to_joint_rotation("knee", "r", np.array(knee))
    foot = shank * angles_to_joint_rotation("ankle", "r", np.array(ankle))
    expect = {"hip_flexion_r": hip[0], "hip_adduction_r": 0.0, "hip_rotation_r": 0.0,
              "knee_flexion_r": knee[0], "ankle_dorsiflexion_r": ankle[0]}
    return {"pelvis": pelvis, "thigh_r": thigh, "shank_r": shank, "foot_r": foot}, expect


def make_node(harness, **params):
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return harness.add_node(JointAngleNode(context=harness.context, parameter_overrides=overrides))


def start_right_leg(harness, **params):
    """The node with ``params``, test publishers for the right leg, recording, spinning, matched."""
    make_node(harness, **params)
    harness.imu_publishers(RIGHT_LEG_SEGMENTS)
    harness.record()
    harness.start()
    harness.wait_matched()


def test_one_joint_state_per_instant_with_copied_stamps_despite_skew_and_order(harness):
    start_right_leg(harness, deadline_s=0.5)  # a long deadline: this test is about pairing, not timing
    rng = np.random.default_rng(7)
    n = 40
    sent = []
    for k in range(n):
        ori, expect = posture(k)
        t_ns = T0_NS + k * PERIOD_NS
        order = list(RIGHT_LEG_SEGMENTS)
        rng.shuffle(order)  # arrival order must not matter
        for seg in order:
            skew = 0 if seg == "pelvis" else int(rng.integers(-1_000_000, 1_000_000))  # any two within 2 ms
            # The shank's fusion reports its attitude covariance (rad², world axes).
            cov = [0.05 ** 2, 0, 0, 0, 0.04 ** 2, 0, 0, 0, 0.1] if seg == "shank_r" else None
            harness.publish(seg, t_ns + skew, ori[seg], frame_id="world", orientation_cov=cov)
        sent.append((t_ns, expect))
        time.sleep(0.002)
    assert harness.wait_for(lambda: len(harness.joint_states) >= n, timeout=10.0)
    time.sleep(0.1)
    got = harness.received()
    assert len(got) == n, "exactly one JointState per instant"
    for (t_ns, expect), (_, msg) in zip(sent, got):
        assert stamp_to_ns(msg.header.stamp) == t_ns  # the pelvis sample's stamp, copied
        assert msg.header.frame_id == "world"
        assert tuple(msg.name) == joint_names("r")
        assert len(msg.velocity) == len(msg.name) and len(msg.effort) == 0
        sigmas = harness.sigma_of(msg)
        for name, pos, sigma in zip(msg.name, msg.position, sigmas):
            assert pos == pytest.approx(expect[name], abs=1e-9), name
            assert 0.0 < sigma < math.radians(15.0)
        sigma = dict(zip(msg.name, sigmas))
        # Thigh: covariance unknown (all zeros) -> orientation_sigma_deg (1 deg); shank: 0.05 rad.
        assert sigma["knee_flexion_r"] == pytest.approx(math.hypot(math.radians(1.0), 0.05), rel=1e-9)
        assert sigma["hip_flexion_r"] == pytest.approx(math.sqrt(2.0) * math.radians(1.0), rel=1e-9)


def test_nan_orientation_invalidates_its_joints_and_is_diagnosed(harness):
    start_right_leg(harness, deadline_s=0.5, diagnostics_period_s=30.0)
    for k in range(10):
        ori, _ = posture(k)
        for seg in RIGHT_LEG_SEGMENTS:
            if seg == "shank_r" and 3 <= k < 7:
                harness.publish(seg, T0_NS + k * PERIOD_NS, xyzw=(math.nan, 0.0, 0.0, 1.0))
            else:
                harness.publish(seg, T0_NS + k * PERIOD_NS, ori[seg])
    assert harness.wait_for(lambda: len(harness.joint_states) >= 10)
    got = [m for _, m in harness.received()]
    names = list(got[0].name)
    knee, ankle, hip = names.index("knee_flexion_r"), names.index("ankle_dorsiflexion_r"), names.index("hip_flexion_r")
    for k, msg in enumerate(got):
        bad = 3 <= k < 7
        assert math.isnan(msg.position[knee]) == bad and math.isnan(msg.position[ankle]) == bad
        assert math.isnan(harness.sigma_of(msg)[knee]) == bad
        assert math.isnan(msg.velocity[knee]) == bad
        assert math.isfinite(msg.position[hip])
    # The state change was published at once (the periodic summary is 30 s away).
    assert harness.wait_for(lambda: any("knee_flexion_r" in st.name and "shank_r orientation NaN" in st.message
                                        for _, arr in harness.diagnostics for st in arr.status), timeout=2.0)
    assert harness.wait_for(lambda: any("knee_flexion_r" in st.name and st.message == "valid"
                                        and st.level == b"\x00" for _, arr in harness.diagnostics[-1:]
                                        for st in arr.status), timeout=2.0)


def test_a_tolerance_not_below_half_the_sample_period_is_an_error(harness):
    # 6 ms tolerance at 100 Hz: two consecutive samples of a segment could share an instant.
    start_right_leg(harness, deadline_s=0.5, sync_tolerance_s=0.006, diagnostics_period_s=0.2)
    for k in range(10):
        ori, _ = posture(k)
        for seg in RIGHT_LEG_SEGMENTS:
            harness.publish(seg, T0_NS + k * PERIOD_NS, ori[seg])
    assert harness.wait_for(lambda: any(
        st.name.endswith(": inputs") and st.level == b"\x02" and "instants merge" in st.message
        and "10.00 ms sample period" in st.message
        for _, arr in harness.diagnostics for st in arr.status), timeout=3.0)


def _inputs_values(harness):
    """Key values of the latest ``inputs`` status (read inside wait_for: no harness lock)."""
    got = [st for _, arr in harness.diagnostics for st in arr.status if st.name.endswith(": inputs")]
    return {kv.key: kv.value for kv in got[-1].values} if got else {}


def _joint_statuses(harness):
    """Latest (level, message) per joint. Called inside wait_for, which holds the harness
    lock: reads the list directly (diag_statuses() would take the lock again)."""
    return {st.name.split(": ", 1)[1]: (st.level, st.message) for _, arr in harness.diagnostics
            for st in arr.status if st.name.startswith("joint_angle_node: ") and not st.name.endswith(": inputs")}


def _send_right_leg(harness, k0, k1):
    """Right-leg samples of instants ``k0..k1-1`` (``posture``), 10 ms apart."""
    for k in range(k0, k1):
        ori, _ = posture(k)
        for seg in RIGHT_LEG_SEGMENTS:
            harness.publish(seg, T0_NS + k * PERIOD_NS, ori[seg])
        time.sleep(0.01)


def _stream_200_hz(harness, k0, k1, foot_lag_ticks=0):
    """Right-leg samples ``k0..k1-1`` at 200 Hz in real time, in 2.5 ms ticks; each foot
    sample ``foot_lag_ticks`` ticks after the other segments' samples of its instant."""
    others = [s for s in RIGHT_LEG_SEGMENTS if s != "foot_r"]
    start = time.monotonic()
    for tick in range(2 * (k1 - k0) + foot_lag_ticks):
        delay = start + tick * 0.0025 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if tick % 2 == 0 and tick < 2 * (k1 - k0):
            k = k0 + tick // 2
            ori, _ = posture(k)
            for seg in others:
                harness.publish(seg, T0_NS + k * 5_000_000, ori[seg])
        if tick >= foot_lag_ticks and (tick - foot_lag_ticks) % 2 == 0:
            k = k0 + (tick - foot_lag_ticks) // 2
            ori, _ = posture(k)
            harness.publish("foot_r", T0_NS + k * 5_000_000, ori["foot_r"])


def test_the_deadline_in_use_at_200_hz(harness):
    # Automatic by default: 1.2 periods of 200 Hz stamps (6 ms), unless the samples of an
    # instant arrived further apart (1.5 x their spread, which the status reports).
    start_right_leg(harness, diagnostics_period_s=0.2)
    _stream_200_hz(harness, 0, 120)
    time.sleep(0.6)   # past a timing update (every 0.5 s)

    def automatic():
        v = _inputs_values(harness)
        if "deadline_ms" not in v:
            return False
        want = min(20.0, max(6.0, 1.5 * float(v["arrival_spread_max_ms"])))
        return abs(float(v["deadline_ms"]) - want) < 0.02
    assert harness.wait_for(automatic, timeout=3.0), _inputs_values(harness)


def test_a_fixed_deadline_stays_whatever_the_rate(harness):
    start_right_leg(harness, diagnostics_period_s=0.2, deadline_s=0.012)
    _stream_200_hz(harness, 0, 120)
    time.sleep(0.6)
    assert harness.wait_for(lambda: _inputs_values(harness).get("deadline_ms") == "12.0", timeout=3.0), \
        _inputs_values(harness)


# Real time on a shared host: a CPU stall of the publishing thread (a tenant, the rest of
# the suite) can break one run; a broken bridge fails every run.
@pytest.mark.flaky(reruns=2)
def test_the_automatic_deadline_covers_how_far_apart_an_instants_samples_arrive(harness):
    # 200 Hz: 1.2 periods are 6 ms. The foot's samples arrive 7.5 ms after the others of
    # their instant (a slow process in its path): a 6 ms deadline would publish instants
    # without the foot. The automatic one rises to 1.5 x that spread (11.25 ms) and falls
    # back once the spread is 5 s old.
    start_right_leg(harness, diagnostics_period_s=0.2)
    n = 400
    _stream_200_hz(harness, 0, n, foot_lag_ticks=3)
    assert harness.wait_for(lambda: len(harness.joint_states) >= n, timeout=5.0), len(harness.joint_states)
    got = harness.received()
    ankle = list(got[0][1].name).index("ankle_dorsiflexion_r")
    nan_share = sum(math.isnan(m.position[ankle]) for _, m in got) / len(got)
    # A stall of this test's publishing thread can still split an instant.
    assert nan_share < 0.02, f"{100 * nan_share:.1f} % of instants without the foot"
    values = _inputs_values(harness)
    assert float(values["arrival_spread_max_ms"]) >= 7.0, values
    lagging_deadline_ms = float(values["deadline_ms"])
    assert lagging_deadline_ms >= 10.5, values
    _stream_200_hz(harness, n, n + 1100)   # 5.5 s, the foot on time
    assert harness.wait_for(lambda: float(_inputs_values(harness).get("deadline_ms", "99")) < lagging_deadline_ms - 1.0,
                            timeout=3.0), _inputs_values(harness)


def test_every_segment_silent_is_an_error_on_every_joint_then_clears(harness):
    # No instant opens when every sensor stops at once (the SYNC master or the bus gone):
    # the all-silent watch says so on /diagnostics, and the joints recover when data return.
    start_right_leg(harness, deadline_s=0.03, diagnostics_period_s=30.0)

    _send_right_leg(harness, 0, 30)
    assert harness.wait_for(lambda: len(harness.joint_states) >= 30, timeout=5.0)
    t_stop = time.monotonic()
    assert harness.wait_for(lambda: _joint_statuses(harness) and all(
        level == b"\x02" and "all silent" in msg for level, msg in _joint_statuses(harness).values()), timeout=3.0), \
        _joint_statuses(harness)
    t_report = next(t for t, st in harness.diag_statuses() if "all silent" in st.message)
    # One period (10 ms) + the 30 ms deadline after the last instant; generous for a loaded machine.
    assert t_report - t_stop < 0.5
    time.sleep(0.2)
    assert len(harness.received()) == 30, "no instant is invented while nothing arrives"
    statuses = _joint_statuses(harness)
    assert "after stamp 1700000000.290 s" in statuses["knee_flexion_r"][1]
    _send_right_leg(harness, 30, 40)
    assert harness.wait_for(lambda: all(level == b"\x00" for level, _ in _joint_statuses(harness).values()),
                            timeout=3.0), \
        _joint_statuses(harness)
    # The first instant back waits for every segment (all were absent): not one alone.
    assert all(math.isfinite(p) for _, m in harness.received()[30:] for p in m.position)


def test_a_bridges_missed_sample_report_ends_the_wait_for_that_segment_at_once(harness):
    # The foot's bridge reports the sample of instant 20 missed (no frame in its SYNC
    # window): instants 20-59 go out without the foot at once, not after the 0.5 s
    # deadline (or the foot's return 0.4 s later); instant 19, whose foot sample arrives after
    # the report, still waits for it.
    start_right_leg(harness, deadline_s=0.5, diagnostics_period_s=30.0)
    missed_pub = harness.node.create_publisher(Header, "foot_r/imu/missed", MISSED_SAMPLE_QOS)
    deadline = time.monotonic() + 10.0
    while missed_pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    sent_at = {}
    for k in range(70):
        ori, _ = posture(k)
        t_ns = T0_NS + k * PERIOD_NS
        sent_at[k] = time.monotonic()
        for seg in RIGHT_LEG_SEGMENTS:
            if seg == "foot_r" and 20 <= k < 60:
                continue
            if seg == "foot_r" and k == 19:
                report = Header(frame_id="foot_r")
                ns_to_stamp(t_ns + PERIOD_NS, report.stamp)
                missed_pub.publish(report)
                time.sleep(0.02)           # the report arrives before this instant's foot sample
            harness.publish(seg, t_ns, ori[seg])
        time.sleep(0.01)
    assert harness.wait_for(lambda: len(harness.joint_states) >= 70, timeout=5.0)
    got = harness.received()
    assert [stamp_to_ns(m.header.stamp) for _, m in got] == [T0_NS + k * PERIOD_NS for k in range(70)]
    names = list(got[0][1].name)
    ankle, knee = names.index("ankle_dorsiflexion_r"), names.index("knee_flexion_r")
    for k, (t_rx, msg) in enumerate(got):
        if k != 60:   # the first sample back may come after its instant went out without it
            assert math.isnan(msg.position[ankle]) == (20 <= k < 60), k
        assert math.isfinite(msg.position[knee]), k
        if 20 <= k < 60:
            # Half the 0.5 s deadline is a wide margin on a loaded host; waiting for the
            # deadline would take longer than it.
            assert t_rx - sent_at[k] < 0.25, f"instant {k} waited {t_rx - sent_at[k]:.3f} s"
    # The ERROR came with the report, before instant 19 went out (it still waited for the
    # foot), and did not flap back to valid for it: ERROR once, then valid once back.
    ankle_diag = [(t, st.level, st.message) for t, st in harness.diag_statuses() if "ankle_dorsiflexion_r" in st.name]
    changes = [d for i, d in enumerate(ankle_diag) if i == 0 or d[1:] != ankle_diag[i - 1][1:]]
    assert [lvl for _, lvl, _ in changes] == [b"\x00", b"\x02", b"\x00"], changes
    assert "SYNC window" in changes[1][2]
    assert changes[1][0] < got[19][0], "the report's ERROR was not said before instant 19 went out"
    assert harness.wait_for(lambda: any("ankle_dorsiflexion_r" in st.name and st.message == "valid"
                                        for _, arr in harness.diagnostics[-1:] for st in arr.status), timeout=2.0)
    values = _inputs_values(harness)
    assert values["foot_r.missed_reported"] == "1" and values["foot_r.deadline_missed"] == "0"




def test_a_bridges_no_sync_report_is_every_joints_warning_at_once_and_a_late_sync_still_counts(harness):
    # The bridges report the SYNC of instant 20 overdue (frame_id no_sync): every joint's
    # WARN at once, while instant 20 has not come; its samples then come (the SYNC was
    # late): published valid, nothing dropped, every joint valid again. A report while
    # nothing streams (before instant 0) is ignored; with every board stopped the
    # all-silent status keeps the reason.
    start_right_leg(harness, deadline_s=0.5, diagnostics_period_s=30.0)
    pubs = [harness.node.create_publisher(Header, f"{seg}/imu/missed", MISSED_SAMPLE_QOS)
            for seg in ("pelvis", "thigh_r")]
    deadline = time.monotonic() + 10.0
    while any(p.get_subscription_count() < 1 for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.02)

    def no_sync(k):
        for pub in pubs:          # every bridge reports it
            report = Header(frame_id="no_sync")
            ns_to_stamp(T0_NS + k * PERIOD_NS, report.stamp)
            pub.publish(report)

    no_sync(0)                    # nothing streams yet: not a fault of the graph's
    time.sleep(0.1)
    _send_right_leg(harness, 0, 20)
    assert harness.wait_for(lambda: len(harness.joint_states) >= 20, timeout=5.0)
    no_sync(20)
    assert harness.wait_for(lambda: all(lvl == b"\x01" and "no SYNC on the bus from stamp 1700000000.200 s" in m
                                        for lvl, m in _joint_statuses(harness).values()), timeout=2.0), \
        _joint_statuses(harness)
    assert len(harness.joint_states) == 20, "the report published no instant"
    time.sleep(0.05)              # the late SYNC
    _send_right_leg(harness, 20, 40)
    assert harness.wait_for(lambda: len(harness.joint_states) >= 40, timeout=5.0)
    got = harness.received()
    assert [stamp_to_ns(m.header.stamp) for _, m in got] == [T0_NS + k * PERIOD_NS for k in range(40)]
    assert all(math.isfinite(p) for _, m in got for p in m.position)
    assert harness.wait_for(lambda: all(m == "valid" for _, m in _joint_statuses(harness).values()), timeout=2.0), \
        _joint_statuses(harness)
    # Counted once: the report before streaming and the second bridge's are ignored
    # (the recovery's update carries the inputs).
    assert harness.wait_for(lambda: _inputs_values(harness).get("no_sync_reported") == "1", timeout=3.0), \
        _inputs_values(harness)
    before_20 = [st.message for t, st in harness.diag_statuses() if t < got[20][0] and "knee_flexion_r" in st.name]
    assert any("no SYNC" in m for m in before_20), "the WARN was not said before instant 20 went out"
    no_sync(40)                   # and this time no board samples: ERROR at the all-silent watch
    assert harness.wait_for(lambda: all(lvl == b"\x02" and "all silent" in m
                                        and "no SYNC on the bus from stamp 1700000000.400 s" in m
                                        for lvl, m in _joint_statuses(harness).values()), timeout=3.0), \
        _joint_statuses(harness)


def test_bad_parameters_refuse_to_start(harness):
    with pytest.raises(ParameterError, match="segments"):
        JointAngleNode(context=harness.context, parameter_overrides=[Parameter("segments", value=["pelvis", "hand"])])
    with pytest.raises(ParameterError, match="deadline_s"):
        JointAngleNode(context=harness.context, parameter_overrides=[Parameter("deadline_s", value=-1.0)])


def test_missing_sensor_across_processes_goes_nan_promptly_and_recovers(harness):
    """The node in its own process; the foot's board stops for 0.6 s, then streams again."""
    node_proc = harness.spawn(["-m", "joint_angles.joint_angle_node", "--ros-args",
                               "-p", "deadline_s:=0.03", "-p", "diagnostics_period_s:=30.0"])
    harness.imu_publishers(RIGHT_LEG_SEGMENTS)
    harness.record()
    harness.start()
    harness.wait_matched(timeout=20.0)
    n, stop_k, resume_k = 160, 50, 110
    sent_wall = {}
    # This process stands in for the boards: a garbage-collector pass (40+ ms after the
    # tests before) would pause every segment at once, which is not this test's fault.
    gc.collect()
    gc.disable()
    try:
        start = time.monotonic()
        for k in range(n):
            ori, _ = posture(k)
            t_ns = T0_NS + k * PERIOD_NS
            # Real-time pacing at 100 Hz.
            delay = start + k * 0.01 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sent_wall[t_ns] = time.monotonic()
            for seg in RIGHT_LEG_SEGMENTS:
                if seg == "foot_r" and stop_k <= k < resume_k:
                    continue
                harness.publish(seg, t_ns, ori[seg])
    finally:
        gc.enable()
    assert harness.wait_for(lambda: len(harness.joint_states) >= n, timeout=10.0), \
        f"received {len(harness.joint_states)} of {n}; node stderr: {node_proc.stderr}"
    got = harness.received()
    assert len(got) == n
    names = list(got[0][1].name)
    ankle = names.index("ankle_dorsiflexion_r")
    for k, (_t_recv, msg) in enumerate(got):
        t_ns = stamp_to_ns(msg.header.stamp)
        assert t_ns == T0_NS + k * PERIOD_NS
        foot_missing = stop_k <= k < resume_k
        # Never a stale ankle value while the foot is silent; back as soon as it returns
        # (its first sample may miss an instant that no longer waited for it).
        if k != resume_k:
            assert math.isnan(msg.position[ankle]) == foot_missing, k
        assert all(math.isfinite(p) for j, p in enumerate(msg.position) if j != ankle), (k, list(msg.position))
    # The first instant without the foot: published after the deadline, not later.
    t_first_nan = got[stop_k][0] - sent_wall[T0_NS + stop_k * PERIOD_NS]
    # 30 ms deadline (long enough that a loaded 2-core test machine does not miss real
    # samples) + the 0.3 ms grace; plus scheduling slack.
    assert t_first_nan < 0.100, f"NaN took {t_first_nan * 1e3:.1f} ms"
    # While it is absent the others are not held back by a deadline per instant: the foot
    # missed one deadline, not one per instant (a count, robust to the machine's load).
    inputs = [st for _, st in harness.diag_statuses() if st.name.endswith(": inputs")]
    missed = {kv.key: kv.value for kv in inputs[-1].values}
    assert missed["foot_r.deadline_missed"] == "1"
    assert missed["pelvis.deadline_missed"] == "0"
    # Diagnostics name the joint and the segment promptly (the periodic summary is 30 s away).
    statuses = harness.diag_statuses()
    bad = [t for t, st in statuses if "ankle_dorsiflexion_r" in st.name and "foot_r" in st.message
           and st.level == b"\x02"]
    assert bad, "no diagnostic named the invalid ankle"
    assert bad[0] - sent_wall[T0_NS + stop_k * PERIOD_NS] < 0.1
    assert any(st.message == "valid" and t > bad[0] for t, st in statuses if "ankle_dorsiflexion_r" in st.name)
    # The knee never changed state, so diagnostics stay quiet about it beyond "valid".
    assert all(st.message == "valid" for t, st in statuses if "knee_flexion_r" in st.name and t > bad[0])


def test_example_controller_receives_angles_in_its_own_process(harness):
    make_node(harness, deadline_s=0.5)
    harness.imu_publishers(RIGHT_LEG_SEGMENTS)
    harness.start()
    # Stamps of 2023 here: no age check (--max-age 0); the hold on stale stamps is tested below.
    ctrl = harness.spawn(["-m", "joint_angles.example_controller", "--count", "15", "--timeout", "30",
                          "--max-age", "0"])
    harness.wait_matched(timeout=20.0, joint_state_publishers=1)
    deadline = time.monotonic() + 25.0
    while time.monotonic() < deadline and harness.node.count_subscribers("joint_angles") < 1:
        time.sleep(0.05)
    time.sleep(0.3)
    expect_by_stamp = {}
    k = 0
    while ctrl.poll() is None and time.monotonic() < deadline:
        ori, expect = posture(k)
        t_ns = T0_NS + k * PERIOD_NS
        expect_by_stamp[t_ns] = expect["knee_flexion_r"]
        for seg in RIGHT_LEG_SEGMENTS:
            harness.publish(seg, t_ns, ori[seg])
        k += 1
        time.sleep(0.01)
    out, err = ctrl.communicate(timeout=10.0)
    assert ctrl.returncode == 0, err
    lines = [ln for ln in out.splitlines() if re.match(r"^\d+ (track|hold)", ln)]
    assert len(lines) == 15
    for ln in lines:
        stamp, action, joint, angle, velocity, sigma = ln.split()
        assert action == "track" and joint == "knee_flexion_r"
        assert float(angle) == pytest.approx(expect_by_stamp[int(stamp)], abs=1e-6)
        assert float(velocity) == pytest.approx(0.0, abs=1e-9)   # the test's gyros read zero
    # the latest joint_angles/uncertainty at each decision (none before the first came)
    sigmas = [float(ln.split()[5]) for ln in lines]
    assert all(0.0 < s < 0.1 for s in sigmas[2:])
    assert CONTROLLER_QOS.depth == 1  # the QoS the example uses is the documented controller profile


def test_a_board_with_a_wild_stamp_is_rejected_without_stalling_the_others(harness):
    make_node(harness, deadline_s=0.05)
    harness.imu_publishers(RIGHT_LEG_SEGMENTS)
    harness.record()
    harness.start()
    harness.wait_matched()
    n, bad = 30, range(10, 15)
    for k in range(n):
        ori, _ = posture(k)
        t_ns = T0_NS + k * PERIOD_NS
        for seg in RIGHT_LEG_SEGMENTS:
            wild = seg == "shank_r" and k in bad
            harness.publish(seg, t_ns + (100 * 10**9 if wild else 0), ori[seg])
        time.sleep(0.01)
    assert harness.wait_for(lambda: len(harness.joint_states) >= n, timeout=10.0)
    time.sleep(0.2)
    got = [m for _, m in harness.received()]
    assert [stamp_to_ns(m.header.stamp) for m in got] == [T0_NS + k * PERIOD_NS for k in range(n)]
    knee = list(got[0].name).index("knee_flexion_r")
    hip = list(got[0].name).index("hip_flexion_r")
    for k, msg in enumerate(got):
        assert math.isfinite(msg.position[hip])
        if k in bad:
            assert math.isnan(msg.position[knee])
        elif k > bad[-1] + 1:
            assert math.isfinite(msg.position[knee]), k


def test_live_output_equals_offline_reprocessing_sample_for_sample(harness):
    """With heading correction acting (drifting headings, hip rotation), node = compute_batch."""
    from joint_angles.core import JointAngleEstimator
    make_node(harness, deadline_s=0.5)
    harness.imu_publishers(RIGHT_LEG_SEGMENTS)
    harness.record(diagnostics=False)
    harness.start()
    harness.wait_matched()
    n = 120
    t = np.arange(n) * 0.01
    w = 2 * np.pi / 1.1
    pelvis = Rotation.from_euler("z", (0.2 + 0.01 * t)[:, None])                    # drifting heading
    hip = np.stack([0.4 * np.sin(w * t), 0.05 * np.cos(w * t), 0.1 + 0.05 * np.sin(w * t)], -1)
    thigh = Rotation.from_euler("z", (-0.02 * t)[:, None]) * pelvis * angles_to_joint_rotation("hip", "r", hip)
    shank = thigh * angles_to_joint_rotation("knee", "r", np.stack([0.6 + 0.5 * np.sin(w * t), 0 * t, 0 * t], -1))
    foot = shank * angles_to_joint_rotation("ankle", "r", np.stack([0.1 * np.sin(w * t), 0 * t, 0 * t], -1))
    ori = {"pelvis": pelvis, "thigh_r": thigh, "shank_r": shank, "foot_r": foot}
    for k in range(n):
        for seg in RIGHT_LEG_SEGMENTS:
            harness.publish(seg, T0_NS + k * PERIOD_NS, ori[seg][k])
        time.sleep(0.002)
    assert harness.wait_for(lambda: len(harness.joint_states) >= n, timeout=10.0)
    live = np.array([m.position for _, m in harness.received()])
    stamps = (T0_NS + np.arange(n) * PERIOD_NS) * 1e-9
    offline = JointAngleEstimator(RIGHT_LEG_SEGMENTS).compute_batch(stamps, ori).angles
    assert live.shape == offline.shape
    np.testing.assert_allclose(live, offline, atol=1e-9, rtol=0)
    # ... and the correction did act (the hip rotation differs from the uncorrected one).
    from marcha_common.contract import joint_angles_from_orientations
    raw = joint_angles_from_orientations(ori)["hip_rotation_r"]
    assert np.max(np.abs(live[:, 2] - raw)) > 1e-4


def test_latency_trace_records_each_published_instant_when_asked(harness, tmp_path, monkeypatch):
    # benchmarks/graph_latency.py reads these trace points (marcha_common.latency_trace).
    from marcha_common import latency_trace
    monkeypatch.setenv(latency_trace.ENV, str(tmp_path))
    node = make_node(harness, deadline_s=0.5)
    harness.imu_publishers(RIGHT_LEG_SEGMENTS)
    harness.record()
    harness.start()
    harness.wait_matched()
    n = 10
    sent_wall = []
    for k in range(n):
        ori, _ = posture(k)
        sent_wall.append(time.time())
        for seg in RIGHT_LEG_SEGMENTS:
            harness.publish(seg, T0_NS + k * PERIOD_NS, ori[seg], frame_id="world")
        time.sleep(0.005)
    assert harness.wait_for(lambda: len(harness.joint_states) >= n, timeout=10.0)
    received_wall = time.time()
    harness.executor.remove_node(node)
    node.destroy_node()                         # writes the trace
    (stamps, wall, name), = latency_trace.load(str(tmp_path))["joint_angles_out"]
    assert name.startswith("joint_angles_out-joint_angle_node-")
    assert stamps.tolist() == [T0_NS + k * PERIOD_NS for k in range(n)]
    assert np.all(wall >= np.array(sent_wall)) and np.all(wall <= received_wall)


def test_velocity_is_each_angles_rate_from_the_gyros_and_sigma_has_its_own_topic(harness):
    # Sagittal motion at known rates: hip f(t), knee g(t), ankle h(t) (rad, rad/s).
    start_right_leg(harness, deadline_s=0.5, diagnostics_period_s=30.0)
    n = 20
    pelvis = Rotation.from_euler("z", 0.4)
    expected = []
    for k in range(n):
        t = 0.01 * k
        f, df = 0.3 * math.sin(2 * t), 0.6 * math.cos(2 * t)
        g, dg = 0.6 + 0.4 * math.sin(3 * t), 1.2 * math.cos(3 * t)
        h, dh = 0.1 * math.cos(t), -0.1 * math.sin(t)
        thigh = pelvis * angles_to_joint_rotation("hip", "r", np.array([f, 0.0, 0.0]))
        shank = thigh * angles_to_joint_rotation("knee", "r", np.array([g, 0.0, 0.0]))
        foot = shank * angles_to_joint_rotation("ankle", "r", np.array([h, 0.0, 0.0]))
        # Body-frame gyro rates about y (hip_flexion = -a, knee_flexion = +a, ankle = -a).
        rates = {"pelvis": 0.0, "thigh_r": -df, "shank_r": -df + dg, "foot_r": -df + dg - dh}
        for seg, rot in (("pelvis", pelvis), ("thigh_r", thigh), ("shank_r", shank), ("foot_r", foot)):
            harness.publish(seg, T0_NS + k * PERIOD_NS, rot, angular_velocity=(0.0, rates[seg], 0.0))
        time.sleep(0.002)
        expected.append({"hip_flexion_r": df, "hip_adduction_r": 0.0, "hip_rotation_r": 0.0,
                         "knee_flexion_r": dg, "ankle_dorsiflexion_r": dh})
    assert harness.wait_for(lambda: len(harness.joint_states) >= n)
    for expect, (_, msg) in zip(expected, harness.received()):
        assert len(msg.effort) == 0
        for name, vel in zip(msg.name, msg.velocity):
            assert vel == pytest.approx(expect[name], abs=1e-9), name
        sigmas = harness.sigma_of(msg)
        assert all(0.0 < s < math.radians(15.0) for s in sigmas)


def test_example_controller_holds_on_nan_on_a_stale_stamp_and_when_angles_stop(harness):
    from sensor_msgs.msg import JointState
    from marcha_common.qos import JOINT_ANGLES_QOS
    from joint_angles.example_controller import ExampleController
    ctrl = harness.add_node(ExampleController("knee_flexion_r", max_age_s=0.1, context=harness.context))
    pub = harness.node.create_publisher(JointState, "joint_angles", JOINT_ANGLES_QOS)
    harness.start()
    assert harness.wait_for(lambda: pub.get_subscription_count() >= 1, timeout=10.0)

    def send(angle, age_s=0.0):
        msg = JointState()
        msg.name = ["hip_flexion_r", "knee_flexion_r"]
        msg.position = [0.1, angle]
        msg.velocity = [0.0, 0.5]
        ns_to_stamp(harness.node.get_clock().now().nanoseconds - int(age_s * 1e9), msg.header.stamp)
        n = len(ctrl.decisions)
        pub.publish(msg)
        assert harness.wait_for(lambda: len(ctrl.decisions) > n, timeout=5.0)
        return ctrl.decisions[n][1]

    assert send(0.7)[:3] == ("track", 0.7, 0.5)
    assert send(math.nan) == ("hold", "knee_flexion_r invalid")
    decision = send(0.7, age_s=1.0)
    assert decision[0] == "hold" and "stale" in decision[1]
    assert send(0.6)[0] == "track"
    # then nothing: held within about max_age, once
    t0 = time.monotonic()
    assert harness.wait_for(lambda: ctrl.decisions[-1][1][0] == "hold", timeout=2.0)
    assert time.monotonic() - t0 < 0.5 and "no angles" in ctrl.decisions[-1][1][1]
    time.sleep(0.3)
    assert sum("no angles" in d[1][1] for d in ctrl.decisions if d[1][0] == "hold") == 1
