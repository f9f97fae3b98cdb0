#!/usr/bin/env bash
# The main job: the paper's experiment through the whole node graph with the simulated plant.
#
#   scripts/main_job.sh [--controller NAME] [--scenario FILE] [--runs DIR] [--realtime]
#
# Sets up .venv (scripts/setup_env.sh), warms the scenario's numba kernels (soft-dosmc warmup
# --if-needed: once per machine and core version), starts every node with scripts/run_sim.sh
# in lockstep (deterministic, faster than real time; --realtime: on the wall clock), records
# the run to an MCAP bag, then prints the metrics table and writes the figures computed from
# the bag alone (soft-dosmc analyze, and the stroboscopic view of the arm, soft-dosmc render,
# to RUNS/NAME/strobe). Each controller's run goes to RUNS/NAME (default
# runs/dosmc); when runs of other controllers exist, a comparison table of all of them follows.
# Exit status: non-zero if a node failed, the run did not finish, or the analysis failed.
set -o errexit -o nounset -o pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
controller="dosmc"
scenario="$root/config/paper_experiment.yaml"
runs="$root/runs"
mode="--lockstep"
while [ $# -gt 0 ]; do
  case "$1" in
    --controller) controller="$2"; shift 2 ;;
    --scenario) scenario="$2"; shift 2 ;;
    --runs) runs="$2"; shift 2 ;;
    --realtime) mode=""; shift ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) echo "main_job.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done

venv="$("$root/scripts/setup_env.sh" | tail -n 1)"
# shellcheck disable=SC1091
source "$venv/bin/activate"
out="$runs/$controller"
rm -rf "$out"
mkdir -p "$out"
# The kernels compile once per machine and core version, here rather than in the six node
# processes at once (run_sim.sh would do it too; this says so on the terminal).
echo "== soft-dosmc warmup $(basename "$scenario") (numba kernels; seconds when already cached)"
soft-dosmc warmup --if-needed --quiet "$scenario" || echo "warm-up failed (status $?); the nodes compile what they need" >&2
echo "== running $(basename "$scenario") with $controller through the node graph (logs: $out/logs)"
# shellcheck disable=SC2086
bash "$root/scripts/run_sim.sh" "$scenario" --controller "$controller" $mode \
  --record "$out/bag" --log-dir "$out/logs"
echo "== metrics computed from the bag $out/bag"
soft-dosmc analyze "$out/bag" --scenario "$scenario" --out "$out/analysis" --overwrite
echo "== the arm's shape over the run (stroboscopic figure, from the bag)"
soft-dosmc render "$out/bag" --scenario "$scenario" --out "$out/strobe" --overwrite
mapfile -t others < <(find "$runs" -mindepth 3 -maxdepth 3 -path '*/analysis/metrics.json' | sort)
if [ "${#others[@]}" -gt 1 ]; then
  echo "== all runs in $runs"
  soft-dosmc compare-runs "${others[@]}"
fi
