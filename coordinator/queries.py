"""`Query`: read-only SQL on the coordinator's database, for `pbrl jobs`, `show`, `wait`, `query`.

Message flow (see `coordinator.server` for the others)
------------------------------------------------------
Query              one SELECT/WITH on a read-only connection -> QueryResult(columns, rows, truncated, note)
                   (Error bad_query for anything else, or SQL that fails)

Read-only by construction, not by reading the text: on SQLite the query runs on a second engine
whose connections are `query_only`, autocommit (a query never holds the WAL snapshot open after it
ran) and under an authorizer that admits reading and calling functions only (writes, PRAGMA,
ATTACH, transactions and DDL are refused by the connection itself); on PostgreSQL in a transaction
opened READ ONLY with a statement timeout. The first keyword is checked only to refuse plainly
what could never return rows. A query is interrupted after `QUERY_TIMEOUT_S` (the loop answers
everyone, one request at a time), and its reply is cut at `MAX_QUERY_ROWS` rows or
`MAX_QUERY_REPLY_BYTES` (the reply travels in the header frame).
"""

from __future__ import annotations

import re
import time
from typing import Any

import msgpack
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import SQLAlchemyError

from coordinator.protocol import MAX_HEADER_BYTES, Error, ErrorCode, Message, Query, QueryResult

MAX_QUERY_ROWS = 10_000
"""the most rows a Query returns; the reply says `truncated` when there were more"""
MAX_QUERY_REPLY_BYTES = MAX_HEADER_BYTES // 2
"""packed size of the rows at which a Query reply is cut short: the reply travels in the header frame"""
QUERY_TIMEOUT_S = 10.0
"""a query running longer is interrupted: the loop answers everyone, one request at a time"""

_FIRST_KEYWORD = re.compile(r"\s*(?:(?:--[^\n]*(?:\n|$)|/\*.*?\*/)\s*)*([A-Za-z]+)", re.DOTALL)

# SQLite actions a query may perform: reading and calling functions. Everything else (writes,
# PRAGMA, ATTACH, transactions, DDL) is refused by the connection itself, whatever the text says.
_SQLITE_READ_ACTIONS = frozenset({21, 20, 31, 33})  # SQLITE_SELECT, SQLITE_READ, SQLITE_FUNCTION, SQLITE_RECURSIVE


class QueryEngine:
    """Answers `Query` messages on a read-only engine of the database that `engine` writes."""

    def __init__(self, engine: Engine):
        self.engine = _read_only_engine(engine)

    def close(self) -> None:
        self.engine.dispose()

    def query(self, msg: Query) -> Message:
        keyword = _FIRST_KEYWORD.match(msg.sql)
        if keyword is None or keyword[1].lower() not in ("select", "with"):
            return Error(ErrorCode.BAD_QUERY, "only a single SELECT (or WITH ... SELECT) statement may be run")
        try:
            with self.engine.connect() as conn:
                if conn.dialect.name == "sqlite":
                    deadline = time.monotonic() + QUERY_TIMEOUT_S
                    conn.connection.dbapi_connection.set_progress_handler(
                        lambda: int(time.monotonic() > deadline), 10_000)
                else:
                    conn.exec_driver_sql("SET TRANSACTION READ ONLY")
                    conn.exec_driver_sql(f"SET LOCAL statement_timeout = {int(QUERY_TIMEOUT_S * 1000)}")
                result = conn.exec_driver_sql(msg.sql)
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
            detail = getattr(error, "orig", None) or error
            return Error(ErrorCode.BAD_QUERY, str(detail).strip().splitlines()[0][:1000])
        note = None
        if truncated:
            note = (f"only the first {len(rows)} rows are returned (at most {MAX_QUERY_ROWS} rows and "
                    f"{MAX_QUERY_REPLY_BYTES} bytes); narrow the query or read the database directly")
        return QueryResult(columns, rows, truncated, note)


def _json_value(value: Any) -> Any:
    """A database value as JSON-like data for the reply (blobs as hex, decimals and dates as text)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (bytes, memoryview)):
        return bytes(value).hex()
    return str(value)


def _read_only_engine(engine: Engine) -> Engine:
    """A second engine on the same database whose connections cannot write (for `Query`)."""
    url = engine.url
    if url.get_backend_name() != "sqlite":
        # PostgreSQL: every query runs in a transaction opened with SET TRANSACTION READ ONLY.
        return create_engine(url, pool_pre_ping=True)
    readonly = create_engine(url)

    @event.listens_for(readonly, "connect")
    def on_connect(dbapi_connection, connection_record):
        # Autocommit: a query never holds a transaction (or the WAL snapshot) open after it ran.
        dbapi_connection.isolation_level = None
        dbapi_connection.execute("PRAGMA query_only = ON")
        dbapi_connection.execute(f"PRAGMA busy_timeout = {int(QUERY_TIMEOUT_S * 1000)}")
        dbapi_connection.set_authorizer(
            lambda action, *args: 0 if action in _SQLITE_READ_ACTIONS else 1)  # SQLITE_OK / SQLITE_DENY

    return readonly
