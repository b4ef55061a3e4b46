"""CanBridgeNode over real DDS, fed by the SimulatedRig on python-can's virtual bus (4 boards)."""
import math
import os
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu
from std_msgs.msg import Header

from imu_driver.can_bridge_node import CanBridgeNode
from marcha_common.contract import RIGHT_LEG_SEGMENTS
from marcha_common.qos import DIAGNOSTICS_QOS, IMU_QOS, MISSED_SAMPLE_QOS
from marcha_common.parameters import ParameterError
from marcha_common.messages import stamp_to_ns
from marcha_common.sensor_calibration import SensorCalibration, save_sensor_calibration
from imu_driver.simulated_rig import SimulatedRig, synthetic_source
from marcha_common.testing import ros_graph

SEGS = RIGHT_LEG_SEGMENTS
G = 9.80665


ros = pytest.fixture(ros_graph)


def _spin_for(executor, seconds, until=None):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
        if until is not None and until():
            return True
    return until() if until else True


def _rig_and_bridges(ctx, add, channel, duration_s=4.0, compensate=(), **rig_kwargs):
    src = synthetic_source(SEGS, 100.0, duration_s)
    boards = {s: i + 1 for i, s in enumerate(SEGS)}
    for seg, b in boards.items():
        add(CanBridgeNode(namespace=f"/{seg}", context=ctx, parameter_overrides=[
            Parameter("board_id", value=b), Parameter("interface", value="virtual"),
            Parameter("channel", value=channel), Parameter("diagnostics_period_s", value=0.5),
            # The synthetic source has no DLPF: stamp at the SYNC time, except where asked.
            Parameter("compensate_filter_delay", value=seg in compensate)]))
    listener = add(Node("listener", context=ctx))
    got = {s: [] for s in SEGS}
    for seg in SEGS:
        listener.create_subscription(Imu, f"/{seg}/imu/data_raw", lambda m, s=seg: got[s].append(m), IMU_QOS)
    diags = []
    listener.create_subscription(DiagnosticArray, "/diagnostics", diags.append, DIAGNOSTICS_QOS)
    rig = SimulatedRig(src, boards, channel=channel, start_delay_s=0.5, **rig_kwargs)
    return rig, got, diags


def _started_rig(ros, **kwargs):
    """:func:`_rig_and_bridges` on a channel of its own, the rig started once the bridges had
    0.3 s to discover each other: ``(executor, rig, got, diags)``."""
    ctx, executor, add = ros
    rig, got, diags = _rig_and_bridges(ctx, add, f"t-{uuid.uuid4().hex[:8]}", **kwargs)
    _spin_for(executor, 0.3)
    rig.start()
    return executor, rig, got, diags


def _last_status(diags, seg):
    for arr in reversed(diags):
        for st in arr.status:
            if st.name.endswith(f"{seg} imu") and f"/{seg}/" in "/" + st.name:
                return st, {kv.key: kv.value for kv in st.values}
    return None, {}


