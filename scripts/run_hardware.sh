#!/usr/bin/env bash
# scripts/run_hardware.sh - the control graph on the real arm: vtem_driver_node replaces
# sim_plant_node, mocap comes from the lab's driver; nothing else changes.
#
# Usage
#   scripts/run_hardware.sh SCENARIO --vtem HOST[:PORT] [--controller NAME] [--record DIR]
#                           [--duration S] [--log-dir DIR] [--mocap-timeout S] [--container] [--viz]
#   scripts/run_hardware.sh SCENARIO --emulate [--arm-timeouts] [--controller NAME] [--record DIR] ...
#   scripts/run_hardware.sh SCENARIO --vtem HOST[:PORT] --excitation --record DIR ...
#
# Contract
#   * First `soft-dosmc warmup --if-needed SCENARIO` (scripts/lib.sh::sdr_warm_kernels, log
#     warmup.log): the numba kernels compile once per machine and core version (~0.2 s after).
#   * Starts (own process groups, `--ros-args --params-file SCENARIO`, one log each):
#     [recorder_node], vtem_driver_node (vtem.host/port from --vtem in a node-specific params
#     file after the scenario; the driver vents, acknowledges errors and enables regulation
#     before it reports READY), pressure_node, observer_node, ik_node, controller_node, and
#     last reference_node, so the reference schedule begins once the loop is running.
#   * Refuses to start the controller (exit 3) unless every mocap topic of the scenario (as
#     its ik_node subscribes them, `mocap.input`; default /vrpn_mocap/<rigid_body>/pose, best
#     effort) delivers frames within --mocap-timeout (default 5 s).
#   * --emulate: runs vtem_emulator on a free loopback port and a mocap stand-in: the
#     simulated arm (sim_plant_node, real time) driven by the *emulator's actual pressures*
#     (/soft_arm/pressure_measured from the driver), so the whole hardware path runs here.
#   * --container: pressure, observer, ik and controller nodes run in one process
#     (chain_container: the same nodes, names, parameters and topics on one executor).
#     benchmarks/hardware_loop.py compares both with --emulate; on this 2-core machine the
#     difference was within the spread of its load.
#   * --emulate also gives pressure_node's stale-input vent and the driver's silence vent and
#     watchdog 0.5 s (80 / 80 / 100 ms on the arm): a loaded 2-core machine running the whole
#     loop stalls longer.
#     --arm-timeouts keeps both at the scenario's values (the arm's), to measure the arm's
#     reaction times here (benchmarks/fault_matrix.py --arm-timeouts); a stall of the host
#     longer than them then vents or latches as it would on the arm. The Modbus request
#     timeout keeps its 1.0 s emulator slack either way (a Python server on a shared host,
#     not a terminal that answers in 1 ms). Without --emulate the timeouts are the arm's.
#   * --excitation: open loop for identification (`soft-dosmc identify`): excitation_node
#     publishes the scenario's excitation schedule as /soft_arm/pressure_command instead of
#     the chain (pressure, observer, ik, controller and reference nodes are not started);
#     the driver's watchdog and pressure ceiling stay in force; --controller does not apply.
#   * --viz: also shape_viz_node (markers, TF when tf2_msgs exists), started before
#     reference_node; with --record the bag also gets /soft_arm/markers, /tf, /tf_static.
#   * Runs for --duration seconds (default: until Ctrl-C). On Ctrl-C, SIGTERM, SIGHUP or
#     when any node dies it stops everything; the driver's shutdown vents all chambers,
#     waits for them to exhaust and switches regulation off before it exits.
#   * The vent sentinel (vtem_sentinel, log vtem_sentinel.log: python -m
#     soft_dosmc_ros.drivers.vtem.vent --watch-pid ...), started once the driver is READY,
#     waits for the driver's exit (a pidfd: the kernel wakes it) and, when the driver is gone
#     without that switch-off (SIGKILL, a crash, the link down at its stop), writes it at
#     once: the terminal keeps its last setpoints and has no other client. It never connects
#     while the driver lives. At the stop the script waits for the sentinel's verdict; without
#     one (the sentinel itself gone, or the driver dead before the sentinel started) it vents
#     from a fresh process (log vtem_vent.log). Exit 1 if the vent could not be written.
#     (A SIGKILL of the script itself runs no trap: the driver and the sentinel then get
#     SIGTERM from the kernel; the driver vents as at Ctrl-C, the sentinel waits for it and
#     vents only if the driver did not.)
#   * Stopping: Ctrl-C at a terminal, SIGTERM or SIGHUP stop the run (exit 130 / 143 / 129
#     unless a node failed). Started in the background by another script or a supervisor,
#     this script has SIGINT ignored (POSIX: a non-interactive shell starts background jobs
#     so, and a trap cannot undo it): stop it with SIGTERM. SIGKILL of the script stops the
#     nodes too: each gets SIGTERM when the script dies (SDR_PARENT_PID, prctl).
#   * Exit status: 0 clean stop, 1 a node died or failed to start, 2 usage, 3 no mocap.
set -o errexit -o nounset -o pipefail

SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=lib.sh
. "$SCRIPT_DIR/lib.sh"

usage() { sed -n '5,9p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2; exit 2; }
SCENARIO="" VTEM="" EMULATE=0 CONTROLLER="" RECORD="" DURATION="" LOG_DIR="" MOCAP_TIMEOUT=5
CONTAINER=0 VIZ=0 EXCITATION=0 ARM_TIMEOUTS=0
while [[ $# -gt 0 ]]; do
    case "$1" in
        --vtem) VTEM="${2:?--vtem needs HOST[:PORT]}"; shift 2 ;;
        --emulate) EMULATE=1; shift ;;
        --arm-timeouts) ARM_TIMEOUTS=1; shift ;;
        --controller) CONTROLLER="${2:?}"; shift 2 ;;
        --record) RECORD="${2:?}"; shift 2 ;;
        --duration) DURATION="${2:?}"; shift 2 ;;
        --log-dir) LOG_DIR="${2:?}"; shift 2 ;;
        --mocap-timeout) MOCAP_TIMEOUT="${2:?}"; shift 2 ;;
        --container) CONTAINER=1; shift ;;
        --viz) VIZ=1; shift ;;
        --excitation) EXCITATION=1; shift ;;
        -h|--help) usage ;;
        -*) sdr_log "unknown option: $1"; usage ;;
        *) SCENARIO="$1"; shift ;;
    esac
done
[[ -f "$SCENARIO" ]] || { sdr_log "SCENARIO: no such file: '$SCENARIO'"; usage; }
[[ -n "$VTEM" || "$EMULATE" == 1 ]] || { sdr_log "give --vtem HOST[:PORT] or --emulate"; usage; }
[[ -z "$RECORD" || ! -e "$RECORD" ]] || { sdr_log "--record: $RECORD exists"; exit 2; }
SCENARIO="$(cd "$(dirname "$SCENARIO")" && pwd)/$(basename "$SCENARIO")"
LOG_DIR="${LOG_DIR:-$(mktemp -d /tmp/run_hardware.XXXXXX)}"
mkdir -p "$LOG_DIR"

# The scenario's mocap topics and type, as its ik_node subscribes them (mocap.input).
if ! MOCAP_FACTS="$("$SDR_PYTHON" - "$SCENARIO" <<'PY'
import sys
from soft_dosmc_ros.core.simulation.scenario import load_scenario
try:
    scenario = load_scenario(sys.argv[1])
except Exception as error:  # noqa: BLE001 - one line for the user
    sys.exit(f"scenario '{sys.argv[1]}': {error}")
sources = scenario.mocap_input.sources(scenario.arm)
print(",".join(dict.fromkeys(topic for topic, _ in sources.values())), scenario.mocap_input.msgtype)
PY
)"; then
    sdr_log "cannot read the scenario (see above)"
    exit 2
