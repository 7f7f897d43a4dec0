"""The transport security of the coordinator's socket (`coordinator.curve`), on its own: real keys
written by `coordinator.keys`, a real ROUTER secured by `TransportSecurity` on a loopback port, and
real clients (`contract.transport.dealer`). (test_security.py runs `coordinator serve` itself.)"""

import logging

import pytest
import zmq

from contract.protocol import CurveKeys
from contract.transport import dealer
from coordinator import access
from coordinator.access import Permission
from coordinator.curve import TransportSecurity, check_transport, log_failed_handshake
from coordinator.keys import RefusalLog, add_client, init_keys, revoke_client, set_permission
from helpers import free_address

WAIT_MS = 10_000


@pytest.mark.parametrize("bind, keys, insecure, refusal", [
    ("tcp://127.0.0.1:5555", "keys", True, "not both"),
    ("tcp://127.0.0.1:5555", None, False, "no CURVE keys"),
    ("tcp://0.0.0.0:5555", None, True, "only served on loopback"),
])
def test_plaintext_is_served_on_loopback_alone_and_when_asked_for(bind, keys, insecure, refusal):
    with pytest.raises(ValueError, match=refusal):
        check_transport(bind, keys, insecure)
    assert check_transport("ipc:///tmp/pbrl.sock", None, True) is None


class Served:
    """A ROUTER on a free loopback port, secured by `security` and watched for failed handshakes."""

    def __init__(self, security):
        self.security = security
        self.context = zmq.Context()
        self.router = self.context.socket(zmq.ROUTER)
        self.handshakes = security.watch(self.router)
        security.secure(self.context, self.router)
        self.router.bind(security.bind)
        self.clients = []

    def client(self, keys=None):
        socket, handshakes = dealer(self.context, self.security.bind, keys)
        self.clients += [socket, handshakes]
        return socket

    def received_from(self, client):
        """Who the security says sent the message `client` sends now."""
        client.send(b"hello")
        assert self.router.poll(WAIT_MS)
        frames = self.router.recv_multipart(copy=False)
        return self.security.peer_of(frames[1])

    def close(self):
        for socket in self.clients:
            socket.close(linger=0)
        self.security.close(self.router)
        self.context.term()


@pytest.fixture
def keys(tmp_path):
    init_keys(tmp_path / "keys")
    return tmp_path / "keys"


@pytest.fixture
def served():
    made = []

    def serve(keys_dir=None, bind=None):
        made.append(Served(TransportSecurity(bind or free_address(), keys_dir, insecure=keys_dir is None)))
        return made[-1]

    yield serve
    for each in made:
        each.close()


def test_plaintext_peers_are_local_and_allowed_everything(served, caplog):
    with caplog.at_level("WARNING", logger="coordinator.server"):
        plain = served()
    assert "serving PLAINTEXT on" in caplog.text and "(--insecure)" in caplog.text
    assert plain.received_from(plain.client()) == access.LOCAL


def test_a_curve_peer_is_its_key_name_with_its_permission(served, keys, caplog):
    alice = add_client(keys, "alice", permission="user")
    with caplog.at_level("INFO", logger="coordinator.server"):
        curve = served(keys)
    assert f"CURVE on: 1 client key(s) authorized in {keys / 'authorized'}" in caplog.text
    client = curve.client(CurveKeys.load(keys / "server.key", alice))
    assert curve.received_from(client) == access.Peer("alice", Permission.USER)
    assert list(curve.security._authenticator.clients.values()) == [("alice", Permission.USER)]


def test_a_revoked_or_replaced_key_loses_its_permission_on_the_connection_it_has(served, keys, monkeypatch):
    """Permissions follow the key, not its name: `keys revoke mallory` then `keys add-client mallory
    --force --permission admin` gives the new key admin; the old key's open connection gets nothing."""
    monkeypatch.setattr("coordinator.keys.RECHECK_S", 0.0)
    mallory = add_client(keys, "mallory", permission="user")
    curve = served(keys)
    old = curve.client(CurveKeys.load(keys / "server.key", mallory))
    assert curve.received_from(old) == access.Peer("mallory", Permission.USER)
    revoke_client(keys, "mallory")
    assert curve.received_from(old) == access.Peer("mallory", None)
    replaced = add_client(keys, "mallory", force=True, permission="admin")
    assert curve.received_from(old) == access.Peer("mallory", None)
    new = curve.client(CurveKeys.load(keys / "server.key", replaced))
    assert curve.received_from(new) == access.Peer("mallory", Permission.ADMIN)
    assert curve.received_from(old) == access.Peer("mallory", None)
    set_permission(keys, "mallory", "worker")  # a changed permission counts on the open connection too
    assert curve.received_from(new) == access.Peer("mallory", Permission.WORKER)


def test_no_client_authorized_yet_is_a_warning(served, keys, caplog):
    with caplog.at_level("WARNING", logger="coordinator.server"):
        served(keys)
    assert f"no client is authorized yet: `coordinator keys add-client NAME --dir {keys}` issues a key" in caplog.text


def test_a_plaintext_client_of_a_curve_socket_is_logged_from_the_monitor(served, keys, caplog):
    curve = served(keys)
    curve.client().send(b"hello")
    assert curve.handshakes.poll(WAIT_MS)
    with caplog.at_level("WARNING", logger="coordinator.server"):
        curve.security.log_handshake(curve.handshakes)
    assert (f"refused a connection to {curve.security.bind} in the handshake: it speaks plaintext; it needs "
            f"--server-key and --client-key") in caplog.text
    assert not curve.router.poll(100)  # nothing of it got through


@pytest.mark.parametrize("event, value, curve, said", [
    (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH, False,
     "WARNING refused a connection to tcp://127.0.0.1:1 in the handshake: it offers CURVE keys, and this "
     "coordinator serves plaintext (--insecure)"),
    (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC, True,
     "WARNING refused a connection to tcp://127.0.0.1:1 in the handshake: its --server-key is not this "
     "coordinator's server.key"),
    (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, 0x30000000, True,
     "WARNING refused a connection to tcp://127.0.0.1:1 in the handshake: libzmq protocol error 0x30000000"),
    (zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, 104, True, "DEBUG a connection to tcp://127.0.0.1:1 closed during the "
                                                      "handshake (Connection reset by peer)"),
])
def test_each_failed_handshake_is_logged_with_why(event, value, curve, said, caplog):
    with caplog.at_level("DEBUG", logger="coordinator.server"):
        log_failed_handshake({"event": event, "value": value, "endpoint": b"tcp://127.0.0.1:1"}, curve)
    assert [f"{record.levelname} {record.getMessage()}" for record in caplog.records] == [said]


def test_a_flood_of_refusals_costs_a_few_log_lines_then_their_count(caplog):
    now = [0.0]
    refusals = RefusalLog(logging.getLogger("coordinator.keys"), per_window=3, window_s=10.0, clock=lambda: now[0])
    with caplog.at_level("WARNING", logger="coordinator.keys"):
        for i in range(3000):
            refusals.warning("refused a connection from %s", i)
        now[0] = 10.0
        refusals.warning("refused a connection from %s", "after")
    assert [record.getMessage() for record in caplog.records] == [
        "refused a connection from 0", "refused a connection from 1", "refused a connection from 2",
        "2997 more refused connections in 10 s were not logged", "refused a connection from after"]
