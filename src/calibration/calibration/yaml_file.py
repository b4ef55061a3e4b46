"""Atomic YAML writing for the calibration files (board and session)."""
from __future__ import annotations

import os
import tempfile

import yaml


def write_yaml_atomically(path: str, data: dict, header: str = "") -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename, so a crash never
    leaves half a file. ``header``: comment lines written first (each ending in a newline)."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".marcha-", suffix=".yaml", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(header)
            yaml.safe_dump(data, fh, sort_keys=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
