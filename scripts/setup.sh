#!/usr/bin/env bash
# Set up the workspace: a venv inside the checkout with the pinned requirements, the npm
# tools the firmware tests use, then colcon build. Idempotent; fast when nothing changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3

if [ -n "${ROS_DISTRO:-}" ] && [ -z "${MARCHA_USE_WHEELS:-}" ]; then
  echo "[setup] using the sourced ROS 2 $ROS_DISTRO (apt); pip installs only what apt lacks"
  venv_args=(--system-site-packages)
  req="$root/requirements-apt-ros.txt"
else
  venv_args=()
  req="$root/requirements.txt"
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($python --version 2>&1)"
  "$python" -m venv "${venv_args[@]}" .venv
fi
# shellcheck disable=SC1091
. .venv/bin/activate

stamp=".venv/.marcha-requirements.sha256"
want="$(sha256sum "$req" | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing $(basename "$req") (pinned) into .venv"
  python -m pip install --quiet --disable-pip-version-check --upgrade "pip==26.0.1" 2>/dev/null \
    || python -m pip install --quiet --disable-pip-version-check --upgrade pip
  python -m pip install --quiet --disable-pip-version-check -r "$req"
  echo "$want" > "$stamp"
else
  echo "[setup] python requirements up to date"
fi

if [ -f package.json ]; then
  if [ ! -d node_modules ] || [ package.json -nt node_modules ] || [ package-lock.json -nt node_modules ]; then
    if command -v npm >/dev/null 2>&1; then
      echo "[setup] installing npm packages (MicroPython for the firmware tests)"
      npm ci --silent --no-audit --no-fund >/dev/null 2>&1 || npm install --silent --no-audit --no-fund >/dev/null
      touch node_modules
    else
      echo "[setup] npm not found: the MicroPython firmware tests will be skipped"
    fi
  fi
fi

echo "[setup] colcon build"
colcon build --symlink-install --event-handlers console_cohesion- summary- status- \
  > "$root/.colcon-build.log" 2>&1 || { cat "$root/.colcon-build.log"; echo "[setup] colcon build failed"; exit 1; }
# Compile the EKF kernel once (numba caches it on disk), so the first node start, test or
# demo does not spend 30-90 s compiling.
echo "[setup] compiling the EKF kernel"
( set +u; . "$root/scripts/env.sh" >/dev/null && python -c "from ekf_fusion.filter import ensure_compiled; ensure_compiled()" ) \
  || { echo "[setup] compiling the EKF kernel failed"; exit 1; }
echo "[setup] compiling the joint-angle step"
( set +u; . "$root/scripts/env.sh" >/dev/null && python - <<'PY'
import numpy as np
from joint_angles.core import JointAngleEstimator
est = JointAngleEstimator(["pelvis", "thigh_r", "shank_r", "foot_r"])
q = {s: np.array([1.0, 0.0, 0.0, 0.0]) for s in est.segments}
w = {s: np.zeros(3) for s in est.segments}
est.update_wxyz(0.0, q, None, w)
est.update_batch_wxyz(np.array([0.01, 0.02]), {s: np.tile(v, (2, 1)) for s, v in q.items()})
PY
) || { echo "[setup] compiling the joint-angle step failed"; exit 1; }
echo "[setup] done: source scripts/env.sh to use the workspace"
