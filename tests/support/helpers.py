"""What tests of more than one directory share (and the scripts beside them: tests/chaos.py,
tests/compare_revision.py, tests/benchmarks/): a free loopback port, polling until something holds,
plain SQL on a test's database, and the metrics records a run wrote.

No pbrl code here: this module must import where pbrl's packages would not (a script run from
tests/, where tests/coordinator etc. would shadow the packages of the same names).
"""

from __future__ import annotations

import contextlib
import json
import socket
import sqlite3
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port nobody listens on at 127.0.0.1 (free when asked: bind it soon)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_address() -> str:
    """A ZeroMQ endpoint on a free loopback port, for `coordinator serve --bind`."""
    return f"tcp://127.0.0.1:{free_port()}"


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.2):
    """Poll `predicate` until it returns something truthy, and return that; fail the test after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@contextlib.contextmanager
def connect(db: Path | str):
    """A DB-API connection to a test's database (no pbrl code: what any user or pandas can do),
    with sqlite3's `?` placeholders on both: `db` is a SQLite file, or a PostgreSQL SQLAlchemy URL."""
    if isinstance(db, Path):
        with contextlib.closing(sqlite3.connect(db)) as con:
            yield con
        return
    import psycopg

    with psycopg.connect(db.replace("postgresql+psycopg://", "postgresql://")) as con:
        yield _QmarkConnection(con)


class _QmarkConnection:
    def __init__(self, con):
        self._con = con

    def execute(self, sql: str, params=()):
        return self._con.execute(sql.replace("?", "%s"), params)


def query(db: Path | str, sql: str, *params) -> list[tuple]:
    """The rows of one statement on `db` (see `connect`), as tuples."""
    with connect(db) as con:
        return [tuple(row) for row in con.execute(sql, params).fetchall()]


def run_records(out: Path) -> list[dict]:
    """The metrics records a run wrote in its output directory (`pbrl train --out`, `train_local`'s
    out_dir): metrics.jsonl, a record a line."""
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
