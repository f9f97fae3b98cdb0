#!/usr/bin/env bash
# Set up the environment, build the package as `colcon build` would for `ros2 run`, warm the
# numba kernels (soft-dosmc warmup), and run the whole test suite. Extra arguments go to
# pytest (e.g. `scripts/test.sh -k model`).
#
# Contract: exits with pytest's status, except that "no tests collected" (5) is a failure.
set -o errexit -o nounset -o pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$("$root/scripts/setup_env.sh" | tail -n 1)"
# shellcheck disable=SC1091
source "$venv/bin/activate"
cd "$root"
mkdir -p build
# The ROS-workspace layout (install/soft_dosmc_ros/lib/soft_dosmc_ros/<exe> + ament index),
# so the tests resolve executables exactly as `ros2 run soft_dosmc_ros <exe>` does.
colcon --log-base build/colcon-log build --base-paths "$root" --build-base build/colcon \
  --install-base install --packages-select soft_dosmc_ros >build/colcon.out 2>&1 || {
  cat build/colcon.out; echo "colcon build failed" >&2; exit 1; }
set +o nounset     # colcon's setup scripts read unset variables
# shellcheck disable=SC1091
source "$root/install/setup.bash"
set -o nounset
# Compile the numba kernels once (or load them from the cache) before the suite starts many
# node processes at once: each would otherwise compile the kernels it meets by itself, all at
# the same time, and the first ones would time out. The tests import the source tree (it
# comes first on their PYTHONPATH, test/ros_harness.py), so that is the copy warmed here.
# SOFT_DOSMC_WARMUP=0 skips it; a failed warm-up is reported and the tests say why.
if [ "${SOFT_DOSMC_WARMUP:-1}" != 0 ]; then
  echo "== soft-dosmc warmup (numba kernels: compiled once per machine and core version)"
  PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}" python -m soft_dosmc_ros.cli.warmup --quiet \
    || echo "warm-up failed (status $?); running the tests anyway" >&2
fi
status=0
python -m pytest -q -p no:cacheprovider "$@" || status=$?
if [ "$status" = 5 ]; then
  echo "no tests were collected: failing" >&2
  exit 1
fi
exit "$status"
