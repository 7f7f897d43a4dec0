"""Database engines and sessions for the coordinator, and creating the schema.

Owns how a connection is set up (SQLite pragmas and transaction mode), the session factory and
`init_db`; the schema itself is in `coordinator.models`. Imports sqlalchemy and the standard
library only; never torch, `envs` or zmq.

SQLite (the default) is set up for one writing process (the coordinator) with many threads and
outside readers (`sqlite3`, pandas):

- WAL journal, so readers never block the writer nor the writer them.
- `busy_timeout`, so a connection waits for the write lock instead of failing at once.
- Foreign keys enforced (SQLite leaves them off per connection unless asked).
- Every transaction starts with `BEGIN IMMEDIATE`, which takes the write lock at its start.
  Under pysqlite's own deferred BEGIN, two transactions could both read (say, the same queued
  task) and then both try to write: SQLite cannot let the second wait for that lock upgrade
  without deadlocking, so it fails at once with "database is locked", busy_timeout or not. With
  IMMEDIATE the second waits at its BEGIN (up to busy_timeout), then sees the first's changes.
  This is the recipe of SQLAlchemy's pysqlite documentation ("Serializable isolation /
  Savepoints / Transactional DDL") with IMMEDIATE in place of a plain BEGIN.
- The coordinator checkpoints the WAL from a thread of its own (`WalCheckpointer`), not in the
  commit that happens to fill it.

Any other SQLAlchemy URL (PostgreSQL: `postgresql+psycopg://user@host/db`) is used as given;
there, concurrent claims are kept apart by `FOR UPDATE SKIP LOCKED` in `coordinator.leases`.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, make_url, text
from sqlalchemy.orm import Session, sessionmaker

from coordinator.models import VIEWS, Base

log = logging.getLogger(__name__)

BUSY_TIMEOUT_MS = 30_000
"""how long a SQLite connection waits for another's write lock before raising "database is locked" """
WAL_CHECKPOINT_INTERVAL_S = 1.0
"""seconds between the background checkpoints of a SQLite WAL (`WalCheckpointer`)"""


def make_engine(url: str, busy_timeout_ms: int = BUSY_TIMEOUT_MS) -> Engine:
    """An engine for a SQLAlchemy URL; a value without "://" is taken as a SQLite file path."""
    if "://" not in url:
        url = f"sqlite:///{Path(url)}"
    if make_url(url).get_backend_name() != "sqlite":
        # A server may drop idle connections (restarts, proxies); test each one before use.
        return create_engine(url, pool_pre_ping=True)
    engine = create_engine(url)
    _configure_sqlite(engine, busy_timeout_ms)
    return engine


def _configure_sqlite(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def on_connect(dbapi_connection, connection_record):
        # Stop pysqlite from emitting its own (deferred) BEGIN, and the COMMIT it emits before
        # DDL; `on_begin` below emits the BEGIN instead.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        # journal_mode is stored in the file; setting it again on every connection is harmless
        # and makes a database created by another tool WAL too. (":memory:" answers "memory".)
        cursor.execute("PRAGMA journal_mode = WAL")
        # Under WAL, NORMAL syncs at checkpoints instead of at every commit: still safe when the
        # coordinator is killed; only an OS crash or power loss can lose the last commits.
        cursor.execute("PRAGMA synchronous = NORMAL")
        cursor.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
        cursor.execute("PRAGMA foreign_keys = ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def on_begin(conn):
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions whose objects stay readable after commit (the server replies with them afterwards)."""
    return sessionmaker(engine, expire_on_commit=False)


def init_db(engine: Engine) -> None:
    """Create the missing tables and indexes and (re)create the views, in one transaction; safe to run
    at every start."""
    with engine.begin() as conn:
        Base.metadata.create_all(conn)
        # create_all adds an index only with its table: a database made by an older pbrl gets the
        # indexes added since then here.
        for table in Base.metadata.sorted_tables:
            for index in table.indexes:
                index.create(conn, checkfirst=True)
        # DROP VIEW IF EXISTS + CREATE VIEW is the form both SQLite and PostgreSQL accept
        # (CREATE VIEW IF NOT EXISTS is SQLite's alone, CREATE OR REPLACE VIEW PostgreSQL's).
        for name, select_sql in VIEWS.items():
            conn.execute(text(f"DROP VIEW IF EXISTS {name}"))
            conn.execute(text(f"CREATE VIEW {name} AS {select_sql}"))


class WalCheckpointer:
    """Checkpoints a SQLite database's WAL every `interval_s` from a thread of its own.

    By default SQLite checkpoints in the commit that takes the WAL past 1000 pages: that commit
    copies the pages into the database file and syncs both files (the only syncs under
    synchronous=NORMAL), so now and then one request waits for the disk, and on average a commit
    cost about three times what it does without. Created before the engine's first connection,
    this turns that off for the engine's connections (wal_autocheckpoint = 0) and runs PASSIVE
    checkpoints instead: they copy what no reader still needs and never block a writer, and
    Python's sqlite3 lets go of the GIL while SQLite works. Commits since the last checkpoint are
    in the WAL, which SQLite replays after a crash, so a killed coordinator loses nothing; a power
    loss may lose about `interval_s` of commits, as NORMAL may anyway.
    """

    def __init__(self, engine: Engine, interval_s: float = WAL_CHECKPOINT_INTERVAL_S):
        self._path = engine.url.database
        self._interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="wal-checkpoint", daemon=True)
        event.listen(engine, "connect", _disable_autocheckpoint)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop after the checkpoint in progress, if any."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        # A plain connection of this thread's own: pysqlite connections stay in their thread.
        connection = sqlite3.connect(self._path, isolation_level=None, timeout=BUSY_TIMEOUT_MS / 1000)
        try:
            connection.execute("PRAGMA synchronous = NORMAL")
            while not self._stop.wait(self._interval_s):
                try:
                    connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
                except sqlite3.Error as error:
                    log.warning("WAL checkpoint of %s failed (%s); trying again in %g s", self._path, error,
                                self._interval_s)
        finally:
            connection.close()


def start_wal_checkpointer(engine: Engine) -> WalCheckpointer | None:
    """A started `WalCheckpointer` for an engine on a SQLite file (call it before the engine's first
    connection); None for any other database, which checkpoints by itself."""
    if engine.dialect.name != "sqlite" or engine.url.database in (None, "", ":memory:"):
        return None
    checkpointer = WalCheckpointer(engine)
    checkpointer.start()
    return checkpointer


def _disable_autocheckpoint(dbapi_connection, connection_record) -> None:
    dbapi_connection.execute("PRAGMA wal_autocheckpoint = 0")
