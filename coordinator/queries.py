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
back with the reply (the server posts it to its loop, which sends it: `coordinator.replies.LaterReplies`);
heartbeats and every other request are answered meanwhile. At most `MAX_QUERIES_IN_FLIGHT` queries
run or wait at once, and at most `MAX_QUERIES_PER_PEER` of one connection: a query beyond that is
answered at once with Error busy ("try again"), which the `pbrl` commands do.

Budgets: a query is interrupted after its time budget (`QUERY_TIMEOUT_S`, `coordinator serve
--query-timeout`); its reply is cut at `MAX_QUERY_ROWS` rows or `MAX_QUERY_REPLY_BYTES` (the reply
travels in the header frame). On SQLite a single value is bounded too: the read-only connections
refuse any string or blob over `MAX_QUERY_VALUE_BYTES` (SQLITE_LIMIT_LENGTH), so that
`randomblob(300000000)` fails at once instead of allocating 300 MB, and keep at most
`QUERY_CACHE_KIB` of pages in memory (sorts and recursive CTEs spill to temporary files). They
call only the SQL functions of `SQLITE_FUNCTIONS`.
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

from contract.protocol import MAX_HEADER_BYTES, Error, ErrorCode, Message, Query, QueryResult
from coordinator.offload import Offload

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
_SQLITE_READ_ACTIONS = frozenset({21, 20, 33})  # SQLITE_SELECT, SQLITE_READ, SQLITE_RECURSIVE
_SQLITE_FUNCTION = 31
SQLITE_FUNCTIONS = frozenset("""
    abs avg char coalesce count format glob hex ifnull iif instr length like likelihood likely lower ltrim max min
    nullif printf quote random randomblob replace round rtrim sign soundex substr substring sum total trim typeof
    unicode unlikely upper zeroblob group_concat
    date time datetime julianday strftime unixepoch current_date current_time current_timestamp
    acos acosh asin asinh atan atan2 atanh ceil ceiling cos cosh degrees exp floor ln log log10 log2 mod pi pow
    power radians sin sinh sqrt tan tanh trunc
    json json_array json_array_length json_extract json_group_array json_group_object json_insert json_object
    json_patch json_quote json_remove json_replace json_set json_type json_valid -> ->>
    row_number rank dense_rank percent_rank cume_dist ntile lag lead first_value last_value nth_value
""".split())
"""the SQL functions a `Query` may call on SQLite: the core, date, math, JSON and window functions.
Refused, with every other function: those that reach past the data (`fts3_tokenizer` returns a
native pointer, `load_extension` loads code, `sqlite_log` writes the log), the full-text and R-tree
internals, and any an extension adds"""


def check_query_timeout(timeout_s: float) -> None:
    """ValueError unless a query's time budget is a positive number of seconds."""
    if not timeout_s > 0:
        raise ValueError(f"the query timeout must be > 0 seconds, got {timeout_s:g}")


class QueryEngine:
    """Answers `Query` messages on a read-only engine of the database that `engine` writes."""

    def __init__(self, engine: Engine, timeout_s: float = QUERY_TIMEOUT_S, threads: int = QUERY_THREADS,
                 max_in_flight: int = MAX_QUERIES_IN_FLIGHT, max_per_peer: int = MAX_QUERIES_PER_PEER):
        check_query_timeout(timeout_s)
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


def _authorize(action: int, first: str | None, second: str | None, *_: object) -> int:
    """SQLITE_OK (0) for reading and for the functions of `SQLITE_FUNCTIONS`, SQLITE_DENY (1) for
    anything else (writes, pragmas, ATTACH, other functions)."""
    if action == _SQLITE_FUNCTION:
        return 0 if (second or "").lower() in SQLITE_FUNCTIONS else 1
    return 0 if action in _SQLITE_READ_ACTIONS else 1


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
        dbapi_connection.set_authorizer(_authorize)

    return readonly
