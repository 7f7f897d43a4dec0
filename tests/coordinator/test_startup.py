"""What `coordinator serve` refuses at its start, with real processes and real files: a bad --db or
--store (one line on stderr, exit 2, nothing created), a schema this pbrl cannot serve (the
migration rule of `coordinator.db.check_schema`), and a second coordinator on one database (the
`coordinator_lock` row, taken over at once from a SIGKILLed holder on this host)."""

import contextlib
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from contract.client import CoordinatorClient
from contract.protocol import Query, QueryResult, Submit, Submitted
from coordinator.db import (LOCK_TIMEOUT_S, DatabaseLocked, LockLost, init_db, make_engine)
from coordinator.models import VIEWS
from coordinator.server import Coordinator
from helpers import free_address, free_port

COORDINATOR = Path(sys.executable).parent / "coordinator"


def serve_args(db, store, address=None) -> list[str]:
    return [str(COORDINATOR), "serve", "--db", str(db), "--store", str(store), "--bind", address or free_address(),
            "--insecure"]


def refused(db, store, cwd, *flags) -> str:
    """Run `coordinator serve`, which must refuse to start: its one line on stderr (after the prefix)."""
    done = subprocess.run([*serve_args(db, store), *flags], capture_output=True, text=True, timeout=60, cwd=cwd)
    assert done.returncode == 2, (done.returncode, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("coordinator serve: "), done.stderr
    return lines[0].removeprefix("coordinator serve: ")


def tree(root: Path) -> set[str]:
    return {str(path.relative_to(root)) for path in root.rglob("*")}


@contextlib.contextmanager
def started(db, store, log: Path, answering, address=None):
    """A `coordinator serve` that answers; stopped with SIGTERM (clean exit 0) unless the block killed it."""
    address = address or free_address()
    with open(log, "a") as out:
        process = subprocess.Popen(serve_args(db, store, address), stdout=out, stderr=subprocess.STDOUT)
    try:
        answering(address, process, log)
        yield address, process
    finally:
        if process.poll() is None:
            process.terminate()
            assert process.wait(timeout=20) == 0, log.read_text()[-3000:]


@contextlib.contextmanager
def read_only_directory(path: Path, empty: bool = True):
    """A directory that even root cannot write into: mode 555 for another user; as root, the immutable
    attribute (`chattr +i`), else (for a new, `empty` one) a read-only tmpfs mounted there; skip if
    neither works. `empty=False` makes an existing directory read-only, its files kept."""
    if empty:
        path.mkdir()
    if os.geteuid() != 0:
        path.chmod(0o555)
        try:
            yield path
        finally:
            path.chmod(0o755)
        return
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode == 0:
        try:
            yield path
        finally:
            subprocess.run(["chattr", "-i", str(path)], check=True)
        return
    if empty and subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(path)],
                                capture_output=True).returncode == 0:
        try:
            yield path
        finally:
            subprocess.run(["umount", str(path)], check=True)
        return
    pytest.skip("running as root without chattr +i" + (" or mount" if empty else "")
                + ": no directory can be made read-only to this process")


# --- a bad --db or --store: one line, exit 2, nothing created ------------------------------------------


def test_a_file_that_is_not_a_database_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("not a database\n" * 10)
    before = tree(tmp_path)
    message = refused(tmp_path / "notes.txt", tmp_path / "store", tmp_path)
    assert "notes.txt is not a SQLite database" in message
    assert tree(tmp_path) == before
    assert (tmp_path / "notes.txt").read_text() == "not a database\n" * 10


def test_a_missing_directory_is_refused(tmp_path):
    message = refused(tmp_path / "no" / "such" / "pbrl.db", tmp_path / "store", tmp_path)
    assert f"the directory {tmp_path / 'no' / 'such'} does not exist" in message and "mkdir -p" in message
    assert tree(tmp_path) == set()


def test_a_read_only_directory_is_refused(tmp_path):
    with read_only_directory(tmp_path / "ro") as ro:
        message = refused(ro / "pbrl.db", tmp_path / "store", tmp_path)
        assert f"its directory {ro} is not writable" in message
        assert tree(tmp_path) == {"ro"}


