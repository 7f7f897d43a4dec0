#!/usr/bin/env bash
# make-secret.sh: the CURVE keys of a Kubernetes deployment, as the Secret pbrl-keys.
#
# Makes the coordinator's keypair and the keypair of the client "worker" in KEYS_DIR (kept
# there, if it has them already), then creates or updates the Secret in the current namespace
# of kubectl (or the one given with -n):
#
#   server.key          the coordinator's public key            (coordinator and workers)
#   server.key_secret   the coordinator's keypair               (coordinator only)
#   worker.key          the workers' public key, authorized     (coordinator only)
#   worker.key_secret   the workers' keypair                    (workers only)
#
# Each pod mounts only its own items of it (coordinator.yaml, worker.yaml). KEYS_DIR keeps the
# only other copy: store it as you would any other secret, or delete it once the Secret exists.
set -euo pipefail

readonly PROG=make-secret.sh
readonly CLIENT=worker

usage() {
    cat <<EOF
usage: $PROG [-n NAMESPACE] KEYS_DIR

Makes the CURVE keys of a pbrl deployment in KEYS_DIR (unless it has them) and stores them
in the Secret pbrl-keys, created or replaced. Needs \`coordinator\` (pbrl) and \`kubectl\`.
EOF
}

namespace=()
while getopts n:h option; do
    case $option in
        n) namespace=(--namespace "$OPTARG") ;;
        h) usage; exit 0 ;;
        *) usage >&2; exit 2 ;;
    esac
done
shift $(( OPTIND - 1 ))
if (( $# != 1 )); then
    usage >&2
    exit 2
fi
keys=$1
for program in coordinator kubectl; do
    command -v "$program" >/dev/null || { echo "$PROG: '$program' is not on PATH" >&2; exit 2; }
done

if [[ ! -f $keys/server.key ]]; then
    coordinator keys init --dir "$keys" >/dev/null
fi
if [[ ! -f $keys/clients/$CLIENT.key_secret ]]; then
    coordinator keys add-client "$CLIENT" --permission worker --dir "$keys" >/dev/null
fi
# A worker key made before keys had roles is a user key: made a worker key in place (idempotent).
coordinator keys set-permission "$CLIENT" worker --dir "$keys" >/dev/null

# `create --dry-run | apply` creates the Secret or replaces its keys, whichever is needed.
kubectl create secret generic pbrl-keys "${namespace[@]}" \
    --from-file=server.key="$keys/server.key" \
    --from-file=server.key_secret="$keys/server.key_secret" \
    --from-file=$CLIENT.key="$keys/authorized/$CLIENT.key" \
    --from-file=$CLIENT.key_secret="$keys/clients/$CLIENT.key_secret" \
    --dry-run=client --output=yaml |
    kubectl apply "${namespace[@]}" --filename=-
