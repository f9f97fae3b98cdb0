#!/usr/bin/env bash
# scripts/run_sim.sh - run the whole node graph against the simulated plant, without launch.
#
# Usage
#   scripts/run_sim.sh SCENARIO [--controller NAME] [--duration S] [--lockstep] [--container]
#                      [--record DIR] [--viz] [--log-dir DIR] [--ready-timeout S] [--wall-timeout S]
#
# Contract
#   * First `soft-dosmc warmup --if-needed SCENARIO` (scripts/lib.sh::sdr_warmup, log
#     warmup.log): the numba kernels compile once per machine and version of the core, not
#     in six processes at once; when that already happened it costs about 0.2 s.
#   * Starts, each in its own process group, with `--ros-args --params-file SCENARIO`, all at
#     once: reference_node, pressure_node, controller_node, observer_node, ik_node (with
#     --record DIR also recorder_node: recorder.output and the list of graph topics); then,
#     once they are all READY, sim_plant_node.
#     Per-run values (--controller, lockstep settings, --duration) go into a
#     node-specific params file after the scenario (a global -p would lose to the scenario).
#   * --container: pressure, controller, observer and ik nodes run in one process
#     (chain_container: the same nodes, names, parameters and topics on one executor), so a
#     frame crosses one process instead of four. Executables come from
#     scripts/lib.sh::sdr_resolve (`ros2 run` when the ros2 CLI exists, else the installed
#     executables, else the source tree); all are resolved before anything starts, so a
#     missing one (e.g. recorder_node for --record) fails at once with status 2.
#   * --lockstep: sim_plant_node owns /clock (lockstep: true, plant.exit_at_end: true)
#     and every other node gets use_sim_time: true; pressure_node's wall-clock watchdog is
#     widened (pressure.watchdog_timeout_s: 60.0): in lockstep wall time between ticks means
#     nothing and the plant has its own per-tick timeout. The run ends when the plant logs
#     SIM DONE and exits (or after --wall-timeout, default 600 s, which is a failure).
#     Realtime (default): the run lasts --duration wall seconds (default scenario.duration_s).
#     --duration is passed to the plant as plant.duration_s in both modes.
#   * --viz: also shape_viz_node (markers on /soft_arm/markers, TF when tf2_msgs exists),
#     started with the first group; with --record the bag also gets /soft_arm/markers, /tf
#     and /tf_static, so Foxglove shows the arm moving.
#   * Waits until every node logged READY (--ready-timeout, default 30 s, counted for each
#     group of nodes started together).
#   * Stopping: Ctrl-C at a terminal, SIGTERM or SIGHUP stop the run (exit 130 / 143 / 129
#     unless a node failed). Started in the background by another script or a supervisor,
#     this script has SIGINT ignored (POSIX: a non-interactive shell starts background jobs
#     so, and a trap cannot undo it): stop it with SIGTERM. SIGKILL of the script stops the
#     nodes too: each gets SIGTERM when the script dies (SDR_PARENT_PID, prctl).
#   * Always stops every process it started (SIGTERM to each process group, then SIGKILL;
#     `ros2 run` does not forward SIGTERM to its node), one log per node in the log directory
#     (--log-dir, default a new /tmp/run_sim.XXXXXX), and prints where the logs and the bag are.
#   * Exit status: 0 when every node started, ran to the end and exited 0; 1 when a node died,
#     failed to start or exited non-zero; 2 for a usage error.
#   * ROS_DOMAIN_ID (random 1..100) and localhost-only discovery are set unless already set.

set -o errexit -o nounset -o pipefail

SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=lib.sh
. "$SCRIPT_DIR/lib.sh"