def test_an_existing_database_in_a_read_only_directory_is_refused(tmp_path):
    db = tmp_path / "ro" / "pbrl.db"
    db.parent.mkdir()
    make_database(db)
    before = tree(tmp_path)
    with read_only_directory(db.parent, empty=False):
        message = refused(db, tmp_path / "store", tmp_path)
    assert message.startswith(f"cannot use the database {db}: its directory {db.parent} is not writable")
    assert "-wal and -shm" in message
    assert tree(tmp_path) == before


def test_a_directory_given_as_the_database_is_refused(tmp_path):
    (tmp_path / "data").mkdir()
    message = refused(tmp_path / "data", tmp_path / "store", tmp_path)
    assert message == (f"the database {tmp_path / 'data'} is a directory, not a file: give a file path, e.g. "
                       f"--db {tmp_path / 'data' / 'pbrl.db'}")
    assert tree(tmp_path) == {"data"}


def test_a_database_server_that_does_not_answer_is_one_line(tmp_path):
    port = free_port()  # a port nobody listens on
    message = refused(f"postgresql+psycopg://pbrl:secret@127.0.0.1:{port}/pbrl", tmp_path / "store", tmp_path)
    assert message.startswith(f"cannot open the database postgresql+psycopg://pbrl:***@127.0.0.1:{port}/pbrl: ")
    assert "secret" not in message and "Connection refused" in message
    assert tree(tmp_path) == set()


@pytest.mark.parametrize("db, store, flags, message", [
    ("pbrl.db", "store", ["--query-timeout", "0"], "the query timeout must be > 0 seconds, got 0"),
    ("pbrl.db", "store", ["--heartbeat-timeout", "-1"], "must exceed the heartbeat interval"),
    ("pbrl.db", "store", ["--store-quota", "0"], "the store quota must be > 0 bytes, got 0"),
    ("sqlite://", "store", [], "'sqlite://' is an in-memory SQLite database, which loses every job"),
    ("pbrl.db", "/proc/pbrl-store", [], "cannot create the checkpoint store /proc/pbrl-store: "),
])
def test_a_bad_setting_is_one_line_and_creates_nothing(tmp_path, db, store, flags, message):
    def given(path: str):
        return path if path.startswith(("/", "sqlite:")) else tmp_path / path

    assert message in refused(given(db), given(store), tmp_path, *flags)
    assert tree(tmp_path) == set()


def test_a_store_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "store").write_text("")
    message = refused(tmp_path / "pbrl.db", tmp_path / "store", tmp_path)
    assert message == f"the checkpoint store {tmp_path / 'store'} is a file, not a directory: give a directory " \
                      "(created if missing)"
    assert tree(tmp_path) == {"store"}  # and no pbrl.db


def test_a_store_that_is_not_writable_is_refused(tmp_path):
    with read_only_directory(tmp_path / "store") as store:
        message = refused(tmp_path / "pbrl.db", store, tmp_path)
        assert message.startswith(f"the checkpoint store {store} is not writable")
        message = refused(tmp_path / "pbrl.db", store / "sub", tmp_path)
        assert message.startswith(f"cannot create the checkpoint store {store / 'sub'}: {store} is not writable")
        assert tree(tmp_path) == {"store"}


# --- the schema check at the start ----------------------------------------------------------------------


def make_database(path: Path) -> None:
    engine = make_engine(str(path))
    init_db(engine)
    engine.dispose()


def rebuild_table(path: Path, table: str, drop: str | None = None, retype: tuple[str, str] | None = None) -> None:
    """Rebuild `table` as SQLite's documentation does it (create the new, copy, drop the old, rename),
    without the column `drop`, or with the column retype[0] declared as retype[1]."""
    with sqlite3.connect(path, isolation_level=None) as conn:
        conn.execute("PRAGMA foreign_keys = OFF")
        for view in VIEWS:  # they name the tables; the start recreates them
            conn.execute(f"DROP VIEW IF EXISTS {view}")
        (sql,) = conn.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?", (table,)).fetchone()
        columns = [row[1] for row in conn.execute(f"PRAGMA table_info({table})")]
        if drop is not None:
            sql, n = re.subn(rf"\n\s*{drop} [^\n]*,", "", sql)
            assert n == 1, sql
            columns.remove(drop)
        if retype is not None:
            sql, n = re.subn(rf"(\n\s*{retype[0]}) [A-Z]+(\(\d+\))?", rf"\1 {retype[1]}", sql)
            assert n == 1, sql
        conn.execute(sql.replace(f"CREATE TABLE {table}", f"CREATE TABLE {table}_new", 1))
        listed = ", ".join(columns)
        conn.execute(f"INSERT INTO {table}_new ({listed}) SELECT {listed} FROM {table}")
        conn.execute(f"DROP TABLE {table}")
        conn.execute(f"ALTER TABLE {table}_new RENAME TO {table}")


