"""`worker join --host HOST[:PORT]`: the command line of a worker machine."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="worker", description="A pbrl worker: runs learners and rollouts for a coordinator.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    join = commands.add_parser("join", help="register with a coordinator and run its work until stopped")
    join.add_argument("--host", required=True, help="the coordinator's address, HOST[:PORT] (default port 5555)")
    join.add_argument("--procs", type=int, default=None, help="worker processes to run (default: one per core)")
    join.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where learners run (default: cpu)")
    join.add_argument("--cache", default=None, help="directory for cached checkpoint blobs")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    print(f"worker {args.command}: not yet available in this version of pbrl (the service is being built)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
