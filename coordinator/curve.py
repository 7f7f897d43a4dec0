"""The transport security of the coordinator's socket, and who sent each message (`TransportSecurity`).

With `keys_dir` (`--keys DIR`) the ROUTER is a CURVE server, and `coordinator.keys.Authenticator`
admits exactly the client keys in DIR/authorized/, logging each refusal with the peer's address.
Handshakes that fail before a key is even checked (a client with another coordinator's server key,
or one speaking plaintext) are logged from a socket monitor; libzmq does not tell a monitor the
peer's address, so those lines name the local endpoint only. Plaintext needs `insecure`
(`--insecure`) and a loopback `bind`; anything else is refused at construction, before the
database is touched.

Who sent a message: the authenticator makes each connection's ZMQ User-Id its client key (Z85);
`peer_of` reads the User-Id of a message and gives `access.Peer(name, permission)` as DIR/authorized/
says now (`Authenticator.who`), which the server checks before any handler runs: a key revoked or
replaced since its handshake has no permission on the connection it already had. Over --insecure
the peer is `access.LOCAL`: allowed everything.

Imports zmq and `coordinator.keys` and `coordinator.access` only.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import zmq
from zmq.utils.monitor import recv_monitor_message

from contract.protocol import is_loopback_endpoint
from coordinator import access, keys

log = logging.getLogger("coordinator.server")  # a part of the server: it logs as the server always has


def check_transport(bind: str, keys_dir: str | os.PathLike | None, insecure: bool) -> tuple[bytes, bytes] | None:
    """The server keypair to serve CURVE with, or None for plaintext where that is allowed; ValueError otherwise."""
    if keys_dir is not None:
        if insecure:
            raise ValueError("give either --keys (CURVE) or --insecure (plaintext), not both")
        return keys.load_server_keypair(keys_dir)
    if not insecure:
        raise ValueError("no CURVE keys: create them with `coordinator keys init` and `coordinator keys add-client "
                         "NAME`, then serve with --keys DIR; or, on a loopback address only, give --insecure to "
                         "serve plaintext")
    if not is_loopback_endpoint(bind):
        raise ValueError(f"plaintext (--insecure) is only served on loopback (127.0.0.0/8, ::1, localhost, ipc://), "
                         f"not on {bind}: serve with --keys DIR (`coordinator keys init` creates them)")
    return None


class TransportSecurity:
    """CURVE (with `keys_dir`) or plaintext (`insecure`, loopback only) on a socket bound to `bind`;
    ValueError at construction for any other combination (`check_transport`)."""

    def __init__(self, bind: str, keys_dir: str | os.PathLike | None, insecure: bool):
        self.bind, self.keys_dir = bind, keys_dir
        self.keypair = check_transport(bind, keys_dir, insecure)
        """the server's (public, secret) keys; None when it serves plaintext"""
        self._authenticator: keys.Authenticator | None = None
        self._refusals = keys.RefusalLog(log)
        self._monitor: zmq.Socket | None = None

    def watch(self, socket: zmq.Socket) -> zmq.Socket:
        """The socket on which libzmq reports `socket`'s failed handshakes (the loop polls it, then `log_handshake`)."""
        self._monitor = socket.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                                                  | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)
        self._monitor.linger = 0
        return self._monitor

    def secure(self, context: zmq.Context, socket: zmq.Socket) -> None:
        """Make `socket` a CURVE server checked by a running authenticator; or warn that it serves plaintext."""
        if self.keypair is None:
            log.warning("serving PLAINTEXT on %s (--insecure): every local user can submit jobs and join as a "
                        "worker; use --keys DIR on shared machines", self.bind)
            return
        # Started before the socket binds: without a ZAP handler, libzmq admits every CURVE client.
        authenticator = keys.Authenticator(context, self.keys_dir)
        authenticator.start()
        self._authenticator = authenticator
        socket.curve_publickey, socket.curve_secretkey = self.keypair
        socket.curve_server = True
        authorized = len(keys.authorized_keys(self.keys_dir))
        log.info("CURVE on: %d client key(s) authorized in %s", authorized,
                 os.path.join(self.keys_dir, keys.AUTHORIZED))
        if not authorized:
            log.warning("no client is authorized yet: `coordinator keys add-client NAME --dir %s` issues a key",
                        self.keys_dir)

    def close(self, socket: zmq.Socket) -> None:
        """Close `socket` and what watched and secured it: the monitor, the socket, then the authenticator
        (last: a CURVE socket without it would admit any client)."""
        socket.disable_monitor()
        self._monitor.close()
        socket.close(linger=0)
        if self._authenticator is not None:
            self._authenticator.stop()
            self._authenticator = None

    def peer_of(self, frame: zmq.Frame) -> access.Peer:
        """Who sent the message `frame` is part of: the name and the permission, now, of the client
        key that the authenticator made the connection's User-Id (`Authenticator.who`)."""
        if self.keypair is None:
            return access.LOCAL  # plaintext on loopback: no key, everything allowed (--insecure)
        if self._authenticator is None:  # not serving (yet, or any more): nobody may do anything
            return access.Peer("?", None)
        try:
            user_id = frame.get("User-Id")
        except zmq.ZMQError:
            user_id = None
        if not user_id:
            return access.Peer("?", None)
        return access.Peer(*self._authenticator.who(user_id))

    def log_handshake(self, monitor: zmq.Socket) -> None:
        """Log the failed handshake waiting on `monitor` (refused keys are the authenticator's to log)."""
        log_failed_handshake(recv_monitor_message(monitor), curve=self.keypair is not None, refusals=self._refusals)


def log_failed_handshake(event: dict[str, Any], curve: bool, refusals: keys.RefusalLog | None = None) -> None:
    """Log a handshake that failed before any key was checked (refused keys are the authenticator's to
    log), through `refusals` (a flood of them costs a few lines)."""
    endpoint = event["endpoint"].decode(errors="replace")
    if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL:
        # A peer that hung up mid-handshake: a port scanner or a TCP health check, nothing refused.
        log.debug("a connection to %s closed during the handshake (%s)", endpoint, os.strerror(event["value"]))
        return
    if event["value"] == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH:
        why = ("it speaks plaintext; it needs --server-key and --client-key" if curve else
               "it offers CURVE keys, and this coordinator serves plaintext (--insecure)")
    elif event["value"] == zmq.PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC:
        why = "its --server-key is not this coordinator's server.key"
    else:
        why = f"libzmq protocol error {event['value']:#x}"
    (refusals or keys.RefusalLog(log)).warning("refused a connection to %s in the handshake: %s", endpoint, why)
