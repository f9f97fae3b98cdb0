# shellcheck shell=bash
# scripts/lib.sh - launch-free orchestration helpers for soft_dosmc_ros nodes.
#
# Contract
#   * Source it from a bash (>= 4) script:  . "$(dirname "$0")/lib.sh"
#     The caller owns the shell options (set -o errexit -o nounset -o pipefail); every
#     function here is safe under them and reports failure through its return status.
#   * Call sdr_start in the script's own shell, never inside $(...) or a pipeline: the
#     process table (SDR_PIDS, SDR_PGIDS, SDR_LOGS) lives in shell variables.
#   * Recommended:  trap sdr_stop_all EXIT
#   * Environment defaults (only when unset): ROS_DOMAIN_ID a free one in 1..100 (locked),
#     ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (unless ROS_LOCALHOST_ONLY is set),
#     PYTHONUNBUFFERED=1 and RCUTILS_LOGGING_BUFFERED_STREAM=0 so READY lines reach logs.
#
# Functions
#   sdr_resolve EXE          print the command that runs executable EXE of the package:
#                            `ros2 run soft_dosmc_ros EXE` if the ros2 CLI exists, else
#                            <prefix>/lib/soft_dosmc_ros/EXE for a prefix of AMENT_PREFIX_PATH,
#                            else $VIRTUAL_ENV/bin/EXE, else EXE on PATH, else (source tree)
#                            `$SDR_PYTHON -m soft_dosmc_ros.nodes.EXE`. Words are separated by
#                            spaces (paths with spaces are not supported). Status 1 if none.
#   sdr_start NAME LOGDIR CMD...
#                            start CMD in its own session/process group (setsid), stdout and
#                            stderr to LOGDIR/NAME.log; records pid and process group. The
#                            node gets SDR_PARENT_PID=$$: it stops when this shell dies.
#                            Also writes LOGDIR/NAME.pid: one line "PID PGID" (the process
#                            started and its process group), for tools that signal one node
#                            of a running graph (benchmarks/fault_matrix.py); left in place
#                            after the run.
#   sdr_wait_ready NAME TIMEOUT [PATTERN]
#                            wait until the log shows READY (or PATTERN, an ERE); status 1 if
#                            the process died or TIMEOUT seconds passed (log tail to stderr).
#   sdr_wait_all_ready TIMEOUT NAME...
#                            sdr_wait_ready for each NAME, started together: the nodes start in
#                            parallel and each gets TIMEOUT seconds from this call.
#   sdr_warmup SCENARIO...   compile the core's numba kernels that the scenarios need, once per
#                            machine and version of the core (`soft-dosmc warmup --if-needed`:
#                            about 0.2 s when that already happened, without importing numba),
#                            with the interpreter and package copy the nodes resolve to. Output
#                            to stdout; status of the warm-up.
#   sdr_warm_kernels LOGDIR SCENARIO...
#                            sdr_warmup into LOGDIR/warmup.log, one line here if it compiled
#                            anything or failed; always status 0.
#   sdr_check_alive          status 1 (and a message per process) if any recorded process died.
#   sdr_stop_all [TIMEOUT]   SIGTERM to every recorded process group, wait up to TIMEOUT
#                            (default $SDR_STOP_TIMEOUT, 10 s), then SIGKILL. SIGTERM because
#                            a background process has SIGINT ignored until its handler is
#                            installed. Signals go to the process group because `ros2 run`
#                            does not forward SIGTERM to the node. Exit codes land in
#                            SDR_STATUS[NAME]; status 1 if any process needed escalation or
#                            exited non-zero (its log's last lines to stderr). Idempotent
#                            (the table is cleared).

if [[ -z "${SDR_LIB_LOADED:-}" ]]; then
SDR_LIB_LOADED=1

SDR_PACKAGE=soft_dosmc_ros
SDR_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
: "${SDR_PYTHON:=${VIRTUAL_ENV:+$VIRTUAL_ENV/bin/python}}"
: "${SDR_PYTHON:=python3}"
: "${SDR_STOP_TIMEOUT:=10}"
declare -gA SDR_PIDS=() SDR_PGIDS=() SDR_LOGS=() SDR_STATUS=()
declare -ga SDR_ORDER=()

