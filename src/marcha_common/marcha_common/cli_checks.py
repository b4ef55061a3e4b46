"""Argument values and paths checked in one place: the validators of every marcha command.

:mod:`marcha_common.cli_args` builds parsers and ends commands; this module holds what
they check. Everything here is re-exported by :mod:`marcha_common.cli_args`, so
``cli_args.finite_float`` and ``cli_checks.finite_float`` are the same function.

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
:func:`read_yaml_file`, :func:`check_writable_file`, :func:`check_writable_dir`. They
raise :class:`CliError`. :func:`output_dir` creates an output folder for the work inside a
``with`` block and removes it again when that work fails.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import threading

DEFAULT_TEXT_MAX_BYTES = 64 * 1024 * 1024
SEED_MAX = 2 ** 32 - 1


class CliError(Exception):
    """An expected error of a command: :func:`run_cli` prints ``error: <message>`` and exits 2."""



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


@contextlib.contextmanager
def output_dir(path, what="output folder"):
    """Context manager: the output folder ``path``, checked and created (an existing one is
    kept); if the work inside fails or is interrupted, a folder made here is removed again
    with what was written into it, so a refused command leaves nothing behind.

    Parameters
    ----------
    path : str or os.PathLike
        The folder.
    what : str
        Its name in the error message (``"--out"``).

    Yields
    ------
    str
        ``path``.
    """
    path = os.fspath(path)
    existed = os.path.lexists(path)
    check_writable_dir(path, what, exists_ok=True, create=True)
    try:
        yield path
    except BaseException:
        if not existed:
            shutil.rmtree(path, ignore_errors=True)
        raise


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


__all__ = ["CliError", "check_range", "finite_float", "bounded_int", "duration_s", "rate_hz", "seed", "keyed",
           "name_list", "readable_file", "readable_text_file", "writable_file", "writable_dir",
           "check_readable_file", "read_text_file", "read_yaml_file", "check_writable_file",
           "check_writable_dir", "output_dir", "DEFAULT_TEXT_MAX_BYTES", "SEED_MAX"]
