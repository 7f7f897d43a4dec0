"""`Query`: read-only SQL on the coordinator's database, for `pbrl jobs`, `show`, `wait`, `query`
(and `pbrl dashboard`, which runs the same engine in its own process); and what `pbrl show` and the
dashboard read about one job (`job_details`).

Message flow (see `coordinator.server` for the others)
------------------------------------------------------
Query              one SELECT/WITH on a read-only connection -> QueryResult(columns, rows, truncated, note)
                   (Error bad_query for anything else, or SQL that fails)

Read-only by construction, not by reading the text: on SQLite the query runs on a second engine
whose connections are `query_only`, autocommit (a query never holds the WAL snapshot open after it
ran) and under an authorizer that admits reading and calling functions only (writes, PRAGMA,
ATTACH, transactions and DDL are refused by the connection itself); on PostgreSQL in a transaction
opened READ ONLY with a statement timeout. The first keyword is checked only to refuse plainly
what could never return rows.

Off the event loop: the socket loop hands each Query to `QueryEngine.submit`, which runs it on one
of `QUERY_THREADS` threads (a `coordinator.offload.Offload`, below the loop in priority) and calls
back with the reply (the server posts it to its loop, which sends it: `Coordinator._defer`);
heartbeats and every other request are answered meanwhile. At most `MAX_QUERIES_IN_FLIGHT` queries
run or wait at once, and at most `MAX_QUERIES_PER_PEER` of one connection: a query beyond that is
answered at once with Error busy ("try again"), which the `pbrl` commands do.

Budgets: a query is interrupted after its time budget (`QUERY_TIMEOUT_S`, `coordinator serve
--query-timeout`); its reply is cut at `MAX_QUERY_ROWS` rows or `MAX_QUERY_REPLY_BYTES` (the reply
travels in the header frame). On SQLite a single value is bounded too: the read-only connections
refuse any string or blob over `MAX_QUERY_VALUE_BYTES` (SQLITE_LIMIT_LENGTH), so that
`randomblob(300000000)` fails at once instead of allocating 300 MB, and keep at most
`QUERY_CACHE_KIB` of pages in memory (sorts and recursive CTEs spill to temporary files).
PostgreSQL streams the rows (a server-side cursor) and stops at the row and byte budgets; a single
row is bounded by the server: the query runs wrapped (`_bounded_rows`) so that a row over
`MAX_QUERY_VALUE_BYTES` (pg_column_size) fails on the server before it is sent, instead of reaching
psycopg whole (up to PostgreSQL's 1 GB per value). The server's own memory (its work_mem per sort
or hash) is the database operator's setting, not the coordinator's.
"""

from __future__ import annotations

import json
import logging
import re
import sqlite3
import time
from typing import Any, Callable, Hashable

import msgpack
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import SQLAlchemyError

from coordinator.offload import Offload
from coordinator.progress import spread_learners, spread_phase
from coordinator.protocol import MAX_HEADER_BYTES, Error, ErrorCode, Message, Query, QueryResult

log = logging.getLogger(__name__)

MAX_QUERY_ROWS = 10_000
"""the most rows a Query returns; the reply says `truncated` when there were more"""
MAX_QUERY_REPLY_BYTES = MAX_HEADER_BYTES // 2
"""packed size of the rows at which a Query reply is cut short: the reply travels in the header frame"""
MAX_QUERY_VALUE_BYTES = 1024**2
"""the largest string or blob a query may build or read on SQLite (SQLITE_LIMIT_LENGTH), and the
largest row (as stored, pg_column_size) a query may return on PostgreSQL"""
_ROW_TOO_BIG = "pbrl: a result row of bytes"
"""the text of the error the PostgreSQL wrapper raises (`_bounded_rows`), found again in its message"""
QUERY_CACHE_KIB = 8 * 1024
"""page cache of a read-only SQLite connection, KiB (PRAGMA cache_size)"""
QUERY_TIMEOUT_S = 10.0
"""a query running longer is interrupted (`coordinator serve --query-timeout`)"""
QUERY_THREADS = 4
"""queries that run at once, each on a thread of its own (SQLite releases the GIL while it steps)"""
MAX_QUERIES_IN_FLIGHT = 8
"""queries running or waiting for a thread; one more is refused with Error busy"""
MAX_QUERIES_PER_PEER = 2
"""queries of one connection running or waiting; one more is refused with Error busy, so that one
client's heavy queries leave room for everyone's `pbrl jobs`"""

