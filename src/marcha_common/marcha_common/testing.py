"""Test helpers shared by the packages' node tests (real rclpy over DDS, no mocks).

``ros_graph`` is a pytest fixture body: one private rclpy Context (so tests in one pytest
process never share a graph), one SingleThreadedExecutor, and ``add(node)`` to spin a node
and destroy it at the end::

    ros = pytest.fixture(ros_graph)

    def test_x(ros):
        ctx, executor, add = ros
        node = add(SomeNode(context=ctx))
        assert spin_until(executor, lambda: node.done, 5.0)
"""
from __future__ import annotations

import importlib.util
import os
import time
from pathlib import Path

# colcon test runs the packages' suites in parallel: each needs a DDS domain of its own,
# or one package's latched topics reach another's tests.
_PACKAGE_SLOT = {"imu_driver": 0, "calibration": 1, "ekf_fusion": 2, "joint_angles": 3, "validation": 4,
                 "marcha_bringup": 5,
                 "marcha_description": 6,
                 "marcha_common": 7}


def isolate_dds_domain(package: str) -> int:
    """Give ``package``'s tests their own ROS_DOMAIN_ID (derived from the one set, if any).

    Called from each package's ``test/conftest.py`` before any rclpy context exists.
    Domains stay in 1..230 (Fast DDS's port range). Returns the domain.
    """
    base = int(os.environ.get("ROS_DOMAIN_ID") or "0")
    domain = 1 + (base * len(_PACKAGE_SLOT) + _PACKAGE_SLOT[package]) % 230
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain


def ros_graph():
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    ctx = Context()
    rclpy.init(context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    nodes = []

    def add(node):
        nodes.append(node)
        executor.add_node(node)
        return node

    yield ctx, executor, add
    for n in nodes:
        executor.remove_node(n)
        n.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=ctx)


def spin_until(executor, condition, timeout_s: float, step_s: float = 0.02) -> bool:
    """Spin until ``condition()`` is true or ``timeout_s`` passes; return ``condition()``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not condition():
        executor.spin_once(timeout_sec=step_s)
    return bool(condition())


# A recorder stand-in for the recording watch: a node named ``recorder`` subscribing to
# /pelvis/imu/data_raw, run with ``python -c`` in its own process (its own DDS participant,
# as ``validation record`` or ``ros2 bag record``).
RECORDER_STAND_IN = """
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import Imu
from marcha_common.qos import IMU_QOS
rclpy.init()
node = Node("recorder")
node.create_subscription(Imu, "/pelvis/imu/data_raw", lambda m: None, IMU_QOS)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def latest_status(diagnostic_arrays, name: str):
    """The newest ``DiagnosticStatus`` called ``name`` among received ``DiagnosticArray``s,
    with its values as a dict: ``(status, {key: value})``, or ``(None, {})``."""
    for arr in reversed(diagnostic_arrays):
        for st in arr.status:
            if st.name == name:
                return st, {kv.key: kv.value for kv in st.values}
    return None, {}


# Search paths a sourced colcon prefix adds to (local_setup.bash).
_SEARCH_PATHS = ("PYTHONPATH", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH", "COLCON_PREFIX_PATH", "LD_LIBRARY_PATH",
                 "PATH")


def vendor_prefix(module: str) -> str | None:
    """The ``install/vendor`` prefix ``module`` is imported from, or None.

    ``scripts/build_vendor_msgs`` builds the message packages the wheels lack there. None where
    ``module`` is not installed, or comes from elsewhere (an apt ROS).
    """
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.origin:
        return None
    parts = Path(spec.origin).resolve().parts
    for k in range(len(parts) - 1):
        if parts[k:k + 2] == ("install", "vendor"):
            return str(Path(*parts[:k + 2]))
    return None


def environment_without(prefix: str) -> dict:
    """A copy of ``os.environ`` whose search paths leave out everything under ``prefix``.

    For a subprocess that must not find the packages installed there (a node's behaviour where
    they are missing).
    """
    root = Path(prefix).resolve()
    env = dict(os.environ)
    for name in _SEARCH_PATHS:
        if name in env:
            kept = [p for p in env[name].split(os.pathsep) if p and not _under(Path(p), root)]
            env[name] = os.pathsep.join(kept)
    return env


def _under(path: Path, root: Path) -> bool:
    try:
        return path.resolve().is_relative_to(root)
    except OSError:
        return False
