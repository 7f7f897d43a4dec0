"""The database fixture of the coordinator tests: a real SQLite file, and a real PostgreSQL
server too when PBRL_TEST_POSTGRES_URL is set."""

import os

import pytest
from sqlalchemy import text

from coordinator.db import init_db, make_engine
from coordinator.models import VIEWS, Base

POSTGRES_URL = os.environ.get("PBRL_TEST_POSTGRES_URL")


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
