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

Any other SQLAlchemy URL (PostgreSQL: `postgresql+psycopg://user@host/db`) is used as given;
there, concurrent claims are kept apart by `FOR UPDATE SKIP LOCKED` in `coordinator.leases`.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Engine, create_engine, event, make_url, text
from sqlalchemy.orm import Session, sessionmaker

from coordinator.models import VIEWS, Base

BUSY_TIMEOUT_MS = 30_000
"""how long a SQLite connection waits for another's write lock before raising "database is locked" """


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
    """Create the missing tables and (re)create the views, in one transaction; safe to run at every start."""
    with engine.begin() as conn:
        Base.metadata.create_all(conn)
        # DROP VIEW IF EXISTS + CREATE VIEW is the form both SQLite and PostgreSQL accept
        # (CREATE VIEW IF NOT EXISTS is SQLite's alone, CREATE OR REPLACE VIEW PostgreSQL's).
        for name, select_sql in VIEWS.items():
            conn.execute(text(f"DROP VIEW IF EXISTS {name}"))
            conn.execute(text(f"CREATE VIEW {name} AS {select_sql}"))
