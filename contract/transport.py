"""The client end of a connection to the coordinator, the socket of `contract.client` (which
the `pbrl` CLI and the workers share): a DEALER socket with the protocol's frame limit and, with
keys, CURVE; and a monitor of its handshake, so that a refused connection fails at once with its
reason instead of timing out (`refusal` says which; `contract.client.explain` what to do).

Imports zmq and `contract.protocol` only: workers may use it (tests/test_imports.py).
"""

from __future__ import annotations

import enum

import zmq
from zmq.utils.monitor import recv_monitor_message

from contract.protocol import MAX_FRAME_BYTES, CurveKeys

HANDSHAKE_FAILED = (zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                    | zmq.EVENT_HANDSHAKE_FAILED_AUTH)


class Refusal(enum.Enum):
    """Why the coordinator's end refused a handshake, as far as the client can tell."""

    PLAINTEXT_REFUSED = "this client is plaintext, the coordinator requires CURVE keys"
    KEY_REFUSED = "the coordinator does not authorize this client's key"
    SERVER_IS_PLAINTEXT = "this client has keys, the coordinator serves plaintext"
    SERVER_KEY_MISMATCH = "the server key is not the coordinator's"


def dealer(context: zmq.Context, endpoint: str, keys: CurveKeys | None) -> tuple[zmq.Socket, zmq.Socket]:
    """A DEALER connected to `endpoint` (CURVE if `keys`), and the monitor of its failed handshakes."""
    socket = context.socket(zmq.DEALER)
    socket.linger = 0
    # Refuse oversized frames before they are buffered (see protocol.MAX_FRAME_BYTES).
    socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
    if keys is not None:
        socket.curve_serverkey = keys.server_public
        socket.curve_publickey = keys.client_public
        socket.curve_secretkey = keys.client_secret
    handshakes = socket.get_monitor_socket(HANDSHAKE_FAILED)
    handshakes.linger = 0
    socket.connect(endpoint)
    return socket, handshakes


def refusal(handshakes: zmq.Socket, keys: CurveKeys | None) -> Refusal:
    """Read the failed-handshake event waiting on `handshakes` and say what it means. A coordinator
    that cannot make sense of the client's first message hangs up, so that a plaintext client, or
    a CURVE client with the wrong server key, mostly sees the connection end with no detail."""
    event = recv_monitor_message(handshakes)
    if keys is None:
        return Refusal.PLAINTEXT_REFUSED
    if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
        return Refusal.KEY_REFUSED
    if (event["event"] == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            and event["value"] == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH):
        return Refusal.SERVER_IS_PLAINTEXT
    return Refusal.SERVER_KEY_MISMATCH
