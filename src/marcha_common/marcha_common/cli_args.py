"""Command-line arguments checked in one place, and one way for a command to end.

Every marcha command-line tool builds its parser from :class:`ArgumentParser` and the
``type=`` factories below, and its console entry point is wrapped by :func:`run_cli`.
A bad value is refused before any work starts, with one line naming the argument and
the problem; nothing ends in a Python traceback.

The argument types (``finite_float``, ``rate_hz``, ``writable_file``...) and the path
checks live in :mod:`marcha_common.cli_checks` and are re-exported here, so a tool
needs only ``from marcha_common import cli_args``.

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
import os
import signal
import sys
import threading
import time
import traceback

from .cli_checks import (  # noqa: F401 - re-exported: one import for every command
    DEFAULT_TEXT_MAX_BYTES, SEED_MAX, CliError, bounded_int, check_range, check_readable_file,
    check_writable_dir, check_writable_file, duration_s, output_dir, finite_float, keyed, name_list,
    read_text_file, read_yaml_file, readable_file, readable_text_file, rate_hz, seed,
    writable_dir, writable_file)
from .cli_checks import _one_line

DEBUG_ENV = "MARCHA_DEBUG"
REPORT_TO = "the marcha maintainers"
EXIT_USAGE = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130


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
    if code == EXIT_INTERRUPTED and not debug:
        # The command has cleaned up (its finally blocks ran on the way out); tearing the
        # interpreter down (freeing every array of a long run) can take seconds more.
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        # multiprocessing's own exit hook still runs (workers joined, their semaphores
        # released), or its resource tracker warns of leaked semaphores after the exit.
        mp_exit = getattr(sys.modules.get("multiprocessing.util"), "_exit_function", None)
        if mp_exit is None and "multiprocessing.util" in sys.modules:
            sys.exit(code)
        if mp_exit is not None:
            mp_exit()
        os._exit(code)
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
           "writable_dir", "check_readable_file", "read_text_file", "read_yaml_file", "check_writable_file",
           "check_writable_dir", "output_dir", "ignore_sigint", "sigint_blocked", "console_main", "describe_unexpected",
           "debug_enabled", "DEBUG_ENV", "SEED_MAX", "DEFAULT_TEXT_MAX_BYTES"]
