"""Command-line arguments checked in one place, and one way for a command to end.

Every marcha command-line tool builds its parser from :class:`ArgumentParser` and the
``type=`` factories below, and its console entry point is wrapped by :func:`run_cli`.
A bad value is refused before any work starts, with one line naming the argument and
the problem; nothing ends in a Python traceback.

Argument types (argparse ``type=`` factories; each returns a callable)
-----------------------------------------------------------------------
finite_float(lo, hi, lo_open=False, hi_open=False, unit="")
    A finite ``float`` in a closed (or half-open) range; ``nan`` and ``inf`` refused.
bounded_int(lo, hi)
    A decimal integer in ``[lo, hi]`` (``1.5`` and ``1e3`` refused).
duration_s(hi, allow_zero=False)
    Seconds, ``(0, hi]`` (``[0, hi]`` with ``allow_zero``).
rate_hz(lo, hi)
    Hertz, ``(0, hi]`` unless ``lo`` is given.
seed()
    A random seed, ``[0, 2**32 - 1]`` (what numpy's generators take).
keyed(value_type, keys=None)
    ``KEY=VALUE``, returning ``(key, value)``; ``keys`` restricts the names.
name_list(choices=None, min_items=1)
    A comma-separated list of distinct names (``--stages ,`` is refused).
readable_file(max_bytes=None)
    An existing regular file that can be opened, at most ``max_bytes``.
readable_text_file(max_bytes=DEFAULT_TEXT_MAX_BYTES)
    As above, and UTF-8 text (a binary or undecodable file is one clear line).
writable_file(overwrite=False) / writable_dir(exists_ok=False)
    An output path whose parent exists and is writable (probed by creating a file,
    so a read-only mount or a full disk is found too), which is not an existing
    directory (files) and does not exist yet unless allowed.

The same checks are plain functions for code that gets paths elsewhere (a node's
parameter, a YAML manifest): :func:`check_readable_file`, :func:`read_text_file`,
:func:`check_writable_file`, :func:`check_writable_dir`. They raise :class:`CliError`.

Ending a command
----------------
``run_cli(main, argv=None, expected=(), interrupt_grace_s=1.0)`` calls ``main(argv)``
and exits with

* ``main``'s return value (``None`` → 0) or its ``SystemExit`` code;
* 2 and ``error: <one line>`` on stderr for an expected error: :class:`CliError`
  (and its subclasses, among them ``marcha_common.parameters.ParameterError``),
  ``OSError`` (a missing, unreadable or full file) and the classes in ``expected``;
* 130 and ``interrupted`` on stderr for SIGINT (Ctrl-C). A SIGINT also starts a
  watchdog: if the command has not ended ``interrupt_grace_s`` seconds later (a
  thread stuck in a C call, a slow clean-up) the process ends with 130 anyway.
  Exceptions raised in other threads print one line, never a traceback;
* 1 and one line naming an unexpected exception, its place and where to report it.

With ``MARCHA_DEBUG=1`` in the environment nothing is hidden: unexpected exceptions
and interrupts show their full traceback.

Worker processes that a command starts (``concurrent.futures.ProcessPoolExecutor``)
get the terminal's SIGINT too; start them inside ``with sigint_blocked():`` (and give
them ``initializer=ignore_sigint``) so only the parent reacts (it shuts the pool down).

Console entry points go through :func:`console_main` (``<package>/_console.py``), which
keeps a Ctrl-C during the imports quiet too.

Examples
--------
>>> from marcha_common import cli_args
>>> ap = cli_args.ArgumentParser(prog="tool")
>>> _ = ap.add_argument("--rate", type=cli_args.rate_hz(hi=1000.0), default=100.0)
>>> ap.parse_args(["--rate", "200"]).rate
200.0

and in the module's ``main``::

    def main(argv=None):
        cli_args.run_cli(_main, argv, expected=(BagError,))
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
import traceback

DEBUG_ENV = "MARCHA_DEBUG"
REPORT_TO = "the marcha maintainers"
DEFAULT_TEXT_MAX_BYTES = 64 * 1024 * 1024
SEED_MAX = 2 ** 32 - 1
EXIT_USAGE = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130


class CliError(Exception):
    """An expected error of a command: :func:`run_cli` prints ``error: <message>`` and exits 2."""


def debug_enabled() -> bool:
    """True when ``MARCHA_DEBUG`` asks for full tracebacks."""
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


# --- parser ---------------------------------------------------------------------------------

class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are one line on stderr, exit 2.

    (argparse prints the whole usage first; the usage stays available with ``--help``.)
    """

    def error(self, message):  # noqa: D102 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {_one_line(message)} (see --help)\n")


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _fmt(v) -> str:
    return f"{v:.12g}" if isinstance(v, float) else str(v)


