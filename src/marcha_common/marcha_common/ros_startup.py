"""How a marcha process starts and ends as a ROS 2 program: its ROS arguments, its node, its signals.

* :func:`split_ros_args` / :func:`check_ros_args` / :func:`init_ros`: a command's own
  arguments kept away from rcl, rcl's argument errors (``-p name:=``, a missing, binary or
  unparsable ``--params-file``) as one :class:`~marcha_common.parameters.ParameterError` line.
* :func:`build_node`, :func:`check_unknown_parameters`: a node's parameters refused in one
  line, including rclpy's own and those the node does not declare.
* :class:`StopOnSignals`: SIGINT/SIGTERM stop the spin loop through a flag, so nodes are
  destroyed while their context still works.
* :func:`run_node` / :func:`node_main`: the standard ``main`` of every node.

"""
from __future__ import annotations

import os
import sys

from marcha_common.cli_args import CliError
from marcha_common.executors import DEFAULT_EXECUTOR, make_executor, spin_until_shutdown
from marcha_common.fastpath import prepare_for_streaming
from marcha_common.parameters import ParameterError, rclpy_parameter_reason


def default_environment() -> None:
    """Keep DDS on loopback unless the user chose otherwise."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _ros_option_values(args, options) -> list:
    """The values of ``options`` (e.g. ``--params-file``) in the ``--ros-args`` parts of ``args``."""
    values, in_ros = [], False
    args = list(args or [])
    for i, a in enumerate(args):
        if a == "--ros-args":
            in_ros = True
        elif a == "--":
            in_ros = False
        elif in_ros and a in options and i + 1 < len(args):
            values.append(args[i + 1])
    return values


def _ros_args_files(args) -> list:
    """The ``--params-file`` paths among the ``--ros-args`` part of ``args``."""
    return _ros_option_values(args, ("--params-file",))


def rcl_error_line(exc) -> str:
    """rcl's error text without its C source locations (``, at /path/x.c:123``), on one line."""
    import re
    text = " ".join(str(exc).split())
    text = re.sub(r",? at /\S+?\.c(pp)?:\d+", "", text)
    for noise in ("Error: error not set", "failed to initialize rcl: ", "Failed to parse ROS arguments: "):
        text = text.replace(noise, "")
    return text.strip(" ,.") or type(exc).__name__


def split_ros_args(argv) -> tuple:
    """``(own arguments, argv for rclpy.init)``: a command's own arguments are those outside
    ``--ros-args ... [--]``; rclpy gets the program name and the ROS part only, so none of
    the command's own values (``--remap a:=b``) is taken for a ROS argument."""
    argv = list(argv or [])
    own, ros, in_ros = [], argv[:1], False
    for a in argv[1:]:
        if a == "--ros-args":
            in_ros = True
            ros.append(a)
        elif in_ros and a == "--":
            in_ros = False
        elif in_ros:
            ros.append(a)
        else:
            own.append(a)
    return own, ros


_CONTEXT_ARGS = {}   # id(context) -> the arguments init_ros gave it (its parameters files)


def check_params_files(args) -> None:
    """Each ``--params-file`` after ``--ros-args`` must be a readable UTF-8 text file
    (rcl's own message for a missing or binary one is a YAML parser error)."""
    from marcha_common.cli_args import read_text_file
    for path in _ros_args_files(args):
        read_text_file(path, "--params-file")


def check_ros_args(argv) -> None:
    """Parse ``argv``'s ROS arguments as ``rclpy.init`` would (without rcl's ERROR log line),
    and check its parameters files; a :class:`ParameterError` names the problem."""
    from rclpy.utilities import remove_ros_args

    check_params_files(argv)
    try:
        remove_ros_args(list(argv))
    except Exception as exc:
        raise ParameterError(f"ROS arguments: {rcl_error_line(exc)}") from None


