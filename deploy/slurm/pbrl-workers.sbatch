#!/usr/bin/env bash
#SBATCH --job-name=pbrl-worker
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --exclusive
#SBATCH --time=24:00:00
#SBATCH --output=pbrl-worker-%A_%a.out
#
# pbrl-workers.sbatch: workers for a coordinator that runs elsewhere (on a service host, or in
# an allocation of pbrl-cluster.sbatch), one per element of a job array:
#
#   export PBRL_HOST=HOST:5555 PBRL_SERVER_KEY=.../server.key PBRL_CLIENT_KEY=.../NAME.key_secret
#   sbatch --array=1-16 pbrl-workers.sbatch
#
# sbatch hands this script the environment it was submitted from: `worker` on PATH (activate the
# virtualenv), and the PBRL_* variables of `worker join --help`. Each element takes a whole node
# (--exclusive); with --cpus-per-task=N instead, Slurm confines it to N CPUs, and the worker sizes
# its task processes by those. PBRL_DEVICE=cuda with --gpus-per-node for GPUs.
#
# At the time limit Slurm stops the worker; its tasks are re-placed by the coordinator and resume
# from their last checkpoint, on this array's other elements or on any other worker.
set -euo pipefail

readonly PROG=pbrl-workers

missing=()
for variable in PBRL_HOST PBRL_SERVER_KEY PBRL_CLIENT_KEY; do
    [[ -n ${!variable:-} ]] || missing+=("$variable")
done
if (( ${#missing[@]} > 0 )); then
    echo "$PROG: set ${missing[*]} before sbatch: the coordinator's HOST:PORT, its server.key and" \
        "this client's NAME.key_secret (from \`coordinator keys add-client NAME --permission worker\`)" >&2
    exit 2
fi
command -v worker >/dev/null || {
    echo "$PROG: 'worker' is not on PATH: activate pbrl's virtualenv before sbatch" >&2
    exit 2
}

# exec: the worker gets Slurm's signals itself. The cache is node-local and kept between jobs.
exec worker join --cache "${PBRL_CACHE:-/tmp/pbrl-cache-$(id -un)}"