def _interval(lo, hi, lo_open, hi_open) -> str:
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    return f"{left}{'-inf' if lo is None else _fmt(lo)}, {'inf' if hi is None else _fmt(hi)}{right}"


# --- numbers ----------------------------------------------------------------------------------

def check_range(value, lo=None, hi=None, *, lo_open=False, hi_open=False, what="", unit=""):
    """Return ``value`` if finite and within the range, else raise :class:`CliError`
    (``what`` names the value in the message)."""
    name = f"{what} = " if what else ""
    if isinstance(value, float) and not math.isfinite(value):
        raise CliError(f"{name}{value!r} is not a finite number")
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and (value >= hi if hi_open else value > hi)
    if below or above:
        u = f" {unit}" if unit else ""
        raise CliError(f"{name}{_fmt(value)}{u} is outside {_interval(lo, hi, lo_open, hi_open)}{u}")
    return value


def _type(fn, name):
    """An argparse type callable with a readable name (argparse names it in its message)."""
    def convert(text):
        try:
            return fn(text)
        except CliError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    convert.__name__ = name
    return convert


def finite_float(lo=None, hi=None, *, lo_open=False, hi_open=False, unit=""):
    """argparse type: a finite float in the range (``nan``/``inf`` refused)."""
    def parse(text):
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise CliError(f"{text!r} is not a number") from None
        return check_range(value, lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)
    return _type(parse, "number")


def bounded_int(lo=None, hi=None):
    """argparse type: a decimal integer in ``[lo, hi]``."""
    def parse(text):
        try:
            value = int(str(text).strip(), 10)
        except (TypeError, ValueError):
            raise CliError(f"{text!r} is not an integer") from None
        return check_range(value, lo, hi)
    return _type(parse, "integer")


def duration_s(hi=24 * 3600.0, *, allow_zero=False):
    """argparse type: a duration in seconds, ``(0, hi]`` (``[0, hi]`` with ``allow_zero``)."""
    return finite_float(0.0, hi, lo_open=not allow_zero, unit="s")


def rate_hz(lo=0.0, hi=10_000.0):
    """argparse type: a rate in Hz, ``(lo, hi]`` with an open lower end at 0."""
    return finite_float(lo, hi, lo_open=lo == 0.0, unit="Hz")


def seed():
    """argparse type: a random seed in ``[0, 2**32 - 1]``."""
    return bounded_int(0, SEED_MAX)


def keyed(value_type, keys=None, check_key=None):
    """argparse type: ``KEY=VALUE`` → ``(key, value_type(VALUE))``; ``keys`` lists the allowed
    keys, or ``check_key(key)`` raises ``ValueError`` with the reason."""
    def parse(text):
        key, sep, raw = str(text).partition("=")
        key = key.strip()
        if not sep or not key:
            raise CliError(f"{text!r} is not KEY=VALUE")
        if keys is not None and key not in keys:
            raise CliError(f"{key!r} is not one of {', '.join(keys)}")
        if check_key is not None:
            try:
                check_key(key)
            except ValueError as exc:
                raise CliError(str(exc)) from None
        try:
            return key, value_type(raw)
        except argparse.ArgumentTypeError as exc:
            raise CliError(f"{key}: {exc}") from None
    return _type(parse, "KEY=VALUE")


