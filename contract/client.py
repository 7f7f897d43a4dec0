"""The one request/reply client of the coordinator, for the `pbrl` CLI and for the workers (their
main process and every task process), in the shape of the zguide's Majordomo client: one DEALER,
one request and one reply at a time, frames never leave it.

Owns the client's socket and the address format (`coordinator_address`). Imports zmq and
`contract.protocol` and `contract.transport` only, never torch, `envs` or the database, so
that workers may use it (tests/test_imports.py).

Envelope: a request goes as the protocol's frames alone (DEALER to ROUTER, no empty delimiter),
and the reply comes back the same way. (The coordinator also serves REQ peers, which put an empty
delimiter first, and echoes it back to them.)

A request that gets no answer in time closes the socket (linger 0), and the next request connects
a new one, as in the zguide's Paranoid Pirate: a late reply to the abandoned request dies with the
old socket instead of answering the next request, and a refused handshake is tried again only
when the caller decides (libzmq would retry it quietly every 100 ms).

With `CurveKeys` the socket is a CURVE client. libzmq reports a refused handshake only to a socket
monitor; the client watches one, so that a key the coordinator does not authorize, a server key
that is not the coordinator's, or plaintext against CURVE fails at once with `HandshakeRefused`,
saying which and what to do: the advice depends on who connects (`USER`: the flags of `pbrl`;
`WORKER`: those of `worker join`).

Exceptions: `CoordinatorUnavailable` (no answer could be had) and its two kinds, `NoReply` (none
came in time: the coordinator is down, restarting, unreachable or busy; worth retrying) and
`HandshakeRefused` (retrying helps only once the keys or `--insecure` change; a worker retries it
with its backoff all the same, since the operator may authorize its key meanwhile).
"""

from __future__ import annotations

import dataclasses
import logging
import os

import zmq

from contract import transport
from contract.protocol import DEFAULT_PORT, CurveKeys, Message, ProtocolError, decode, encode

log = logging.getLogger(__name__)

DEFAULT_HOST = f"tcp://127.0.0.1:{DEFAULT_PORT}"
HOST_ENV = "PBRL_HOST"
"""environment variable holding the default `--host`"""
SERVER_KEY_ENV = "PBRL_SERVER_KEY"
"""environment variable holding the default `--server-key` (the coordinator's server.key)"""
CLIENT_KEY_ENV = "PBRL_CLIENT_KEY"
"""environment variable holding the default `--client-key` (this client's NAME.key_secret)"""
INSECURE_ENV = "PBRL_INSECURE"
"""environment variable that, set to 1, true or yes, is `--insecure`"""
REQUEST_TIMEOUT_S = 10.0
"""how long a request waits for its reply by default"""


class CoordinatorUnavailable(ConnectionError):
    """No answer could be had from the coordinator (see `NoReply` and `HandshakeRefused`)."""


class NoReply(CoordinatorUnavailable):
    """No reply came in time: the coordinator is down, restarting, unreachable or busy."""


class HandshakeRefused(CoordinatorUnavailable):
    """The coordinator refused the connection in the security handshake: a key it does not
    authorize, a server key that is not its own, or plaintext on one side and CURVE on the other."""


@dataclasses.dataclass(frozen=True)
class Advice:
    """Who connects, for the advice in the errors: the parts of the texts that differ (a person's
    `pbrl` command or a worker). Not who sent a message: that is the coordinator's `access.Peer`."""

    noun: str
    """what the connecting end is called ("client", "worker")"""
    give_keys: str
    """how to give CURVE keys"""
    get_key_authorized: str
    """what to do about a key the coordinator does not authorize"""
    give_insecure: str
    """how to speak plaintext"""
    absent: str
    """a hint after "no reply", or ""."""


USER = Advice(
    noun="client",
    give_keys=(f"it requires CURVE keys. Give --server-key (its server.key) and --client-key (a NAME.key_secret "
               f"from `coordinator keys add-client NAME`), or ${SERVER_KEY_ENV} and ${CLIENT_KEY_ENV}"),
    get_key_authorized=("ask its operator to run `coordinator keys add-client NAME` and use the NAME.key_secret "
                        "it writes as --client-key"),
    give_insecure="give --insecure instead of keys",
    absent=f" (is `coordinator serve` running there? set --host or ${HOST_ENV})",
)
"""A person with the `pbrl` commands."""

WORKER = Advice(
    noun="worker",
    give_keys="join it with --server-key and --client-key",
    get_key_authorized=("its operator must authorize it (`coordinator keys add-client NAME` issues a key "
                        "for --client-key)"),
    give_insecure="join it with --insecure",
    absent="",
)
"""`worker join` and its task processes."""