# Real time on a shared host: a CPU stall of the simulated rig's thread (a tenant, the rest of
# the suite) can break one run; a broken bridge fails every run.
@pytest.mark.flaky(reruns=2)
def test_four_boards_rate_units_stamps(ros):
    executor, rig, got, diags = _started_rig(ros, duration_s=3.0, jitter_s=0.002, compensate=("foot_r",))
    try:
        _spin_for(executor, 4.5, until=lambda: rig.finished.is_set() and all(len(got[s]) >= 300 for s in SEGS))
        _spin_for(executor, 0.6)   # one more diagnostics period
    finally:
        rig.stop()
    # foot_r compensates the DLPF delay of DLPF_CFG 3 (datasheet 4.9/4.8 ms): stamps 4.85 ms earlier.
    foot = np.array([stamp_to_ns(x.header.stamp) for x in got["foot_r"]])
    shank = np.array([stamp_to_ns(x.header.stamp) for x in got["shank_r"]])
    assert len(foot) == len(shank) and np.max(np.abs(shank - foot - 4_850_000)) < 1_000_000
    for seg in SEGS[:3]:
        msgs = got[seg]
        assert len(msgs) == 300, f"{seg}: {len(msgs)} samples of 300"
        m = msgs[0]
        assert m.header.frame_id == f"{seg}_imu" and m.orientation_covariance[0] == -1.0
        acc = np.array([[x.linear_acceleration.x, x.linear_acceleration.y, x.linear_acceleration.z] for x in msgs])
        assert np.allclose(acc, [0, 0, G], atol=1e-9)                     # +g up at rest, m/s²
        assert m.linear_acceleration_covariance[0] > 0 and m.angular_velocity_covariance[8] > 0
        stamps = np.array([stamp_to_ns(x.header.stamp) for x in msgs]) * 1e-9
        intervals = np.diff(stamps)
        # After the ~1 s acquisition (first envelope fit) the interval jitter is < 0.1 ms.
        assert np.std(intervals[100:]) < 1e-4, f"{seg}: interval std {np.std(intervals[100:]) * 1e3:.3f} ms"
        assert np.max(np.abs(intervals - 0.01)) < 1e-3
        assert np.mean(intervals[100:]) == pytest.approx(0.01, rel=1e-3)   # after the acquisition
        # The stamp is the sample time: the synthetic gyro x is sin(2π·t_sample), rad/s.
        t = stamps - rig.t0_s
        gx = np.array([x.angular_velocity.x for x in msgs])
        err = np.abs(gx - np.sin(2 * np.pi * t))
        assert np.max(err[150:]) < 0.02          # stamps within ~2 ms of the sample time after 1.5 s
        assert np.max(err) < 0.15                # and within ~20 ms from the start
        assert gx[50] == pytest.approx(math.sin(2 * math.pi * 0.5), abs=2e-3)  # counter 50 is t = 0.5 s
    # Same SYNC sample, different boards: < 1 ms apart.
    ref = np.array([stamp_to_ns(x.header.stamp) for x in got["pelvis"]])
    for seg in SEGS[1:3]:
        other = np.array([stamp_to_ns(x.header.stamp) for x in got[seg]])
        assert np.max(np.abs(other - ref)) < 1_000_000
    st, values = _last_status(diags, "thigh_r")
    assert st is not None and values["dropped_samples"] == "0" and values["malformed_frames"] == "0"
    assert values["firmware_version"] == "1.0" and values["accel_range_g"] == "8"


# Real time on a shared host: a CPU stall of the simulated rig's thread (a tenant, the rest of
# the suite) can break one run; a broken bridge fails every run.
@pytest.mark.flaky(reruns=2)
def test_latency_trace_holds_each_samples_first_frame_time(ros, tmp_path, monkeypatch):
    # benchmarks/graph_latency.py counts from these trace points (marcha_common.latency_trace).
    from marcha_common import latency_trace
    monkeypatch.setenv(latency_trace.ENV, str(tmp_path))
    executor, rig, got, _ = _started_rig(ros, duration_s=1.0)
    try:
        _spin_for(executor, 3.0, until=lambda: rig.finished.is_set() and all(len(got[s]) >= 100 for s in SEGS))
    finally:
        rig.stop()
    for node in list(executor.get_nodes()):
        if isinstance(node, CanBridgeNode):
            executor.remove_node(node)
            node.destroy_node()                 # writes the trace
    traces = latency_trace.load(str(tmp_path))["bridge_in"]
    assert sorted(name.split("-")[1] for _, _, name in traces) == sorted(f"{s}.can_bridge" for s in SEGS)
    for stamps, first_rx, name in traces:
        seg = name.split("-")[1].split(".")[0]
        published = [stamp_to_ns(m.header.stamp) for m in got[seg]]
        assert set(published) <= set(stamps.tolist()), name
        # Stamps are the fitted SYNC clock (no DLPF compensation here), receive times the
        # frames' own: within a few ms of each other, and in sample order.
        # A loaded host delays the receiving thread by a few ms now and then (seen: 9 ms with
        # both cores busy), so the bound is on the typical lag, with a loose cap on the worst.
        lag = first_rx - stamps * 1e-9
        assert np.median(np.abs(lag)) < 0.002, name
        assert np.all(np.abs(lag) < 0.05), name
        assert np.all(np.diff(first_rx[np.argsort(stamps)]) > 0.0), name


