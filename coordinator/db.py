"""Database engines and sessions for the coordinator, checking and creating the schema, and the lock
that keeps a second coordinator off a database.

Owns how a connection is set up (SQLite pragmas and transaction mode), the session factory,
`init_db`, the checks a coordinator's start makes before it creates anything, and
`DatabaseLock`; the schema itself is in `coordinator.models`. Imports sqlalchemy and the standard
library only; never torch, `envs` or zmq.

A coordinator's start (`coordinator.server.Coordinator`), in this order, so that a bad `--db`
leaves nothing behind:

1. `check_database_location`: a SQLite path must be a SQLite file (or not exist yet), writable, in
   an existing writable directory; nothing is opened or created yet. DatabaseSetupError otherwise,
   a one-line message saying what is wrong and what to do (`coordinator serve` prints it, exit 2).
2. `open_engine`: the URL's dialect and driver load (DatabaseSetupError if not).
3. `init_db` with a `DatabaseLock`, in one transaction: connect (a server that does not answer:
   DatabaseSetupError), compare the tables and columns with `coordinator.models` (`check_schema`:
   nullable columns and `ADDED_TABLES` are added in place and `RENAMED_COLUMNS` renamed, each
   logged at INFO, any other difference
   is SchemaMismatch), take the `coordinator_lock` row (DatabaseLocked while another coordinator
   holds it), create what is missing, recreate the views. A refusal rolls all of it back.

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

import contextlib
import dataclasses
import logging
import os
import secrets
import socket
import sqlite3
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Callable, Iterator

from sqlalchemy import Column, Connection, Engine, Inspector, create_engine, delete, event, exc, inspect, insert, make_url, select, \
    text, types, update
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.schema import CreateColumn

from coordinator.models import VIEWS, Base, CoordinatorLock, LeaseRecord

log = logging.getLogger(__name__)

BUSY_TIMEOUT_MS = 30_000
"""how long a SQLite connection waits for another's write lock before raising "database is locked" """
WAL_CHECKPOINT_INTERVAL_S = 1.0
"""seconds between the background checkpoints of a SQLite WAL (`WalCheckpointer`)"""
LOCK_HEARTBEAT_INTERVAL_S = 2.0
"""seconds between a serving coordinator's writes of `coordinator_lock.heartbeat_at` (`DatabaseLock`)"""
LOCK_TIMEOUT_S = 3 * LOCK_HEARTBEAT_INTERVAL_S
"""a lock whose heartbeat is older than this is taken over by the next coordinator to start: its holder is
gone (killed, or its host down). A holder on the same host whose process is gone is taken over at once."""
ADDED_TABLES = frozenset({CoordinatorLock.__tablename__, LeaseRecord.__tablename__})
RENAMED_COLUMNS = {("policies", "role"): "slot"}
"""(table, old name) -> new name of the columns renamed since the first release: a start renames
them in place (ALTER TABLE RENAME COLUMN), before the schema is compared"""
"""tables added to the schema after its first release: a database that lacks them gets them, empty, at the
start (`check_schema`). Any other missing table means the database is not pbrl's, or is damaged."""
SQLITE_HEADER = b"SQLite format 3\x00"
"""the first 16 bytes of every SQLite database file"""


class DatabaseSetupError(ValueError):
    """The database cannot be used as given; the message (one line) says what is wrong and what to do."""


class SchemaMismatch(DatabaseSetupError):
    """The database's tables or columns differ from `coordinator.models` in a way no start may repair."""


class DatabaseLocked(DatabaseSetupError):
    """Another coordinator serves this database (its `coordinator_lock` row is live)."""


class LockLost(RuntimeError):
    """Another coordinator took this one's database over (after this one was silent for `LOCK_TIMEOUT_S`)."""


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


