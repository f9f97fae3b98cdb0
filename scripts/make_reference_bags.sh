#!/usr/bin/env bash
# scripts/make_reference_bags.sh - regenerate the reference recordings in bags/.
#
# Usage
#   scripts/make_reference_bags.sh [OUT_DIR]        (default: <repo>/bags)
#
# Contract
#   * Writes, with `soft-dosmc record-sim` (the source tree's CLI, no ROS needed):
#       OUT_DIR/paper_experiment_dosmc   closed loop, DOSMC, config/paper_experiment.yaml, 16 s
#       OUT_DIR/pressure_sweep           open-loop quasi-static pressure sweep, same arm, 8 s
#       OUT_DIR/controller_fault         DOSMC, controller output NaN from 4 s on, 8 s
#       OUT_DIR/excitation               open-loop identification excitation, same arm, 15 s
#     replacing existing bags of those names (--overwrite), then prints `du -sh` and
#     `soft-dosmc bag-info` of each (the numbers bags/README.md quotes).
#   * Deterministic: the seeds come from the scenario file; running it twice on one machine
#     gives the same messages (test/test_bags_reference.py checks the shipped bags this way).
#   * Python: $SDR_PYTHON, else <repo>/.venv/bin/python, else python3; PYTHONPATH gets <repo>.
#   * Exit status: 0 on success, 1 when a command failed.
#
# The commands below are the ones bags/README.md documents; keep both in step.

set -o errexit -o nounset -o pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$root/bags}"
python="${SDR_PYTHON:-}"
if [ -z "$python" ]; then
    if [ -x "$root/.venv/bin/python" ]; then python="$root/.venv/bin/python"; else python=python3; fi
fi
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
cd "$root"
mkdir -p "$out"

soft_dosmc() { "$python" -m soft_dosmc_ros.cli.main "$@"; }

soft_dosmc record-sim --scenario config/paper_experiment.yaml --controller dosmc --out "$out/paper_experiment_dosmc" --overwrite
soft_dosmc record-sim --scenario config/paper_experiment.yaml --kind sweep --duration 8.0 --out "$out/pressure_sweep" --overwrite
soft_dosmc record-sim --scenario config/paper_experiment.yaml --controller dosmc --duration 8.0 --fault-at 4.0 --out "$out/controller_fault" --overwrite
soft_dosmc record-sim --scenario config/paper_experiment.yaml --kind excitation --duration 15.0 --out "$out/excitation" --overwrite

for name in paper_experiment_dosmc pressure_sweep controller_fault excitation; do
    echo
    du -sh "$out/$name"
    soft_dosmc bag-info "$out/$name"
done
echo
du -sh "$out"