fi
read -r MOCAP_TOPICS MOCAP_TYPE <<< "$MOCAP_FACTS"

# the verdict lines of drivers/vtem/vent.py (its docstring): written, not needed, FAILED
VENT_VERDICT='^vent (written|not needed|FAILED): '

finish() {
    local status=$? stop_rc=0 pid sentinel verdict=""
    trap - EXIT INT TERM HUP
    # The driver first and alone: it vents, waits for the chambers to exhaust and switches
    # regulation off while the link (and, with --emulate, the emulator) is still up.
    pid="${SDR_PIDS[vtem_driver_node]:-}"
    if [[ -n "$pid" ]] && kill -0 "$pid" 2>/dev/null; then
        kill -TERM -- "-${SDR_PGIDS[vtem_driver_node]}" 2>/dev/null || true
        for (( i = 0; i < 200; i++ )); do kill -0 "$pid" 2>/dev/null || break; sleep 0.05; done
    fi
    # A driver gone without its own switch-off (SIGKILL, a crash, a failed switch-off) leaves
    # the terminal at its last setpoints, and nothing else writes to it. The sentinel vented
    # at the death (or, seeing the switch-off in the driver's log, wrote nothing); without
    # its verdict a fresh process decides the same way. Nothing may write after that vent:
    # the driver, if it ignored SIGTERM, is killed first (the sentinel is waiting for that).
    if [[ -n "$pid" && -n "${HOST:-}" ]]; then
        kill -KILL -- "-${SDR_PGIDS[vtem_driver_node]}" 2>/dev/null || true
        sentinel="${SDR_PIDS[vtem_sentinel]:-}"
        if [[ -n "$sentinel" ]]; then
            # its vent waits exhaust_s between the zeros and regulation off (attempts: ~4 s)
            for (( i = 0; i < 1200; i++ )); do kill -0 "$sentinel" 2>/dev/null || break; sleep 0.05; done
            verdict="$(grep -E "$VENT_VERDICT" "${SDR_LOGS[vtem_sentinel]}" 2>/dev/null | tail -n 1 || true)"
            if [[ -z "$verdict" ]]; then
                kill -KILL -- "-${SDR_PGIDS[vtem_sentinel]}" 2>/dev/null || true
                sdr_log "the vent sentinel gave no verdict (see ${SDR_LOGS[vtem_sentinel]})"
            fi
        fi
        if [[ -z "$verdict" ]]; then
            "$SDR_PYTHON" -m soft_dosmc_ros.drivers.vtem.vent --host "$HOST" --port "$PORT" \
                --params-file "$SCENARIO" --driver-log "${SDR_LOGS[vtem_driver_node]}" \
                >"$LOG_DIR/vtem_vent.log" 2>&1 || true
            verdict="$(grep -E "$VENT_VERDICT" "$LOG_DIR/vtem_vent.log" | tail -n 1 || true)"
            [[ -n "$verdict" ]] || verdict="vent FAILED: $(tail -n 1 "$LOG_DIR/vtem_vent.log")"
        fi
        case "$verdict" in
            "vent not needed:"*) ;;
            "vent written:"*) sdr_log "vtem_driver_node did not switch the VTEM off; $verdict" ;;
            *) sdr_log "vtem_driver_node did not switch the VTEM off; $verdict"; status=1 ;;
        esac
    fi
    sdr_stop_all 15 || stop_rc=$?
    [[ "$status" != 0 || "$stop_rc" == 0 ]] || status=1
    sdr_log "logs: $LOG_DIR"; [[ -z "$RECORD" ]] || sdr_log "bag: $RECORD"
    exit "$status"
}
trap finish EXIT
INTERRUPTED=""
trap 'INTERRUPTED=130' INT
trap 'INTERRUPTED=143' TERM
trap 'INTERRUPTED=129' HUP

