#!/usr/bin/env bash
#SBATCH --job-name=pbrl
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=24:00:00
#SBATCH --output=pbrl-%j.out
# One allocation of this job name at a time: two coordinators must never share a PBRL_DIR, and
# `sbatch ... wait JOB` submitted now starts when the running allocation ends. Another PBRL_DIR
# runs beside it under another --job-name.
#SBATCH --dependency=singleton
# TERM to this script two minutes before the time limit, so that it stops the workers and then the
# coordinator in order instead of Slurm killing everything at once.
#SBATCH --signal=B:TERM@120
#
# pbrl-cluster.sbatch: a whole pbrl service in one Slurm allocation. The coordinator runs on the
# first node (the one this script runs on), and `worker join` on every node, the first included,
# as one job step with a task per node.
#
#   sbatch pbrl-cluster.sbatch                                 serve until the time limit or scancel
#   sbatch pbrl-cluster.sbatch submit KIND [OPTIONS]           `pbrl submit KIND OPTIONS`, wait for
#                                                              the job, then end the allocation
#   sbatch pbrl-cluster.sbatch wait JOB                        wait for an earlier job, then end
#
# Everything durable lives in PBRL_DIR on a filesystem that all nodes share, so a later
# allocation on other nodes resumes every unfinished job (`wait JOB` follows one on). The CURVE
# keys are made there on first use. sbatch hands this script the environment it was submitted
# from, which must have `coordinator`, `worker` and `pbrl` on PATH (activate the virtualenv).
#
#   PBRL_DIR    database, store, keys and logs (default: $SLURM_SUBMIT_DIR/pbrl-state)
#   PBRL_PORT   the coordinator's TCP port (default: 5555)
#   PBRL_BIND   the address it listens on (default: 0.0.0.0, every interface, so that the other
#               nodes reach it; 127.0.0.1 for an allocation of one node)
#   PBRL_DB     the database (default: SQLite in PBRL_DIR; if the shared filesystem's locking
#               is unreliable, as on some NFS and Lustre mounts, a postgresql+psycopg:// URL)
#   PBRL_STORE  the checkpoint store (default: PBRL_DIR/store; on the shared filesystem too)
#   PBRL_CACHE  each node's checkpoint cache (default: /tmp/pbrl-cache-USER, node-local)
#   PBRL_DEVICE cuda to train on GPUs (add --gpus-per-node to the #SBATCH lines)
set -euo pipefail

readonly PROG=pbrl-cluster
# A coordinator on a fresh database answers in seconds; after this long something is wrong.
readonly READY_TIMEOUT_S=300

