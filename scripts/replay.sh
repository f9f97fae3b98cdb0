#!/usr/bin/env bash
# scripts/replay.sh - run the estimation/control chain on a bag's mocap over DDS, without launch.
#
# Usage
#   scripts/replay.sh BAG SCENARIO [--controller NAME] [--lockstep] [--rate R] [--record DIR] [--viz]
#                     [--log-dir DIR] [--ready-timeout S] [--wall-timeout S] [--drain S]
#                     [--start-delay S]
#
# Contract
#   * Checks before anything starts (exit 2, one line naming the bag or topic): BAG exists and
#     opens (rosbag2 directory, .mcap or .db3), SCENARIO exists and loads, and the bag holds
#     every mocap topic of the scenario, of the type its ik_node takes (ik_node `mocap.input`
#     and `topics.mocap_*`; default PoseStamped on /vrpn_mocap/<arm.<seg>.mocap.rigid_body>/pose).
#   * Then `soft-dosmc warmup --if-needed SCENARIO` (scripts/lib.sh::sdr_warm_kernels, log
#     warmup.log): the numba kernels compile once per machine and core version (~0.2 s after).
#   * Starts, each in its own process group, with `--ros-args --params-file SCENARIO
#     -p use_sim_time:=true`: [recorder_node], [reference_node], pressure_node,
#     controller_node (with --controller: a node-specific params file selecting NAME, after the
#     scenario), observer_node, ik_node. There is no plant: the chain's input is the bag.
#   * Reference: when the bag has /soft_arm/reference it is replayed from the bag (the run's
#     own reference, stamped like the mocap) and reference_node is NOT started; otherwise
#     reference_node runs on the bag's /clock with -p time_origin:=first_tick (the schedule
#     starts at the first clock tick; `absolute` would evaluate it at the epoch stamps).
#   * Replay: bag_replay_node (no params file, wall clock) with replay.bag:=BAG,
#     replay.rate:=R (default 1.0), replay.publish_clock:=true, replay.topics:= the scenario's
#     mocap topics (+ /soft_arm/reference when taken from the bag). Nothing else is replayed:
#     the bag's own /soft_arm/joint_states, disturbance_estimate, ... would collide with what
#     the replayed nodes publish. It starts only when the graph is wired (every link of the
#     chain, the recorder's subscriptions and the /clock subscriptions of the sim-time nodes
#     are visible; --ready-timeout), waits for one matched subscriber per topic and for
#     every link of the replay and the chain to be matched at both ends, as each node reports
#     it in its diagnostics (replay.confirm_matched; a link matched only at the writer loses
#     the first frame, which once made a lockstep replay differ from the offline one), then
#     --start-delay more (default 1.0 s): without it the replay node's own warm-up made the
#     first messages ~0.3 s late, and the catch-up burst overflowed ik_node's 5-deep
#     best-effort mocap queue (the first ~60 frames were lost in a measured run).
#   * --lockstep: flow-controlled replay. bag_replay_node publishes one mocap frame (all the
#     scenario's mocap topics with one stamp, and the messages recorded before it), then waits
#     for the pressure_command it causes (replay.answer_topic) before the next; the observer
#     runs with sync_input:=true (it steps tick k with the control_input of tick k-1). No
#     catch-up bursts, no best-effort losses, no reordering: the result equals the offline
#     replay (`soft-dosmc replay`) to rounding. --rate then caps the speed (default 1000 = as
#     fast as the chain answers). Without --lockstep the bag's recorded timing is kept
#     (default rate 1.0), as a live mocap stream would arrive.
#   * Clock: every node but the replay node uses the bag's time (use_sim_time), so stamps,
#     latencies and the recorder's receive times are bag times; the controller then runs
#     with sync_reference (its default under use_sim_time).
#   * pressure_node: pressure.watchdog_timeout_s:=60.0. Its watchdog runs on the steady
#     clock and no valve is connected in a replay; at small R (or on a loaded machine) mocap
#     gaps stretch to more than the 80 ms default and would insert vent commands that the
#     recorded run never sent.
#   * --record DIR: recorder_node records what the chain produces: /soft_arm/joint_states,
#     disturbance_estimate, control_input, generalized_forces, saturation_law,
#     pressure_command, /diagnostics, and the /soft_arm/reference the controller used (so
#     `soft-dosmc analyze DIR` works; the replay waits until the recorder has subscribed to
#     a replayed reference too). DIR must not exist.
#   * --viz: also shape_viz_node on the bag's time (markers, TF when tf2_msgs exists); with
#     --record the new bag also gets /soft_arm/markers, /tf and /tf_static.
#   * Waits until every node logged READY (--ready-timeout, default 30 s each), then until the
#     replay node logs REPLAY DONE and exits (--wall-timeout, default bag length / R + 60 s,
#     with --lockstep 4 x bag length + 60 s,
#     which is a failure), then lets the chain drain (--drain, default 1.0 s: the last frame's
#     commands reach the recorder), then stops everything (SIGTERM to each process group, then
#     SIGKILL), one log per node in the log directory (--log-dir, default a new
#     /tmp/replay.XXXXXX), and prints where the logs and the bag are.
#   * Stopping: Ctrl-C at a terminal, SIGTERM or SIGHUP stop the run (exit 130 / 143 / 129
#     unless a node failed). Started in the background by another script or a supervisor,
#     this script has SIGINT ignored (POSIX: a non-interactive shell starts background jobs
#     so, and a trap cannot undo it): stop it with SIGTERM. SIGKILL of the script stops the
#     nodes too: each gets SIGTERM when the script dies (SDR_PARENT_PID, prctl).
#   * Exit status: 0 when every node started, the replay ran to its end and every node exited
#     0; 1 when a node died, failed to start, exited non-zero, or the replay did not finish;
#     2 for a usage error (missing bag or scenario, mocap topic not in the bag, bad option);
#     130 / 143 on Ctrl-C / SIGTERM.
#   * ROS_DOMAIN_ID (random 1..100) and localhost-only discovery are set unless already set.

