#!/usr/bin/env bash
# pbrl-local.sh: a coordinator and N workers on this machine, supervised until Ctrl-C.
#
# The coordinator binds loopback only. Its database, checkpoint store, CURVE keys, the workers'
# checkpoint caches and every process's log live under one directory (--dir), so running the
# script again on the same directory resumes every unfinished job.
#
# A worker sizes its task processes and their torch threads by its CPU affinity, so several
# workers on one machine are each pinned (taskset) to a disjoint share of this script's CPUs;
# where that cannot be done they all see every core and their threads oversubscribe them.
#
# Each process is started in a process group of its own (`set -m` while starting them): a Ctrl-C
# in the terminal reaches this script alone, and the script decides what each process gets.
# Stopping mirrors `worker join`: the first SIGINT/SIGTERM is a warm stop (the workers finish
# their running tasks and take no new ones), the second a cold stop (they terminate their tasks
# and hand them back, to resume from their last checkpoint), the third kills everything. The
# coordinator is stopped only after the last worker has left, so that every worker can report to
# it until the end. If any process exits by itself, the others are stopped cold.
#
# Exit status: 0 when everything stopped cleanly on request, 1 when a process failed, 2 for bad
# usage.
set -euo pipefail

readonly PROG=pbrl-local
# A coordinator on a fresh database answers in a few seconds; two minutes means something is wrong.
readonly READY_TIMEOUT_S=120
# How long the processes of a worker that has exited may take to follow it before they are killed.
readonly GROUP_EXIT_GRACE_S=5

