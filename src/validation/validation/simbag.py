"""Raw session bags from the simulated subject (for tests, benchmarks and examples).

Writes what the CAN bridges would have published: ``<segment>/imu/data_raw``
(sensor_msgs/Imu, frame ``<segment>_imu``, nominal scaling of the simulated MPU-6050
counts, stamps on the session's uniform grid) into a rosbag2 MCAP bag, with log times
``stamp + latency`` as a recorder would see them.
"""
from __future__ import annotations

import functools

import numpy as np

from marcha_common import contract
from validation.bag_metadata import qos_dict
from validation.bag_writer import BagWriter
from marcha_common.cdr import encode_imu_batch

BASE_STAMP_NS = 1_765_000_000_000_000_000  # a wall-clock-like epoch for the session start


def ideal_sensor_calibrations(model, segments) -> dict:
    """seg → imu_driver SensorCalibration undoing the simulated boards' true offset, scale/cross
    axis and gyro bias (what a perfect six-position calibration would find)."""
    from marcha_common.sensor_calibration import SensorCalibration
    out = {}
    for k, seg in enumerate(segments):
        e = model.errors(seg)
        out[seg] = SensorCalibration(board_id=k + 1, accel_range_g=model.accel_range_g,
                                     gyro_range_dps=model.gyro_range_dps, accel_offset_mps2=e.accel_offset_mps2,
                                     accel_correction=np.linalg.inv(e.accel_matrix),
                                     gyro_bias_radps=e.gyro_bias_rps, segment=seg, method="simulation truth")
    return out


@functools.lru_cache(maxsize=4)
def _simulate(seed, segments, walk_s, rate_hz, realism=None, protocol="full", walkway_m=None):
    import dataclasses

    from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session
    subject = draw_subject(seed)
    if walkway_m is not None:
        subject = dataclasses.replace(subject, gait=dataclasses.replace(subject.gait, walkway_m=float(walkway_m)))
    session = simulate_session(subject, rate_hz=rate_hz, segments=segments, walk_s=walk_s, seed=seed,
                               realism=realism, protocol=protocol)
    return session, Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=seed)


def simulated_raw_streams(seed: int = 1, segments=contract.RIGHT_LEG_SEGMENTS, walk_s: float = 10.0,
                          rate_hz: float = 100.0, calibrated: bool = True, return_model: bool = False,
                          realism=None, protocol: str = "full", walkway_m=None):
    """(session, {seg: (accel m/s² (N,3), gyro rad/s (N,3))}) of one simulated subject.

    ``protocol``: what the subject does before walking (``simulate_session``'s ``protocol``).
    ``walkway_m``: the straight length between turns, m (None: the subject's own, 8-12 m).

    ``calibrated``: as a bridge with each board's sensor calibration file publishes them
    (:func:`ideal_sensor_calibrations`); else nominal scaling (no calibration file).
    The simulated session is cached per arguments (treat it as read-only). ``realism``: an
    ``imu_driver.simulation.realism.GaitRealism`` (None: off).
    """
    session, model = _simulate(int(seed), tuple(segments), float(walk_s), float(rate_hz), realism, str(protocol),
                              None if walkway_m is None else float(walkway_m))
    cals = ideal_sensor_calibrations(model, segments)
    streams = {}
    for seg in segments:
        ac, gc = model.measure(session, seg)
        streams[seg] = model.counts_to_si(ac, gc)
        if calibrated:
            streams[seg] = cals[seg].apply(*streams[seg])
    return (session, streams, model) if return_model else (session, streams)


def write_raw_bag(path, t_s, streams: dict, base_ns: int = BASE_STAMP_NS, latency_ns: int = 2_000_000,
                  compression: str = "zstd", repeat: int = 1, extra=None) -> int:
    """Write ``streams`` (seg → (accel, gyro)) sampled at ``t_s`` (N,) s as a raw bag.

    ``repeat`` > 1 concatenates the data that many times (time continues), for long
    benchmark sessions. ``extra(writer)`` may add topics. Returns the message count.
    """
    t_s = np.asarray(t_s, dtype=float)
    n = len(t_s)
    period_ns = int(round(np.median(np.diff(t_s)) * 1e9))
    w = BagWriter(path, compression=compression, flush_period_s=1.0, fsync=False, live_metadata=False, bulk=True)
    segs = list(streams)
    for seg in segs:
        w.add_topic(f"/{seg}/{contract.TOPIC_IMU_RAW}", "sensor_msgs/msg/Imu", [qos_dict(depth=200)])
    if extra is not None:
        extra(w)
    unknown_q = np.zeros((n, 9))
    unknown_q[:, 0] = -1.0  # REP-145: no orientation estimate in a raw IMU message
    gyro_cov = np.tile(np.diag([1e-5] * 3).ravel(), (n, 1))
    accel_cov = np.tile(np.diag([4e-3] * 3).ravel(), (n, 1))
    count = 0
    for r in range(repeat):
        stamps = base_ns + np.rint(t_s * 1e9).astype(np.int64) + r * n * period_ns
        batch = []
        for k, seg in enumerate(segs):
            accel, gyro = streams[seg]
            block = encode_imu_batch(stamps, contract.imu_frame(seg), np.zeros((n, 4)), unknown_q, gyro,
                                     gyro_cov, accel, accel_cov)
            # receive order: sample by sample, the segments 10 us apart
            batch.append((f"/{seg}/{contract.TOPIC_IMU_RAW}", stamps + latency_ns + 10_000 * k, block))
            count += n
        w.write_streams(batch)
    w.close()
    return count