_FIRST_KEYWORD = re.compile(r"\s*(?:(?:--[^\n]*(?:\n|$)|/\*.*?\*/)\s*)*([A-Za-z]+)", re.DOTALL)

# SQLite actions a query may perform: reading and calling functions. Everything else (writes,
# PRAGMA, ATTACH, transactions, DDL) is refused by the connection itself, whatever the text says.
_SQLITE_READ_ACTIONS = frozenset({21, 20, 31, 33})  # SQLITE_SELECT, SQLITE_READ, SQLITE_FUNCTION, SQLITE_RECURSIVE


class QueryEngine:
    """Answers `Query` messages on a read-only engine of the database that `engine` writes."""

    def __init__(self, engine: Engine, timeout_s: float = QUERY_TIMEOUT_S, threads: int = QUERY_THREADS,
                 max_in_flight: int = MAX_QUERIES_IN_FLIGHT, max_per_peer: int = MAX_QUERIES_PER_PEER):
        if not timeout_s > 0:
            raise ValueError(f"the query timeout must be > 0 seconds, got {timeout_s:g}")
        self.timeout_s = timeout_s
        self.engine = _read_only_engine(engine, timeout_s)
        self._offload = Offload("query", threads, max_in_flight, max_per_peer, what="queries")

    def close(self) -> None:
        self._offload.close()
        self.engine.dispose()

    @property
    def in_flight(self) -> int:
        """Queries running or waiting for a thread."""
        return self._offload.in_flight

    def submit(self, msg: Query, peer: Hashable, done: Callable[[Message], None]) -> Error | None:
        """Run `msg` on a query thread and call `done(reply)` there when it ends (never raises into
        the pool); or, when `peer` or everyone has as many queries as allowed, Error busy at once."""
        return self._offload.submit(lambda: self.query(msg), peer, done)

    def query(self, msg: Query) -> Message:
        keyword = _FIRST_KEYWORD.match(msg.sql)
        if keyword is None or keyword[1].lower() not in ("select", "with"):
            return Error(ErrorCode.BAD_QUERY, "only a single SELECT (or WITH ... SELECT) statement may be run")
        started = time.monotonic()
        try:
            with self.engine.connect() as conn:
                if conn.dialect.name == "sqlite":
                    deadline = started + self.timeout_s
                    conn.connection.dbapi_connection.set_progress_handler(
                        lambda: int(time.monotonic() > deadline), 10_000)
                else:
                    conn.exec_driver_sql("SET TRANSACTION READ ONLY")
                    conn.exec_driver_sql(f"SET LOCAL statement_timeout = {int(self.timeout_s * 1000)}")
                    conn = conn.execution_options(stream_results=True, max_row_buffer=1000)
                result = conn.exec_driver_sql(msg.sql if conn.dialect.name == "sqlite" else _bounded_rows(msg.sql))
                if not result.returns_rows:
                    return Error(ErrorCode.BAD_QUERY, "the statement returns no rows")
                columns = [str(name) for name in result.keys()]
                rows, size, truncated = [], 0, False
                for row in result:
                    values = [_json_value(v) for v in row]
                    size += len(msgpack.packb(values, use_bin_type=True))
                    if len(rows) == MAX_QUERY_ROWS or size > MAX_QUERY_REPLY_BYTES:
                        truncated = True
                        break
                    rows.append(values)
                conn.rollback()
        except SQLAlchemyError as error:
            detail = str(getattr(error, "orig", None) or error).strip().splitlines()[0][:1000]
            if detail == "interrupted":
                detail = (f"interrupted after {time.monotonic() - started:.1f} s: a query may run "
                          f"{self.timeout_s:g} s (coordinator serve --query-timeout)")
            elif "too big" in detail:
                detail += (f": a query may build or read strings and blobs of at most {MAX_QUERY_VALUE_BYTES:,} "
                           f"bytes")
            elif _ROW_TOO_BIG in detail:
                size = re.search(_ROW_TOO_BIG + r" (\d+)", detail)
                detail = (f"a result row of {int(size[1]) if size else 'more than'} bytes: a query may return rows "
                          f"of at most {MAX_QUERY_VALUE_BYTES:,} bytes")
            return Error(ErrorCode.BAD_QUERY, detail)
        note = None
        if truncated:
            note = (f"only the first {len(rows)} rows are returned (at most {MAX_QUERY_ROWS} rows and "
                    f"{MAX_QUERY_REPLY_BYTES} bytes); narrow the query or read the database directly")
        return QueryResult(columns, rows, truncated, note)


