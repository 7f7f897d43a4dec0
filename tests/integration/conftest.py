"""The integration tests' fixtures. Their shared helpers are the modules `harness` and `netns` here
(tests/conftest.py puts this directory on sys.path)."""

import os

import pytest

POSTGRES_URL = os.environ.get("PBRL_TEST_POSTGRES_URL")


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request, tmp_path):
    """The coordinator's database for a test: a fresh SQLite file, or the PostgreSQL server of
    PBRL_TEST_POSTGRES_URL emptied first (skipped when it is unset)."""
    if request.param == "sqlite":
        return tmp_path / "pbrl.db"
    if not POSTGRES_URL:
        pytest.skip("PBRL_TEST_POSTGRES_URL is not set")
    import psycopg

    with psycopg.connect(POSTGRES_URL.replace("postgresql+psycopg://", "postgresql://"), autocommit=True) as con:
        con.execute("DROP SCHEMA public CASCADE")
        con.execute("CREATE SCHEMA public")
    return POSTGRES_URL