def init_ros(args=None, context=None, signal_handlers: bool = True) -> None:
    """``rclpy.init`` whose argument errors are a :class:`ParameterError` (one line).

    The parameters files named after ``--ros-args`` are read first, so a missing, binary
    or undecodable one is named plainly. With ``signal_handlers=False`` rclpy installs
    none: SIGINT stays Python's ``KeyboardInterrupt`` (used by :func:`run_node`).
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    check_ros_args(sys.argv if args is None else args)
    options = SignalHandlerOptions.ALL if signal_handlers else SignalHandlerOptions.NO
    try:
        rclpy.init(args=args, context=context, signal_handler_options=options)
    except Exception as exc:  # RCLError, and rclpy's own argument errors
        raise ParameterError(f"ROS arguments: {rcl_error_line(exc)}") from None
    ctx = context if context is not None else rclpy.utilities.get_default_context()
    _CONTEXT_ARGS[id(ctx)] = list(sys.argv if args is None else args)


def _wildcard_parameter_names(files) -> set:
    """Parameter names set for every node (``/**`` sections) in the parameters files."""
    import yaml
    names = set()
    for path in files:
        try:
            with open(path, encoding="utf-8") as f:
                doc = yaml.safe_load(f) or {}
        except (OSError, ValueError, yaml.YAMLError):
            continue
        for node_name, section in (doc.items() if isinstance(doc, dict) else ()):
            if "*" in str(node_name) and isinstance(section, dict):
                names.update((section.get("ros__parameters") or {}).keys())
    return names


def _global_parameter_rules(args) -> set:
    """Names of the ``-p name:=value`` rules among ``args``' ROS arguments that name no node
    (``-p node:name:=value`` does): rcl gives those to every node of the process."""
    lhs = (rule.split(":=", 1)[0] for rule in _ros_option_values(args, ("-p", "--param")))
    return {name for name in lhs if ":" not in name}


_COMPOSED = set()   # contexts composing several nodes (None: every context of this process)


def compose_nodes(context=None) -> None:
    """``context`` (default: every context of this process, as ``validation graph``) holds
    several nodes: a parameter given to all of them (``-p name:=v`` or a ``/**:`` section)
    need only be declared by one; :func:`check_shared_parameters` then refuses the names
    that none declares. :func:`end_composition` undoes it for a private context."""
    _COMPOSED.add(None if context is None else id(context))


def end_composition(context) -> None:
    _COMPOSED.discard(id(context))


def _shared_names(args, context=None) -> set:
    """Names given to every node of a context composing several (none in a one-node process:
    there a ``/**:`` section or a ``-p`` rule is that node's alone, and a name it does not
    declare is a typo)."""
    if None not in _COMPOSED and (context is None or id(context) not in _COMPOSED):
        return set()
    return _wildcard_parameter_names(_ros_args_files(args)) | _global_parameter_rules(args)


def check_unknown_parameters(node, args=None) -> None:
    """Refuse parameters given to ``node`` that it does not declare (a typo is never silent).

    In a process composing several nodes, names set for every node (``/**:`` in a parameters
    file, ``-p name:=value``) are checked once all the nodes exist
    (:func:`check_shared_parameters`). A node alone in its process (``ros2 run``, a launch
    file's ``Node``, whose ``parameters=[{...}]`` become a ``/**:`` file) refuses them at once.
    """
    overrides = getattr(node, "_parameter_overrides", None) or {}
    unknown = sorted(n for n in overrides if not node.has_parameter(n))
    if not unknown:
        return
    if args is None:
        args = _CONTEXT_ARGS.get(id(node.context), sys.argv)
    shared = _shared_names(args, node.context)
    unknown = [n for n in unknown if n not in shared]
    if unknown:
        raise ParameterError(f"node '{node.get_name()}' has no parameter {', '.join(repr(n) for n in unknown)}")


def check_shared_parameters(nodes, args=None) -> None:
    """In a process composing ``nodes``: refuse a ``-p name:=value`` or a ``/**:`` entry of a
    parameters file that none of them declares."""
    nodes = list(nodes)
    if not nodes:
        return
    if args is None:
        args = _CONTEXT_ARGS.get(id(nodes[0].context), sys.argv)
    shared = _global_parameter_rules(args) | _wildcard_parameter_names(_ros_args_files(args))
    unused = sorted(n for n in shared if not any(nd.has_parameter(n) for nd in nodes))
    if unused:
        raise ParameterError(f"no node of this graph has a parameter {', '.join(repr(n) for n in unused)}")


class StopOnSignals:
    """Context manager: SIGINT and SIGTERM set :attr:`requested` (and remember which came)
    instead of raising, while the block runs; the previous handlers come back at its end.

    A ``KeyboardInterrupt`` raised inside an executor's callback is caught and logged by
    rclpy's executors (the EventsExecutor logs it FATAL and spins on), and rclpy's own
    handlers shut the context down before the nodes are destroyed (their last log lines
    then fail to reach ``/rosout``). A flag that the spin loop checks does neither; a
    second signal during the clean-up changes nothing.
    """

    def __init__(self):
        import threading
        self.requested = threading.Event()
        self.signum = None

    def _on_signal(self, signum, _frame):
        if self.signum is None:
            self.signum = signum
        self.requested.set()

    def __enter__(self):
        import signal
        self._previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        import signal
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        return False

    @property
    def interrupted(self) -> bool:
        """True when it was SIGINT (Ctrl-C)."""
        import signal
        return self.signum == signal.SIGINT


def build_node(node_factory):
    """``node_factory()``, with rclpy's own refusals of a parameter given to every node
    (``use_sim_time``, ``start_type_description_service``, raised while ``Node.__init__``
    declares them) turned into a :class:`ParameterError` like the node's own."""
    from rclpy.exceptions import ParameterException
    try:
        return node_factory()
    except ParameterException as exc:
        name = getattr(exc, "parameter_name", None) or " ".join(str(exc).split()).rsplit(": ", 1)[-1]
        raise ParameterError(f"parameter '{name}': {rclpy_parameter_reason(exc, name)}") from None


def run_node(node_factory, args=None, executor_kind: str = DEFAULT_EXECUTOR, freeze_heap: bool = True) -> int:
    """Standard ``main`` body: init, build the node, spin, shut down cleanly; the exit code.

    ``executor_kind``: :func:`~marcha_common.executors.make_executor`'s ``kind``. ``freeze_heap``:
    :func:`~marcha_common.fastpath.prepare_for_streaming` once the node is built.

    rcl argument errors (``-p name:=``, a missing or binary ``--params-file``), a
    :class:`ParameterError` at construction and parameters the node does not declare
    print one ``error:`` line and give 2. SIGINT and SIGTERM stop the node (0) through
    :class:`StopOnSignals`: the node is destroyed (a recorder closes its bag, and logs it
    to ``/rosout``) before the context shuts down.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    default_environment()
    try:
        init_ros(args, signal_handlers=False)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    node = None
    executor = None
    code = 0
    with StopOnSignals() as stop:
        try:
            node = build_node(node_factory)
            check_unknown_parameters(node, args)
            executor = make_executor(kind=executor_kind)
            executor.add_node(node)
            if freeze_heap:
                prepare_for_streaming()   # opt-in: see marcha_common.fastpath
            spin_until_shutdown(executor, stop=stop.requested)
        except ParameterError as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = 2
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            # A shutdown from elsewhere while the node is still being built shuts the context
            # down under it (rclpy raises from whatever call it was in): that is a normal stop.
            if rclpy.ok():
                raise
        finally:
            try:
                if executor is not None:
                    executor.shutdown(timeout_sec=1.0)
                if node is not None:
                    node.destroy_node()
            finally:
                if rclpy.ok():
                    rclpy.shutdown()
    return code


def node_main(node_factory, args=None, interrupt_grace_s: float = 1.0) -> None:
    """A node's console entry point: :func:`run_node` under :func:`marcha_common.cli_args.run_cli`
    (no traceback reaches the user; unexpected errors are one line, exit 1)."""
    from marcha_common.cli_args import run_cli

    def _main(argv):
        usage = _node_usage(node_factory, sys.argv if argv is None else argv)
        if usage is not None:
            return usage
        return run_node(node_factory, argv)

    run_cli(_main, args, interrupt_grace_s=interrupt_grace_s)


def _node_usage(node_factory, argv):
    """``--help`` prints the node's description (0); any other argument outside
    ``--ros-args`` is refused (2): a node takes parameters, never starts on a typo."""
    from rclpy.utilities import remove_ros_args

    from marcha_common.cli_args import CliError
    check_params_files(argv)
    try:
        rest = remove_ros_args(list(argv))[1:]
    except Exception as exc:  # rclpy's parser on malformed --ros-args
        raise CliError(f"ROS arguments: {rcl_error_line(exc)}") from None
    prog = os.path.basename(str(argv[0])) if argv else "node"
    if any(a in ("-h", "--help") for a in rest):
        doc = (sys.modules.get(node_factory.__module__).__doc__ or "").strip()
        print(f"usage: ros2 run <package> {prog} [--ros-args -p NAME:=VALUE ... "
              f"--params-file FILE ...]\n\n{doc}\n\nParameters, with their ranges, of a running node: "
              f"ros2 param describe <node> <name>")
        return 0
    if rest:
        raise CliError(f"{prog}: unexpected argument {rest[0]!r}; a node takes parameters: "
                       f"--ros-args -p NAME:=VALUE")
    return None


__all__ = ["default_environment", "split_ros_args", "check_params_files", "check_ros_args", "init_ros",
           "rcl_error_line", "check_unknown_parameters", "check_shared_parameters", "compose_nodes",
           "end_composition", "StopOnSignals", "build_node", "run_node", "node_main"]
