# Source me: the workspace's environment (venv, built packages, loopback-only DDS).
# Works from bash; does nothing harmful when sourced twice.
# The venv's and colcon's setup scripts read unset variables: relax nounset while sourcing.
case $- in *u*) _marcha_nounset=1; set +u ;; *) _marcha_nounset= ;; esac
_marcha_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export MARCHA_ROOT="$_marcha_root"
# DDS stays on this machine unless the user chose otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
if [ -z "${ROS_DISTRO:-}" ] || [ -n "${MARCHA_USE_WHEELS:-}" ]; then
  # No apt-installed ROS sourced: use the wheels in the workspace's venv.
  if [ -f "$_marcha_root/.venv/bin/activate" ]; then
    # shellcheck disable=SC1091
    . "$_marcha_root/.venv/bin/activate"
  fi
fi
if [ -f "$_marcha_root/install/vendor/local_setup.bash" ] && { [ -z "${ROS_DISTRO:-}" ] || [ -n "${MARCHA_USE_WHEELS:-}" ]; }; then
  # tf2_msgs and rosbag2_interfaces generated for the wheel environment (scripts/build_vendor_msgs),
  # if they were: before the workspace, whose packages use them.
  # shellcheck disable=SC1091
  . "$_marcha_root/install/vendor/local_setup.bash"
fi
if [ -f "$_marcha_root/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  . "$_marcha_root/install/setup.bash"
fi
export PATH="$_marcha_root/scripts:$PATH"
unset _marcha_root
if [ -n "$_marcha_nounset" ]; then set -u; fi
unset _marcha_nounset
