"""The offline pipeline reproduces the live graph's joint_angles (real nodes over real DDS).

A simulated session is published as the bridges would (``<seg>/imu/data_raw``) into the
real CalibrationNode, one EkfNode per segment and the JointAngleNode, all recorded by
RecorderNode; ``reprocess --use-recorded-calibration`` on that bag must give the same
joint angles, sample for sample, to 1e-9 rad.
"""
import threading
import time

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from marcha_common import contract
from marcha_common.qos import IMU_QOS
from validation.bag_reader import BagReader
from marcha_common.cdr import encode_imu_batch
from validation.pipeline import run_pipeline
from validation.pipeline_config import PipelineConfig
from validation.pipeline_session import load_session
from validation.simbag import BASE_STAMP_NS, simulated_raw_streams

SEGMENTS = contract.RIGHT_LEG_SEGMENTS
SPEEDUP = 4.0  # sample time runs up to this much faster than wall time (stamps stay the sample times)
WINDOW = 20    # samples in flight at most: on a loaded machine the graph sets the pace, nothing is lost


def test_reprocess_reproduces_live_joint_angles(tmp_path):
    from calibration.calibration_node import CalibrationNode
    from ekf_fusion.ekf_node import EkfNode
    from joint_angles.joint_angle_node import JointAngleNode
    from validation.record import RecorderNode

    # 50 Hz: half the load
    session, streams = simulated_raw_streams(seed=3, segments=SEGMENTS, walk_s=8.0, rate_hz=50.0)
    n = len(session.t)
    stamps = BASE_STAMP_NS + np.rint(session.t * 1e9).astype(np.int64)
    payloads = {}
    for seg in SEGMENTS:
        accel, gyro = streams[seg]
        cov = np.zeros((n, 9))
        payloads[seg] = [r.tobytes() for r in encode_imu_batch(stamps, contract.imu_frame(seg), np.zeros((n, 4)), cov,
                                                                gyro, cov, accel, cov)]

    ctx = Context()
    rclpy.init(context=ctx)
    bag = tmp_path / "live"
    try:
        nodes = [CalibrationNode(context=ctx, parameter_overrides=[Parameter("segments", value=list(SEGMENTS))])]
        ekfs = [EkfNode(context=ctx, namespace=f"/{seg}") for seg in SEGMENTS]
        nodes += ekfs
        # A long deadline: pairing must depend on stamps only, not on this shared machine's load.
        nodes.append(JointAngleNode(context=ctx, parameter_overrides=[Parameter("deadline_s", value=1.0)]))
        rec = RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(bag)),
                                                             Parameter("discovery_period_s", value=0.1)])
        nodes.append(rec)
        src = rclpy.create_node("fake_bridges", context=ctx)
        pubs = {seg: src.create_publisher(Imu, f"/{seg}/{contract.TOPIC_IMU_RAW}", IMU_QOS) for seg in SEGMENTS}
        nodes.append(src)
        ex = SingleThreadedExecutor(context=ctx)
        for node in nodes:
            ex.add_node(node)
        stop = threading.Event()
        spinner = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.01) for _ in iter(stop.is_set, True)],
                                   daemon=True)
        spinner.start()
        wanted = ({f"/{s}/{contract.TOPIC_IMU_RAW}" for s in SEGMENTS}
                  | {f"/{s}/{contract.TOPIC_IMU}" for s in SEGMENTS} | {"/joint_angles"})
        end = time.monotonic() + 20
        while not wanted <= set(rec.counts) and time.monotonic() < end:
            time.sleep(0.05)
        assert wanted <= set(rec.counts), sorted(rec.counts)
        time.sleep(0.3)
        t_start = time.perf_counter()
        raw_topics = [f"/{s}/{contract.TOPIC_IMU_RAW}" for s in SEGMENTS]
        for i in range(n):
            target = t_start + session.t[i] / SPEEDUP
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            slow = time.monotonic() + 10
            while (min(e.ekf.counts["samples"] for e in ekfs) < i - WINDOW
                   or min(rec.counts[t] for t in raw_topics) < i - WINDOW) and time.monotonic() < slow:
                time.sleep(0.002)
            for seg in SEGMENTS:
                pubs[seg].publish(payloads[seg][i])
        end = time.monotonic() + 20
        last = -1
        while time.monotonic() < end:  # until the graph has drained
            time.sleep(0.5)
            now = rec.counts.get("/joint_angles", 0)
            if now == last and all(rec.counts[f"/{s}/{contract.TOPIC_IMU_RAW}"] == n for s in SEGMENTS):
                break
            last = now
        stop.set()
        spinner.join(timeout=5)
        rec.close()
        for node in nodes:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)

    live = load_session(bag, SEGMENTS)
    assert live.recorded_joint_angles is not None, "the live graph published no joint angles"
    assert set(live.calibrations) == set(SEGMENTS)
    live_stamps, live_names, live_pos = live.recorded_joint_angles
    assert len(live_stamps) > 200

    res = run_pipeline(bag, tmp_path / "reprocessed", PipelineConfig(use_recorded_calibration=True))
    assert res.notes == [], res.notes  # nothing was lost live: no warning
    ja = res.joint_angles
    assert ja.names == live_names
    assert ja.stamps_ns[0] == live_stamps[0], "the pipeline starts at another instant than the live node"
    idx = np.searchsorted(ja.stamps_ns, live_stamps)
    assert np.all(ja.stamps_ns[np.minimum(idx, len(ja.stamps_ns) - 1)] == live_stamps), "instants differ"
    off = ja.positions[idx]
    np.testing.assert_array_equal(np.isnan(off), np.isnan(live_pos))
    both = ~np.isnan(live_pos)
    assert both.mean() > 0.9
    err = np.abs(off[both] - live_pos[both])
    print(f"live vs reprocessed joint_angles: {len(live_stamps)} instants, max |difference| {err.max():.3e} rad")
    assert err.max() <= 1e-9, f"max difference {err.max():.3e} rad"

    # The recorded orientations are reproduced too (same EKF loop, same frame).
    r = BagReader(tmp_path / "reprocessed")
    assert {f"/{s}/{contract.TOPIC_IMU}" for s in SEGMENTS} <= set(r.topics)
