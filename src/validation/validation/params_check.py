"""A ROS 2 parameters file checked by the nodes' own declarations, before an offline run.

``reprocess --params-file`` runs the cores the nodes run, with the parameters the nodes
would take from that file. The file is checked here by building the nodes themselves
(``ekf_node`` in each segment's namespace, ``calibration_node``, ``joint_angle_node``) in a
private rclpy context that discovers nothing, with the file as their ``--params-file``:
the same descriptors, ranges, types and start-up checks as a live start, and the same
section matching (``/**``, ``/<segment>/ekf_node``...). Nothing else defines what a valid
parameter is.
"""
from __future__ import annotations

import contextlib
import os

from marcha_common import contract
from marcha_common.cli_args import CliError


class ParametersFileError(CliError):
    """A parameters file the nodes would refuse: one line naming file, node, parameter and problem."""


def _node_factories(segments):
    from calibration.calibration_node import CalibrationNode
    from ekf_fusion.ekf_node import EkfNode
    from joint_angles.joint_angle_node import JointAngleNode

    for seg in segments:
        yield f"/{seg}/ekf_node", lambda ctx, seg=seg: EkfNode(namespace=seg, context=ctx)
    yield "/calibration_node", lambda ctx: CalibrationNode(start_worker=False, context=ctx)
    yield "/joint_angle_node", lambda ctx: JointAngleNode(context=ctx)


@contextlib.contextmanager
def _quiet_logger(node_name):
    """The logger of the node ``node_name`` (``/pelvis/ekf_node``) at ERROR while it is built."""
    import rclpy.logging
    logger = node_name.strip("/").replace("/", ".")
    rclpy.logging.set_logger_level(logger, rclpy.logging.LoggingSeverity.ERROR)
    try:
        yield
    finally:
        rclpy.logging.set_logger_level(logger, rclpy.logging.LoggingSeverity.UNSET)


def check_parameters_file(path, segments=None) -> None:
    """Build every node of an offline run with ``path`` as its parameters file.

    Parameters
    ----------
    path : str
        The ROS 2 parameters YAML.
    segments : sequence of str, optional
        Segments whose ``ekf_node`` is checked (default: every contract segment).

    Raises
    ------
    ParametersFileError
        An unreadable or binary file, YAML rcl cannot parse, a value a node refuses (type,
        range, choices, its own start-up checks), or a parameter no node declares.
    """
    import rclpy
    from rclpy.context import Context

    from marcha_common.parameters import ParameterError
    from marcha_common.ros_startup import (_wildcard_parameter_names, build_node, compose_nodes,
                                           end_composition, init_ros)

    segments = tuple(segments or contract.SEGMENTS)
    ctx = Context()
    saved = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"     # nothing of this reaches a live graph
    try:
        try:
            init_ros(["reprocess", "--ros-args", "--params-file", str(path)], context=ctx, signal_handlers=False)
        except CliError as exc:
            raise ParametersFileError(f"--params-file {path}: {exc}") from None
        compose_nodes(ctx)     # the nodes of an offline run share the file: its /** entries are checked below
        declared, unknown_of = set(), {}
        for name, factory in _node_factories(segments):
            try:
                with _quiet_logger(name):       # a check, not a start: the nodes' start-up lines stay out
                    node = build_node(lambda factory=factory: factory(ctx))
            except ParameterError as exc:
                raise ParametersFileError(f"--params-file {path}: node {name}: {exc}") from None
            try:
                given = set(getattr(node, "_parameter_overrides", None) or {})
                unknown_of[name] = {k for k in given if not node.has_parameter(k)}
                declared.update(k for k in given if node.has_parameter(k))
            finally:
                node.destroy_node()
        # A `/**` entry is for every node: it is a typo only when no node declares it.
        shared = _wildcard_parameter_names([path])
        for name, keys in unknown_of.items():
            unknown = sorted(k for k in keys if not (k in shared and k in declared))
            if unknown:
                raise ParametersFileError(f"--params-file {path}: node {name}: no such parameter "
                                          f"{', '.join(repr(k) for k in unknown)}")
    finally:
        end_composition(ctx)
        if saved is None:
            os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved
        if ctx.ok():
            rclpy.shutdown(context=ctx)