def test_a_missing_not_null_column_is_refused_naming_it(tmp_path):
    db = tmp_path / "pbrl.db"
    make_database(db)
    rebuild_table(db, "workers", drop="cores")
    message = refused(db, tmp_path / "store", tmp_path)
    assert message.startswith(f"the database {db}: table workers has no column cores (INTEGER, NOT NULL), which this "
                              "pbrl needs and cannot add in place")
    assert "serve it with the pbrl that made it, or give a new database" in message
    assert not (tmp_path / "store").exists()


def test_a_column_of_another_type_is_refused_naming_it(tmp_path):
    db = tmp_path / "pbrl.db"
    make_database(db)
    rebuild_table(db, "metrics", retype=("episode_return_mean", "TEXT"))
    message = refused(db, tmp_path / "store", tmp_path)
    assert message.startswith(f"the database {db}: column metrics.episode_return_mean is TEXT in the database, but "
                              "this pbrl stores float values in it")


def test_a_missing_table_is_refused_and_another_applications_database_too(tmp_path):
    db = tmp_path / "pbrl.db"
    make_database(db)
    with sqlite3.connect(db) as conn:
        conn.execute("DROP TABLE evaluations")
    assert refused(db, tmp_path / "store", tmp_path).startswith(
        f"the database {db} has no table evaluations, which pbrl needs")
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE invoices (id INTEGER PRIMARY KEY, total REAL)")
    assert refused(other, tmp_path / "store", tmp_path) == (
        f"the database {other} is not a pbrl database: it has tables (invoices) and none of pbrl's; give a new file "
        "name or an empty database")
    with sqlite3.connect(other) as conn:
        assert [row[0] for row in conn.execute("SELECT name FROM sqlite_master")] == ["invoices"]


def test_a_missing_nullable_column_and_the_added_tables_are_added_in_place(tmp_path, answering):
    db = tmp_path / "pbrl.db"
    make_database(db)
    with sqlite3.connect(db) as conn:
        conn.execute("INSERT INTO jobs (kind, state, spec, created_at, timesteps_done) "
                     "VALUES ('selfplay', 'failed', '{}', 1.0, 0)")
        conn.execute("DROP TABLE coordinator_lock")  # as a database made before the lock existed
        conn.execute("DROP TABLE lease_history")  # and before the lease history
    rebuild_table(db, "jobs", drop="error")
    log = tmp_path / "coordinator.log"
    with started(db, tmp_path / "store", log, answering) as (address, _):
        with CoordinatorClient(address) as client:
            reply = client.request(Query("SELECT id, error FROM jobs"), timeout_s=10)
            assert isinstance(reply, QueryResult) and reply.rows == [[1, None]], reply
            assert isinstance(client.request(Submit({"kind": "selfplay", "env": "laser_tag", "timesteps": 20000}),
                                             timeout_s=10), Submitted)
    text = log.read_text()
    assert re.search(r"INFO coordinator\.db: database .*pbrl\.db: added the column jobs\.error \(TEXT, nullable\)", text)
    assert "added the table coordinator_lock" in text and "added the table lease_history" in text


# --- one coordinator per database -------------------------------------------------------------------------


def lock_row(db: Path):
    with sqlite3.connect(db) as conn:
        return conn.execute("SELECT host, pid, started_at, heartbeat_at FROM coordinator_lock").fetchall()


