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

import time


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
