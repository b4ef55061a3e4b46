"""Every package.xml dependency resolves with rosdep on a lab machine, and every import is declared.

A key that is neither a rosdep key (rosdistro's ``rosdep/python.yaml`` and ``rosdep/base.yaml``)
nor a package released into Jazzy nor a package of this workspace stops
``rosdep install --from-paths src --ignore-src`` on Ubuntu 24.04. The key lists are copied
into ``data/rosdistro/`` (BSD 3-Clause, LICENSE there) so the check runs offline.

Python modules with no rosdep key are installed by ``requirements-apt-ros.txt`` on the
apt path; they must be listed there instead.
"""
import ast
import os
import re
import sys
import xml.etree.ElementTree as ET

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.abspath(os.path.join(HERE, "..", ".."))
REPO = os.path.dirname(SRC)
DATA = os.path.join(HERE, "data", "rosdistro")

# Third-party import name -> the rosdep key that installs it.
IMPORT_KEYS = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "can": "python3-can",
    "numba": "python3-numba",
    "matplotlib": "python3-matplotlib",
    "mcap": "mcap-ros2-support",          # its pip package depends on mcap
    "mcap_ros2": "mcap-ros2-support",
    "rosbags": "python3-rosbags-pip",
    "filterpy": "python3-filterpy-pip",
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
    "yourdfpy": "python3-yourdfpy-pip",
    "websockets": "python3-websockets",
}
# Imports with no rosdep key: the apt path installs them from requirements-apt-ros.txt.
PIP_ONLY = {"c3d", "ezc3d", "vqf", "imufusion", "lz4", "zstandard", "foxglove"}
# Pip-only imports whose distribution has another name.
PIP_DISTRIBUTION = {"foxglove": "foxglove-sdk"}
# Modules of the firmware (MicroPython on the board) and test-local helpers: not dependencies.
NOT_DEPENDENCIES = {"pyb", "micropython", "machine", "utime", "ustruct", "vfs"}


def _lines(name):
    with open(os.path.join(DATA, name), encoding="utf-8") as f:
        return {ln.strip() for ln in f if ln.strip() and not ln.startswith("#")}


def _packages():
    out = {}
    for name in sorted(os.listdir(SRC)):
        xml = os.path.join(SRC, name, "package.xml")
        if os.path.isfile(xml):
            out[name] = ET.parse(xml).getroot()
    return out


PACKAGES = _packages()


def _deps(root, tags):
    return {el.text.strip() for tag in tags for el in root.findall(tag)}


def _module_names(pkg_dir):
    """Top-level names of the package's own modules and of its test helpers (local imports)."""
    names = set()
    for dirpath, _, files in os.walk(pkg_dir):
        for f in files:
            if f.endswith(".py"):
                names.add(f[:-3])
        names.add(os.path.basename(dirpath))
    return names


def _imports(paths):
    found = set()
    for path in paths:
        with open(path, encoding="utf-8") as f:
            tree = ast.parse(f.read(), filename=path)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return found


def _py_files(pkg, test):
    base = os.path.join(SRC, pkg)
    for dirpath, _, files in os.walk(base):
        in_test = os.sep + "test" in dirpath[len(base):] or dirpath[len(base):].startswith(os.sep + "test")
        if in_test != test:
            continue
        for f in files:
            if f.endswith(".py") and f != "setup.py":
                yield os.path.join(dirpath, f)


def _third_party(names, pkg):
    local = _module_names(os.path.join(SRC, pkg)) | set(PACKAGES)
    stdlib = set(sys.stdlib_module_names)
    return {n for n in names if n not in stdlib and n not in local and n not in NOT_DEPENDENCIES}


def _pip_only_requirements():
    with open(os.path.join(REPO, "requirements-apt-ros.txt"), encoding="utf-8") as f:
        return {re.split(r"[=<>~\[ ]", ln.strip(), maxsplit=1)[0].lower()
                for ln in f if ln.strip() and not ln.startswith("#")}


def test_the_key_lists_are_there():
    assert len(_lines("rosdep_keys.txt")) > 2000
    assert "rclpy" in _lines("jazzy_packages.txt")