class TurnSessions:
    """The handlers' sessions: a session of its own for each request, or, while `batch()` is open,
    the batch's one session and transaction for every request.

    A batch is how the socket loop answers a burst (`coordinator.server`, "Batches"): what costs
    most in a short request is not its statements but the transaction around them (BEGIN
    IMMEDIATE, COMMIT, a connection checked out and in), and a batch pays for it once. A SAVEPOINT
    per request would cost as much again, so a batch is optimistic instead: an exception that
    leaves a request's `with sessions()` block (a database error, or a result refused after some of
    its writes) marks the batch `spoiled`, and its owner rolls the whole batch back (`batch()`
    exits by an exception) and handles its requests again one at a time, each in a transaction of
    its own. A handler that turns an exception into an Error lets it leave its session's block
    first, so that its writes are rolled back with it either way. Each request of a batch starts
    with an empty identity map, as a session of its own would. Nothing of a batch is visible
    outside it before `batch()` exits, which commits it; its replies must not leave before that.
    Called like the `sessionmaker` it wraps: `with sessions() as session`."""

    def __init__(self, factory: sessionmaker[Session]):
        self.factory = factory
        """the sessionmaker, for work outside any request (a start's, a tool's)"""
        self._batching = False
        self._batch_stack = contextlib.ExitStack()
        """the open batch's session and transaction, once a request asked for them"""
        self._session: Session | None = None
        self.spoiled = False
        """whether a request of the open batch raised out of its session's block (class docstring)"""

    def __call__(self) -> contextlib.AbstractContextManager[Session]:
        if not self._batching:
            return self.factory()
        if self._session is None:
            # Begun by the batch's first request that asks: a batch of heartbeats that claim nothing
            # (most of them) costs no session at all.
            self._session = self._batch_stack.enter_context(self.factory())
            self._batch_stack.enter_context(self._session.begin())
        return self._in_batch(self._session)

    @contextlib.contextmanager
    def _in_batch(self, session: Session) -> Iterator[Session]:
        try:
            yield session
            session.flush()
        except BaseException:
            self.spoiled = True
            raise
        finally:
            session.expunge_all()

    def begin(self) -> contextlib.AbstractContextManager[Session]:
        """A session in a transaction of its own, as `sessionmaker.begin`; never inside a batch."""
        if self._batching:
            raise RuntimeError("a transaction of its own cannot be begun inside a batch")
        return self.factory.begin()

    @property
    def batching(self) -> bool:
        return self._batching

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """One transaction for the requests handled inside: committed at exit, rolled back when the
        block raises (and when the commit fails, which raises)."""
        if self._batching:
            raise RuntimeError("a batch is already open")
        self._batching, self.spoiled = True, False
        try:
            with self._batch_stack:  # the transaction's end (commit, or rollback on an exception), then the session's
                yield
        finally:
            self._batching, self._session = False, None


def init_db(engine: Engine, lock: DatabaseLock | None = None) -> None:
    """Check the schema against `coordinator.models`, bring it up to date, and (re)create the views, in
    one transaction; safe to run at every start.

    An empty database gets the whole schema. Otherwise the migration rule (`check_schema`) applies:
    missing nullable columns and the tables in `ADDED_TABLES` are added in place (logged at INFO),
    any other difference raises SchemaMismatch and changes nothing. With `lock`, the coordinator's
    lock row is taken in the same transaction (DatabaseLocked if another coordinator holds it, and
    then nothing is changed either). A database the driver cannot open raises DatabaseSetupError."""
    url = _shown(engine)
    try:
        with engine.begin() as conn:
            existing = set(inspect(conn).get_table_names())
            _rename_columns(conn, url)
            inspector = inspect(conn)
            columns_to_add, tables_to_add = check_schema(inspector, url)
            if lock is not None:
                # Taken before anything else changes: a refused start migrates nothing.
                CoordinatorLock.__table__.create(conn, checkfirst=True)
                lock.acquire(conn)
            for column in columns_to_add:
                spec = CreateColumn(column).compile(dialect=conn.dialect)
                conn.exec_driver_sql(f"ALTER TABLE {conn.dialect.identifier_preparer.format_table(column.table)} "
                                     f"ADD COLUMN {spec}")
                log.info("database %s: added the column %s.%s (%s, nullable), new in this pbrl", url,
                         column.table.name, column.name, column.type.compile(dialect=conn.dialect))
            Base.metadata.create_all(conn)
            if existing:
                for name in tables_to_add:
                    log.info("database %s: added the table %s, new in this pbrl", url, name)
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
    except exc.IntegrityError as error:
        if lock is not None and CoordinatorLock.__tablename__ in str(error):
            raise DatabaseLocked(f"another coordinator took the database {url} at the same moment: stop one of "
                                 "them (two coordinators never share a database)") from None
        raise
    except exc.DBAPIError as error:
        if type(error) in (exc.OperationalError, exc.DatabaseError, exc.InterfaceError):
            remedy = ("check that the file and its directory can be read and written" if engine.dialect.name == "sqlite"
                      else "check the URL, and that the database server is running and reachable")
            raise DatabaseSetupError(f"cannot open the database {url}: {_first_line(error.orig)}; {remedy}") from None
        raise