def test_faults_are_counted_and_bus_loss_recovers(ros):
    executor, rig, got, diags = _started_rig(ros, duration_s=5.0)
    try:
        _spin_for(executor, 1.2)
        for kind, n in (("skip", 3), ("duplicate", 2), ("drop_accel", 1), ("wrong_dlc", 1), ("unknown_id", 1),
                        ("garbage", 1), ("swap", 1)):
            rig.inject(kind, "thigh_r", n)
        rig.silence("shank_r", 1.0)
        _spin_for(executor, 1.3)
        n_before = {s: len(got[s]) for s in SEGS}
        assert rig.bus_off(0.4) == 1                                  # the four bridges share one bus reader
        _spin_for(executor, 0.45)
        n_down = len(diags)
        _spin_for(executor, 2.3, until=lambda: rig.finished.is_set())
        _spin_for(executor, 0.6)
    finally:
        rig.stop()
    st, v = _last_status(diags, "thigh_r")
    assert int(v["duplicates"]) == 2 * 2                  # each duplicated sample = 2 repeated frames
    assert int(v["orphan_gyro"]) == 2                      # drop_accel, and the wrong-DLC accel's twin
    assert int(v["malformed_frames"]) == 2                 # wrong DLC accel + garbage status
    assert int(v["unknown_ids"]) == 1
    assert int(v["out_of_order"]) == 2                     # the swapped sample's two frames arrive late
    assert int(v["bus_errors"]) >= 1 and int(v["bus_reopens"]) >= 1 and v["bus_state"] == "up"
    _, vs = _last_status(diags, "shank_r")
    assert int(vs["dropped_samples"]) >= 95               # 1 s silent at 100 Hz (plus the bus-off gap)
    # The bus-off was reported as an ERROR while it lasted...
    levels = [st.level for arr in diags[n_down - 8:n_down + 4] for st in arr.status if "pelvis imu" in st.name]
    assert bytes([2]) in levels
    # ...and publishing resumed by itself on every board.
    for seg in SEGS:
        assert len(got[seg]) > n_before[seg] + 100, f"{seg} did not resume"


def test_calibration_file_is_applied(ros, tmp_path):
    ctx, executor, add = ros
    path = tmp_path / "board2.yaml"
    save_sensor_calibration(path, SensorCalibration(2, 8, 1000, accel_offset_mps2=[0, 0, 0.2],
                                                    gyro_bias_radps=[0, 0, 0.05], accel_residual_std_mps2=0.01))
    channel = f"t-{uuid.uuid4().hex[:8]}"
    src = synthetic_source(("pelvis", "thigh_r"), 100.0, 1.0)
    bridge = add(CanBridgeNode(namespace="/thigh_r", context=ctx, parameter_overrides=[
        Parameter("board_id", value=2), Parameter("channel", value=channel),
        Parameter("sensor_calibration_file", value=str(path))]))
    listener = add(Node("listener", context=ctx))
    got = []
    listener.create_subscription(Imu, "/thigh_r/imu/data_raw", got.append, IMU_QOS)
    rig = SimulatedRig(src, {"pelvis": 1, "thigh_r": 2}, channel=channel, start_delay_s=0.3)
    _spin_for(executor, 0.2)
    rig.start()
    try:
        _spin_for(executor, 2.0, until=lambda: len(got) >= 80)
    finally:
        rig.stop()
    assert len(got) >= 80 and bridge.stream.calibration_applied
    assert got[10].linear_acceleration.z == pytest.approx(G - 0.2)
    assert got[10].angular_velocity.z == pytest.approx(0.2 - 0.05, abs=6e-4)   # synthetic z = 0.1·(i+1)


def test_failed_sensor_is_an_error_while_heartbeats_go_on(ros):
    executor, rig, got, diags = _started_rig(ros, duration_s=4.0)
    try:
        _spin_for(executor, 1.0)
        rig.fail_sensor("foot_r", 1.6)
        _spin_for(executor, 1.5)
        st, v = _last_status(diags, "foot_r")
        n_failed = len(got["foot_r"])
        _spin_for(executor, 1.5)
    finally:
        rig.stop()
    assert st.level == bytes([2]) and "not answering" in st.message, st.message
    assert int(v["board_i2c_errors"]) >= 30 and int(v["heartbeats"]) >= 2   # STATUS is 1 Hz
    assert len(got["foot_r"]) > n_failed + 50          # samples again once the sensor answers


@pytest.mark.parametrize("overrides,match", [
    ([Parameter("board_id", value=0)], "board_id"),
    ([Parameter("board_id", value=16)], "board_id"),
    ([Parameter("interface", value="nonsense")], "interface"),
    ([Parameter("segment", value="arm_r")], "segment"),
    ([Parameter("sensor_calibration_file", value="/nonexistent/cal.yaml")], "sensor_calibration_file"),
    ([Parameter("expected_rate_hz", value=0.0)], "expected_rate_hz"),
])
def test_invalid_parameters_refuse_start(ros, overrides, match):
    ctx, _, _ = ros
    with pytest.raises(ParameterError, match=match):
        CanBridgeNode(namespace="/thigh_r", context=ctx, parameter_overrides=overrides)