def test_a_second_coordinator_on_the_same_database_is_refused_naming_the_first(tmp_path, answering):
    db = tmp_path / "pbrl.db"
    with started(db, tmp_path / "store", tmp_path / "first.log", answering) as (_, first):
        ((host, pid, started_at, heartbeat_at),) = lock_row(db)
        assert (host, pid) == (socket.gethostname(), first.pid)
        time.sleep(2.5)  # at least one heartbeat
        assert lock_row(db)[0][3] > heartbeat_at
        message = refused(db, tmp_path / "store2", tmp_path)
        assert message.startswith(f"the database {db} is served by another coordinator: pid {first.pid} on {host}, "
                                  "started ")
        assert re.search(r"last seen \d+ s ago\. Stop it first, or give this one another --db", message), message
        assert not (tmp_path / "store2").exists()
    assert lock_row(db) == []  # released by the clean stop: a restart takes it at once
    with started(db, tmp_path / "store", tmp_path / "again.log", answering):
        pass


def test_a_coordinator_killed_is_taken_over_at_once_on_its_host(tmp_path, answering):
    db = tmp_path / "pbrl.db"
    with started(db, tmp_path / "store", tmp_path / "killed.log", answering) as (_, killed):
        killed.send_signal(signal.SIGKILL)
        killed.wait(timeout=10)
    assert lock_row(db)[0][1] == killed.pid  # it could not release the lock
    begun = time.monotonic()
    log = tmp_path / "restarted.log"
    with started(db, tmp_path / "store", log, answering) as (_, restarted):
        assert time.monotonic() - begun < LOCK_TIMEOUT_S
        assert lock_row(db)[0][1] == restarted.pid
    assert f"took the coordinator lock over from pid {killed.pid} on {socket.gethostname()}, since its process " \
           f"{killed.pid} is gone" in log.read_text()


def plant_lock(db: Path, heartbeat_age_s: float, pid_scope: str = "gpu07 another-boot pid:[1]") -> None:
    """A lock row as a coordinator on another host would have left it, its last heartbeat that long ago."""
    now = time.time()
    with sqlite3.connect(db) as conn:
        conn.execute("DELETE FROM coordinator_lock")
        conn.execute("INSERT INTO coordinator_lock (id, host, pid, pid_scope, token, started_at, heartbeat_at) "
                     "VALUES (1, 'gpu07', 4242, ?, 'theirs', ?, ?)", (pid_scope, now - 600, now - heartbeat_age_s))


def test_a_holder_on_another_host_is_taken_over_only_once_silent_past_the_timeout(tmp_path, answering):
    db = tmp_path / "pbrl.db"
    make_database(db)
    plant_lock(db, heartbeat_age_s=1)
    message = refused(db, tmp_path / "store", tmp_path)
    assert message.startswith(f"the database {db} is served by another coordinator: pid 4242 on gpu07, started ")
    assert f"once it has been silent for {LOCK_TIMEOUT_S:g} s" in message
    plant_lock(db, heartbeat_age_s=LOCK_TIMEOUT_S + 1)
    log = tmp_path / "coordinator.log"
    with started(db, tmp_path / "store", log, answering):
        pass
    assert "took the coordinator lock over from pid 4242 on gpu07, since its last heartbeat was" in log.read_text()


def test_a_coordinator_whose_lock_was_taken_over_stops_serving(tmp_path):
    coordinator = Coordinator(f"sqlite:///{tmp_path / 'pbrl.db'}", str(tmp_path / "store"), bind=free_address(),
                              insecure=True)
    try:
        with pytest.raises(DatabaseLocked, match=r"this very process"):
            Coordinator(f"sqlite:///{tmp_path / 'pbrl.db'}", str(tmp_path / "store"), insecure=True)
        plant_lock(tmp_path / "pbrl.db", heartbeat_age_s=0)  # another coordinator took it over
        coordinator._db_lock.heartbeat()
        assert coordinator._db_lock.lost
        outcome = []

        def serve():
            try:
                coordinator.serve(threading.Event())
            except LockLost as error:
                outcome.append(str(error))

        thread = threading.Thread(target=serve)
        thread.start()
        thread.join(timeout=10)
        assert not thread.is_alive() and outcome and "pid 4242 on gpu07 holds it now" in outcome[0], outcome
    finally:
        coordinator.close()
    assert lock_row(tmp_path / "pbrl.db")[0][:2] == ("gpu07", 4242)  # not released: it was not its own
