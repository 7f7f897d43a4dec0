"""`coordinator serve|keys`: the command line of the coordinator's machine.

`coordinator serve` runs the server (`coordinator.server.Coordinator`) on a database and a
checkpoint store; `coordinator keys` manages the CURVE keys and the permission of each client key
(`coordinator.keys`). Every connection is CURVE (`--keys DIR`) unless `--insecure`, which is
plaintext on loopback only. The user's commands are `pbrl`'s (`pbrl.cli`).

Exit codes: 0 success, 1 runtime error (cannot bind, the database lock lost), 2 bad usage (a bad
--db, --store or key directory, a bad client name or permission).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

import zmq

from coordinator import keys
from coordinator.access import DEFAULT_PERMISSION, Permission
from coordinator.leases import HEARTBEAT_TIMEOUT_S
from coordinator.server import DEFAULT_BIND


def format_table(table: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return "\n".join("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in table)


def byte_count(text: str) -> int:
    """A size for a flag: bytes, or a number with K, M, G or T (powers of 1024)."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMGT]?)i?B?\s*", text, re.IGNORECASE)
    if match is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size: give bytes, or a number with K, M, G or T")
    return int(float(match[1]) * 1024 ** " KMGT".index(match[2].upper() or " "))


# --- coordinator --------------------------------------------------------------------------------


def build_coordinator_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coordinator", description="The pbrl coordinator: job database, scheduler, checkpoint store.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    serve = commands.add_parser("serve", help="run the coordinator")
    serve.add_argument("--db", default="sqlite:///pbrl.db",
                       help="SQLAlchemy database URL or SQLite file path (default: sqlite:///pbrl.db, in WAL mode)")
    serve.add_argument("--store", default="store", help="checkpoint store directory, created if missing (default: ./store)")
    serve.add_argument("--bind", default=DEFAULT_BIND, help=f"ZeroMQ address to bind (default: {DEFAULT_BIND})")
    serve.add_argument("--heartbeat-timeout", type=float, default=HEARTBEAT_TIMEOUT_S, dest="heartbeat_timeout",
                       metavar="S", help=f"seconds of worker silence before its leases are taken back "
                                         f"(default: {HEARTBEAT_TIMEOUT_S:g})")
    serve.add_argument("--keys", metavar="DIR",
                       help="serve CURVE with the server key in DIR, admitting the clients in DIR/authorized/ "
                            "(see `coordinator keys`)")
    serve.add_argument("--insecure", action="store_true",
                       help="serve plaintext, no keys: only on a loopback --bind (127.0.0.0/8, ::1, localhost, ipc://)")
    from coordinator.queries import QUERY_TIMEOUT_S
    from contract.store import DEFAULT_STORE_QUOTA_BYTES

    serve.add_argument("--query-timeout", type=float, default=QUERY_TIMEOUT_S, dest="query_timeout", metavar="S",
                       help=f"seconds a Query (pbrl query, jobs, show, wait) may run before it is interrupted "
                            f"(default: {QUERY_TIMEOUT_S:g})")
    serve.add_argument("--store-quota", type=byte_count, default=DEFAULT_STORE_QUOTA_BYTES, dest="store_quota",
                       metavar="BYTES", help=f"the most bytes of checkpoints the store may hold; uploads past it are "
                                             f"refused (suffixes K, M, G, T: powers of 1024; default: "
                                             f"{DEFAULT_STORE_QUOTA_BYTES // 1024**3}G)")
    serve.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    serve.set_defaults(func=_serve)

    keys_cmd = commands.add_parser(
        "keys", help="create and manage CURVE keys",
        description="The coordinator's keypair and its clients' (see coordinator/keys.py for the layout of DIR). "
                    "The coordinator reads DIR/authorized/ at every new connection and whenever it changes: "
                    "added, revoked and changed clients count within a second, no restart needed.")
    actions = keys_cmd.add_subparsers(dest="action", required=True, metavar="ACTION")
    where = argparse.ArgumentParser(add_help=False)
    where.add_argument("--dir", default=keys.DEFAULT_KEYS_DIR,
                       help=f"the key directory (default: {keys.DEFAULT_KEYS_DIR})")
    init = actions.add_parser("init", parents=[where], help="create the coordinator's keypair, DIR/server.key(_secret)")
    init.add_argument("--force", action="store_true", help="replace an existing server key (every client then "
                                                           "needs the new server.key)")
    init.set_defaults(func=_keys_init)
    permissions = [str(permission) for permission in Permission]
    add = actions.add_parser("add-client", parents=[where], help="issue a client a keypair and authorize it")
    add.add_argument("name", help="the client's name: a worker host or a person (letters, digits, . _ -)")
    add.add_argument("--permission", choices=permissions, default=str(DEFAULT_PERMISSION),
                     help=f"what the key may do: worker (`worker join`: register, heartbeat, report its own "
                          f"leases), user (`pbrl`: submit, query, cancel its own jobs) or admin (everything) "
                          f"(default: {DEFAULT_PERMISSION})")
    add.add_argument("--force", action="store_true", help="issue an existing client a new keypair (its old one is "
                                                          "then refused)")
    add.set_defaults(func=_keys_add_client)
    set_permission = actions.add_parser("set-permission", parents=[where],
                                  help="change an authorized client's permission, keeping its key (from its next "
                                       "connection)")
    set_permission.add_argument("name")
    set_permission.add_argument("permission", choices=permissions)
    set_permission.set_defaults(func=_keys_set_permission)
    listing = actions.add_parser("list", parents=[where], help="list the clients and their permissions, authorized or "
                                                               "revoked")
    listing.set_defaults(func=_keys_list)
    revoke = actions.add_parser("revoke", parents=[where], help="stop admitting a client (its new connections)")
    revoke.add_argument("name")
    revoke.set_defaults(func=_keys_revoke)
    return parser


