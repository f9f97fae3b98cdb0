#!/usr/bin/env bash
# Create or reuse the project's virtual environment in .venv and install the package into it.
#
# Contract: idempotent; prints the venv path on its last line. If a ROS 2 Jazzy environment
# is sourced (rclpy importable by python3 and ROS_DISTRO=jazzy), the venv sees the system
# site-packages and reuses the system rclpy; otherwise the PyPI wheels of rclpy and the
# standard messages are installed (the `ros` extra). Set SOFT_DOSMC_VENV to use another path.
set -o errexit -o nounset -o pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${SOFT_DOSMC_VENV:-$root/.venv}"
extras="test,hardware"
system_ros=0
if [ "${ROS_DISTRO:-}" = "jazzy" ] && python3 -c "import rclpy" >/dev/null 2>&1; then
  system_ros=1
fi

if [ ! -x "$venv/bin/python" ]; then
  if [ "$system_ros" = 1 ]; then
    python3 -m venv --system-site-packages "$venv"
  else
    python3 -m venv "$venv"
  fi
fi
if [ "$system_ros" = 0 ]; then
  extras="ros,$extras"
fi
stamp="$venv/.soft_dosmc_installed"
if [ ! -f "$stamp" ] || [ "$root/setup.py" -nt "$stamp" ]; then
  "$venv/bin/python" -m pip install --quiet --upgrade pip
  "$venv/bin/python" -m pip install --quiet -e "$root[$extras]"
  touch "$stamp"
fi
echo "$venv"