if [[ -z "${ROS_DOMAIN_ID:-}" ]]; then
    # Claim a free domain with the same flock'ed files the test harness uses
    # (test/ros_harness.py), held on fd 9 for this shell's lifetime: two graphs started at
    # the same time on this machine never share a domain.
    SDR_LOCK_DIR="${SOFT_DOSMC_LOCK_DIR:-/tmp/soft_dosmc_ros_domains}"
    mkdir -p "$SDR_LOCK_DIR"
    start=$(( RANDOM % 100 ))
    for (( step = 0; step < 100; step++ )); do
        candidate=$(( (start + step) % 100 + 1 ))
        exec 9>>"$SDR_LOCK_DIR/$candidate.lock"
        if flock -n 9; then ROS_DOMAIN_ID=$candidate; break; fi
        exec 9>&-
    done
    unset start step candidate
    if [[ -z "${ROS_DOMAIN_ID:-}" ]]; then
        ROS_DOMAIN_ID=$(( (RANDOM % 100) + 1 ))
        printf '[sdr] no free domain in %s; using %s unlocked\n' "$SDR_LOCK_DIR" "$ROS_DOMAIN_ID" >&2
    fi
fi
export ROS_DOMAIN_ID
if [[ -z "${ROS_LOCALHOST_ONLY:-}" && -z "${ROS_AUTOMATIC_DISCOVERY_RANGE:-}" ]]; then
    export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
fi
export PYTHONUNBUFFERED=1
export RCUTILS_LOGGING_BUFFERED_STREAM="${RCUTILS_LOGGING_BUFFERED_STREAM:-0}"

sdr_log() { printf '[sdr] %s\n' "$*" >&2; }

# sdr_node_params FILE NODE NAME:=VALUE...: write a params file for NODE alone (dotted names
# become nested keys, values are YAML scalars: 0.0 float, true bool, text string) and print
# FILE. Pass it with --params-file AFTER the scenario: a command-line `-p NAME:=VALUE` is global
# and loses to the same key in the scenario's own section of NODE.
sdr_node_params() {
    local file="${1:?usage: sdr_node_params FILE NODE NAME:=VALUE...}" node="${2:?node}"
    shift 2
    "$SDR_PYTHON" - "$file" "$node" "$@" <<'PY' || return 1
import sys

import yaml

path, node, *pairs = sys.argv[1:]
params = {}
for pair in pairs:
    name, sep, value = pair.partition(":=")
    if not sep or not name:
        sys.exit(f"sdr_node_params: expected NAME:=VALUE, got {pair!r}")
    *groups, leaf = name.split(".")
    target = params
    for group in groups:
        target = target.setdefault(group, {})
    target[leaf] = yaml.safe_load(value)
with open(path, "w", encoding="utf-8") as handle:
    yaml.safe_dump({node: {"ros__parameters": params}}, handle, sort_keys=False)
PY
    printf '%s\n' "$file"
}

# now + $1 seconds (decimals allowed) in nanoseconds since the epoch
sdr_deadline_ns() { awk -v now="$(date +%s%N)" -v t="$1" 'BEGIN { printf "%.0f\n", now + t * 1e9 }'; }

sdr_resolve() {
    local exe="${1:?usage: sdr_resolve EXE}" prefix
    if command -v ros2 >/dev/null 2>&1; then
        printf 'ros2 run %s %s\n' "$SDR_PACKAGE" "$exe"
        return 0
    fi
    local -a prefixes=()
    IFS=':' read -r -a prefixes <<< "${AMENT_PREFIX_PATH:-}"
    for prefix in "${prefixes[@]}"; do
        if [[ -n "$prefix" && -x "$prefix/lib/$SDR_PACKAGE/$exe" ]]; then
            printf '%s\n' "$prefix/lib/$SDR_PACKAGE/$exe"
            return 0
        fi
    done
    if [[ -n "${VIRTUAL_ENV:-}" && -x "$VIRTUAL_ENV/bin/$exe" ]]; then
        printf '%s\n' "$VIRTUAL_ENV/bin/$exe"
        return 0
    fi
    if command -v "$exe" >/dev/null 2>&1; then
        command -v "$exe"
        return 0
    fi
    if [[ -f "$SDR_ROOT/$SDR_PACKAGE/nodes/$exe.py" ]]; then
        printf '%s -m %s.nodes.%s\n' "$SDR_PYTHON" "$SDR_PACKAGE" "$exe"
        return 0
    fi
    sdr_log "executable '$exe' of $SDR_PACKAGE not found (ros2, AMENT_PREFIX_PATH, VIRTUAL_ENV, PATH)"
    return 1
}

# pgid of a pid, empty when the process is gone
sdr_pgid_of() { ps -o pgid= -p "$1" 2>/dev/null | tr -d ' ' || true; }