usage() {
    sed -n '4,6p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

die_usage() { sdr_log "$*"; usage; }

SCENARIO=""
CONTROLLER=""
DURATION=""
LOCKSTEP=0
CONTAINER=0
RECORD=""
VIZ=0
LOG_DIR=""
READY_TIMEOUT=30
WALL_TIMEOUT=600

is_number() { [[ "$1" =~ ^[0-9]+([.][0-9]+)?$ ]]; }

while [[ $# -gt 0 ]]; do
    case "$1" in
        --controller) [[ $# -ge 2 ]] || die_usage "--controller needs a NAME"; CONTROLLER="$2"; shift 2 ;;
        --duration) [[ $# -ge 2 ]] || die_usage "--duration needs seconds"; DURATION="$2"; shift 2 ;;
        --lockstep) LOCKSTEP=1; shift ;;
        --container) CONTAINER=1; shift ;;
        --viz) VIZ=1; shift ;;
        --record) [[ $# -ge 2 ]] || die_usage "--record needs a DIR"; RECORD="$2"; shift 2 ;;
        --log-dir) [[ $# -ge 2 ]] || die_usage "--log-dir needs a DIR"; LOG_DIR="$2"; shift 2 ;;
        --ready-timeout) [[ $# -ge 2 ]] || die_usage "--ready-timeout needs seconds"; READY_TIMEOUT="$2"; shift 2 ;;
        --wall-timeout) [[ $# -ge 2 ]] || die_usage "--wall-timeout needs seconds"; WALL_TIMEOUT="$2"; shift 2 ;;
        -h|--help) usage ;;
        -*) die_usage "unknown option: $1" ;;
        *) [[ -z "$SCENARIO" ]] || die_usage "only one SCENARIO, got '$SCENARIO' and '$1'"; SCENARIO="$1"; shift ;;
    esac
done

[[ -n "$SCENARIO" ]] || die_usage "SCENARIO (a parameter file) is required"
[[ -f "$SCENARIO" ]] || die_usage "SCENARIO: no such file: $SCENARIO"
SCENARIO="$(cd "$(dirname "$SCENARIO")" && pwd)/$(basename "$SCENARIO")"
if [[ -n "$DURATION" ]] && ! { is_number "$DURATION" && awk -v d="$DURATION" 'BEGIN { exit !(d > 0) }'; }; then
    die_usage "--duration: expected a positive number of seconds, got '$DURATION'"
fi
for value in "$READY_TIMEOUT" "$WALL_TIMEOUT"; do
    is_number "$value" || die_usage "timeouts: expected a number of seconds, got '$value'"
done
if [[ -n "$DURATION" && "$DURATION" != *.* ]]; then DURATION="$DURATION.0"; fi  # ROS float
if [[ -n "$RECORD" && -e "$RECORD" ]]; then
    die_usage "--record: $RECORD exists; the recorder refuses to overwrite a bag"
fi

# scenario facts the script needs: duration and the mocap rigid bodies
read -r SCENARIO_DURATION MOCAP_TOPICS < <("$SDR_PYTHON" - "$SCENARIO" <<'PY'
import sys
import yaml
doc = yaml.safe_load(open(sys.argv[1], encoding="utf-8"))
shared = (doc.get("/**") or {}).get("ros__parameters") or {}
arm = shared.get("arm") or {}
bodies = [((arm.get(s) or {}).get("mocap") or {}).get("rigid_body", s) for s in arm.get("segments", [])]
print(shared.get("scenario", {}).get("duration_s", 0.0),
      ",".join(f"/vrpn_mocap/{b}/pose" for b in bodies) or "-")
PY
) || { sdr_log "cannot read $SCENARIO"; exit 2; }

if [[ -z "$LOG_DIR" ]]; then LOG_DIR="$(mktemp -d /tmp/run_sim.XXXXXX)"; fi
mkdir -p "$LOG_DIR"
LOG_DIR="$(cd "$LOG_DIR" && pwd)"

if [[ "$CONTAINER" == 1 ]]; then
    NODES=(reference_node chain_container sim_plant_node)
else
    NODES=(reference_node pressure_node controller_node observer_node ik_node sim_plant_node)
fi
if [[ -n "$RECORD" ]]; then NODES=(recorder_node "${NODES[@]}"); fi
if [[ "$VIZ" == 1 ]]; then NODES+=(shape_viz_node); fi

declare -A COMMANDS=()
for node in "${NODES[@]}"; do
    if ! COMMANDS[$node]="$(sdr_resolve "$node")"; then
        sdr_log "cannot start $node: executable not found (install the package or run from the source tree)"
        exit 2
    fi
    if [[ "${COMMANDS[$node]}" == *" -m "* ]]; then   # source tree: make the package importable
        export PYTHONPATH="$SDR_ROOT${PYTHONPATH:+:$PYTHONPATH}"
    fi
done

CHAIN_NODES=(pressure_node controller_node observer_node ik_node)

node_args() {   # extra --ros-args of one node (or of the container's nodes)
    local node="$1" inner
    local -a args=(--params-file "$SCENARIO") set=()
    if [[ "$node" == chain_container ]]; then
        for inner in "${CHAIN_NODES[@]}"; do
            mapfile -t set < <(node_overrides "$inner")
            if (( ${#set[@]} )); then
                args+=(--params-file "$(sdr_node_params "$LOG_DIR/$inner.params.yaml" "$inner" "${set[@]}")")
            fi
        done
    else
        mapfile -t set < <(node_overrides "$node")
        if (( ${#set[@]} )); then
            args+=(--params-file "$(sdr_node_params "$LOG_DIR/$node.params.yaml" "$node" "${set[@]}")")
        fi
    fi
    printf '%s\n' "${args[@]}"
}

node_overrides() {   # NAME:=VALUE parameter overrides of one node, one per line
    local node="$1"
    # They go into a params file for this node alone, after the scenario: a global
    # `-p NAME:=VALUE` would lose to the same key in the scenario's section of the node.
    local -a set=()
    if [[ "$LOCKSTEP" == 1 && "$node" != sim_plant_node ]]; then set+=(use_sim_time:=true); fi
    case "$node" in
        sim_plant_node)
            if [[ "$LOCKSTEP" == 1 ]]; then
                set+=(lockstep:=true plant.exit_at_end:=true)
                # No per-tick reference handshake: controller_node (sync_reference) already
                # waits for the reference stamped t_k, which reference_node publishes at the
                # /clock of tick k, so the handshake only put two hops in series with the
                # chain. 16 s experiment, one sitting, plant's "wall=" with / without it:
                # separate nodes 21.7 / 18.5 and 26.9 / 19.8 s, --container 19.3 / 17.4 and
                # 16.6 / 15.0 s. The trajectory is unchanged (4.4e-15 rad from the offline).
                set+=(plant.wait_for_reference:=false)
                # Tick 0 only once every link inside the chain is in the graph (its messages
                # would be lost otherwise). /clock: the five sim-time nodes (+ recorder).
                # With --record the recorder is one more subscriber on every topic it records
                # (tick 0 must not start before it has them either).
                local r=0
                if [[ -n "$RECORD" ]]; then r=1; fi
                local graph="'/soft_arm/joint_states:1:$((2 + r))','/soft_arm/disturbance_estimate:1:$((1 + r))'"
                graph+=",'/soft_arm/control_input:1:$((1 + r))','/soft_arm/generalized_forces:1:$((1 + r))'"
                graph+=",'/soft_arm/reference:1:$((2 + r))','/clock:1:$((5 + r))'"
                graph+=",'/soft_arm/pressure_command:1:$((1 + r))'"
                if [[ -n "$RECORD" ]]; then
                    graph+=",'/soft_arm/ground_truth/joint_states:1:1','/soft_arm/ground_truth/disturbance:1:1'"
                    graph+=",'/soft_arm/pressure_measured:1:1'"
                fi
                set+=("wait_for_graph:=[${graph}]")
                # The graph being complete (wait_for_graph) precedes every link having
                # matched at both ends; tick 0 is lost if a reader is still matching. The plant
                # waits until every node reports its side matched (plant.confirm_matched).
                set+=(plant.confirm_matched:=true plant.start_delay_s:=0.0)
            fi
            if [[ -n "$DURATION" ]]; then set+=("plant.duration_s:=$DURATION"); fi ;;
        controller_node)
            if [[ -n "$CONTROLLER" ]]; then set+=("controller:=\"$CONTROLLER\""); fi ;;
        pressure_node)
            if [[ "$LOCKSTEP" == 1 ]]; then set+=(pressure.watchdog_timeout_s:=60.0); fi ;;
        recorder_node)
            local topics="/clock,/diagnostics,/soft_arm/joint_states,/soft_arm/reference"
            topics+=",/soft_arm/disturbance_estimate,/soft_arm/control_input"
            topics+=",/soft_arm/generalized_forces,/soft_arm/saturation_law"
            topics+=",/soft_arm/pressure_command,/soft_arm/pressure_measured"
            topics+=",/soft_arm/ground_truth/joint_states,/soft_arm/ground_truth/disturbance"
            if [[ "$MOCAP_TOPICS" != "-" ]]; then topics+=",$MOCAP_TOPICS"; fi
            if [[ "$VIZ" == 1 ]]; then topics+=",/soft_arm/markers,/tf,/tf_static"; fi
            set+=("recorder.output:=\"$RECORD\"" "recorder.topics:=[${topics}]") ;;
    esac
    if (( ${#set[@]} )); then printf '%s\n' "${set[@]}"; fi
}

INTERRUPTED=""
RC=0
trap sdr_finish EXIT
trap 'INTERRUPTED=130' INT
trap 'INTERRUPTED=143' TERM
trap 'INTERRUPTED=129' HUP

sdr_log "scenario $SCENARIO, $([[ "$LOCKSTEP" == 1 ]] && echo lockstep || echo realtime), ROS_DOMAIN_ID=$ROS_DOMAIN_ID, logs in $LOG_DIR"

# Compile the kernels before starting six processes that would each compile them at once
# (only the first run after installing or changing the core; ~0.2 s otherwise).
sdr_warm_kernels "$LOG_DIR" "$SCENARIO"
if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi

declare -A ARGS=()
for node in "${NODES[@]}"; do ARGS[$node]="$(node_args "$node")"; done

start_node() {
    local node="$1"
    local -a cmd=() extra=()
    read -r -a cmd <<< "${COMMANDS[$node]}"
    mapfile -t extra <<< "${ARGS[$node]}"
    sdr_start "$node" "$LOG_DIR" "${cmd[@]}" --ros-args "${extra[@]}"
}

# Every node but the plant starts at once: they only wait for messages. The plant starts
# once they are all READY: a realtime plant runs from its READY on, and a lockstep plant,
# which would wait for the chain by itself, would start its ticks while the other nodes are
# still busy with their first moments (a starved recorder then lost reliable samples in a
# measured run: its writers keep only 10).
FIRST=() LATER=()
for node in "${NODES[@]}"; do
    if [[ "$node" == sim_plant_node ]]; then LATER+=("$node"); else FIRST+=("$node"); fi
done
start_group() {   # start the named nodes together and wait until all are READY
    local node
    for node in "$@"; do start_node "$node"; done
    if ! sdr_wait_all_ready "$READY_TIMEOUT" "$@"; then
        sdr_log "a node failed to start"
        exit 1
    fi
    if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi
}
start_group "${FIRST[@]}"
if (( ${#LATER[@]} )); then start_group "${LATER[@]}"; fi
sdr_log "all ${#NODES[@]} nodes READY"

plant_log="$LOG_DIR/sim_plant_node.log"
if [[ "$LOCKSTEP" == 1 ]]; then
    limit_ns=$(sdr_deadline_ns "$WALL_TIMEOUT")
else
    limit_ns=$(sdr_deadline_ns "${DURATION:-$SCENARIO_DURATION}")
fi
while :; do
    if [[ -n "$INTERRUPTED" ]]; then sdr_log "interrupted"; exit "$INTERRUPTED"; fi
    if [[ "$LOCKSTEP" == 1 ]] && grep -q "SIM DONE" "$plant_log" 2>/dev/null; then
        sdr_log "plant: $(grep -m 1 -o 'SIM DONE.*' "$plant_log")"
        # the plant exits by itself after SIM DONE; give it a moment, then stop the rest
        for (( i = 0; i < 100; i++ )); do
            kill -0 "${SDR_PIDS[sim_plant_node]}" 2>/dev/null || break
            sleep 0.05
        done
        break
    fi
    if ! sdr_check_alive; then
        sdr_log "a node died during the run"
        exit 1
    fi
    if (( $(date +%s%N) > limit_ns )); then
        if [[ "$LOCKSTEP" == 1 ]]; then
            sdr_log "lockstep run not done after ${WALL_TIMEOUT} s"
            exit 1
        fi
        break
    fi
    sleep 0.1
done
exit "$RC"
