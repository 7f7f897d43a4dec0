"""A request/reply client of the coordinator, for the `pbrl` CLI (Majordomo-style: frames never leave it).

Owns the client's DEALER socket and the address format (`coordinator_address`). One request is
in flight at a time; a request that gets no answer in time closes the socket, so that a late reply
can never be taken for the answer to the next request. Imports zmq and `coordinator.protocol`
only; never torch, `envs` or the database.
"""

from __future__ import annotations

import os

import zmq

from coordinator.protocol import DEFAULT_PORT, MAX_FRAME_BYTES, Message, decode, encode

DEFAULT_HOST = f"tcp://127.0.0.1:{DEFAULT_PORT}"
HOST_ENV = "PBRL_HOST"
"""environment variable holding the default `--host`"""
REQUEST_TIMEOUT_S = 10.0
"""how long a request waits for its reply by default"""


class NoCoordinatorError(ConnectionError):
    """No reply came in time: the coordinator is down, unreachable or busy."""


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
    """Requests to one coordinator: `request(msg)` returns its reply message."""

    def __init__(self, address: str):
        self.address = address
        self._context = zmq.Context()
        self._socket: zmq.Socket | None = None

    def __enter__(self) -> CoordinatorClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._drop_socket()
        self._context.term()

    def _drop_socket(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def request(self, message: Message, timeout_s: float = REQUEST_TIMEOUT_S) -> Message:
        """Send `message`, return the reply (Reply, Error, ...); NoCoordinatorError if none came in time."""
        if self._socket is None:
            self._socket = self._context.socket(zmq.DEALER)
            self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
            self._socket.setsockopt(zmq.LINGER, 0)
            self._socket.connect(self.address)
        # The empty delimiter makes the envelope the one REQ uses, which the server echoes back.
        self._socket.send_multipart([b"", *encode(message)], copy=False)
        if not self._socket.poll(int(timeout_s * 1000), zmq.POLLIN):
            self._drop_socket()
            raise NoCoordinatorError(f"no coordinator answered at {self.address} within {timeout_s:g} s "
                                     f"(is `coordinator serve` running there? set --host or ${HOST_ENV})")
        frames = self._socket.recv_multipart()
        return decode(frames[1:] if frames and frames[0] == b"" else frames)
