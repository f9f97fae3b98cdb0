#!/usr/bin/env bash
# Set up the environment, build the package as `colcon build` would for `ros2 run`, and run
# the whole test suite. Extra arguments go to pytest (e.g. `scripts/test.sh -k model`).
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
status=0
python -m pytest -q -p no:cacheprovider "$@" || status=$?
if [ "$status" = 5 ]; then
  echo "no tests were collected: failing" >&2
  exit 1
fi
exit "$status"