start() {   # start NAME [args...]: resolve, start, wait READY
    local name="$1"; shift
    local cmd; cmd="$(sdr_resolve "$name")" || { sdr_log "cannot resolve $name"; exit 2; }
    read -r -a argv <<< "$cmd"
    sdr_start "$name" "$LOG_DIR" "${argv[@]}" "$@"
    sdr_wait_ready "$name" 30 || { sdr_log "$name failed to start (see $LOG_DIR/$name.log)"; exit 1; }
}

# the numba kernels compile once per machine and core version, before anything connects
sdr_warm_kernels "$LOG_DIR" "$SCENARIO"
if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi

if [[ "$EMULATE" == 1 ]]; then
    cmd="$(sdr_resolve vtem_emulator)" || { sdr_log "cannot resolve vtem_emulator"; exit 2; }
    read -r -a argv <<< "$cmd"
    sdr_start vtem_emulator "$LOG_DIR" "${argv[@]}" --host 127.0.0.1 --port 0 --rate 200
    for (( i = 0; i < 200; i++ )); do
        port="$(grep -o 'listening on 127.0.0.1:[0-9]*' "$LOG_DIR/vtem_emulator.log" 2>/dev/null | grep -o '[0-9]*$' || true)"
        [[ -z "$port" ]] || break
        sleep 0.05
    done
    [[ -n "${port:-}" ]] || { sdr_log "vtem_emulator did not start"; exit 1; }
    VTEM="127.0.0.1:$port"
    # Mocap stand-in: the simulated arm driven by the pressures the emulator delivers.
    # The emulator already lags like the regulator: the arm takes its pressures as they are.
    # It runs as long as the graph does (a hardware run has no scenario duration).
    plant_params="$(sdr_node_params "$LOG_DIR/emulated_arm.yaml" sim_plant_node \
        topics.pressure_command:=/soft_arm/pressure_measured \
        topics.pressure_measured:=/soft_arm/emulated_arm/pressure_measured \
        plant.regulator.time_constant_s:=0.0 plant.command_timeout_s:=1.0 \
        plant.duration_s:=86400.0)"
    start sim_plant_node --ros-args --params-file "$SCENARIO" --params-file "$plant_params"
fi
HOST="${VTEM%%:*}"; PORT=502; [[ "$VTEM" != *:* ]] || PORT="${VTEM##*:}"
DRIVER_PARAMS=("vtem.host:=\"$HOST\"" "vtem.port:=$PORT")
# The emulator is a Python server sharing two cores with the whole graph: give its link the
# slack a loaded laptop needs (a real VTEM answers in about a millisecond).
# The same holds for the command watchdog: the graph itself can stall for more than 100 ms on
# a loaded 2-core machine, and a latched driver stays vented until re-armed.
# (--arm-timeouts: the watchdogs stay the scenario's, only the link keeps its slack.)
[[ "$EMULATE" == 0 ]] || DRIVER_PARAMS+=(vtem.timeout_s:=1.0)
[[ "$EMULATE" == 0 || "$ARM_TIMEOUTS" == 1 ]] || DRIVER_PARAMS+=(vtem.watchdog_timeout_s:=0.5 vtem.silence_vent_s:=0.5)
# And for pressure_node's stale-input vent (80 ms on the arm): a CI run of the emulated loop
# once stalled the chain for 80-170 ms fifty times in 20 s, and each vent deflated the arm.
PRESSURE_OVERRIDE=()
if [[ "$EMULATE" == 1 && "$ARM_TIMEOUTS" == 0 ]]; then
    PRESSURE_OVERRIDE=(--params-file "$(sdr_node_params "$LOG_DIR/pressure_node.params.yaml" \
        pressure_node pressure.watchdog_timeout_s:=0.5)")
fi

