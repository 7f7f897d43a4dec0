"""`coordinator.queries.QueryEngine` on SQLite and PostgreSQL (when PBRL_TEST_POSTGRES_URL is set): a
single huge value or row is refused with a clear error before the coordinator holds it, and the
bound changes nothing else a query returns."""

import resource

import pytest

from contract.protocol import Error, ErrorCode, Query, QueryResult
from coordinator.queries import MAX_QUERY_VALUE_BYTES, QueryEngine


@pytest.fixture
def queries(engine):
    queries = QueryEngine(engine, timeout_s=60.0)
    yield queries
    queries.close()


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


HUGE = {"sqlite": "SELECT hex(randomblob(150000000))", "postgresql": "SELECT repeat('x', 150000000)"}
"""a 150 MB (300 MB as hex) value, in each database's functions"""


def test_a_value_over_the_bound_is_refused_before_it_reaches_the_coordinator(queries, engine):
    before = peak_rss_mib()
    reply = queries.query(Query(HUGE[engine.dialect.name]))
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_QUERY, reply
    assert f"{MAX_QUERY_VALUE_BYTES:,} bytes" in reply.message
    # The value would have passed through the process whole.
    assert peak_rss_mib() - before < 100


def test_the_bound_keeps_columns_order_and_values(queries):
    assert queries.query(Query("SELECT 1 AS a, 2 AS b;")) == QueryResult(["a", "b"], [[1, 2]], False, None)
    rows = queries.query(Query("WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c WHERE x < 5) "
                               "SELECT x FROM c ORDER BY x DESC -- newest first"))
    assert rows.rows == [[5], [4], [3], [2], [1]]
    half = MAX_QUERY_VALUE_BYTES // 2
    near = queries.query(Query(f"SELECT length(zeroblob({half})), length(hex(zeroblob({half // 2})))"
                               if queries.engine.dialect.name == "sqlite" else
                               f"SELECT length(repeat('x', {half})), length(repeat('xx', {half // 2}))"))
    assert near.rows == [[half, half]]


@pytest.mark.parametrize("sql", ["SELECT fts3_tokenizer('simple')", "SELECT load_extension('x')",
                                 "SELECT sqlite_log(1, 'x')", "SELECT FTS3_TOKENIZER('porter')"])
def test_sqlite_functions_that_reach_past_the_data_are_refused(queries, engine, sql):
    if engine.dialect.name != "sqlite":
        pytest.skip("SQLite's functions")
    reply = queries.query(Query(sql))
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_QUERY and "not authorized" in reply.message, reply


def test_the_functions_a_query_needs_still_answer(queries, engine):
    if engine.dialect.name != "sqlite":
        pytest.skip("SQLite's functions")
    sql = ("SELECT COUNT(*), round(avg(x), 2), max(x), group_concat(x, ','), json_extract('{\"a\": 3}', '$.a'), "
           "strftime('%Y', 0, 'unixepoch'), sqrt(16), row_number() OVER () "
           "FROM (SELECT 1 AS x UNION ALL SELECT 2)")
    assert queries.query(Query(sql)).rows == [[2, 1.5, 2, "1,2", 3, "1970", 4.0, 1]]
