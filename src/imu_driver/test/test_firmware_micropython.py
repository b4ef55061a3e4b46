"""The firmware's own modules under real MicroPython (npm WebAssembly port) and CPython:
the same script must print the same transcript on both."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
FIRMWARE = HERE.parent / "imu_driver" / "firmware"
SCRIPT = HERE / "mp_firmware_check.py"


def _node_modules():
    for parent in HERE.parents:
        nm = parent / "node_modules" / "@micropython" / "micropython-webassembly-pyscript"
        if nm.is_dir():
            return parent / "node_modules"
    return None


def _cpython_transcript():
    env = dict(os.environ, PYTHONPATH=str(FIRMWARE))
    out = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, env=env, timeout=60,
                         cwd=str(FIRMWARE))
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_firmware_script_under_cpython():
    out = _cpython_transcript()
    assert "ALL OK" in out and "roundtrips 900" in out and "bad_frames_caught 6/6" in out


def test_firmware_script_under_micropython_matches_cpython():
    nm = _node_modules()
    if nm is None or shutil.which("node") is None:
        pytest.skip("node_modules/@micropython/micropython-webassembly-pyscript absent (run `npm ci` "
                    "at the workspace root) or node not installed")
    out = subprocess.run(["node", str(HERE / "micropython_runner.mjs"), str(nm), str(FIRMWARE), str(SCRIPT)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ALL OK" in out.stdout, out.stdout
    # Interrupt-path work ran with the heap locked and did not allocate.
    assert "MP: isr_alloc_free True counter 2 overruns 1" in out.stdout, out.stdout
    cp = _cpython_transcript()
    mp_lines = [ln for ln in out.stdout.strip().splitlines() if not ln.startswith("MP:")]
    assert mp_lines == cp.strip().splitlines()