def coordinator_address(host: str | None = None) -> str:
    """A ZeroMQ address for HOST, HOST:PORT or tcp://HOST:PORT (default: $PBRL_HOST, else local)."""
    host = (host or os.environ.get(HOST_ENV) or DEFAULT_HOST).strip()
    if "://" in host:
        return host
    if host.count(":") == 1:  # HOST:PORT (an IPv6 address would need the tcp://[...] form)
        name, port = host.split(":")
        if not port.isdigit():
            raise ValueError(f"bad coordinator address {host!r}: the port must be a number")
        return f"tcp://{name}:{port}"
    return f"tcp://{host}:{DEFAULT_PORT}"


def explain(refusal: transport.Refusal, address: str, keys: CurveKeys | None, advice: Advice) -> str:
    """What a refused handshake means for the client `advice` speaks of, and what to do."""
    where = f"the coordinator at {address}"
    if refusal is transport.Refusal.PLAINTEXT_REFUSED:
        return f"{where} refused this plaintext (--insecure) {advice.noun}: {advice.give_keys}"
    if refusal is transport.Refusal.KEY_REFUSED:
        return f"{where} refused this {advice.noun}'s key ({keys.client_public.decode()}): {advice.get_key_authorized}"
    if refusal is transport.Refusal.SERVER_IS_PLAINTEXT:
        return f"{where} serves plaintext (`coordinator serve --insecure`): {advice.give_insecure}"
    return (f"the server key does not match {where}: --server-key must be the server.key of its "
            "`coordinator keys init` (or, if it serves plaintext, give --insecure)")


class CoordinatorClient:
    """Requests to one coordinator: `request(msg)` returns its reply message.

    `keys` makes the connection CURVE; None is plaintext, which a coordinator serves on loopback
    only. `advice` says who connects, for the advice in errors. `context` is used as given and left
    running by `close`; without one, the client makes its own and terminates it on `close`.
    Usable as a context manager (closed on exit), or kept for many requests.
    """

    def __init__(self, address: str, keys: CurveKeys | None = None, *, advice: Advice = USER,
                 context: zmq.Context | None = None):
        self.address = address
        self._keys = keys
        self._advice = advice
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        self._socket: zmq.Socket | None = None
        self._handshakes: zmq.Socket | None = None  # the socket's monitor, for failed handshakes

    def __enter__(self) -> CoordinatorClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, message: Message, timeout_s: float = REQUEST_TIMEOUT_S) -> Message:
        """Send `message`, return the reply (its answer type, or `Error`).

        Raises NoReply after `timeout_s` seconds without one, HandshakeRefused at once when the
        coordinator refused the connection, and ProtocolError for a reply that cannot be decoded
        (logged: a coordinator of another version, say)."""
        self._send(message)
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        poller.register(self._handshakes, zmq.POLLIN)
        ready = dict(poller.poll(timeout_s * 1000))
        if self._socket not in ready:
            if self._handshakes in ready:
                refusal = explain(transport.refusal(self._handshakes, self._keys), self.address, self._keys,
                                  self._advice)
                self.disconnect()
                raise HandshakeRefused(refusal)
            self.disconnect()
            raise NoReply(f"no coordinator answered at {self.address} within {timeout_s:g} s{self._advice.absent}")
        try:
            return decode(self._socket.recv_multipart(copy=False))
        except ProtocolError as error:
            log.error("undecodable reply from %s to %s: %s", self.address, type(message).__name__, error)
            raise

    def send_only(self, message: Message) -> None:
        """Send a message that is not answered (`Disconnect`); dropped if it cannot go at once."""
        try:
            self._send(message)
        except NoReply:
            pass

    def _send(self, message: Message) -> None:
        if self._socket is None:
            self._socket, self._handshakes = transport.dealer(self._context, self.address, self._keys)
        try:
            self._socket.send_multipart(encode(message), flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:  # the queue to an absent coordinator is full
            self.disconnect()
            raise NoReply(f"cannot send to the coordinator at {self.address}{self._advice.absent}") from None

    def disconnect(self, linger_s: float = 0.0) -> None:
        """Close the socket (the next request connects a new one); queued messages get `linger_s`
        seconds to leave."""
        if self._socket is not None:
            self._socket.disable_monitor()
            self._handshakes.close()
            self._socket.close(linger=int(linger_s * 1000))
            self._socket = self._handshakes = None

    def close(self, linger_s: float = 0.0) -> None:
        """`disconnect`, and terminate the context if the client made it."""
        self.disconnect(linger_s)
        if self._own_context:
            self._context.term()