def name_list(choices=None, min_items=1):
    """argparse type: comma-separated distinct names (empty items refused)."""
    def parse(text):
        names = [n.strip() for n in str(text).split(",")]
        if any(not n for n in names) or len(names) < min_items:
            raise CliError(f"{text!r} is not a comma-separated list of at least {min_items} name(s)")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise CliError(f"{', '.join(dup)} given twice in {text!r}")
        unknown = [n for n in names if choices is not None and n not in choices]
        if unknown:
            raise CliError(f"{', '.join(unknown)} not one of {', '.join(choices)}")
        return names
    return _type(parse, "list")


# --- files ------------------------------------------------------------------------------------

def check_readable_file(path, what="file", max_bytes=None) -> str:
    """Return ``path`` if it is an existing regular file that opens, at most ``max_bytes``."""
    path = os.fspath(path)
    if not path:
        raise CliError(f"{what}: empty path")
    if not os.path.exists(path):
        raise CliError(f"cannot read {what} {path}: no such file")
    if os.path.isdir(path):
        raise CliError(f"cannot read {what} {path}: is a directory, not a file")
    try:
        with open(path, "rb"):
            pass
        size = os.path.getsize(path)
    except OSError as exc:
        raise CliError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    if max_bytes is not None and size > max_bytes:
        raise CliError(f"{what} {path}: {size} bytes, larger than the {max_bytes} accepted")
    return path


def read_text_file(path, what="file", max_bytes=DEFAULT_TEXT_MAX_BYTES) -> str:
    """The UTF-8 text of ``path``; a missing, binary, oversized or undecodable file raises :class:`CliError`."""
    check_readable_file(path, what, max_bytes)
    try:
        with open(path, "rb") as f:
            data = f.read() if max_bytes is None else f.read(max_bytes + 1)
    except OSError as exc:
        raise CliError(f"{what} {path}: {exc.strerror or exc}") from None
    if b"\0" in data:
        raise CliError(f"{what} {path}: is a binary file, not text")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise CliError(f"{what} {path}: not UTF-8 text (undecodable byte at line {line})") from None



def read_yaml_file(path, what="file", max_bytes=DEFAULT_TEXT_MAX_BYTES):
    """The parsed YAML document of ``path``; unreadable text (see :func:`read_text_file`) or
    invalid YAML raises :class:`CliError` naming the file."""
    import yaml
    text = read_text_file(path, what, max_bytes)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CliError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None

def _probe_dir(directory, what):
    """Create and remove a file in ``directory``: the only sure test of writability
    (permissions, a read-only mount, a full disk; root passes ``os.access`` everywhere)."""
    probe = os.path.join(directory, f".marcha-write-probe-{os.getpid()}-{threading.get_ident()}")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, b"\0")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise CliError(f"{what}: cannot write in {directory}: {exc.strerror or exc}") from None


def _check_parent(path, what):
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CliError(f"{what} {path}: folder {parent} does not exist")
    _probe_dir(parent, f"{what} {path}")


def check_writable_file(path, what="output", overwrite=False) -> str:
    """Return ``path`` if a file can be written there: parent writable, not a directory,
    not existing unless ``overwrite``. Raises :class:`CliError`."""
    path = os.fspath(path)
    if not path:
        raise CliError(f"{what}: empty path")
    if os.path.isdir(path):
        raise CliError(f"{what} {path}: is a directory")
    if os.path.lexists(path) and not overwrite:
        raise CliError(f"{what} {path}: already exists")
    if os.path.exists(path) and not os.path.isfile(path):
        raise CliError(f"{what} {path}: is not a regular file")
    _check_parent(path, what)
    return path


def check_writable_dir(path, what="output folder", exists_ok=False, create=False) -> str:
    """Return ``path`` if a folder can be written there.

    A missing folder needs a writable parent (and is made with ``create``); an existing
    one is refused unless ``exists_ok``, and is then probed itself.
    """
    path = os.fspath(path)
    if not path:
        raise CliError(f"{what}: empty path")
    if os.path.lexists(path):
        if not os.path.isdir(path):
            raise CliError(f"{what} {path}: exists and is not a folder")
        if not exists_ok:
            raise CliError(f"{what} {path}: already exists")
        _probe_dir(path, f"{what} {path}")
        return path
    _check_parent(path, what)
    if create:
        try:
            os.makedirs(path)
        except OSError as exc:
            raise CliError(f"{what} {path}: {exc.strerror or exc}") from None
    return path


