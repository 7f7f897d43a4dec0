"""The integration tests' fixtures. They import their shared helpers (`harness`, `netns`) as
top-level modules: pytest's importlib mode does not put test directories on sys.path, so this does."""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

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