sdr_log "waiting for mocap on $MOCAP_TOPICS (${MOCAP_TIMEOUT} s)"
if ! "$SDR_PYTHON" -m soft_dosmc_ros.nodes.mocap_probe --topics "$MOCAP_TOPICS" \
        --type "$MOCAP_TYPE" --timeout "$MOCAP_TIMEOUT" >"$LOG_DIR/mocap_probe.log" 2>&1; then
    sdr_log "no mocap: $(tail -n 1 "$LOG_DIR/mocap_probe.log"); refusing to start the controller"
    exit 3
fi
if [[ -n "$RECORD" ]]; then
    topics="/diagnostics,/soft_arm/joint_states,/soft_arm/reference,/soft_arm/disturbance_estimate"
    topics+=",/soft_arm/control_input,/soft_arm/generalized_forces,/soft_arm/saturation_law"
    topics+=",/soft_arm/pressure_command,/soft_arm/pressure_measured,$MOCAP_TOPICS"
    if [[ "$VIZ" == 1 ]]; then topics+=",/soft_arm/markers,/tf,/tf_static"; fi
    start recorder_node --ros-args -p "recorder.output:=$RECORD" -p "recorder.topics:=[$topics]"
fi
start vtem_driver_node --ros-args --params-file "$SCENARIO" --params-file \
    "$(sdr_node_params "$LOG_DIR/vtem_override.yaml" vtem_driver_node "${DRIVER_PARAMS[@]}")"
# The vent sentinel, ready before anything can command pressure: it holds the driver (pidfd)
# and vents the moment the driver is gone without its switch-off.
sdr_start vtem_sentinel "$LOG_DIR" "$SDR_PYTHON" -m soft_dosmc_ros.drivers.vtem.vent \
    --watch-pid "${SDR_PIDS[vtem_driver_node]}" --driver-log "${SDR_LOGS[vtem_driver_node]}" \
    --host "$HOST" --port "$PORT" --params-file "$SCENARIO"
sdr_wait_ready vtem_sentinel 30 || { sdr_log "the vent sentinel failed to start (see $LOG_DIR/vtem_sentinel.log)"; exit 1; }
ctl=(--ros-args --params-file "$SCENARIO")
if [[ -n "$CONTROLLER" ]]; then
    ctl+=(--params-file "$(sdr_node_params "$LOG_DIR/controller_node.params.yaml" \
        controller_node "controller:=\"$CONTROLLER\"")")
fi
if [[ "$EXCITATION" == 1 ]]; then
    # open loop: the excitation's commands go straight to the driver
    start excitation_node --ros-args --params-file "$SCENARIO"
elif [[ "$CONTAINER" == 1 ]]; then
    # one process; each override file names its node, so only that node reads it
    start chain_container "${ctl[@]}" "${PRESSURE_OVERRIDE[@]}"
else
    start pressure_node --ros-args --params-file "$SCENARIO" "${PRESSURE_OVERRIDE[@]}"
    for node in observer_node ik_node; do
        start "$node" --ros-args --params-file "$SCENARIO"
    done
    start controller_node "${ctl[@]}"
fi
# Last: the schedule starts at the reference's first tick, i.e. once the loop is running
# (node start-up takes seconds; started first, an 8 s step could pass before the controller).
if [[ "$VIZ" == 1 ]]; then start shape_viz_node --ros-args --params-file "$SCENARIO"; fi
[[ "$EXCITATION" == 1 ]] || start reference_node --ros-args --params-file "$SCENARIO"
sdr_log "running on VTEM $HOST:$PORT; Ctrl-C stops and vents"
deadline=""
[[ -z "$DURATION" ]] || deadline=$(sdr_deadline_ns "$DURATION")
while :; do
    [[ -z "$INTERRUPTED" ]] || { sdr_log "stopping (vent, exhaust, regulation off)"; exit "$INTERRUPTED"; }
    sdr_check_alive || { sdr_log "a node died: stopping everything (the driver vents)"; exit 1; }
    if [[ -n "$deadline" ]] && (( $(date +%s%N) > deadline )); then exit 0; fi
    sleep 0.1
done