set -o errexit -o nounset -o pipefail

SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=lib.sh
. "$SCRIPT_DIR/lib.sh"

usage() {
    sed -n '4,7p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

die_usage() { sdr_log "$*"; usage; }
die() { sdr_log "$*"; exit 2; }

BAG=""
SCENARIO=""
CONTROLLER=""
RATE=""
LOCKSTEP=0
RECORD=""
VIZ=0
LOG_DIR=""
READY_TIMEOUT=30
WALL_TIMEOUT=""
DRAIN=1.0
START_DELAY=1.0

is_number() { [[ "$1" =~ ^[0-9]+([.][0-9]+)?$ ]]; }

while [[ $# -gt 0 ]]; do
    case "$1" in
        --controller) [[ $# -ge 2 ]] || die_usage "--controller needs a NAME"; CONTROLLER="$2"; shift 2 ;;
        --rate) [[ $# -ge 2 ]] || die_usage "--rate needs a number"; RATE="$2"; shift 2 ;;
        --lockstep) LOCKSTEP=1; shift ;;
        --record) [[ $# -ge 2 ]] || die_usage "--record needs a DIR"; RECORD="$2"; shift 2 ;;
        --viz) VIZ=1; shift ;;
        --log-dir) [[ $# -ge 2 ]] || die_usage "--log-dir needs a DIR"; LOG_DIR="$2"; shift 2 ;;
        --ready-timeout) [[ $# -ge 2 ]] || die_usage "--ready-timeout needs seconds"; READY_TIMEOUT="$2"; shift 2 ;;
        --wall-timeout) [[ $# -ge 2 ]] || die_usage "--wall-timeout needs seconds"; WALL_TIMEOUT="$2"; shift 2 ;;
        --drain) [[ $# -ge 2 ]] || die_usage "--drain needs seconds"; DRAIN="$2"; shift 2 ;;
        --start-delay) [[ $# -ge 2 ]] || die_usage "--start-delay needs seconds"; START_DELAY="$2"; shift 2 ;;
        -h|--help) usage ;;
        -*) die_usage "unknown option: $1" ;;
        *)
            if [[ -z "$BAG" ]]; then BAG="$1"
            elif [[ -z "$SCENARIO" ]]; then SCENARIO="$1"
            else die_usage "expected BAG and SCENARIO, got a third argument '$1'"
            fi
            shift ;;
    esac
done

[[ -n "$BAG" && -n "$SCENARIO" ]] || die_usage "BAG and SCENARIO are required"
[[ -e "$BAG" ]] || die "BAG: no such bag: $BAG"
[[ -f "$SCENARIO" ]] || die "SCENARIO: no such file: $SCENARIO"
BAG="$(cd "$(dirname "$BAG")" && pwd)/$(basename "$BAG")"
SCENARIO="$(cd "$(dirname "$SCENARIO")" && pwd)/$(basename "$SCENARIO")"
if [[ -z "$RATE" ]]; then RATE=$([[ "$LOCKSTEP" == 1 ]] && echo 1000.0 || echo 1.0); fi
if ! { is_number "$RATE" && awk -v r="$RATE" 'BEGIN { exit !(r > 0 && r <= 1000) }'; }; then
    die_usage "--rate: expected a number in (0, 1000], got '$RATE'"
fi
if [[ "$RATE" != *.* ]]; then RATE="$RATE.0"; fi   # ROS float parameter
for value in "$READY_TIMEOUT" "$DRAIN" "$START_DELAY" ${WALL_TIMEOUT:+"$WALL_TIMEOUT"}; do
    is_number "$value" || die_usage "timeouts: expected a number of seconds, got '$value'"
done
if [[ "$START_DELAY" != *.* ]]; then START_DELAY="$START_DELAY.0"; fi
if [[ -n "$RECORD" && ( -e "$RECORD" || -L "$RECORD" ) ]]; then
    die_usage "--record: $RECORD exists; the recorder refuses to overwrite a bag"
fi

# Bag and scenario facts, checked before anything starts: the scenario's mocap topics must be
# in the bag; is the reference recorded; how long is the bag.
if ! FACTS="$("$SDR_PYTHON" - "$BAG" "$SCENARIO" "$LOCKSTEP" <<'PY'
import sys
import warnings

bag_path, scenario_path, lockstep = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
try:
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    scenario = load_scenario(scenario_path)
    mocap_input = scenario.mocap_input
    mocap = list(dict.fromkeys(t for t, _ in mocap_input.sources(scenario.arm).values()))
except Exception as error:  # noqa: BLE001 - one line for the user
    sys.exit(f"scenario '{scenario_path}': {error}")
try:
    from soft_dosmc_ros.bags import open_bag
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_bag(bag_path) as bag:
            topics = dict(bag.topics)
            length_s = max(bag.end_ns - bag.start_ns, 0) * 1e-9
except Exception as error:  # noqa: BLE001 - one line for the user
    sys.exit(f"bag '{bag_path}': cannot be opened: {error}")
for topic in mocap:
    if topic not in topics:
        sys.exit(f"bag '{bag_path}', topic '{topic}': the scenario's mocap topic is not in the "
                 f"bag (topics: {', '.join(sorted(topics)) or 'none'})")
    if not topics[topic].count:
        sys.exit(f"bag '{bag_path}', topic '{topic}': no messages")
    if topics[topic].msgtype != mocap_input.msgtype:
        sys.exit(f"bag '{bag_path}', topic '{topic}': type {topics[topic].msgtype}, but the "
                 f"scenario's ik_node takes mocap.input {mocap_input.kind!r} "
                 f"({mocap_input.msgtype})")
if lockstep and mocap_input.kind == "tf":
    sys.exit(f"scenario '{scenario_path}': --lockstep groups mocap frames by header stamp; "
             "tf2_msgs/TFMessage has none (record PoseStamped, TransformStamped or RigidBodies)")
print(",".join(mocap), int("/soft_arm/reference" in topics), f"{length_s:.3f}")
PY
)"; then
    sdr_log "cannot replay $BAG with $SCENARIO (see above)"
    exit 2
fi
read -r MOCAP_TOPICS BAG_HAS_REFERENCE BAG_LENGTH <<< "$FACTS"
if [[ -z "$WALL_TIMEOUT" ]]; then
    WALL_TIMEOUT="$(awk -v l="$BAG_LENGTH" -v r="$RATE" -v s="$LOCKSTEP" \
        'BEGIN { printf "%.0f\n", (s ? 4 * l : l / r) + 60 }')"
fi

if [[ -z "$LOG_DIR" ]]; then LOG_DIR="$(mktemp -d /tmp/replay.XXXXXX)"; fi
mkdir -p "$LOG_DIR"
LOG_DIR="$(cd "$LOG_DIR" && pwd)"

CHAIN=(pressure_node controller_node observer_node ik_node)
if [[ "$BAG_HAS_REFERENCE" == 0 ]]; then CHAIN=(reference_node "${CHAIN[@]}"); fi
NODES=("${CHAIN[@]}")
if [[ -n "$RECORD" ]]; then NODES=(recorder_node "${NODES[@]}"); fi
if [[ "$VIZ" == 1 ]]; then NODES+=(shape_viz_node); fi
REPLAY_TOPICS="$MOCAP_TOPICS"
if [[ "$BAG_HAS_REFERENCE" == 1 ]]; then REPLAY_TOPICS+=",/soft_arm/reference"; fi
RECORD_TOPICS="/soft_arm/joint_states,/soft_arm/disturbance_estimate,/soft_arm/control_input"
RECORD_TOPICS+=",/soft_arm/generalized_forces,/soft_arm/saturation_law"
RECORD_TOPICS+=",/soft_arm/pressure_command,/soft_arm/reference,/diagnostics"
if [[ "$VIZ" == 1 ]]; then RECORD_TOPICS+=",/soft_arm/markers,/tf,/tf_static"; fi

declare -A COMMANDS=()
for node in "${NODES[@]}" bag_replay_node; do
    if ! COMMANDS[$node]="$(sdr_resolve "$node")"; then
        sdr_log "cannot start $node: executable not found (install the package or run from the source tree)"
        exit 2
    fi
    if [[ "${COMMANDS[$node]}" == *" -m "* ]]; then   # source tree: make the package importable
        export PYTHONPATH="$SDR_ROOT${PYTHONPATH:+:$PYTHONPATH}"
    fi
done

node_args() {   # extra --ros-args of one node
    local node="$1"
    local -a args=()
    if [[ "$node" == bag_replay_node ]]; then
        args+=(-p "replay.bag:=$BAG" -p "replay.rate:=$RATE" -p replay.publish_clock:=true
               -p "replay.topics:=[${REPLAY_TOPICS}]" -p replay.min_subscribers:=1
               -p "replay.wait_for_subscribers_s:=${READY_TIMEOUT}.0" -p "replay.start_delay_s:=${START_DELAY}"
               -p replay.confirm_matched:=true -p "replay.confirm_topics:=[$(confirm_topics)]")
        if [[ "$LOCKSTEP" == 1 ]]; then
            args+=(-p replay.answer_topic:=/soft_arm/pressure_command
                   -p "replay.frame_topics:=[${MOCAP_TOPICS}]")
        fi
        printf '%s\n' "${args[@]}"
        return
    fi
    # Overrides go into a params file for this node alone, after the scenario: a global
    # `-p NAME:=VALUE` would lose to the same key in the scenario's section of the node.
    local -a set=(use_sim_time:=true)
    case "$node" in
        controller_node)
            if [[ -n "$CONTROLLER" ]]; then set+=("controller:=\"$CONTROLLER\""); fi ;;
        pressure_node) set+=(pressure.watchdog_timeout_s:=60.0) ;;
        observer_node)
            if [[ "$LOCKSTEP" == 1 ]]; then set+=(sync_input:=true); fi ;;
        reference_node) set+=(time_origin:=first_tick) ;;
        recorder_node) set+=("recorder.output:=\"$RECORD\"" "recorder.topics:=[${RECORD_TOPICS}]") ;;
    esac
    args+=(--params-file "$SCENARIO"
           --params-file "$(sdr_node_params "$LOG_DIR/$node.params.yaml" "$node" "${set[@]}")")
    printf '%s\n' "${args[@]}"
}