def readable_file(max_bytes=None):
    """argparse type: an existing regular file at most ``max_bytes``."""
    return _type(lambda p: check_readable_file(p, "file", max_bytes), "file")


def readable_text_file(max_bytes=DEFAULT_TEXT_MAX_BYTES):
    """argparse type: a UTF-8 text file (checked by reading it once); returns the path."""
    def parse(p):
        read_text_file(p, "file", max_bytes)
        return p
    return _type(parse, "text file")


def writable_file(overwrite=False):
    """argparse type: an output file path (see :func:`check_writable_file`)."""
    return _type(lambda p: check_writable_file(p, "output", overwrite), "output file")


def writable_dir(exists_ok=False):
    """argparse type: an output folder path (see :func:`check_writable_dir`)."""
    return _type(lambda p: check_writable_dir(p, "output folder", exists_ok), "output folder")


# --- ending -----------------------------------------------------------------------------------

def ignore_sigint() -> None:
    """For worker processes: the terminal's SIGINT reaches the whole process group; only
    the parent should react (it shuts its workers down)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class sigint_blocked:
    """Context manager: SIGINT blocked in this thread while child processes are started.

    A blocked mask survives fork and exec, so a worker started inside (multiprocessing
    ``spawn``) never gets the terminal's Ctrl-C, not even while it imports; the parent
    shuts it down. The signal still reaches the parent through its other threads, or
    when the block ends.
    """

    def __enter__(self):
        self._old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        return self

    def __exit__(self, *exc):
        signal.pthread_sigmask(signal.SIG_SETMASK, self._old)
        return False


def _exit_interrupted(_signum, _frame):
    _err("interrupted")
    os._exit(EXIT_INTERRUPTED)


def console_main(target: str):
    """Import and call ``"package.module:function"`` (a console entry point's command) with
    a Ctrl-C during the imports (rclpy, numpy, scipy: a second or more, before
    :func:`run_cli` takes over) ending the process quietly: ``interrupted``, exit 130.

    Each package's ``_console.py`` has one function per executable calling this; its
    ``setup.py`` names those functions."""
    module_name, _, func_name = target.partition(":")
    if not debug_enabled() and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _exit_interrupted)
    import importlib
    func = getattr(importlib.import_module(module_name), func_name)
    # The quiet exit stays until run_cli, inside its try, installs Python's own handler.
    return func()


def _err(line: str) -> None:
    try:
        sys.stderr.write(line.rstrip("\n") + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass


def _where(exc) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    if not tb:
        return ""
    frame = tb[-1]
    return f" at {os.path.basename(frame.filename)}:{frame.lineno} in {frame.name}"


def describe_unexpected(exc) -> str:
    """One line for an unexpected exception: its type, message, place and where to report it."""
    return (f"internal error: {type(exc).__name__}: {_one_line(exc) or '(no message)'}{_where(exc)}; "
            f"please report it to {REPORT_TO} with the command and its output under {DEBUG_ENV}=1")


def _thread_hook(args):
    if args.exc_type in (SystemExit,) or issubclass(args.exc_type, KeyboardInterrupt):
        return
    if debug_enabled():
        sys.__excepthook__(args.exc_type, args.exc_value, args.exc_traceback)
        return
    name = args.thread.name if args.thread is not None else "a thread"
    if isinstance(args.exc_value, (CliError, OSError)):
        _err(f"error: {_one_line(args.exc_value)} (in {name})")
    else:
        _err(f"error: {describe_unexpected(args.exc_value)} (in {name})")


class _InterruptWatchdog:
    """Ends the process ``grace_s`` after the first SIGINT if it has not ended by then.

    The C-level signal handler writes to a wakeup pipe at once, even while the main
    thread is stuck in a long call; a daemon thread waiting on that pipe does the rest.
    """

    def __init__(self, grace_s: float):
        self.grace_s = float(grace_s)
        self.reported = False
        self._armed = False
        try:
            r, w = os.pipe()
            os.set_blocking(w, False)
            signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        except (ValueError, OSError):   # not the main thread, or no pipes: no watchdog
            return
        self._r = r
        threading.Thread(target=self._wait, name="sigint-watchdog", daemon=True).start()

    def _wait(self):
        while True:
            try:
                data = os.read(self._r, 64)
            except OSError:
                return
            if not data:
                return
            if signal.SIGINT in data and not self._armed:
                self._armed = True
                time.sleep(self.grace_s)
                if not self.reported:
                    _err("interrupted")
                try:
                    sys.stdout.flush()
                except (OSError, ValueError):
                    pass
                os._exit(EXIT_INTERRUPTED)


def run_cli(main, argv=None, expected=(), interrupt_grace_s: float = 1.0, exit_process: bool = True):
    """Run ``main(argv)`` as a console command and exit; see the module docstring.

    Parameters
    ----------
    main : callable
        The command's body, ``main(argv) -> int | None``.
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``, as ``main`` reads them itself).
    expected : tuple of exception classes
        Errors of the command's own domain (``BagError``...) that end it with exit 2.
    interrupt_grace_s : float
        Seconds a SIGINT leaves for clean-up before the process ends anyway.
    exit_process : bool
        False: return the exit code instead of exiting (a ``main(argv) -> int`` that
        tests call in-process; ``sys.exit(main())`` in the console script still exits).

    Returns
    -------
    int
        The exit code, when ``exit_process`` is False.
    """
    debug = debug_enabled()
    expected = (CliError, OSError) + tuple(expected)
    code = 0
    watchdog = None
    try:
        # Inside the try: a Ctrl-C while the handler and the watchdog are being set up is an
        # interrupt like any other (until here, console_main's quiet exit answers it).
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.default_int_handler)
        threading.excepthook = _thread_hook
        watchdog = _watchdog(interrupt_grace_s)
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    except KeyboardInterrupt:
        if debug:
            raise
        _stop_reacting_to_sigint(watchdog)
        code = EXIT_INTERRUPTED
    except BrokenPipeError:
        # Output piped into a reader that left (``| head``): nothing more to say.
        _silence_stdout()
        code = 0
    except expected as exc:
        if debug and not isinstance(exc, CliError):
            traceback.print_exc()
        _err(f"error: {_one_line(exc) or type(exc).__name__}")
        code = EXIT_USAGE
    except Exception as exc:  # noqa: BLE001 - the last line of defence
        if debug:
            raise
        _err(f"error: {describe_unexpected(exc)}")
        code = EXIT_INTERNAL
    if code is None:
        code = 0
    elif not isinstance(code, int):
        _err(f"error: {code}")
        code = EXIT_USAGE
    if code == EXIT_INTERRUPTED and not debug:
        _stop_reacting_to_sigint(watchdog, say=False)    # the command said it (or it was said above)
    _flush_quietly()
    if not exit_process:
        if watchdog is not None:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        return code
    sys.exit(code)


_WATCHDOG = []


def _watchdog(grace_s):
    """The process's one interrupt watchdog (main thread only), its grace set to ``grace_s``."""
    if threading.current_thread() is not threading.main_thread():
        return None
    if not _WATCHDOG:
        _WATCHDOG.append(_InterruptWatchdog(grace_s))
    dog = _WATCHDOG[0]
    dog.grace_s, dog.reported = float(grace_s), False
    return dog


def _stop_reacting_to_sigint(watchdog, say=True):
    """After the first interrupt: say so once, and let a second Ctrl-C not interrupt the clean-up."""
    if watchdog is not None and watchdog.reported:
        return
    if say:
        _err("interrupted")
    if watchdog is not None:
        watchdog.reported = True
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        pass


def _silence_stdout():
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _flush_quietly():
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        _silence_stdout()


__all__ = ["CliError", "ArgumentParser", "run_cli", "check_range", "finite_float", "bounded_int", "duration_s",
           "rate_hz", "seed", "keyed", "name_list", "readable_file", "readable_text_file", "writable_file",
           "writable_dir", "check_readable_file", "read_text_file", "check_writable_file", "check_writable_dir",
           "ignore_sigint", "sigint_blocked", "console_main", "describe_unexpected", "debug_enabled", "DEBUG_ENV",
           "SEED_MAX"]