def job_details(rows_of: Callable[[str], list[dict[str, Any]]], job_id: int,
                lease_history: bool = True) -> dict[str, Any] | None:
    """What `pbrl show` says about one job (None when there is none): its row, policies, tasks,
    dependencies, children, results, checkpoints and leases; a spread job's `learners` (a row per
    policy, `progress.spread_learners`; empty for other jobs) and `phase` (`progress.spread_phase`;
    None for other jobs). `rows_of(sql)` runs one read-only query and returns its rows as dicts (a
    coordinator's Query, or a local `QueryEngine`).

    `leases`: one entry per (task, lease epoch) granted (`lease_history`: its worker and when it
    was claimed) or that recorded metrics or checkpoints: the iterations and timesteps it
    recorded, when, and whether it resumed (its first iteration is not the first). A database
    that no coordinator of this pbrl has served yet has no `lease_history` table (say
    `lease_history=False`), nor does one keep the leases granted before it had one: there the
    worker is known only for a task's current epoch (`tasks.lease_owner`)."""
    job_id = int(job_id)
    found = rows_of(f"SELECT * FROM jobs WHERE id = {job_id}")
    if not found:
        return None
    details = {
        "job": found[0],
        "policies": rows_of(f"SELECT id, role, side, seed, env, timesteps, latest_checkpoint FROM policies "
                            f"WHERE job_id = {job_id} ORDER BY id"),
        "tasks": rows_of(f"SELECT id, kind, state, attempts, max_attempts, lease_owner, lease_epoch, "
                         f"last_error, result FROM tasks WHERE job_id = {job_id} ORDER BY id"),
        "depends_on": [r["depends_on_job_id"] for r in rows_of(
            f"SELECT depends_on_job_id FROM job_dependencies WHERE job_id = {job_id}")],
        "children": [r["id"] for r in rows_of(f"SELECT id FROM jobs WHERE parent_id = {job_id} ORDER BY id")],
        "exploitability": rows_of(f"SELECT * FROM exploitability WHERE attack_job_id = {job_id}"),
        "evaluations": rows_of(f"SELECT * FROM evaluations WHERE job_id = {job_id} ORDER BY id"),
        "checkpoints": rows_of(f"SELECT c.sha256, c.policy_id, c.timesteps, c.iteration, c.size_bytes, c.created_at, "
                               f"c.task_id, c.lease_epoch FROM checkpoints AS c JOIN policies AS p "
                               f"ON p.id = c.policy_id WHERE p.job_id = {job_id} ORDER BY c.policy_id, c.timesteps"),
    }
    # JSON columns come back as their stored text; show them as the structures they are.
    for row in [details["job"], *details["tasks"]]:
        for key in ("spec", "result"):
            if isinstance(row.get(key), str):
                row[key] = json.loads(row[key])
    details["leases"] = _leases(rows_of, job_id, details["tasks"], lease_history)
    details["learners"] = spread_learners(rows_of, [job_id]).get(job_id, [])
    details["phase"] = spread_phase(details["job"]["kind"], details["learners"]) if details["learners"] else None
    return details


