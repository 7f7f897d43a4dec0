"""A request/reply client of the coordinator, for the `pbrl` CLI (Majordomo-style: frames never leave it).

Owns the client's DEALER socket and the address format (`coordinator_address`). One request is
in flight at a time; a request that gets no answer in time closes the socket, so that a late reply
can never be taken for the answer to the next request. Imports zmq and `coordinator.protocol`
only; never torch, `envs` or the database.

With `CurveKeys` the socket is a CURVE client. libzmq reports a refused handshake only to a socket
monitor, and would otherwise retry it quietly until the request timed out; the client watches
one, so that a key the coordinator does not authorize, a server key that is not the
coordinator's, or plaintext against CURVE fails at once with `HandshakeError`, saying which.
"""

from __future__ import annotations

import os

import zmq

from coordinator import transport
from coordinator.protocol import DEFAULT_PORT, CurveKeys, Message, decode, encode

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



class NoCoordinatorError(ConnectionError):
    """No reply came in time: the coordinator is down, unreachable or busy."""


class HandshakeError(ConnectionError):
    """The coordinator refused the connection in the security handshake; retrying will not help
    until the keys (or `--insecure`) are changed."""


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


class CoordinatorClient:
    """Requests to one coordinator: `request(msg)` returns its reply message.

    `keys` makes the connection CURVE; None is plaintext, which a coordinator serves on loopback only.
    """

    def __init__(self, address: str, keys: CurveKeys | None = None):
        self.address = address
        self._keys = keys
        self._context = zmq.Context()
        self._socket: zmq.Socket | None = None
        self._handshakes: zmq.Socket | None = None  # the socket's monitor, for failed handshakes

    def __enter__(self) -> CoordinatorClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._drop_socket()
        self._context.term()

    def _open_socket(self) -> None:
        self._socket, self._handshakes = transport.dealer(self._context, self.address, self._keys)

    def _drop_socket(self) -> None:
        if self._socket is not None:
            self._socket.disable_monitor()
            self._handshakes.close()
            self._socket.close(linger=0)
            self._socket = self._handshakes = None

    def request(self, message: Message, timeout_s: float = REQUEST_TIMEOUT_S) -> Message:
        """Send `message`, return the reply (Reply, Error, ...). Raises NoCoordinatorError if none came
        in time, HandshakeError if the coordinator refused the connection."""
        if self._socket is None:
            self._open_socket()
        # The empty delimiter makes the envelope the one REQ uses, which the server echoes back.
        self._socket.send_multipart([b"", *encode(message)], copy=False)
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        poller.register(self._handshakes, zmq.POLLIN)
        ready = dict(poller.poll(timeout_s * 1000))
        if self._socket in ready:
            frames = self._socket.recv_multipart()
            return decode(frames[1:] if frames and frames[0] == b"" else frames)
        if self._handshakes in ready:
            refusal = self._explain(transport.refusal(self._handshakes, self._keys))
            self._drop_socket()
            raise HandshakeError(refusal)
        self._drop_socket()
        raise NoCoordinatorError(f"no coordinator answered at {self.address} within {timeout_s:g} s "
                                 f"(is `coordinator serve` running there? set --host or ${HOST_ENV})")

    def _explain(self, refusal: transport.Refusal) -> str:
        """What a refused handshake means for the user, and what to do."""
        where = f"the coordinator at {self.address}"
        if refusal is transport.Refusal.PLAINTEXT_REFUSED:
            return (f"{where} refused this plaintext (--insecure) client: it requires CURVE keys. Give --server-key "
                    f"(its server.key) and --client-key (a NAME.key_secret from `coordinator keys add-client NAME`), "
                    f"or ${SERVER_KEY_ENV} and ${CLIENT_KEY_ENV}")
        if refusal is transport.Refusal.KEY_REFUSED:
            return (f"{where} refused this client's key ({self._keys.client_public.decode()}): ask its operator "
                    "to run `coordinator keys add-client NAME` and use the NAME.key_secret it writes as --client-key")
        if refusal is transport.Refusal.SERVER_IS_PLAINTEXT:
            return f"{where} serves plaintext (`coordinator serve --insecure`): give --insecure instead of keys"
        return (f"the server key does not match the coordinator at {self.address}: --server-key must be the "
                "server.key of its `coordinator keys init` (or, if it serves plaintext, give --insecure)")