def test_namespace_without_segment_is_refused(ros):
    ctx, _, _ = ros
    with pytest.raises(ParameterError, match="segment"):
        CanBridgeNode(namespace="/", context=ctx)


def test_calibration_for_another_board_is_refused(ros, tmp_path):
    ctx, _, _ = ros
    path = tmp_path / "b3.yaml"
    save_sensor_calibration(path, SensorCalibration(3, 8, 1000))
    with pytest.raises(ParameterError, match="board 3"):
        CanBridgeNode(namespace="/thigh_r", context=ctx, parameter_overrides=[
            Parameter("board_id", value=2), Parameter("sensor_calibration_file", value=str(path))])


def test_executable_exits_with_one_clear_line():
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-m", "imu_driver.can_bridge_node", "--ros-args", "-r", "__ns:=/thigh_r",
                          "-p", "board_id:=99"], capture_output=True, text=True, timeout=30, env=env)
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert lines == [lines[0]] and lines[0].startswith("error: parameter 'board_id'")


def _levels_after(diag_log, seg, t_from):
    """[(receive time, level, message)] of ``seg``'s bridge status received after ``t_from``."""
    return [(t, lv, msg) for t, name, lv, msg in diag_log if name.startswith(f"{seg}/") and t >= t_from]


# Real time on a shared host: a CPU stall of the simulated rig's thread (a tenant, the rest of
# the suite) can break one run; a broken bridge fails every run.
@pytest.mark.flaky(reruns=2)
def test_every_injected_fault_is_diagnosed_within_one_second_and_recovers(ros):
    """Default diagnostics period (1 s): the fault watch publishes a new fault at once."""
    ctx, executor, add = ros
    channel = f"t-{uuid.uuid4().hex[:8]}"
    boards = {s: i + 1 for i, s in enumerate(SEGS)}
    for seg, b in boards.items():
        add(CanBridgeNode(namespace=f"/{seg}", context=ctx, parameter_overrides=[
            Parameter("board_id", value=b), Parameter("channel", value=channel),
            Parameter("reopen_backoff_min_s", value=0.1), Parameter("reopen_backoff_max_s", value=0.4),
            # The rig's own pace dips on a loaded test host: rate warnings are not under test here.
            Parameter("rate_warn_fraction", value=0.3), Parameter("rate_error_fraction", value=0.1)]))
    listener = add(Node("listener", context=ctx))
    log = []
    listener.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda arr: log.extend((time.monotonic(), st.name, st.level[0], st.message) for st in arr.status),
        DIAGNOSTICS_QOS)
    rig = SimulatedRig(synthetic_source(SEGS, 100.0, 9.0), boards, channel=channel, start_delay_s=0.3)
    _spin_for(executor, 0.3)
    rig.start()
    try:
        _spin_for(executor, 2.3)
        t_faults = time.monotonic()
        rig.silence("shank_r", 0.6)                 # a board going silent (no samples, no heartbeat)
        rig.inject("skip", "thigh_r", 3)            # dropped frames: a sequence gap
        rig.inject("duplicate", "foot_r", 1)        # duplicated frames
        rig.inject("garbage", "pelvis", 1)          # a corrupt frame
        _spin_for(executor, 2.9)
        t_bus = time.monotonic()
        assert rig.bus_off(0.5) == 1  # the bridges share one bus reader
        _spin_for(executor, 2.6)
    finally:
        rig.stop()
    expected = {"shank_r": (2, "no samples"), "thigh_r": (1, "dropped"), "foot_r": (1, "duplicates"),
                "pelvis": (1, "malformed")}
    for seg, (level, word) in expected.items():
        before = [(lv, m) for t, lv, m in _levels_after(log, seg, 0.0) if t < t_faults]
        assert any(lv == 0 for lv, _m in before), f"{seg} never OK before the faults: {before}"
        assert not any(word in m for _lv, m in before[-2:]), f"{seg}: '{word}' before the fault: {before}"
        after = _levels_after(log, seg, t_faults)
        hit = next(((t, lv, m) for t, lv, m in after if lv >= level and word in m), None)
        assert hit is not None, f"{seg}: no '{word}' diagnostic: {after[:5]}"
        assert hit[0] - t_faults < 1.0, f"{seg}: '{word}' shown after {hit[0] - t_faults:.2f} s"
        assert any(lv == 0 for t, lv, _ in after if hit[0] < t < t_bus), f"{seg} did not recover: {after}"
    for seg in SEGS:                                 # bus-off: ERROR within 1 s on every bridge, then OK
        after = _levels_after(log, seg, t_bus)
        hit = next((t for t, lv, m in after if lv == 2 and "bus down" in m), None)
        assert hit is not None and hit - t_bus < 1.0, f"{seg}: bus-off shown late or never: {after[:4]}"
        assert after[-1][1] == 0, f"{seg} did not recover from the bus-off: {after[-3:]}"