sdr_start() {
    local name="${1:?usage: sdr_start NAME LOGDIR CMD...}" logdir="${2:?usage: sdr_start NAME LOGDIR CMD...}"
    shift 2
    if [[ $# -eq 0 ]]; then sdr_log "sdr_start $name: no command"; return 1; fi
    if [[ -n "${SDR_PIDS[$name]:-}" ]]; then sdr_log "sdr_start: '$name' already started"; return 1; fi
    mkdir -p "$logdir"
    local log="$logdir/$name.log"
    # From a non-interactive script the background job is not a group leader, so setsid does
    # not fork and $! is the node itself, leader of its own process group.
    # SDR_PARENT_PID: the node stops (SIGTERM to itself, prctl PR_SET_PDEATHSIG) when this
    # shell dies, even by SIGKILL, instead of living on in its own session
    SDR_PARENT_PID=$$ setsid "$@" >"$log" 2>&1 </dev/null &
    local pid=$! pgid="" child i
    for (( i = 0; i < 200; i++ )); do   # until setsid() has run (at most ~2 s)
        pgid="$(sdr_pgid_of "$pid")"
        [[ -z "$pgid" || "$pgid" == "$pid" ]] && break
        child="$(pgrep -P "$pid" 2>/dev/null | head -n 1 || true)"   # setsid forked
        if [[ -n "$child" && "$(sdr_pgid_of "$child")" == "$child" ]]; then pgid="$child"; break; fi
        sleep 0.01
    done
    SDR_PIDS[$name]=$pid
    SDR_PGIDS[$name]=${pgid:-$pid}
    SDR_LOGS[$name]=$log
    SDR_ORDER+=("$name")
    printf '%s %s\n' "$pid" "${pgid:-$pid}" >"$logdir/$name.pid"
    sdr_log "started $name (pid $pid, log $log): $*"
}

sdr_wait_ready() {
    local name="${1:?usage: sdr_wait_ready NAME TIMEOUT [PATTERN]}" timeout="${2:?usage: sdr_wait_ready NAME TIMEOUT}"
    local pattern="${3:-(^|[^A-Za-z_])READY( |$)}"
    local pid="${SDR_PIDS[$name]:-}" log="${SDR_LOGS[$name]:-}"
    if [[ -z "$pid" ]]; then sdr_log "sdr_wait_ready: '$name' was not started"; return 1; fi
    local limit_ns; limit_ns=$(sdr_deadline_ns "$timeout")
    while :; do
        if grep -Eq -- "$pattern" "$log" 2>/dev/null; then
            return 0
        fi
        if ! kill -0 "$pid" 2>/dev/null; then
            sdr_log "$name died before it was ready; last lines of $log:"
            tail -n 20 "$log" >&2 || true
            return 1
        fi
        if (( $(date +%s%N) > limit_ns )); then
            sdr_log "$name not ready after ${timeout} s; last lines of $log:"
            tail -n 20 "$log" >&2 || true
            return 1
        fi
        sleep 0.05
    done
}

sdr_wait_all_ready() {
    local timeout="${1:?usage: sdr_wait_all_ready TIMEOUT NAME...}" name
    shift
    local limit_ns; limit_ns=$(sdr_deadline_ns "$timeout")
    for name in "$@"; do
        local left; left=$(awk -v l="$limit_ns" -v now="$(date +%s%N)" 'BEGIN { t = (l - now) / 1e9; printf "%.3f\n", (t > 0 ? t : 0) }')
        sdr_wait_ready "$name" "$left" || return 1
    done
}

# The command (words) that runs `soft-dosmc warmup` like the nodes run: the soft-dosmc found
# where sdr_resolve finds node executables (never through `ros2 run`, whose CLI costs about a
# second), as `<its python> -m soft_dosmc_ros.cli.warmup` when it is a Python script; the
# source tree's module otherwise.
sdr_warmup_command() {
    local exe="" prefix py=""
    local -a prefixes=()
    IFS=':' read -r -a prefixes <<< "${AMENT_PREFIX_PATH:-}"
    for prefix in "${prefixes[@]}"; do
        if [[ -n "$prefix" && -x "$prefix/lib/$SDR_PACKAGE/soft-dosmc" ]]; then exe="$prefix/lib/$SDR_PACKAGE/soft-dosmc"; break; fi
    done
    if [[ -z "$exe" && -n "${VIRTUAL_ENV:-}" && -x "$VIRTUAL_ENV/bin/soft-dosmc" ]]; then exe="$VIRTUAL_ENV/bin/soft-dosmc"; fi
    if [[ -z "$exe" ]]; then exe="$(command -v soft-dosmc 2>/dev/null || true)"; fi
    if [[ -n "$exe" ]]; then
        py="$(head -n 1 "$exe" 2>/dev/null | sed -n 's/^#![[:space:]]*\([^[:space:]]*python[0-9.]*\)[[:space:]]*$/\1/p')"
        if [[ -n "$py" && -x "$py" ]]; then
            printf '%s -m %s.cli.warmup\n' "$py" "$SDR_PACKAGE"
        else
            printf '%s warmup\n' "$exe"
        fi
        return 0
    fi
    printf 'env PYTHONPATH=%s %s -m %s.cli.warmup\n' "$SDR_ROOT${PYTHONPATH:+:$PYTHONPATH}" \
        "$SDR_PYTHON" "$SDR_PACKAGE"
}

sdr_warmup() {
    local -a cmd=()
    read -r -a cmd <<< "$(sdr_warmup_command)"
    "${cmd[@]}" --if-needed --quiet "$@"
}

# sdr_warm_kernels LOGDIR SCENARIO...: sdr_warmup with its output in LOGDIR/warmup.log and one
# line here when it compiled something or failed (a failure is not fatal: the nodes then
# compile what they need themselves, slowly).
sdr_warm_kernels() {
    local logdir="${1:?usage: sdr_warm_kernels LOGDIR SCENARIO...}"
    shift
    local log="$logdir/warmup.log"
    if ! sdr_warmup "$@" >"$log" 2>&1; then
        sdr_log "warm-up failed (see $log); the nodes compile what they need themselves"
    elif ! grep -q "already done" "$log"; then
        sdr_log "$(grep -m 1 -o 'warmup took.*' "$log" || echo "warm-up done")"
    fi
    return 0
}

sdr_check_alive() {
    local name rc=0
    for name in "${SDR_ORDER[@]}"; do
        if ! kill -0 "${SDR_PIDS[$name]}" 2>/dev/null; then
            sdr_log "$name (pid ${SDR_PIDS[$name]}) is not running; last lines of ${SDR_LOGS[$name]}:"
            tail -n 15 "${SDR_LOGS[$name]}" >&2 2>/dev/null || true
            rc=1
        fi
    done
    return "$rc"
}

# true while any recorded process group still has a member
sdr_any_alive() {
    local name
    for name in "${SDR_ORDER[@]}"; do
        if kill -0 -- "-${SDR_PGIDS[$name]}" 2>/dev/null; then return 0; fi
    done
    return 1
}

sdr_signal_all() {
    local sig="$1" name
    for name in "${SDR_ORDER[@]}"; do
        kill "-$sig" -- "-${SDR_PGIDS[$name]}" 2>/dev/null || true
    done
}

# wait until no recorded group is alive or $1 seconds passed; status 1 on timeout
sdr_wait_gone() {
    local limit_ns; limit_ns=$(sdr_deadline_ns "$1")
    while sdr_any_alive; do
        if (( $(date +%s%N) > limit_ns )); then return 1; fi
        sleep 0.05
    done
    return 0
}

sdr_stop_all() {
    local timeout="${1:-$SDR_STOP_TIMEOUT}" rc=0 name status
    if [[ ${#SDR_ORDER[@]} -eq 0 ]]; then return 0; fi
    # SIGTERM, not SIGINT: a process started in the background by a script has SIGINT
    # ignored until it installs its own handler (POSIX), so a node still starting would miss
    # it; SIGTERM is handled like SIGINT once the node runs and ends it before that
    sdr_signal_all TERM
    if ! sdr_wait_gone "$timeout"; then
        rc=1
        sdr_log "some processes ignored SIGTERM for ${timeout} s; sending SIGKILL"
        sdr_signal_all KILL
        sdr_wait_gone 5 || true
    fi
    for name in "${SDR_ORDER[@]}"; do
        status=0
        wait "${SDR_PIDS[$name]}" 2>/dev/null || status=$?
        SDR_STATUS[$name]=$status
        if [[ "$status" != 0 ]]; then
            sdr_log "$name exited with status $status; last lines of ${SDR_LOGS[$name]}:"
            tail -n 15 "${SDR_LOGS[$name]}" >&2 2>/dev/null || true
            rc=1
        fi
    done
    SDR_ORDER=()
    SDR_PIDS=()
    SDR_PGIDS=()
    SDR_LOGS=()
    return "$rc"
}

fi

# EXIT trap of the graph scripts: stop everything started, say where the logs (and the bag,
# if RECORD is set) are, and exit non-zero when a node failed. Uses LOG_DIR and RECORD.
sdr_finish() {
    local status=$? stop_rc=0
    trap - EXIT INT TERM HUP
    sdr_stop_all || stop_rc=$?
    if [[ "$status" == 0 && "$stop_rc" != 0 ]]; then status=1; fi
    sdr_log "logs: $LOG_DIR ($(cd "$LOG_DIR" && ls -- *.log 2>/dev/null | tr '\n' ' '))"
    if [[ -n "${RECORD:-}" ]]; then sdr_log "bag: $RECORD"; fi
    sdr_log "exit status $status"
    exit "$status"
}
