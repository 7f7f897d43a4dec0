"""The coordinator tests' fixtures: a coordinator driven through `handle` (`coord`, on `clock`), the database (a real SQLite file, and a real PostgreSQL server
too when PBRL_TEST_POSTGRES_URL is set), and a real `coordinator serve` process."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import text

from contract.client import CoordinatorClient, NoReply
from contract.protocol import Query, QueryResult
from coordinator.db import init_db, make_engine
from coordinator.models import VIEWS, Base
from handling import Clock, start_coordinator
from helpers import free_address

POSTGRES_URL = os.environ.get("PBRL_TEST_POSTGRES_URL")


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def coord(tmp_path, clock):
    """A coordinator over a real SQLite file, driven through `handle` (no sockets), on `clock`."""
    coordinator = start_coordinator(tmp_path, clock)
    yield coordinator
    coordinator.close()


def _drop_all(engine):
    with engine.begin() as conn:
        for name in VIEWS:
            conn.execute(text(f"DROP VIEW IF EXISTS {name}"))
        Base.metadata.drop_all(conn)


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request, tmp_path):
    if request.param == "postgresql" and not POSTGRES_URL:
        pytest.skip("PBRL_TEST_POSTGRES_URL is not set")
    engine = make_engine(POSTGRES_URL if request.param == "postgresql" else f"sqlite:///{tmp_path / 'pbrl.db'}")
    if request.param == "postgresql":
        _drop_all(engine)
    init_db(engine)
    yield engine
    if request.param == "postgresql":
        _drop_all(engine)
    engine.dispose()


def wait_until_answering(address: str, process: subprocess.Popen, log: Path, keys=None) -> None:
    """Return once the `coordinator serve` at `address` answers a Query; fail with its log if it exits
    or stays silent for a minute."""
    with CoordinatorClient(address, keys) as client:
        for _ in range(60):
            try:
                assert isinstance(client.request(Query("SELECT 1"), timeout_s=1.0), QueryResult)
                return
            except NoReply:
                assert process.poll() is None, log.read_text()
    pytest.fail(f"coordinator serve did not answer at {address}:\n{log.read_text()[-3000:]}")


@pytest.fixture(scope="session")
def answering():
    """`wait_until_answering`, for test modules that start a coordinator of their own."""
    return wait_until_answering


@dataclasses.dataclass
class Served:
    address: str
    process: subprocess.Popen
    db: Path


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """`coordinator serve --insecure` on a free loopback port, once it answers; it must exit
    cleanly when terminated at the end of the module."""
    tmp = tmp_path_factory.mktemp("coordinator")
    address = free_address()
    # A file, not a pipe: a coordinator logging every rejected frame would fill an unread pipe and block.
    log = tmp / "coordinator.log"
    with open(log, "w") as out:
        process = subprocess.Popen([Path(sys.executable).parent / "coordinator", "serve", "--db",
                                    str(tmp / "pbrl.db"), "--store", str(tmp / "store"), "--bind", address,
                                    "--insecure"], stdout=out, stderr=subprocess.STDOUT)
    wait_until_answering(address, process, log)
    yield Served(address, process, tmp / "pbrl.db")
    process.terminate()
    process.wait(timeout=10)
    assert process.returncode == 0, log.read_text()[-3000:]
