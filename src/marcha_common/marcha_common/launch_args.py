"""Launch-argument values of the marcha launch files, read and checked in one place.

Launch arguments are strings. The launch files (``launch/*.launch.py`` of each package and
``marcha_bringup``) turn them into the nodes' parameter values here, so a bad value is one
line naming the argument (``launch`` prints an exception raised in an ``OpaqueFunction`` as
one line), never a node started with a silent default. The value functions take and return
plain values; only :func:`launch_description` and :func:`text_parameter` import ``launch`` /
``launch_ros``, when called.
"""
from __future__ import annotations

import os

from marcha_common import contract

# Board id per segment when none is given: README "A lab session", step 1.
DEFAULT_BOARD_IDS = {seg: i + 1 for i, seg in enumerate(contract.SEGMENTS)}
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


class LaunchArgumentError(ValueError):
    """A launch argument the launch files refuse: one line naming it."""


def segments(text: str) -> list:
    """``segments:=pelvis,thigh_r,...`` (or ``all``, or ``right``/``left`` for the pelvis and one
    leg) → contract segment names in the rig's order (the first board is the SYNC master)."""
    text = str(text).strip()
    presets = {"all": contract.SEGMENTS, "right": contract.RIGHT_LEG_SEGMENTS,
               "left": ("pelvis",) + tuple(s for s in contract.SEGMENTS if s.endswith("_l"))}
    if text in presets:
        return list(presets[text])
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise LaunchArgumentError("launch argument 'segments' is empty")
    for name in names:
        if name not in contract.SEGMENTS:
            raise LaunchArgumentError(f"launch argument 'segments': {name!r} is not one of "
                                      f"{', '.join(contract.SEGMENTS)} (or all, right, left)")
    if len(set(names)) != len(names):
        raise LaunchArgumentError(f"launch argument 'segments': a segment is given twice in {text!r}")
    return names


def board_ids(text: str, segs) -> list:
    """``board_ids:=1,2,3,4`` in the order of ``segs``; empty → the default id of each segment."""
    text = str(text).strip()
    if not text:
        return [DEFAULT_BOARD_IDS[s] for s in segs]
    try:
        ids = [int(x) for x in text.split(",")]
    except ValueError:
        raise LaunchArgumentError(f"launch argument 'board_ids' = {text!r}: comma-separated integers") from None
    if len(ids) != len(segs):
        raise LaunchArgumentError(f"launch argument 'board_ids' has {len(ids)} ids for {len(segs)} segments "
                                  f"({', '.join(segs)})")
    if len(set(ids)) != len(ids) or not all(contract.BOARD_ID_MIN <= b <= contract.BOARD_ID_MAX for b in ids):
        raise LaunchArgumentError(f"launch argument 'board_ids' = {text!r}: ids must be distinct, in "
                                  f"{contract.BOARD_ID_MIN}..{contract.BOARD_ID_MAX}")
    return ids


def flag(text: str, name: str) -> bool:
    """``true``/``false`` (also 1/0, yes/no, on/off) → bool."""
    value = str(text).strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise LaunchArgumentError(f"launch argument '{name}' = {text!r}: true or false")


def number(text: str, name: str, lo: float, hi: float) -> float:
    """A finite number within ``[lo, hi]``."""
    try:
        value = float(text)
    except ValueError:
        raise LaunchArgumentError(f"launch argument '{name}' = {text!r}: not a number") from None
    if not lo <= value <= hi:
        raise LaunchArgumentError(f"launch argument '{name}' = {text!r}: outside [{lo:g}, {hi:g}]")
    return value


def integer(text: str, name: str, lo: int, hi: int) -> int:
    """An integer within ``[lo, hi]``."""
    try:
        value = int(str(text).strip())
    except ValueError:
        raise LaunchArgumentError(f"launch argument '{name}' = {text!r}: not an integer") from None
    if not lo <= value <= hi:
        raise LaunchArgumentError(f"launch argument '{name}' = {text!r}: outside [{lo}, {hi}]")
    return value


def non_empty(text: str, name: str) -> str:
    value = str(text).strip()
    if not value:
        raise LaunchArgumentError(f"launch argument '{name}' is empty")
    return value


def params_file(text: str, package: str, default_name: str) -> str:
    """The parameters file of a node: ``text`` if given (must be a readable file), else the
    package's installed ``config/<default_name>``."""
    if str(text).strip():
        path = os.path.expanduser(str(text).strip())
        if not os.path.isfile(path):
            raise LaunchArgumentError(f"parameters file {path!r}: no such file")
        return path
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory(package), "config", default_name)


def calibration_file(directory: str, board_id: int) -> str:
    """``<directory>/board_<id>.yaml`` (calibration sensor_calibration's output), or '' without a
    directory; a directory given without that board's file is refused (the bridge would
    otherwise run on the nominal scale unnoticed)."""
    if not str(directory).strip():
        return ""
    path = os.path.join(os.path.expanduser(str(directory).strip()), f"board_{board_id}.yaml")
    if not os.path.isfile(path):
        raise LaunchArgumentError(f"launch argument 'sensor_calibration_dir': {path} does not exist "
                                  f"(calibrate board {board_id} first, or leave the argument empty)")
    return path


# The arguments the rig's launch files declare alike: name → (default, description).
SEGMENTS_ARGUMENT = ("pelvis,thigh_r,shank_r,foot_r", "worn segments in rig order (or all, right, left)")
BOARD_IDS_ARGUMENT = ("", "board id per segment, same order (empty: pelvis 1, thigh_r 2, ... foot_l 7)")


def can_arguments(channel: str) -> dict:
    """The ``interface`` (default ``socketcan``) and ``channel`` arguments of a launch file on one CAN bus."""
    return {"interface": ("socketcan", "python-can interface"), "channel": (channel, "python-can channel")}


def params_file_argument(package: str, default_name: str, node: str = "") -> tuple:
    """The ``params_file`` argument of a node (by default named like its file) whose parameters
    default to ``<package>/config/<default_name>`` (read with :func:`params_file`)."""
    owner = f"{package}'" if package.endswith("s") else f"{package}'s"
    node = node or os.path.splitext(default_name)[0]
    return ("", f"{node} parameters file (empty: {owner} config/{default_name})")


def launch_description(arguments: dict, actions):
    """A launch description declaring ``arguments`` (name → ``(default, description)``) and
    returning ``actions(arg)``, ``arg`` the arguments' string values by name, when launched."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration

    def perform(context):
        return actions({name: LaunchConfiguration(name).perform(context) for name in arguments})
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, (default, text) in arguments.items()]
        + [OpaqueFunction(function=perform)])


def text_parameter(value):
    """A string parameter kept a string (launch_ros reads a plain one as YAML: '007' → 7, 'off' → false)."""
    from launch_ros.parameter_descriptions import ParameterValue
    return ParameterValue(value, value_type=str)


__all__ = ["DEFAULT_BOARD_IDS", "LaunchArgumentError", "segments", "board_ids", "flag", "number", "integer",
           "non_empty", "params_file", "calibration_file", "SEGMENTS_ARGUMENT", "BOARD_IDS_ARGUMENT",
           "can_arguments", "params_file_argument", "launch_description", "text_parameter"]
