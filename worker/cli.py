"""`worker join --host HOST[:PORT]`: the command line of a worker machine.

Every flag can also be set from the environment as `PBRL_<FLAG>` (`PBRL_HOST`, `PBRL_PROCS`,
...); a flag on the command line wins. Exit codes: 0 stopped normally, 1 runtime error, 2 bad
usage. SIGTERM or SIGINT once: warm stop (finish the running tasks); twice: cold stop.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
from pathlib import Path

from contract import protocol

ENV_PREFIX = "PBRL_"


def _env_default(flag: str, default=None):
    """The default of `--flag`: $PBRL_FLAG if set, else `default`."""
    return os.environ.get(ENV_PREFIX + flag.upper().replace("-", "_"), default)


def _add(parser: argparse.ArgumentParser, flag: str, help: str, default=None, **kwargs) -> None:
    """A flag whose default comes from the environment, and whose help says so."""
    env = ENV_PREFIX + flag.upper().replace("-", "_")
    parser.add_argument(f"--{flag}", default=_env_default(flag, default), help=f"{help} [env: {env}]", **kwargs)


def _flag_from_env(flag: str) -> bool:
    return _env_default(flag, "").lower() in ("1", "true", "yes")


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/pbrl/checkpoints, or ~/.cache/pbrl/checkpoints."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "pbrl" / "checkpoints"


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, as set by taskset, Slurm or a cgroup)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def parse_host(host: str) -> str:
    """HOST, HOST:PORT or tcp://HOST:PORT -> tcp://HOST:PORT (port `protocol.DEFAULT_PORT` if none)."""
    address = host.strip()
    if address.startswith("tcp://"):
        address = address[len("tcp://"):]
    elif "://" in address:
        raise ValueError(f"--host {host!r}: only tcp:// addresses are supported")
    if address.startswith("["):  # [IPv6]:PORT
        name, _, rest = address[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
        name = f"[{name}]"
    else:
        name, _, port = address.partition(":")
    if not name:
        raise ValueError(f"--host {host!r} names no host")
    if port and not (port.isdigit() and 0 < int(port) < 65536):
        raise ValueError(f"--host {host!r}: {port!r} is not a TCP port")
    return f"tcp://{name}:{port or protocol.DEFAULT_PORT}"


def route_address(endpoint: str) -> str:
    """The address of this host on the route to `endpoint` (tcp://HOST:PORT): where the coordinator's
    other workers can reach it too. No packet is sent: connecting a UDP socket only picks the route."""
    host, _, port = endpoint.removeprefix("tcp://").rpartition(":")
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.connect((host, int(port)))
            return probe.getsockname()[0]
    except OSError as error:
        raise ValueError(f"no route to the coordinator at {endpoint} ({error}): give --data-host") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="worker", description="A pbrl worker: runs training and evaluation tasks for a coordinator.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    join = commands.add_parser("join", help="register with a coordinator and run its work until stopped")
    _add(join, "host", f"the coordinator's address, HOST, HOST:PORT or tcp://HOST:PORT (default port {protocol.DEFAULT_PORT})")
    # argparse applies `type` to string defaults too, so values from the environment are converted.
    _add(join, "procs", "task processes to run at once (default: one per core)", type=int)
    _add(join, "device", "where tasks train (default: cpu)", default="cpu", choices=["cpu", "cuda"])
    _add(join, "cache", "directory for cached checkpoint blobs (default: ~/.cache/pbrl/checkpoints)")
    _add(join, "name", "this worker's id (default: HOSTNAME-PID)")
    _add(join, "max-tasks", "exit after this many tasks ended (default: run until stopped)", type=int)
    _add(join, "rollout-procs", "rollout processes per training task, which play its rollouts while it learns "
         "(default: 0, the task plays them itself: faster on few cores; K > 0 pays off on many cores)", type=int)
    _add(join, "data-host", "the address of this host at which rollout helpers on other workers reach its learners "
         "(default: this host's address on the route to the coordinator)")
    _add(join, "server-key", "the coordinator's public key file (from `coordinator keys init`)")
    _add(join, "client-key", "this worker's secret key file (from `coordinator keys add-client NAME`)")
    join.add_argument("--insecure", action="store_true", default=_flag_from_env("insecure"),
                      help=f"plaintext, no CURVE keys: only for a coordinator on loopback [env: {ENV_PREFIX}INSECURE]")
    join.add_argument("--log-level", default=_env_default("log-level", "INFO"),
                      choices=["DEBUG", "INFO", "WARNING", "ERROR"], help=f"default: INFO [env: {ENV_PREFIX}LOG_LEVEL]")
    join.set_defaults(func=_join)
    return parser


def _join(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    # Imported here: `worker --help` should not pay for zmq and multiprocessing.
    from worker.agent import DEFAULT_ROLLOUT_PROCS, Agent, WorkerConfig, default_worker_id
    from worker.processes import LOG_FORMAT

    logging.basicConfig(level=args.log_level, format=LOG_FORMAT)
    if not args.host:
        parser.error("join needs --host (or PBRL_HOST)")
    try:
        endpoint = parse_host(args.host)
    except ValueError as error:
        parser.error(str(error))
    data_host = args.data_host
    if not data_host:
        try:
            data_host = route_address(endpoint)
        except ValueError as error:
            # The coordinator may be unreachable for now (the worker retries); helpers only need this later.
            data_host = socket.gethostbyname(socket.gethostname())
            logging.getLogger("worker").warning("%s; learners here take %s as their address", error, data_host)
    cores = available_cores()
    procs = args.procs if args.procs is not None else cores
    if procs < 1:
        parser.error(f"--procs must be at least 1, got {procs}")
    if args.max_tasks is not None and args.max_tasks < 1:
        parser.error(f"--max-tasks must be at least 1, got {args.max_tasks}")
    if args.rollout_procs is not None and args.rollout_procs < 0:
        parser.error(f"--rollout-procs must be 0 (rollouts in the task process) or more, got {args.rollout_procs}")
    if args.insecure:
        if not protocol.is_loopback_endpoint(endpoint):
            # No coordinator serves plaintext off loopback: whatever answered there would be an impostor.
            parser.error(f"--insecure is plaintext, which a coordinator serves on loopback only, not at {endpoint}: "
                         "give --server-key and --client-key")
        keys = None
    else:
        if not (args.server_key and args.client_key):
            parser.error("give --server-key and --client-key (CURVE), or --insecure for a coordinator on loopback")
        try:
            keys = protocol.CurveKeys.load(args.server_key, args.client_key)
        except (OSError, ValueError) as error:
            print(f"worker join: cannot read the keys: {error}", file=sys.stderr)
            return 1
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            print("worker join: --device cuda was asked for, but torch sees no CUDA device", file=sys.stderr)
            return 1
    config = WorkerConfig(endpoint=endpoint, worker_id=args.name or default_worker_id(), procs=procs, cores=cores,
                          device=args.device, cache_dir=Path(args.cache) if args.cache else default_cache_dir(),
                          max_tasks=args.max_tasks, keys=keys, data_host=data_host,
                          rollout_procs=DEFAULT_ROLLOUT_PROCS if args.rollout_procs is None else args.rollout_procs)
    agent = Agent(config)
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: agent.request_stop())
    agent.run()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.func(args, parser)


if __name__ == "__main__":
    sys.exit(main())