usage() {
    cat <<EOF
usage: $PROG [--workers N] [--procs N] [--port PORT] [--dir DIR] [--insecure]

Starts \`coordinator serve\` on 127.0.0.1:PORT and N \`worker join\` processes, then waits.
Ctrl-C (or SIGTERM) once: the workers finish their running tasks, then everything stops.
Twice: the workers hand their tasks back now. Three times: everything is killed.

  --workers N   worker processes to start, each pinned to its share of the CPUs (default: 1)
  --procs N     task processes per worker (default: one per CPU it is pinned to)
  --port PORT   the coordinator's TCP port on 127.0.0.1 (default: 5555)
  --dir DIR     database, store, keys, caches and logs (default: runs/local);
                the same DIR again resumes its jobs
  --insecure    plaintext on loopback instead of CURVE keys (made in DIR/keys on first use)

The commands \`coordinator\`, \`worker\` and \`pbrl\` are taken from PATH, else from this
checkout's .venv (make setup).
EOF
}

die_usage() {
    echo "$PROG: $1" >&2
    echo "Run '$PROG --help' for the options." >&2
    exit 2
}

say() { echo "$PROG: $*"; }

require_count() {  # NAME VALUE MIN MAX: VALUE must be an integer in [MIN, MAX]
    if ! [[ $2 =~ ^[0-9]+$ ]] || (( 10#$2 < $3 || 10#$2 > $4 )); then
        die_usage "$1 must be an integer from $3 to $4, got '$2'"
    fi
}

# 4.3 brought `wait -n`; 4.4 lets `set -u` accept an empty array.
if (( BASH_VERSINFO[0] < 4 || (BASH_VERSINFO[0] == 4 && BASH_VERSINFO[1] < 4) )); then
    echo "$PROG: needs bash 4.4 or newer (this is $BASH_VERSION)" >&2
    exit 2
fi

# --- options ------------------------------------------------------------------------------------

workers=1
procs=
port=5555
dir=runs/local
insecure=false
while (( $# > 0 )); do
    case $1 in
        --workers|--procs|--port|--dir)
            (( $# >= 2 )) || die_usage "$1 needs a value"
            case $1 in
                --workers) workers=$2 ;;
                --procs) procs=$2 ;;
                --port) port=$2 ;;
                --dir) dir=$2 ;;
            esac
            shift 2 ;;
        --insecure) insecure=true; shift ;;
        -h|--help) usage; exit 0 ;;
        *) die_usage "unknown argument '$1'" ;;
    esac
done
require_count --workers "$workers" 1 256
require_count --port "$port" 1 65535
if [[ -n $procs ]]; then
    require_count --procs "$procs" 1 1024
fi

checkout_venv="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)/.venv/bin"
if ! command -v coordinator >/dev/null && [[ -x $checkout_venv/coordinator ]]; then
    PATH="$checkout_venv:$PATH"
fi
for program in coordinator worker pbrl; do
    command -v "$program" >/dev/null || {
        echo "$PROG: '$program' is not on PATH: install pbrl (make setup) or activate its virtualenv" >&2
        exit 2
    }
done

mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
# One run per directory: two coordinators on one database would both write to it. Every process
# started below inherits the lock, so it is held until the last of them has exited.
if command -v flock >/dev/null; then
    exec {lock_fd}>"$dir/.lock"
    if ! flock --nonblock "$lock_fd"; then
        echo "$PROG: $dir is in use by another run of $PROG (or processes it left)" >&2
        exit 1
    fi
fi
logs=$dir/logs
mkdir -p "$logs"
export PBRL_HOST="127.0.0.1:$port"

# The `pbrl` client (the readiness probe below, and the user's commands) is configured through
# the environment, printed once the coordinator answers.
if [[ $insecure == true ]]; then
    unset PBRL_SERVER_KEY PBRL_CLIENT_KEY
    export PBRL_INSECURE=1
    client_env="PBRL_HOST=$PBRL_HOST PBRL_INSECURE=1"
    serve_security=(--insecure)
    worker_security=(--insecure)
else
    keys=$dir/keys
    # Keys are made once and kept: workers and clients of an earlier run stay authorized.
    if [[ ! -f $keys/server.key ]]; then
        (umask 077 && coordinator keys init --dir "$keys")
    fi
    # Two clients: `local` for the pbrl commands (role user), `local-worker` for the workers
    # (role worker): a key may only do what its role allows.
    if [[ ! -f $keys/clients/local.key_secret ]]; then
        (umask 077 && coordinator keys add-client local --permission user --dir "$keys")
    fi
    if [[ ! -f $keys/clients/local-worker.key_secret ]]; then
        (umask 077 && coordinator keys add-client local-worker --permission worker --dir "$keys")
    fi
    unset PBRL_INSECURE
    export PBRL_SERVER_KEY=$keys/server.key PBRL_CLIENT_KEY=$keys/clients/local.key_secret
    printf -v client_env 'PBRL_HOST=%s PBRL_SERVER_KEY=%q PBRL_CLIENT_KEY=%q' \
        "$PBRL_HOST" "$PBRL_SERVER_KEY" "$PBRL_CLIENT_KEY"
    serve_security=(--keys "$keys")
    worker_security=(--server-key "$PBRL_SERVER_KEY" --client-key "$keys/clients/local-worker.key_secret")
fi

# --- CPUs: worker i is pinned to cpu_sets[i-1] ---------------------------------------------------

allowed_cpus() {  # the CPU ids this script may run on, one a line, from Linux's "0-3,8" list form
    local list range ranges
    list=$(sed -n 's/^Cpus_allowed_list:[[:space:]]*//p' /proc/self/status)
    IFS=, read -ra ranges <<<"$list"
    for range in "${ranges[@]}"; do
        seq "${range%-*}" "${range#*-}"
    done
}

cpu_sets=()
if command -v taskset >/dev/null && [[ -r /proc/self/status ]]; then
    mapfile -t cpus < <(allowed_cpus)
    if (( ${#cpus[@]} >= workers )); then
        share=$(( ${#cpus[@]} / workers ))
        for (( i = 0; i < workers; i++ )); do
            set_list=${cpus[*]:i * share:share}
            cpu_sets+=("${set_list// /,}")
        done
    fi
fi
if (( ${#cpu_sets[@]} == 0 && workers > 1 )); then
    say "warning: cannot pin $workers workers to CPUs of their own (taskset missing, or fewer CPUs than" \
        "workers); each sizes its torch threads for every core, so together they oversubscribe them"
fi

# --- processes ----------------------------------------------------------------------------------

names=()  # names[i] is the process of pids[i]; index 0 is the coordinator
pids=()
stop_requests=0

start() {  # NAME COMMAND...: start COMMAND in its own process group, output to logs/NAME.log
    local name=$1
    shift
    "$@" >>"$logs/$name.log" 2>&1 &
    names+=("$name")
    pids+=("$!")
}

alive() { kill -0 "$1" 2>/dev/null; }

signal_workers() {  # SIGNAL...: send each signal, in order, to every worker still running
    local i signal
    for (( i = 1; i < ${#pids[@]}; i++ )); do
        for signal in "$@"; do
            kill "-$signal" "${pids[i]}" 2>/dev/null || true
        done
    done
}

# shellcheck disable=SC2317  # called from a trap, which shellcheck does not follow
kill_all_groups() {
    local pid
    for pid in "${pids[@]}"; do
        kill -KILL -- "-$pid" 2>/dev/null || true
    done
}

# shellcheck disable=SC2317  # called from a trap
request_stop() {
    stop_requests=$(( stop_requests + 1 ))
    case $stop_requests in
        1)  say "stopping: the workers finish their running tasks (Ctrl-C again to stop them now)"
            signal_workers TERM ;;
        2)  say "stopping now: the workers hand their running tasks back (Ctrl-C again to kill everything)"
            signal_workers TERM ;;
        *)  say "killing every process"
            kill_all_groups ;;
    esac
}

stop_cold() {
    say "stopping the others now"
    stop_requests=1
    # A worker's second stop signal makes its stop a cold one. Two different signals, so that the
    # kernel cannot merge them into one while the first is still pending.
    signal_workers TERM INT
}

wait_for() {  # PID: until it has exited; returns its exit status
    local status
    while :; do
        wait "$1" 2>/dev/null && status=0 || status=$?
        # A trapped signal interrupts `wait` too: only a process that is gone has given its status.
        alive "$1" || return "$status"
    done
}

wait_group_gone() {  # PGID: give its remaining processes a moment to exit, then kill them
    local tries=$(( GROUP_EXIT_GRACE_S * 10 ))
    while kill -0 -- "-$1" 2>/dev/null && (( tries-- > 0 )); do
        sleep 0.1
    done
    kill -KILL -- "-$1" 2>/dev/null || true
}

log_tail() {  # NAME: the end of its log, for a process that failed
    echo "--- last lines of $logs/$1.log" >&2
    tail -n 20 "$logs/$1.log" >&2 || true
}

# Whatever ends this script (an error, a failed start), no process of it outlives it.
trap kill_all_groups EXIT
trap request_stop INT TERM

set -m
start coordinator coordinator serve --db "$dir/pbrl.db" --store "$dir/store" \
    --bind "tcp://$PBRL_HOST" "${serve_security[@]}"
for (( i = 1; i <= workers; i++ )); do
    pinning=()
    if (( ${#cpu_sets[@]} > 0 )); then
        pinning=(taskset -c "${cpu_sets[i - 1]}")
    fi
    start "worker-$i" "${pinning[@]}" worker join --host "$PBRL_HOST" --name "local-$i" \
        ${procs:+--procs "$procs"} --cache "$dir/cache/worker-$i" "${worker_security[@]}"
done
# Off again: with job control on, foreground commands (the probe below) would get process groups
# of their own too, and a Ctrl-C during one would not reach this script.
set +m
say "coordinator on $PBRL_HOST, $workers worker(s)${cpu_sets[*]:+ on CPUs ${cpu_sets[*]}}; state in $dir, logs in $logs"

# --- ready: the coordinator answers a client ----------------------------------------------------

failed=  # the process whose log tells why this run ends early; empty while all is well

fail() {  # NAME MESSAGE
    failed=$1
    echo "$PROG: $2" >&2
    log_tail "$1"
}

first_exited() {  # prints the name of a process that is no longer running, if any
    local i
    for i in "${!pids[@]}"; do
        if ! alive "${pids[i]}"; then
            echo "${names[i]}"
            return 0
        fi
    done
    return 1
}

deadline=$(( SECONDS + READY_TIMEOUT_S ))
until (( stop_requests > 0 )) || pbrl jobs --timeout-request 2 >/dev/null 2>&1; do
    if exited=$(first_exited); then
        fail "$exited" "$exited exited during start-up"
        break
    fi
    if (( SECONDS >= deadline )); then
        fail coordinator "the coordinator did not answer on $PBRL_HOST within $READY_TIMEOUT_S s"
        break
    fi
    sleep 0.5
done
if [[ -z $failed ]] && (( stop_requests == 0 )); then
    say "ready. In another shell:"
    echo "    export $client_env"
    echo "    pbrl submit selfplay --env simple_push_comm50 --timesteps 200000 --preset fast"
    echo "    pbrl jobs --watch"
fi

# --- supervise until a stop is asked for or a process exits by itself ----------------------------

while [[ -z $failed ]] && (( stop_requests == 0 )); do
    if exited=$(first_exited); then
        fail "$exited" "$exited exited by itself"
        break
    fi
    wait -n || true  # returns when a child exits or a trapped signal arrives
done
if [[ -n $failed ]]; then
    stop_cold
fi

# --- stop: the workers first, then the coordinator ------------------------------------------------

status=0
if [[ -n $failed ]]; then
    status=1
fi

stop_process() {  # INDEX: wait for process INDEX to exit, then for the rest of its process group
    local code=0
    wait_for "${pids[$1]}" || code=$?
    wait_group_gone "${pids[$1]}"
    if (( code != 0 )) && [[ ${names[$1]} != "$failed" ]]; then
        echo "$PROG: ${names[$1]} exited with status $code; see $logs/${names[$1]}.log" >&2
        status=1
    fi
}

for (( i = 1; i < ${#pids[@]}; i++ )); do
    stop_process "$i"
done
kill -TERM "${pids[0]}" 2>/dev/null || true
stop_process 0
say "stopped"
exit "$status"