def _keys_command(func):
    """Run a `coordinator keys` action, turning a KeysError into its message (exit 2 for a bad name, else 1)."""

    def run(args: argparse.Namespace) -> int:
        try:
            func(args)
        except keys.KeysError as error:
            print(f"coordinator keys {args.action}: {error}", file=sys.stderr)
            return 2 if isinstance(error, (keys.BadClientName, keys.BadPermission)) else 1
        return 0

    return run


@_keys_command
def _keys_init(args: argparse.Namespace) -> None:
    server_key = keys.init_keys(args.dir, force=args.force)
    print(f"wrote the coordinator's keypair to {server_key}_secret (keep it on this machine) and its public key "
          f"to {server_key}: every client needs a copy of {server_key} as its --server-key.\n"
          f"next: `coordinator keys add-client NAME --dir {args.dir}` for each worker host and user, then "
          f"`coordinator serve --keys {args.dir}`")


@_keys_command
def _keys_add_client(args: argparse.Namespace) -> None:
    secret = keys.add_client(args.dir, args.name, force=args.force, permission=args.permission)
    server_key = os.path.join(args.dir, keys.SERVER_KEY)
    example = (f"worker join --host HOST --server-key server.key --client-key {args.name}.key_secret"
               if args.permission != Permission.USER else
               f"pbrl jobs --host HOST --server-key server.key --client-key {args.name}.key_secret")
    print(f"client {args.name} is authorized with the permission {args.permission}. Give it, over a private channel, {secret} "
          f"(its --client-key, secret) and {server_key} (its --server-key), e.g.\n  {example}")


@_keys_command
def _keys_set_permission(args: argparse.Namespace) -> None:
    before = keys.set_permission(args.dir, args.name, args.permission)
    was = f" (was {before})" if before is not None else ""
    print(f"client {args.name} now has the permission {args.permission}{was}: the coordinator applies it within "
          f"{keys.RECHECK_S:g} s, on connections already open too")


@_keys_command
def _keys_list(args: argparse.Namespace) -> None:
    clients = keys.list_clients(args.dir)
    if not clients:
        print(f"no clients yet: `coordinator keys add-client NAME --dir {args.dir}`")
        return
    print(format_table([["NAME", "STATUS", "PERMISSION", "PUBLIC KEY"]] + [
        [client.name, "authorized" if client.authorized else "revoked", client.permission, client.public_key]
        for client in clients]))


@_keys_command
def _keys_revoke(args: argparse.Namespace) -> None:
    keys.revoke_client(args.dir, args.name)
    print(f"client {args.name} is revoked: the coordinator refuses its new connections from now on, and every "
          f"message on a connection it has open within {keys.RECHECK_S:g} s.")


def _serve(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from coordinator.db import LockLost
    from coordinator.server import Coordinator
    from contract.store import StoreError

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        coordinator = Coordinator(args.db, args.store, bind=args.bind, heartbeat_timeout_s=args.heartbeat_timeout,
                                  keys_dir=args.keys, insecure=args.insecure, query_timeout_s=args.query_timeout,
                                  store_quota_bytes=args.store_quota)
    except (ValueError, StoreError) as error:
        # A bad --db or --store (coordinator.db.DatabaseSetupError: not a database, unwritable, a schema
        # this pbrl cannot serve, another coordinator on it) or bad keys: one line, nothing created.
        print(f"coordinator serve: {error}", file=sys.stderr)
        return 2
    stop = threading.Event()
    # The first SIGINT/SIGTERM stops the loop after the request in hand; all state is already durable.
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    try:
        coordinator.serve(stop)
    except zmq.ZMQError as error:
        print(f"coordinator serve: cannot bind {args.bind}: {error}", file=sys.stderr)
        return 1
    except LockLost as error:
        print(f"coordinator serve: {error}", file=sys.stderr)
        return 1
    finally:
        coordinator.close()
    return 0


def coordinator_main(argv: list[str] | None = None) -> int:
    args = build_coordinator_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(coordinator_main())
