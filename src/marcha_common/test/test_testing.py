"""The test helpers that hide the vendored message packages from a subprocess."""
import os
import subprocess
import sys

from marcha_common.testing import environment_without, vendor_prefix


def _vendored_module(tmp_path, name):
    site = tmp_path / "ws" / "install" / "vendor" / name / "lib" / "python3.11" / "site-packages"
    (site / name).mkdir(parents=True)
    (site / name / "__init__.py").write_text("")
    return site


def test_vendor_prefix_is_the_install_vendor_root_or_none(tmp_path, monkeypatch):
    site = _vendored_module(tmp_path, "marcha_fake_msgs")
    monkeypatch.syspath_prepend(str(site))
    assert vendor_prefix("marcha_fake_msgs") == str((tmp_path / "ws" / "install" / "vendor").resolve())
    assert vendor_prefix("json") is None                       # installed, not vendored
    assert vendor_prefix("marcha_no_such_module") is None      # not installed


def test_environment_without_hides_the_prefix_and_keeps_the_rest(tmp_path, monkeypatch):
    site = _vendored_module(tmp_path, "marcha_fake_msgs")
    vendor = tmp_path / "ws" / "install" / "vendor"
    other = tmp_path / "other"
    other.mkdir()
    (tmp_path / "link").symlink_to(vendor)                     # the same prefix through a symlink
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(other), str(site), str(tmp_path / "link" / "x")]))
    monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join([str(vendor / "marcha_fake_msgs"), str(other)]))
    env = environment_without(str(vendor))
    assert env["PYTHONPATH"] == str(other)
    assert env["AMENT_PREFIX_PATH"] == str(other)
    assert env["HOME"] == os.environ["HOME"]
    probe = [sys.executable, "-c", "import marcha_fake_msgs"]
    assert subprocess.run(probe, env=dict(os.environ), capture_output=True).returncode == 0
    hidden = subprocess.run(probe, env=env, capture_output=True, text=True)
    assert hidden.returncode == 1 and "ModuleNotFoundError" in hidden.stderr