def _leases(rows_of: Callable[[str], list[dict[str, Any]]], job_id: int,
            tasks: list[dict[str, Any]], lease_history: bool) -> list[dict[str, Any]]:
    """`job_details`' leases, ordered by task and epoch."""
    leases: dict[tuple[int, int], dict[str, Any]] = {}

    def lease(task_id: int, epoch: int) -> dict[str, Any]:
        return leases.setdefault((task_id, epoch), {
            "task_id": task_id, "lease_epoch": epoch, "first_iteration": None, "last_iteration": None,
            "timesteps": None, "first_recorded_at": None, "last_recorded_at": None, "checkpoints": 0,
            "worker": None, "claimed_at": None})

    for row in rows_of(f"SELECT task_id, lease_epoch, MIN(iteration) AS first_iteration, MAX(iteration) AS "
                       f"last_iteration, MAX(timesteps) AS timesteps, MIN(recorded_at) AS first_recorded_at, "
                       f"MAX(recorded_at) AS last_recorded_at FROM metrics WHERE job_id = {job_id} "
                       f"GROUP BY task_id, lease_epoch"):
        lease(row["task_id"], row["lease_epoch"]).update(row)
    for row in rows_of(f"SELECT c.task_id, c.lease_epoch, COUNT(*) AS checkpoints FROM checkpoints AS c "
                       f"JOIN policies AS p ON p.id = c.policy_id WHERE p.job_id = {job_id} "
                       f"GROUP BY c.task_id, c.lease_epoch"):
        lease(row["task_id"], row["lease_epoch"])["checkpoints"] = row["checkpoints"]
    if lease_history:
        for row in rows_of(f"SELECT h.task_id, h.lease_epoch, h.worker_id, h.claimed_at FROM lease_history AS h "
                           f"JOIN tasks AS t ON t.id = h.task_id WHERE t.job_id = {job_id}"):
            lease(row["task_id"], row["lease_epoch"]).update(worker=row["worker_id"], claimed_at=row["claimed_at"])
    for task in tasks:
        if (task["id"], task["lease_epoch"]) in leases and leases[task["id"], task["lease_epoch"]]["worker"] is None:
            leases[task["id"], task["lease_epoch"]]["worker"] = task["lease_owner"]
    for entry in leases.values():
        entry["resumed"] = bool(entry["first_iteration"] and entry["first_iteration"] > 1)
    return [leases[key] for key in sorted(leases)]


def _bounded_rows(sql: str) -> str:
    """PostgreSQL: `sql` as a subquery whose every row the server measures before sending it, failing
    the query when one is over `MAX_QUERY_VALUE_BYTES`. The failing cast depends on the row, so the
    planner cannot fold it into an error for every query; the outer query only filters, so the
    rows keep their order and columns."""
    body = sql.strip().rstrip(";")
    return (f"SELECT pbrl_q.* FROM ({body}\n) AS pbrl_q WHERE CASE WHEN pg_column_size(pbrl_q.*) > "
            f"{MAX_QUERY_VALUE_BYTES} THEN CAST('{_ROW_TOO_BIG} ' || pg_column_size(pbrl_q.*) AS integer) "
            "ELSE 1 END = 1")


def _json_value(value: Any) -> Any:
    """A database value as JSON-like data for the reply (blobs as hex, decimals and dates as text;
    a JSON column as its JSON text, which PostgreSQL's driver would have parsed and SQLite's not)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (bytes, memoryview)):
        return bytes(value).hex()
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    return str(value)


def _read_only_engine(engine: Engine, timeout_s: float = QUERY_TIMEOUT_S) -> Engine:
    """A second engine on the same database whose connections cannot write (for `Query`)."""
    url = engine.url
    if url.get_backend_name() != "sqlite":
        # PostgreSQL: every query runs in a transaction opened with SET TRANSACTION READ ONLY.
        return create_engine(url, pool_pre_ping=True, pool_size=QUERY_THREADS)
    # One connection per query thread; SQLAlchemy's pool hands each to one thread at a time.
    readonly = create_engine(url, pool_size=QUERY_THREADS, connect_args={"check_same_thread": False})

    @event.listens_for(readonly, "connect")
    def on_connect(dbapi_connection, connection_record):
        # Autocommit: a query never holds a transaction (or the WAL snapshot) open after it ran.
        dbapi_connection.isolation_level = None
        dbapi_connection.execute("PRAGMA query_only = ON")
        dbapi_connection.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1000)}")
        dbapi_connection.execute(f"PRAGMA cache_size = -{QUERY_CACHE_KIB}")
        dbapi_connection.execute("PRAGMA temp_store = FILE")
        dbapi_connection.setlimit(sqlite3.SQLITE_LIMIT_LENGTH, MAX_QUERY_VALUE_BYTES)
        dbapi_connection.set_authorizer(
            lambda action, *args: 0 if action in _SQLITE_READ_ACTIONS else 1)  # SQLITE_OK / SQLITE_DENY

    return readonly
