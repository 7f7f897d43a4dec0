"""Every key of a learner's metrics record reaches the database, or is left out on purpose
(`contract.metrics.NOT_STORED`, each with its reason): checked on the records real procedures make."""

import pytest

from contract import metrics
from contract.protocol import MetricsRecord
from coordinator.models import Metric
from worker.procedures import make_procedure, make_run

TINY = {"num_envs": 4, "batch_size": 200, "minibatch_size": 100, "num_epochs": 1, "hidden_sizes": (8,)}


@pytest.mark.parametrize("kind, settings", [("selfplay", {}), ("pbrl", {"opponents": 2, "side": "aggressor"})])
def test_every_key_of_a_record_is_stored_or_left_out_on_purpose(kind, settings):
    records = make_procedure(make_run(kind, "simple_push", 400, overrides=TINY, **settings)).iterate()
    known = set(metrics.KEYS) | set(metrics.FLOATS) | set(metrics.NOT_STORED)
    for record in records:
        assert set(record) <= known, f"{sorted(set(record) - known)}: neither stored nor left out on purpose"
        assert set(metrics.KEYS) <= set(record)
    produced = set().union(*records)
    assert set(metrics.FLOATS) <= produced, f"{sorted(set(metrics.FLOATS) - produced)} are stored but never made"


def test_the_three_sets_do_not_overlap_and_every_stored_key_has_its_column():
    stored = set(metrics.KEYS) | set(metrics.FLOATS)
    assert len(stored) == len(metrics.KEYS) + len(metrics.FLOATS) and not stored & set(metrics.NOT_STORED)
    assert stored <= set(Metric.__table__.columns.keys())
    assert all(reason for reason in metrics.NOT_STORED.values())


def test_a_record_travels_with_its_stored_keys_and_finite_floats_only():
    sent = metrics.record_of({"policy_id": "shared", "iteration": 2, "timesteps": 400, "episode_count": 0,
                              "pg_loss": float("nan"), "entropy": float("inf"), "v_loss": 0.5, "loss": 1.0})
    assert (sent.pg_loss, sent.entropy, sent.v_loss, sent.episode_return_mean) == (None, None, 0.5, None)
    with pytest.raises(KeyError, match="timesteps"):
        metrics.record_of({"policy_id": "shared", "iteration": 1})


@pytest.mark.parametrize("records, words", [
    ([MetricsRecord("shared", 1, int(9e18), 4)], "needs 1 <= iteration <= timesteps <= 1,000,000,000,000"),
    ([MetricsRecord("shared", -5, 200, 4)], "iteration -5"),
    ([MetricsRecord("shared", 3, 2, 4)], "needs 1 <= iteration <= timesteps"),
    ([MetricsRecord("shared", 1, 200, -1)], "episode_count -1 is out of range"),
    ([MetricsRecord("shared", 2, 400, 4), MetricsRecord("shared", 1, 200, 4)], "after iteration 2 at 400 timesteps"),
    ([MetricsRecord("shared", 1, 200, 4), MetricsRecord("shared", 2, 200, 4)], "after iteration 1 at 200 timesteps"),
])
def test_records_out_of_range_or_out_of_order_are_named(records, words):
    assert any(words in problem for problem in metrics.problems(records)), metrics.problems(records)


def test_records_in_training_order_have_no_problem():
    assert metrics.problems([MetricsRecord("protagonist", 1, 200, 4), MetricsRecord("opponent_0", 1, 200, 0),
                             MetricsRecord("protagonist", 2, 400, 4)]) == []
