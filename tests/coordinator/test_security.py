"""CURVE on every coordinator connection, with real processes, real sockets and real files.

`coordinator keys` writes and refuses to overwrite (called in this process: it is about files);
`coordinator serve` refuses plaintext except on loopback with --insecure; against a CURVE
coordinator, an authorized `pbrl submit` and `worker join` get in, while an unknown client key,
another coordinator's server key and a plaintext client are refused with an error that says
which, logged by the coordinator, and write nothing.
"""

from __future__ import annotations

import os
import sqlite3
import stat
import subprocess
import sys
import types
from pathlib import Path

import pytest

import zmq.auth

from contract.protocol import HEARTBEAT_INTERVAL_S, CurveKeys, is_loopback_endpoint, read_certificate
from coordinator.access import Permission
from coordinator.cli import coordinator_main
from coordinator.keys import KeysError, add_client, authorized_clients, read_permission
from helpers import free_address, free_port, wait_for

BIN = Path(sys.executable).parent
WAIT_S = 60
"""how long a test waits for a process to get somewhere before it fails (nothing takes close)"""


def run(command: str, *args, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / command), *map(str, args)], capture_output=True, text=True, timeout=WAIT_S,
                          env={**os.environ, **(env or {})})


def keys_command(capsys, *args) -> tuple[int, str, str]:
    """`coordinator keys ARGS` in this process: (exit code, stdout, stderr)."""
    code = coordinator_main(["keys", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# --- pure helpers -----------------------------------------------------------------------------------


@pytest.mark.parametrize("endpoint, loopback", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.0.0.3:5555", True), ("tcp://localhost:5555", True),
    ("tcp://[::1]:5555", True), ("ipc:///tmp/pbrl.sock", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://10.0.0.1:5555", False),
    ("tcp://lo:5555", False), ("tcp://coordinator-host:5555", False), ("tcp://127.0.0.1;10.0.0.1:5555", False),
    ("127.0.0.1:5555", False),
])
def test_loopback_endpoints(endpoint, loopback):
    assert is_loopback_endpoint(endpoint) is loopback


def test_a_damaged_key_file_is_named(tmp_path):
    damaged = tmp_path / "server.key"
    damaged.write_text('curve\n    public-key = "too short"\n')
    with pytest.raises(ValueError, match=r"server.key, line 2: the public-key is not a 40-character Z85 key"):
        read_certificate(damaged)
    (tmp_path / "empty.key").write_text("# nothing\n")
    with pytest.raises(ValueError, match="holds no public-key"):
        read_certificate(tmp_path / "empty.key")


# --- coordinator keys -----------------------------------------------------------------------------


def test_keys_init_writes_the_server_keypair_and_refuses_to_overwrite_it(tmp_path, capsys):
    keys = tmp_path / "keys"
    assert keys_command(capsys, "init", "--dir", keys)[0] == 0
    public, secret = read_certificate(keys / "server.key_secret")
    assert secret is not None and read_certificate(keys / "server.key") == (public, None)
    assert mode(keys / "server.key_secret") == 0o600 and mode(keys / "clients") == 0o700
    assert (keys / "authorized").is_dir() and not any((keys / "authorized").iterdir())

    code, _, err = keys_command(capsys, "init", "--dir", keys)
    assert code == 1 and "already has a server key" in err and "--force" in err
    assert read_certificate(keys / "server.key_secret") == (public, secret)

    assert keys_command(capsys, "init", "--dir", keys, "--force")[0] == 0
    assert read_certificate(keys / "server.key")[0] != public


def test_add_client_issues_an_authorized_keypair_and_revoke_takes_it_back(tmp_path, capsys):
    keys = tmp_path / "keys"
    assert keys_command(capsys, "init", "--dir", keys)[0] == 0
    code, out, _ = keys_command(capsys, "add-client", "alice", "--dir", keys)
    assert code == 0 and str(keys / "clients" / "alice.key_secret") in out and str(keys / "server.key") in out
    public, secret = read_certificate(keys / "clients" / "alice.key_secret")
    assert secret is not None and mode(keys / "clients" / "alice.key_secret") == 0o600
    assert read_certificate(keys / "authorized" / "alice.key") == (public, None)

    code, _, err = keys_command(capsys, "add-client", "alice", "--dir", keys)
    assert code == 1 and "exists" in err
    assert read_certificate(keys / "clients" / "alice.key_secret") == (public, secret)
    for bad in ("../evil", "a/b", ".hidden", ""):
        code, _, err = keys_command(capsys, "add-client", bad, "--dir", keys)
        assert code == 2 and "bad client name" in err, bad
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keys"]
    assert sorted(p.name for p in (keys / "authorized").iterdir()) == ["alice.key"]

    assert keys_command(capsys, "revoke", "alice", "--dir", keys)[0] == 0
    assert not (keys / "authorized" / "alice.key").exists()
    code, out, _ = keys_command(capsys, "list", "--dir", keys)
    assert code == 0 and "alice" in out and "revoked" in out
    assert keys_command(capsys, "revoke", "alice", "--dir", keys)[0] == 1


def test_keys_have_permissions_that_list_shows_and_set_permission_changes(tmp_path, capsys):
    keys = tmp_path / "keys"
    assert keys_command(capsys, "init", "--dir", keys)[0] == 0
    code, out, _ = keys_command(capsys, "add-client", "gpu01", "--permission", "worker", "--dir", keys)
    assert code == 0 and "permission worker" in out and "worker join" in out
    assert keys_command(capsys, "add-client", "alice", "--dir", keys)[0] == 0  # user, by default
    assert keys_command(capsys, "add-client", "root", "--permission", "admin", "--dir", keys)[0] == 0
    assert read_permission(keys / "authorized" / "gpu01.key") == Permission.WORKER
    assert read_permission(keys / "authorized" / "alice.key") == Permission.USER
    # Still a certificate that zmq reads, with the key that was issued.
    public = read_certificate(keys / "clients" / "gpu01.key")[0]
    assert zmq.auth.load_certificate(keys / "authorized" / "gpu01.key") == (public, None)
    assert authorized_clients(keys)[public] == ("gpu01", Permission.WORKER)

    code, out, _ = keys_command(capsys, "list", "--dir", keys)
    lines = {line.split()[0]: line.split()[1:3] for line in out.splitlines()[1:]}
    assert lines == {"alice": ["authorized", "user"], "gpu01": ["authorized", "worker"],
                     "root": ["authorized", "admin"]}, out

    # A key issued before permissions existed (no metadata) is a user key; set-permission migrates it in place.
    legacy = keys / "authorized" / "old.key"
    legacy.write_text(f'curve\n    public-key = "{public.decode()}"\n')
    assert read_permission(legacy) == Permission.USER
    code, out, _ = keys_command(capsys, "set-permission", "old", "worker", "--dir", keys)
    assert code == 0 and "now has the permission worker (was user)" in out
    assert read_permission(legacy) == Permission.WORKER and read_certificate(legacy) == (public, None)

    code, _, err = keys_command(capsys, "set-permission", "nobody", "worker", "--dir", keys)
    assert code == 1 and "no authorized client named 'nobody'" in err
    with pytest.raises(SystemExit) as exit:  # argparse: not a permission
        keys_command(capsys, "set-permission", "gpu01", "root", "--dir", keys)
    assert exit.value.code == 2
    with pytest.raises(KeysError, match="bad permission"):
        add_client(keys, "eve", permission="superuser")
    # A permission that is not one authorizes nobody.
    (keys / "authorized" / "alice.key").write_text(
        (keys / "authorized" / "alice.key").read_text().replace('permission = "user"', 'permission = "root"'))
    assert "alice" not in {name for name, _ in authorized_clients(keys).values()}
    code, out, _ = keys_command(capsys, "list", "--dir", keys)
    assert "unreadable" in out


def test_add_client_needs_an_initialized_directory(tmp_path, capsys):
    code, _, err = keys_command(capsys, "add-client", "alice", "--dir", tmp_path / "nowhere")
    assert code == 1 and "coordinator keys init" in err


# --- coordinator serve: where plaintext may go ------------------------------------------------------


@pytest.mark.parametrize("bind, flags, says", [
    ("tcp://0.0.0.0:{port}", [], "coordinator keys init"),
    ("tcp://127.0.0.1:{port}", [], "--insecure"),
    ("tcp://0.0.0.0:{port}", ["--insecure"], "only served on loopback"),
    ("tcp://127.0.0.1:{port}", ["--keys", "no-such-dir"], "coordinator keys init --dir no-such-dir"),
])
def test_serve_refuses_plaintext_except_insecure_on_loopback(tmp_path, bind, flags, says):
    done = subprocess.run([str(BIN / "coordinator"), "serve", "--db", str(tmp_path / "pbrl.db"), "--store",
                           str(tmp_path / "store"), "--bind", bind.format(port=free_port()), *flags],
                          capture_output=True, text=True, timeout=WAIT_S, cwd=tmp_path)
    assert done.returncode == 2 and says in done.stderr, done.stderr
    assert not (tmp_path / "pbrl.db").exists()  # refused before the database was touched


# --- a CURVE coordinator and its clients ------------------------------------------------------------


@pytest.fixture(scope="module")
def curve(tmp_path_factory, answering):
    """A `coordinator serve --keys` on a loopback port; clients alice (a user), gpu01 (a worker host:
    `--permission worker`) and mallory (issued, then revoked), and another coordinator's key directory."""
    tmp = tmp_path_factory.mktemp("curve")
    keys, other = tmp / "keys", tmp / "other"
    for args in (["init", "--dir", keys], ["add-client", "alice", "--dir", keys],
                 ["add-client", "gpu01", "--permission", "worker", "--dir", keys],
                 ["add-client", "mallory", "--permission", "worker", "--dir", keys], ["revoke", "mallory", "--dir", keys],
                 ["init", "--dir", other]):
        assert coordinator_main(["keys", *map(str, args)]) == 0
    address = free_address()
    log_path = tmp / "coordinator.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen([str(BIN / "coordinator"), "serve", "--db", str(tmp / "pbrl.db"), "--store",
                                    str(tmp / "store"), "--bind", address, "--keys", str(keys)],
                                   stdout=log, stderr=subprocess.STDOUT)
    answering(address, process, log_path, CurveKeys.load(keys / "server.key", keys / "clients" / "alice.key_secret"))
    yield types.SimpleNamespace(address=address, tmp=tmp, keys=keys, other=other, db=tmp / "pbrl.db",
                                log=log_path, mallory_public=read_certificate(keys / "clients" / "mallory.key")[0])
    process.terminate()
    assert process.wait(timeout=10) == 0, log_path.read_text()