@pytest.mark.parametrize("pkg", sorted(PACKAGES))
def test_every_dependency_key_resolves_on_jazzy(pkg):
    known = _lines("rosdep_keys.txt") | _lines("jazzy_packages.txt") | set(PACKAGES)
    tags = ("depend", "exec_depend", "build_depend", "test_depend", "buildtool_depend")
    unknown = sorted(_deps(PACKAGES[pkg], tags) - known)
    assert not unknown, f"{pkg}/package.xml: no rosdep key or Jazzy package for {', '.join(unknown)}"


def _declared_for(names, declared, pkg, what):
    missing = []
    pip_only = _pip_only_requirements()
    for name in sorted(names):
        if name in PIP_ONLY:
            if PIP_DISTRIBUTION.get(name, name).lower() not in pip_only:
                missing.append(f"{name} (no rosdep key: list it in requirements-apt-ros.txt)")
            continue
        key = IMPORT_KEYS.get(name, name)   # ROS packages (rclpy, *_msgs) import by their own name
        if key not in declared:
            missing.append(f"{name} (key {key})")
    assert not missing, f"{pkg}: {what} imports not declared in package.xml: {', '.join(missing)}"


@pytest.mark.parametrize("pkg", sorted(PACKAGES))
def test_every_runtime_import_is_an_exec_dependency(pkg):
    names = _third_party(_imports(_py_files(pkg, test=False)), pkg)
    declared = _deps(PACKAGES[pkg], ("depend", "exec_depend"))
    _declared_for(names, declared, pkg, "module")


@pytest.mark.parametrize("pkg", sorted(PACKAGES))
def test_every_test_import_and_the_test_runner_plugins_are_declared(pkg):
    names = _third_party(_imports(_py_files(pkg, test=True)), pkg)
    declared = _deps(PACKAGES[pkg], ("depend", "exec_depend", "test_depend"))
    _declared_for(names, declared, pkg, "test")
    # pytest.ini's --timeout needs the pytest-timeout plugin in every package's test run.
    assert "python3-pytest-timeout" in declared, f"{pkg}: test_depend python3-pytest-timeout missing"


def _launched_packages(path):
    """The ``package=`` of every ``Node(...)`` in a launch file, and the packages whose launch
    files it includes (``_include("pkg", ...)`` / ``get_package_share_directory("pkg")``)."""
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), filename=path)
    found = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = getattr(node.func, "id", getattr(node.func, "attr", ""))
        if name == "Node":
            found.update(kw.value.value for kw in node.keywords
                         if kw.arg == "package" and isinstance(kw.value, ast.Constant))
        elif name in ("_include", "get_package_share_directory") and node.args \
                and isinstance(node.args[0], ast.Constant):
            found.add(node.args[0].value)
    return found


@pytest.mark.parametrize("pkg", sorted(PACKAGES))
def test_every_package_a_launch_file_starts_is_an_exec_dependency(pkg):
    """``ros2 launch`` on a lab machine finds the executables of the packages rosdep installed."""
    launch_dir = os.path.join(SRC, pkg, "launch")
    files = [os.path.join(launch_dir, f) for f in sorted(os.listdir(launch_dir))] if os.path.isdir(launch_dir) else []
    started = set().union(*(_launched_packages(p) for p in files if p.endswith(".launch.py"))) if files else set()
    declared = _deps(PACKAGES[pkg], ("depend", "exec_depend"))
    missing = sorted(started - declared - {pkg})
    assert not missing, f"{pkg}: its launch files start {', '.join(missing)}, not exec_depend in package.xml"
    if files:
        assert {"launch", "launch_ros"} <= declared, f"{pkg}: launch files need exec_depend launch, launch_ros"


def test_the_bringup_package_runs_the_diagnostics_aggregator():
    declared = _deps(PACKAGES["marcha_bringup"], ("exec_depend",))
    assert {"launch", "launch_ros", "diagnostic_aggregator", "imu_driver", "calibration", "ekf_fusion",
            "joint_angles", "validation"} <= declared