usage() {
    cat <<EOF
usage: sbatch [SBATCH OPTIONS] $PROG.sbatch [submit KIND [SUBMIT OPTIONS] | wait JOB]

Runs a pbrl coordinator on the allocation's first node and a worker on every node. With no
arguments it serves until the time limit; with \`submit\` it submits one job (once, even if the
allocation is requeued) and ends when that job does; with \`wait JOB\` it ends when JOB does.
The exit status is then \`pbrl wait\`'s: 0 if the job succeeded.
EOF
}

die_usage() {
    echo "$PROG: $1" >&2
    usage >&2
    exit 2
}

mode=serve
job=
case ${1:-} in
    "") ;;
    submit)
        (( $# >= 2 )) || die_usage "submit needs a job kind and its options"
        mode=submit
        shift ;;
    wait)
        if (( $# != 2 )) || ! [[ $2 =~ ^[0-9]+$ ]]; then
            die_usage "wait needs one job id"
        fi
        mode="wait"
        job=$2 ;;
    -h|--help) usage; exit 0 ;;
    *) die_usage "unknown command '$1'" ;;
esac
if [[ -z ${SLURM_JOB_ID:-} ]]; then
    echo "$PROG: not in a Slurm allocation: submit this script with sbatch" >&2
    exit 2
fi
for program in coordinator worker pbrl srun scontrol; do
    command -v "$program" >/dev/null || {
        echo "$PROG: '$program' is not on PATH (for pbrl's: activate its virtualenv before sbatch)" >&2
        exit 2
    }
done

dir=${PBRL_DIR:-$SLURM_SUBMIT_DIR/pbrl-state}
port=${PBRL_PORT:-5555}
mkdir -p "$dir/logs"
keys=$dir/keys
if [[ ! -f $keys/server.key ]]; then
    coordinator keys init --dir "$keys" >/dev/null
fi
# Two clients: the workers' key (role worker: it may only work) and this script's own for the
# `pbrl` commands (role user: it may only submit, wait and read).
if [[ ! -f $keys/clients/slurm.key_secret ]]; then
    coordinator keys add-client slurm --permission user --dir "$keys" >/dev/null
fi
if [[ ! -f $keys/clients/slurm-worker.key_secret ]]; then
    coordinator keys add-client slurm-worker --permission worker --dir "$keys" >/dev/null
fi
# `worker join` and `pbrl` read these; srun passes them on to every node.
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
export PBRL_HOST="${nodes[0]}:$port"
export PBRL_SERVER_KEY=$keys/server.key PBRL_CLIENT_KEY=$keys/clients/slurm.key_secret
worker_key=$keys/clients/slurm-worker.key_secret

# --- stopping: workers first, then the coordinator, whatever ends the script ----------------------

coordinator_pid=
workers_pid=
waiter_pid=

# shellcheck disable=SC2317  # called from a trap, which shellcheck does not follow
stop_all() {
    trap '' TERM INT  # a second signal must not cut the stop short
    local pid
    # srun passes TERM on to the workers: a warm stop, cut short by Slurm at the time limit;
    # tasks still running then resume from their last checkpoint in a later allocation.
    for pid in "$waiter_pid" "$workers_pid" "$coordinator_pid"; do
        if [[ -n $pid ]]; then
            kill -TERM "$pid" 2>/dev/null || true
            wait "$pid" 2>/dev/null || true
        fi
    done
}
trap stop_all EXIT
trap 'echo "$PROG: stopping on a signal" >&2; exit 143' TERM INT

alive() { [[ -n $1 ]] && kill -0 "$1" 2>/dev/null; }

# --- start ----------------------------------------------------------------------------------------

echo "$PROG: coordinator on $PBRL_HOST, workers on ${nodes[*]}; state in $dir"
coordinator serve --db "${PBRL_DB:-$dir/pbrl.db}" --store "${PBRL_STORE:-$dir/store}" \
    --bind "tcp://${PBRL_BIND:-0.0.0.0}:$port" \
    --keys "$keys" >>"$dir/logs/coordinator-$SLURM_JOB_ID.log" 2>&1 &
coordinator_pid=$!

deadline=$(( SECONDS + READY_TIMEOUT_S ))
until pbrl jobs --timeout-request 5 >/dev/null 2>&1; do
    if ! alive "$coordinator_pid" || (( SECONDS >= deadline )); then
        echo "$PROG: the coordinator did not come up; see $dir/logs/coordinator-$SLURM_JOB_ID.log" >&2
        exit 1
    fi
    sleep 1
done

# One task per node with the node's CPUs (alike on every node), so that each worker's CPU
# affinity, by which it sizes its task processes and torch threads, is the whole node.
srun --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 \
    --cpus-per-task="${SLURM_CPUS_PER_TASK:-$SLURM_CPUS_ON_NODE}" --kill-on-bad-exit=0 \
    --output="$dir/logs/worker-$SLURM_JOB_ID-%N.log" \
    worker join --host "$PBRL_HOST" --client-key "$worker_key" --cache "${PBRL_CACHE:-/tmp/pbrl-cache-$(id -un)}" &
workers_pid=$!

# --- the job to end with --------------------------------------------------------------------------

if [[ $mode == submit ]]; then
    # Kept per Slurm job id: an allocation that is requeued (same id) waits for the job it
    # submitted before, rather than submitting it twice.
    job_file=$dir/slurm-$SLURM_JOB_ID.job
    if [[ ! -s $job_file ]]; then
        pbrl submit "$@" | tail -n 1 >"$job_file"
    fi
    job=$(<"$job_file")
    echo "$PROG: job $job submitted; ends with it"
fi
if [[ $mode != serve ]]; then
    # In the background: a trap runs only once the foreground command is done.
    pbrl wait "$job" &
    waiter_pid=$!
fi

# --- supervise ------------------------------------------------------------------------------------

while :; do
    if [[ -n $waiter_pid ]] && ! alive "$waiter_pid"; then
        wait "$waiter_pid" && status=0 || status=$?
        waiter_pid=
        exit "$status"
    fi
    if ! alive "$coordinator_pid"; then
        echo "$PROG: the coordinator exited; see $dir/logs/coordinator-$SLURM_JOB_ID.log" >&2
        exit 1
    fi
    if ! alive "$workers_pid"; then
        echo "$PROG: the worker step exited; see $dir/logs/worker-$SLURM_JOB_ID-*.log" >&2
        exit 1
    fi
    wait -n || true  # returns when a child exits or a trapped signal arrives
done
