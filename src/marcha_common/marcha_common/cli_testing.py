"""Running marcha's commands as a user does, for the packages' command-line tests.

:func:`command` builds the argv of an executable run through its console entry point
(``<package>._console``, as ``ros2 run`` runs it); :func:`run` runs it and returns a
:class:`Result`; :func:`assert_refused` is the contract of a refusal (exit 2, exactly one
line on stderr, no traceback anywhere); :func:`interrupt` sends SIGINT to a running
command's process group, as a terminal's Ctrl-C does, and measures how long it takes
to end; :func:`stop_process` ends a process a test started.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass


@dataclass
class Result:
    """A finished command: exit code, stdout and stderr text, wall time (s)."""
    returncode: int
    stdout: str
    stderr: str
    seconds: float = 0.0


def command(package: str, executable: str, *args) -> list:
    """argv running ``package``'s ``executable`` through its console entry point."""
    code = (f"import sys; sys.argv[0] = {executable!r}; from {package}._console import {executable} as m; "
            f"sys.exit(m())")
    return [sys.executable, "-c", code, *map(str, args)]


def environment(**extra) -> dict:
    """The test's environment (its DDS domain) with loopback discovery and no debug output."""
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.pop("MARCHA_DEBUG", None)
    env.update({k: str(v) for k, v in extra.items()})
    return env


def run(argv, timeout: float = 60.0, cwd=None, **env) -> Result:
    """Run ``argv`` to its end (stdin closed)."""
    t0 = time.monotonic()
    out = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=cwd,
                         stdin=subprocess.DEVNULL, env=environment(**env))
    return Result(out.returncode, out.stdout, out.stderr, time.monotonic() - t0)


def assert_refused(result: Result, *needles) -> str:
    """Exit 2, one line on stderr (containing each of ``needles``), no traceback; the line."""
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in result.stderr + result.stdout, result.stderr[-3000:]
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert len(lines) == 1, result.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def assert_no_traceback(result: Result) -> None:
    assert "Traceback" not in result.stderr + result.stdout, result.stderr[-3000:]
    assert "Exception in" not in result.stderr, result.stderr[-3000:]


def interrupt(argv, after_s: float = None, ready=None, timeout: float = 30.0, cwd=None, **env) -> Result:
    """Start ``argv`` in a new process group, SIGINT the group once ``ready(stdout+stderr so
    far)`` is true (or after ``after_s``), and wait; ``seconds`` is the time from the signal
    to the end of the command."""
    import tempfile
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, cwd=cwd,
                                env=environment(**env), start_new_session=True)
        deadline = time.monotonic() + timeout
        try:
            if after_s is not None:
                time.sleep(after_s)
            while ready is not None and time.monotonic() < deadline and proc.poll() is None:
                out.flush()
                err.flush()
                if ready(_text(out) + _text(err)):
                    break
                time.sleep(0.05)
            assert proc.poll() is None, f"ended before the signal: {_text(err)[-2000:]}"
            t0 = time.monotonic()
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=timeout)
            seconds = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        # Children in the group (workers, stages) must end too and print nothing after.
        time.sleep(0.3)
        return Result(proc.returncode, _text(out), _text(err), seconds)


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """End ``proc`` with SIGTERM, or SIGKILL if it is still running ``timeout_s`` later; reaped either way."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _text(f) -> str:
    f.seek(0)
    return f.read()