# Real time on a shared host: a CPU stall of the simulated rig's thread (a tenant, the rest of
# the suite) can break one run; a broken bridge fails every run.
@pytest.mark.flaky(reruns=2)
def test_a_silent_board_is_reported_missed_once_with_the_stamp_of_its_first_missing_sample(ros):
    ctx, executor, add = ros
    rig, got, diags = _rig_and_bridges(ctx, add, f"t-{uuid.uuid4().hex[:8]}", duration_s=4.0)
    listener = add(Node("missed_listener", context=ctx))
    missed = {s: [] for s in SEGS}
    for seg in SEGS:
        listener.create_subscription(Header, f"/{seg}/imu/missed", lambda m, s=seg: missed[s].append(m),
                                     MISSED_SAMPLE_QOS)
    _spin_for(executor, 0.3)
    rig.start()
    try:
        _spin_for(executor, 1.2)
        rig.silence("shank_r", 0.5)
        _spin_for(executor, 1.0)
        rig.fail_sensor("foot_r", 0.5)     # heartbeats go on, no samples
        _spin_for(executor, 1.0)
        rig.silence("pelvis", 0.3)         # the SYNC master: no SYNC, every board stops
        _spin_for(executor, 0.8)
    finally:
        rig.stop()
    late_reports = {}
    for seg in SEGS:
        stamps = [stamp_to_ns(x.header.stamp) for x in got[seg]]
        gaps = [i for i in range(1, len(stamps)) if stamps[i] - stamps[i - 1] > 15_000_000]
        # Each gap's first missing sample is reported once: one period after the last one
        # received, with the stamp it would have had (the SYNC master's: on every board).
        assert len(gaps) == (2 if seg in ("shank_r", "foot_r") else 1), f"{seg}: {len(gaps)} gaps"
        # On a loaded host a frame or a SYNC can come after its deadline: it is reported
        # missed (or overdue) and then published after all. Such a report carries the stamp
        # of a sample that was received; it is counted apart (after_sync_window,
        # sync_after_due) and checked below, not taken for a gap.
        received = np.array(stamps)
        late = [m for m in missed[seg] if np.min(np.abs(received - stamp_to_ns(m.stamp))) < 1_000_000]
        reports = [m for m in missed[seg] if m not in late]
        late_reports[seg] = late
        assert len(late) <= 0.05 * len(stamps), f"{seg}: {len(late)} late reports of {len(stamps)}"
        # The SYNC master's silence (the last gap) is no board's miss (no SYNC, nothing
        # owed): every bridge reports the overdue SYNC instead, frame_id no_sync.
        assert len(reports) == len(gaps), f"{seg}: {len(reports)} reports for {len(gaps)} gaps"
        for n, (i, m) in enumerate(zip(gaps, reports)):
            last_gap = n == len(gaps) - 1
            assert m.frame_id == ("no_sync" if last_gap else got[seg][0].header.frame_id)
            assert abs(stamp_to_ns(m.stamp) - stamps[i - 1] - 10_000_000) < 1_000_000
    _, v = _last_status(diags, "shank_r")
    late_board = sum(m.frame_id != "no_sync" for m in late_reports["shank_r"])
    late_sync = sum(m.frame_id == "no_sync" for m in late_reports["shank_r"])
    # The last status may be older than the last late report: counted, at most, as many.
    assert 1 <= int(v["missed_sync_window"]) <= 1 + late_board
    assert int(v["after_sync_window"]) <= late_board
    assert 1 <= int(v["sync_overdue"]) <= 1 + late_sync
    assert 4.9 <= float(v["sync_window_ms"]) <= 20.0 and 4.9 <= float(v["sync_wait_ms"]) <= 10.0