class WalCheckpointer:
    """Checkpoints a SQLite database's WAL every `interval_s` from a thread of its own.

    By default SQLite checkpoints in the commit that takes the WAL past 1000 pages: that commit
    copies the pages into the database file and syncs both files (the only syncs under
    synchronous=NORMAL), so now and then one request waits for the disk, and every commit pays for
    those on average. Created before the engine's first connection,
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


# --- opening a coordinator's database: checks before anything is created --------------------------


def shown_url(url: str | object) -> str:
    """A database URL as shown to people: a SQLite file as its path, any other URL without its password."""
    try:
        parsed = make_url(_as_url(str(url)) if isinstance(url, str) else url)
    except exc.ArgumentError:
        return str(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, ""):
        return parsed.database
    return parsed.render_as_string(hide_password=True)


def check_database_location(url: str) -> Path | None:
    """Refuse, before anything is created, a database that cannot be opened as given: DatabaseSetupError,
    whose one-line message says what is wrong and what to do.

    Checked without creating anything: that a SQLite file is one (its header), is not a directory
    and is writable, and that its directory exists and is writable (SQLite writes its -wal and -shm
    files beside it); a URL, that it parses. Returns the path of a SQLite file that does not exist
    yet (the start creates it, and `remove_new_database` removes it if the start then fails), else
    None. Whether a server answers is found by connecting (`init_db`)."""
    try:
        parsed = make_url(_as_url(url))
    except exc.ArgumentError:
        raise DatabaseSetupError(f"{url!r} is not a database URL: give a SQLite file path (pbrl.db) or a SQLAlchemy "
                                 "URL such as postgresql+psycopg://user@host/db") from None
    database = parsed.database
    if parsed.get_backend_name() == "sqlite" and database in (None, "", ":memory:"):
        raise DatabaseSetupError(f"{url!r} is an in-memory SQLite database, which loses every job when the "
                                 "coordinator stops: give a file path (pbrl.db)")
    if parsed.get_backend_name() != "sqlite" or database.startswith("file:") or parsed.query.get("uri"):
        return None
    path = Path(database)
    if path.is_dir():
        raise DatabaseSetupError(f"the database {path} is a directory, not a file: give a file path, e.g. "
                                 f"--db {path / 'pbrl.db'}")
    if path.exists():
        if not path.is_file():
            raise DatabaseSetupError(f"the database {path} is not a regular file: give the path of a SQLite file "
                                     "(or a new one)")
        try:
            with open(path, "rb") as file:
                head = file.read(len(SQLITE_HEADER))
        except OSError as error:
            raise DatabaseSetupError(f"cannot read the database {path} ({error.strerror}): fix its permissions, or "
                                     "give another path") from None
        if head and head != SQLITE_HEADER:  # an empty file is an empty database to SQLite
            raise DatabaseSetupError(f"{path} is not a SQLite database (it does not start with SQLite's header): "
                                     "give the coordinator's database file, or a new file name")
        if not os.access(path, os.W_OK):
            raise DatabaseSetupError(f"the database {path} is read-only: make it writable, or copy it to a writable "
                                     "place and give that path")
        _check_writable_directory(f"cannot use the database {path}", path.parent)
        return None
    parent = path.parent
    if not parent.exists():
        raise DatabaseSetupError(f"cannot create the database {path}: the directory {parent} does not exist; create "
                                 f"it (mkdir -p {parent}) or give another path")
    if not parent.is_dir():
        raise DatabaseSetupError(f"cannot create the database {path}: {parent} is not a directory; give another path")
    _check_writable_directory(f"cannot create the database {path}", parent)
    return path


def _check_writable_directory(what: str, directory: Path) -> None:
    # access(2) also answers EROFS (read-only mount) and EPERM (immutable) to root, who ignores modes.
    if not os.access(directory, os.W_OK | os.X_OK):
        raise DatabaseSetupError(f"{what}: its directory {directory} is not writable (a "
                                 "read-only file system or permissions), and SQLite writes its -wal and -shm files "
                                 "there; give a path in a writable directory")


def open_engine(url: str) -> Engine:
    """`make_engine` for a coordinator's `--db`, after `check_database_location`; a URL whose dialect or
    driver cannot be loaded raises DatabaseSetupError instead of an import error."""
    check_database_location(url)
    try:
        return make_engine(url)
    except exc.NoSuchModuleError:
        raise DatabaseSetupError(f"{shown_url(url)}: SQLAlchemy knows no database of that kind; give a SQLite file "
                                 "path or a URL such as postgresql+psycopg://user@host/db") from None
    except ImportError as error:
        raise DatabaseSetupError(f"no driver for {shown_url(url)} ({error}): install it (PostgreSQL: pip install "
                                 "'psycopg[binary]' and a postgresql+psycopg:// URL)") from None
    except exc.ArgumentError as error:
        raise DatabaseSetupError(f"{shown_url(url)} is not a usable database URL ({_first_line(error)}); give a "
                                 "SQLite file path or a URL such as postgresql+psycopg://user@host/db") from None


def remove_new_database(path: Path | None) -> None:
    """Remove a SQLite file created by a start that then failed, with its -wal, -shm and -journal files."""
    if path is None:
        return
    for suffix in ("", "-wal", "-shm", "-journal"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def _as_url(url: str) -> str:
    return url if "://" in url else f"sqlite:///{Path(url)}"


def _shown(engine: Engine) -> str:
    return shown_url(engine.url)


def _first_line(error: object) -> str:
    lines = str(error).strip().splitlines()
    return lines[0].strip() if lines else type(error).__name__


# --- the schema check and its migration rule -------------------------------------------------------


def _rename_columns(conn: Connection, url: str) -> None:
    """Rename the columns of `RENAMED_COLUMNS` that still have their old name. The views go first:
    they name the columns, and the start creates them again."""
    inspector = inspect(conn)
    tables = set(inspector.get_table_names())
    renames = [(table, old, new) for (table, old), new in RENAMED_COLUMNS.items() if table in tables
               and {old} <= {column["name"] for column in inspector.get_columns(table)}]
    if not renames:
        return
    for name in VIEWS:
        conn.execute(text(f"DROP VIEW IF EXISTS {name}"))
    quote = conn.dialect.identifier_preparer.quote
    for table, old, new in renames:
        conn.exec_driver_sql(f"ALTER TABLE {quote(table)} RENAME COLUMN {quote(old)} TO {quote(new)}")
        log.info("database %s: renamed the column %s.%s to %s, as this pbrl names it", url, table, old, new)


def check_schema(inspector: Inspector, url: str = "") -> tuple[list[Column], list[str]]:
    """Compare the database's tables and columns with `coordinator.models`: (the columns, then the tables,
    that a start adds in place), or SchemaMismatch naming the first difference it may not repair.

    The migration rule: a nullable column the database lacks is added (ALTER TABLE ADD COLUMN: rows
    already there read NULL, which every nullable column allows), and so is a table of
    `ADDED_TABLES`, empty. Refused: a table of the first schema missing from a database that has
    tables (it is another application's, or damaged), a missing NOT NULL column (old rows would
    have no value), a column holding another kind of value (integer, float, text), a column pbrl
    writes NULL into that the database declares NOT NULL, and a NOT NULL column without a default
    that pbrl does not know (pbrl's inserts would fail). Other extra tables and columns are left alone."""
    where = f"the database {url}" if url else "the database"
    existing = set(inspector.get_table_names())
    ours = Base.metadata.tables
    if not existing:
        return [], sorted(ours)
    if not existing & set(ours):
        shown = ", ".join(sorted(existing)[:5]) + (", ..." if len(existing) > 5 else "")
        raise SchemaMismatch(f"{where} is not a pbrl database: it has tables ({shown}) and none of pbrl's; give a new "
                             "file name or an empty database")
    missing_tables = sorted(set(ours) - existing)
    for name in missing_tables:
        if name not in ADDED_TABLES:
            raise SchemaMismatch(f"{where} has no table {name}, which pbrl needs: it was not made by pbrl or has been "
                                 "damaged; restore it from a backup, or give a new database")
    to_add: list[Column] = []
    for name, table in ours.items():
        if name not in existing:
            continue
        found = {column["name"]: column for column in inspector.get_columns(name)}
        for column in table.columns:
            have = found.get(column.name)
            declared = column.type.compile(dialect=inspector.dialect)
            if have is None:
                if column.nullable and not column.primary_key:
                    to_add.append(column)
                    continue
                raise SchemaMismatch(f"{where}: table {name} has no column {column.name} ({declared}, NOT NULL), which "
                                     "this pbrl needs and cannot add in place (a start adds nullable columns only): "
                                     "the database was made by another pbrl version or changed by hand; serve it "
                                     "with the pbrl that made it, or give a new database")
            expected, actual = _type_family(column.type), _type_family(have["type"])
            if expected and actual and expected != actual:
                raise SchemaMismatch(f"{where}: column {name}.{column.name} is {have['type']} in the database, but "
                                     f"this pbrl stores {expected} values in it ({declared}): the database was made "
                                     "by another pbrl version or changed by hand; serve it with the pbrl that made "
                                     "it, or give a new database")
            if column.nullable and not column.primary_key and not have["nullable"]:
                raise SchemaMismatch(f"{where}: column {name}.{column.name} is NOT NULL in the database, but this pbrl "
                                     "writes NULL into it: the database was made by another pbrl version or changed "
                                     "by hand; serve it with the pbrl that made it, or give a new database")
        for extra, have in found.items():
            if extra not in table.columns and not have["nullable"] and have.get("default") is None:
                raise SchemaMismatch(f"{where}: table {name} has a column {extra} (NOT NULL, no default) that this pbrl "
                                     "does not know, so its inserts would fail: the database was made by a newer "
                                     "pbrl; serve it with that version")
    return to_add, missing_tables


def _type_family(type_: types.TypeEngine) -> str | None:
    """The kind of value a column holds, as far as a mismatch matters: integer, float or text (JSON is
    text to SQLite); None for a type reflection could not name."""
    if isinstance(type_, (types.Integer, types.Boolean)):
        return "integer"
    if isinstance(type_, (types.Float, types.Numeric)):
        return "float"
    if isinstance(type_, (types.String, types.JSON)):
        return "text"
    return None


# --- one coordinator per database ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LockHolder:
    """Who holds a database's `coordinator_lock` row."""

    host: str
    pid: int
    pid_scope: str
    """hostname, boot id and pid namespace: another process with the same scope can tell whether `pid` lives"""
    token: str
    """random, per coordinator: tells two coordinators of one process apart, and a pid reused"""

    @classmethod
    def this_process(cls) -> LockHolder:
        return cls(socket.gethostname(), os.getpid(), _pid_scope(), secrets.token_hex(16))


class DatabaseLock:
    """The `coordinator_lock` row that keeps a second coordinator off a database.

    `acquire` takes the row in the transaction of `init_db`; `start` heartbeats it every
    `interval_s` from a thread of its own, on an engine of its own: the request loop may be busy in
    one request for seconds (a Query runs up to `QUERY_TIMEOUT_S`), and a missed heartbeat must
    not hand the database to a second coordinator. `release` (clean close) deletes the row, so a
    restart takes it at once.

    A coordinator starting while the row is held is refused (DatabaseLocked, naming the holder),
    unless the holder is gone: its heartbeat is older than `timeout_s`, or it ran on this host (same
    pid scope) and its process no longer exists (a coordinator SIGKILLed and restarted at once).
    Heartbeat times are each coordinator's own clock: hosts sharing a database must agree on the
    time within a few seconds. A coordinator that finds its row taken over (it was silent past the
    timeout, e.g. stopped, or cut off from a database server) sets `lost`; the serve loop then stops.
    """

    def __init__(self, engine: Engine, holder: LockHolder | None = None,
                 interval_s: float = LOCK_HEARTBEAT_INTERVAL_S, timeout_s: float = LOCK_TIMEOUT_S,
                 clock: Callable[[], float] = time.time):
        self._main_engine = engine
        self._engine: Engine | None = None
        self.holder = holder or LockHolder.this_process()
        self.interval_s = interval_s
        self.timeout_s = timeout_s
        self._clock = clock
        self._stop = threading.Event()
        self._lost = threading.Event()
        self.lost_reason: str | None = None
        self._thread: threading.Thread | None = None
        self._acquired = False

    @property
    def lost(self) -> bool:
        """Whether another coordinator took the database over from this one."""
        return self._lost.is_set()

    def check(self) -> None:
        """LockLost if another coordinator took the database over from this one."""
        if self._lost.is_set():
            raise LockLost(self.lost_reason)

    def acquire(self, conn) -> None:
        """Take the row inside `conn`'s transaction; DatabaseLocked if a live coordinator holds it."""
        table = CoordinatorLock.__table__
        now = self._clock()
        # SQLite: the transaction began IMMEDIATE (the write lock); PostgreSQL: the row is locked here.
        row = conn.execute(select(table).where(table.c.id == 1).with_for_update()).first()
        values = dict(host=self.holder.host, pid=self.holder.pid, pid_scope=self.holder.pid_scope,
                      token=self.holder.token, started_at=now, heartbeat_at=now)
        if row is None:
            conn.execute(insert(table).values(id=1, **values))
        else:
            if row.token != self.holder.token:
                why = self._takeover_reason(row, now)
                log.warning("database %s: took the coordinator lock over from pid %d on %s, since %s",
                            _shown(conn.engine), row.pid, row.host, why)
            conn.execute(update(table).where(table.c.id == 1).values(**values))
        self._acquired = True  # (if the transaction is rolled back after this, `release` deletes nothing)

    def _takeover_reason(self, row, now: float) -> str:
        silent_s = now - row.heartbeat_at
        if silent_s > self.timeout_s:
            return f"its last heartbeat was {silent_s:.0f} s ago (the timeout is {self.timeout_s:g} s)"
        if row.pid_scope == self.holder.pid_scope and not _process_alive(row.pid):
            return f"its process {row.pid} is gone (it exited without releasing the lock)"
        this = " (this very process: close the first Coordinator)" if (
            row.pid_scope == self.holder.pid_scope and row.pid == os.getpid()) else ""
        started = datetime.fromtimestamp(row.started_at).strftime("%Y-%m-%d %H:%M:%S")
        raise DatabaseLocked(
            f"the database {_shown(self._main_engine)} is served by another coordinator: pid {row.pid} on {row.host}"
            f"{this}, started {started}, last seen {max(0.0, silent_s):.0f} s ago. Stop it first, or give this one "
            f"another --db: two coordinators on one database would each hand jobs to their own workers only. If it "
            f"is gone (killed on another host, or its host is down), start this one again once it has been silent "
            f"for {self.timeout_s:g} s")

    def start(self) -> None:
        """Heartbeat the row every `interval_s` until `release` (nothing to do for an in-memory SQLite database,
        which no other process can open)."""
        url = self._main_engine.url
        if url.get_backend_name() == "sqlite" and url.database in (None, "", ":memory:"):
            return
        self._engine = make_engine(url.render_as_string(hide_password=False))
        if self._engine.dialect.name == "sqlite":
            event.listen(self._engine, "connect", _disable_autocheckpoint)  # the WalCheckpointer's job
        self._thread = threading.Thread(target=self._run, name="database-lock", daemon=True)
        self._thread.start()

    def heartbeat(self) -> None:
        """Write the row's heartbeat; if the row is no longer this coordinator's, set `lost` instead."""
        table = CoordinatorLock.__table__
        with (self._engine or self._main_engine).begin() as conn:
            written = conn.execute(update(table).where(table.c.id == 1, table.c.token == self.holder.token)
                                   .values(heartbeat_at=self._clock())).rowcount
            if written:
                return
            row = conn.execute(select(table).where(table.c.id == 1)).first()
        now = f"pid {row.pid} on {row.host} holds it now" if row is not None else "nobody holds it now"
        self.lost_reason = (f"another coordinator took the database {_shown(self._main_engine)} over ({now}): this "
                            f"one was silent for more than {self.timeout_s:g} s; it stops serving, so that only one "
                            "coordinator hands out the jobs")
        log.error("%s", self.lost_reason)
        self._lost.set()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s) and not self._lost.is_set():
            try:
                self.heartbeat()
            except exc.SQLAlchemyError as error:
                log.warning("could not write the coordinator lock's heartbeat (%s); trying again in %g s (after %g s "
                            "without one, another coordinator may take the database over)", _first_line(error),
                            self.interval_s, self.timeout_s)

    def release(self) -> None:
        """Stop heartbeating and delete the row if it is still this coordinator's: a restart takes it at once."""
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join()
        if not self._acquired:
            return
        self._acquired = False
        table = CoordinatorLock.__table__
        try:
            with (self._engine or self._main_engine).begin() as conn:
                conn.execute(delete(table).where(table.c.id == 1, table.c.token == self.holder.token))
        except exc.SQLAlchemyError as error:
            log.warning("could not release the coordinator lock (%s): the next coordinator takes it over after %g s",
                        _first_line(error), self.timeout_s)
        finally:
            if self._engine is not None:
                self._engine.dispose()
                self._engine = None


def _pid_scope() -> str:
    """Where a pid names one process: this host, since its last boot, in this pid namespace."""
    parts = [socket.gethostname()]
    for source in ("/proc/sys/kernel/random/boot_id", "/proc/self/ns/pid"):
        try:
            parts.append(os.readlink(source) if source.endswith("/pid") else Path(source).read_text().strip())
        except OSError:
            pass
    return " ".join(parts)


def _process_alive(pid: int) -> bool:
    """Whether process `pid` of this pid scope exists and is not a zombie (killed, not yet reaped)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's process, alive
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[-1].split()[:1] != ["Z"]
