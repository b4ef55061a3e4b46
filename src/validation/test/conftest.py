"""Test set-up shared by this package's tests."""
import pytest

from marcha_common.testing import isolate_dds_domain

# Before any rclpy context: a DDS domain of this package's own (colcon test runs packages in parallel).
isolate_dds_domain("validation")


@pytest.fixture
def ctx():
    """A private rclpy Context for one test, shut down after it."""
    import rclpy
    from rclpy.context import Context
    c = Context()
    rclpy.init(context=c)
    yield c
    rclpy.shutdown(context=c)


class CliResult:
    """Exit code and captured output of a command's ``main()``."""

    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def _run_reprocess(*args, subprocess_run=False):
    """The reprocess CLI: its main() in this process (fast), or as a real process."""
    import contextlib
    import io
    import os
    import subprocess
    import sys
    if subprocess_run:
        return subprocess.run([sys.executable, "-m", "validation.reprocess", *map(str, args)], capture_output=True,
                              text=True, timeout=120, env=os.environ)
    from validation import reprocess
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            reprocess.main([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code
    return CliResult(code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def run_reprocess():
    """``run_reprocess(*args, subprocess_run=False)``: the reprocess CLI's exit code, stdout, stderr."""
    return _run_reprocess


def _simulated_raw_bag(tmp_path_factory, name, **simulation):
    """A raw session bag from ``simulated_raw_streams(**simulation)``: ``(session, path)``."""
    from validation.simbag import simulated_raw_streams, write_raw_bag
    session, streams = simulated_raw_streams(**simulation)
    path = tmp_path_factory.mktemp(name) / "session"
    write_raw_bag(path, session.t, streams)
    return session, path


@pytest.fixture(scope="session")
def simulated_raw_bag(tmp_path_factory):
    """``simulated_raw_bag(name, **simulation)``: a raw session bag in a new temporary folder."""
    return lambda name, **simulation: _simulated_raw_bag(tmp_path_factory, name, **simulation)


def _write_estimate_bag(path, t, angles, gyros, joint_log_offset_ns=2_000_000, nan_span=None):
    """A bag with ``/joint_angles`` (``angles``: joint → (N,) rad at stamps ``t`` s) and, per
    segment of ``gyros`` (segment → (N, 3) rad/s), ``/<segment>/imu/data_raw``. Joint angles
    inside ``nan_span`` ``(start_s, end_s)`` are NaN."""
    import math

    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu, JointState

    from validation.bag_writer import BagWriter
    names = list(angles)
    with BagWriter(path, compression="none", fsync=False) as w:
        w.add_topic("/joint_angles", "sensor_msgs/msg/JointState")
        for seg in gyros:
            w.add_topic(f"/{seg}/imu/data_raw", "sensor_msgs/msg/Imu")
        for i, ti in enumerate(t):
            ns = int(round(ti * 1e9))
            m = JointState()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            m.name = names
            pos = [float(angles[n][i]) for n in names]
            if nan_span and nan_span[0] <= ti <= nan_span[1]:
                pos = [math.nan] * len(names)
            m.position = pos
            w.write("/joint_angles", ns + joint_log_offset_ns, serialize_message(m))
            for seg, g in gyros.items():
                imu = Imu()
                imu.header.stamp = m.header.stamp
                imu.header.frame_id = f"{seg}_imu"
                imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = (float(v) for v in g[i])
                w.write(f"/{seg}/imu/data_raw", ns + 1_000_000, serialize_message(imu))


@pytest.fixture(scope="session")
def write_estimate_bag():
    """``write_estimate_bag(path, t, angles, gyros, joint_log_offset_ns=2 ms, nan_span=None)``:
    an estimate bag of joint angles and raw gyroscope streams."""
    return _write_estimate_bag