# The wiring the replay needs before its first message, as topic:publishers:subscribers
# (at least). Messages sent before a link is matched are lost (volatile QoS), and a chain that
# misses its first frames starts its estimator and laws on other samples than the recorded run.
graph_requirements() {
    local rec=0 sim_nodes=${#NODES[@]} topic
    if [[ -n "$RECORD" ]]; then rec=1; fi
    local -a req=()
    IFS=',' read -r -a mocap <<< "$MOCAP_TOPICS"
    for topic in "${mocap[@]}"; do req+=("$topic:0:1"); done
    req+=("/soft_arm/joint_states:1:$((2 + rec))" "/soft_arm/disturbance_estimate:1:$((1 + rec))"
          "/soft_arm/control_input:1:$((1 + rec))" "/soft_arm/generalized_forces:1:$((1 + rec))"
          "/soft_arm/saturation_law:1:$rec" "/soft_arm/pressure_command:1:$rec"
          "/clock:0:$sim_nodes")
    # the recorder subscribes to a topic once it has a publisher: a replayed reference has
    # none before the replay starts, so only reference_node's is waited for with the recorder
    if [[ "$BAG_HAS_REFERENCE" == 1 ]]; then
        req+=("/soft_arm/reference:0:1")
    else
        req+=("/soft_arm/reference:1:$((1 + rec))")
    fi
    printf '%s\n' "${req[@]}"
}

confirm_topics() {   # the chain's links, as /topic:N for replay.confirm_topics
    local entry out=""
    while IFS= read -r entry; do
        out+="${out:+,}'${entry%:*:*}:${entry##*:}'"
    done < <(graph_requirements)
    # the recorder subscribes to a replayed reference once the replay node publishes it:
    # counted here, where the replay node exists (replay.confirm_topics keeps the larger N)
    if [[ "$BAG_HAS_REFERENCE" == 1 && -n "$RECORD" ]]; then out+=",'/soft_arm/reference:2'"; fi
    printf '%s' "$out"
}

wait_for_graph() {   # status 1 when the graph is not complete within $1 seconds
    local -a req=()
    mapfile -t req < <(graph_requirements)
    "$SDR_PYTHON" - "$1" "${req[@]}" <<'PY'
import sys
import time

import rclpy

timeout = float(sys.argv[1])
wanted = [(t, int(p), int(s)) for t, p, s in (e.rsplit(":", 2) for e in sys.argv[2:])]
rclpy.init()
node = rclpy.create_node(f"replay_graph_probe_{__import__('os').getpid()}")
try:
    deadline = time.monotonic() + timeout
    while True:
        short = [(t, node.count_publishers(t), p, node.count_subscribers(t), s)
                 for t, p, s in wanted]
        short = [x for x in short if x[1] < x[2] or x[3] < x[4]]
        if not short:
            sys.exit(0)
        if time.monotonic() > deadline:
            print("[sdr] graph incomplete after %s s: %s" % (timeout, "; ".join(
                f"{t} has {pc}/{p} publishers, {sc}/{s} subscribers"
                for t, pc, p, sc, s in short)), file=sys.stderr)
            sys.exit(1)
        time.sleep(0.05)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
PY
}

INTERRUPTED=""
trap sdr_finish EXIT
trap 'INTERRUPTED=130' INT
trap 'INTERRUPTED=143' TERM
trap 'INTERRUPTED=129' HUP

sdr_log "replay $BAG (${BAG_LENGTH} s) with $SCENARIO $([[ "$LOCKSTEP" == 1 ]] && echo "in lockstep (rate cap $RATE)" || echo "at rate $RATE"), reference from $([[ "$BAG_HAS_REFERENCE" == 1 ]] && echo "the bag" || echo reference_node), ROS_DOMAIN_ID=$ROS_DOMAIN_ID, logs in $LOG_DIR"
# the numba kernels compile once per machine and core version, not in every node at once
sdr_warm_kernels "$LOG_DIR" "$SCENARIO"
if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi
for node in "${NODES[@]}"; do
    read -r -a cmd <<< "${COMMANDS[$node]}"
    mapfile -t extra < <(node_args "$node")
    sdr_start "$node" "$LOG_DIR" "${cmd[@]}" --ros-args "${extra[@]}"
    if ! sdr_wait_ready "$node" "$READY_TIMEOUT"; then
        sdr_log "$node failed to start"
        exit 1
    fi
    if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi
done
if ! wait_for_graph "$READY_TIMEOUT"; then
    sdr_log "the chain is not wired; not replaying"
    exit 1
fi
if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi
sdr_log "all ${#NODES[@]} nodes READY and connected; replaying $REPLAY_TOPICS"

read -r -a cmd <<< "${COMMANDS[bag_replay_node]}"
mapfile -t extra < <(node_args bag_replay_node)
sdr_start bag_replay_node "$LOG_DIR" "${cmd[@]}" --ros-args "${extra[@]}"
if ! sdr_wait_ready bag_replay_node "$READY_TIMEOUT"; then
    sdr_log "bag_replay_node failed to start"
    exit 1
fi

replay_log="$LOG_DIR/bag_replay_node.log"
replay_pid="${SDR_PIDS[bag_replay_node]}"
limit_ns=$(sdr_deadline_ns "$WALL_TIMEOUT")
while :; do
    if [[ -n "$INTERRUPTED" ]]; then sdr_log "interrupted"; exit "$INTERRUPTED"; fi
    if ! kill -0 "$replay_pid" 2>/dev/null; then
        if grep -q "REPLAY DONE" "$replay_log" 2>/dev/null; then
            sdr_log "replay: $(grep -m 1 -o 'REPLAY DONE.*' "$replay_log")"
            break
        fi
        sdr_log "bag_replay_node exited before REPLAY DONE; last lines of $replay_log:"
        tail -n 20 "$replay_log" >&2 || true
        exit 1
    fi
    for node in "${NODES[@]}"; do
        if ! kill -0 "${SDR_PIDS[$node]}" 2>/dev/null; then
            sdr_log "$node died during the replay; see ${SDR_LOGS[$node]}"
            exit 1
        fi
    done
    if (( $(date +%s%N) > limit_ns )); then
        sdr_log "replay not done after ${WALL_TIMEOUT} s"
        exit 1
    fi
    sleep 0.1
done
if grep -q "starting without" "$replay_log"; then
    sdr_log "the replay started before every topic had a subscriber; results are incomplete"
    exit 1
fi

# The chain has no end-of-stream marker: give the last frame time to reach the recorder.
drain_ns=$(sdr_deadline_ns "$DRAIN")
while (( $(date +%s%N) < drain_ns )); do
    if [[ -n "$INTERRUPTED" ]]; then exit "$INTERRUPTED"; fi
    sleep 0.05
done
for node in "${NODES[@]}"; do
    if ! kill -0 "${SDR_PIDS[$node]}" 2>/dev/null; then
        sdr_log "$node died during the replay; see ${SDR_LOGS[$node]}"
        exit 1
    fi
done
exit 0