def submit(curve, *key_flags, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    # A request that hangs would end in "no coordinator answered", which no test expects.
    return run("pbrl", "submit", "selfplay", "--env", "simple_push", "--timesteps", "5000", "--host", curve.address,
               "--timeout-request", WAIT_S // 2, *key_flags, env=env)


def key_flags(server_key: Path, client_key: Path) -> list:
    return ["--server-key", server_key, "--client-key", client_key]


def job_count(curve) -> int:
    with sqlite3.connect(curve.db) as con:
        return con.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]


def test_an_authorized_client_submits_over_curve(curve):
    before = job_count(curve)
    # The keys from the environment, as a user's shell profile would set them.
    env = {"PBRL_SERVER_KEY": str(curve.keys / "server.key"),
           "PBRL_CLIENT_KEY": str(curve.keys / "clients" / "alice.key_secret")}
    done = submit(curve, env=env)
    assert done.returncode == 0, done.stderr
    job_id = int(done.stdout.strip().splitlines()[-1])
    assert job_count(curve) == before + 1
    with sqlite3.connect(curve.db) as con:
        assert con.execute("SELECT kind FROM jobs WHERE id = ?", (job_id,)).fetchone() == ("selfplay",)
    assert "client alice (permission user) connected from 127.0.0.1" in curve.log.read_text()
    # Cancelled, so that no worker of a later test trains it.
    cancelled = run("pbrl", "cancel", job_id, "--host", curve.address, env=env)
    assert cancelled.returncode == 0, cancelled.stderr


def test_an_unauthorized_client_key_is_refused_and_logged(curve):
    before = job_count(curve)
    done = submit(curve, *key_flags(curve.keys / "server.key", curve.keys / "clients" / "mallory.key_secret"))
    assert done.returncode == 1
    mallory = curve.mallory_public.decode()
    assert "refused this client's key" in done.stderr and mallory in done.stderr
    assert "coordinator keys add-client" in done.stderr
    refusal = f"WARNING coordinator.keys: refused a connection from 127.0.0.1: its client key {mallory}"
    wait_for(lambda: refusal in curve.log.read_text(), WAIT_S, "the coordinator to log the refusal", poll_s=0.1)
    assert job_count(curve) == before


def test_a_wrong_server_key_is_refused_and_logged(curve):
    before = job_count(curve)
    done = submit(curve, *key_flags(curve.other / "server.key", curve.keys / "clients" / "alice.key_secret"))
    assert done.returncode == 1
    assert f"the server key does not match the coordinator at {curve.address}" in done.stderr
    wait_for(lambda: "its --server-key is not this coordinator's server.key" in curve.log.read_text(), WAIT_S,
             "the coordinator to log the failed handshake", poll_s=0.1)
    assert job_count(curve) == before


def test_a_plaintext_client_is_refused(curve):
    done = run("pbrl", "jobs", "--host", curve.address, "--timeout-request", WAIT_S // 2, "--insecure")
    assert done.returncode == 1 and "requires CURVE keys" in done.stderr, done.stderr


def test_a_worker_with_an_unauthorized_key_never_registers(curve):
    server_key = curve.keys / "server.key"
    logs = {name: curve.tmp / f"worker-{name}.log" for name in ("gpu01", "mallory")}
    workers = []
    for name, log_path in logs.items():
        with open(log_path, "w") as log:
            workers.append(subprocess.Popen(
                [str(BIN / "worker"), "join", "--host", curve.address, "--name", f"worker-{name}", "--procs", "1",
                 "--cache", str(curve.tmp / f"cache-{name}"), "--server-key", str(server_key),
                 "--client-key", str(curve.keys / "clients" / f"{name}.key_secret")],
                stdout=log, stderr=subprocess.STDOUT))
    try:
        def heartbeats_seen():
            with sqlite3.connect(curve.db) as con:
                row = con.execute("SELECT last_heartbeat - registered_at FROM workers WHERE id = 'worker-gpu01'")
                seen = row.fetchone()
            return seen is not None and seen[0] >= 3 * HEARTBEAT_INTERVAL_S

        wait_for(heartbeats_seen, WAIT_S, "the authorized worker to heartbeat for 3 intervals", poll_s=0.1)
        # The refused worker keeps trying, with its backoff, in case its key is authorized later.
        wait_for(lambda: logs["mallory"].read_text().count("refused this worker's key") >= 2, WAIT_S,
                 "the refused worker to try twice", poll_s=0.1)
        with sqlite3.connect(curve.db) as con:
            registered = {row[0] for row in con.execute("SELECT id FROM workers")}
        assert "worker-gpu01" in registered and "worker-mallory" not in registered
        with sqlite3.connect(curve.db) as con:
            bound = con.execute("SELECT key_name FROM workers WHERE id = 'worker-gpu01'").fetchone()
        assert bound == ("gpu01",)
    finally:
        for worker in workers:
            worker.terminate()
        for worker in workers:
            try:
                worker.wait(timeout=WAIT_S // 2)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()
