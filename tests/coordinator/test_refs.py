"""Policy references: `contract.refs`, the one parser and formatter of JOB:SLOT."""

import pytest

from contract.refs import PolicyRef, is_sha256, parse_ref, policy_id, slot_of

SHA = "ab" * 32


def test_a_reference_round_trips():
    ref = PolicyRef.parse("12:opponent_3")
    assert ref == PolicyRef(12, "opponent_3") and ref.format() == "12:opponent_3" == str(ref)
    assert policy_id(12, "protagonist") == "12:protagonist" and slot_of("12:protagonist") == "protagonist"


@pytest.mark.parametrize("text", ["12", ":protagonist", "12:", "x:protagonist", "12:opp-1", "12:a'b", "-1:adversary",
                                  "12:protagonist ", " 12:protagonist", "1 2:adversary"])
def test_anything_else_is_refused(text):
    with pytest.raises(ValueError, match="JOB:SLOT"):
        PolicyRef.parse(text)
    with pytest.raises(ValueError, match="64-hex checkpoint hash"):
        parse_ref(text)


def test_a_hash_is_the_other_form():
    assert parse_ref(SHA) == SHA and is_sha256(SHA)
    assert not is_sha256(SHA.upper()) and not is_sha256(SHA[:-1]) and not is_sha256(None)
    assert parse_ref("7:adversary") == PolicyRef(7, "adversary")


def test_a_reference_is_checked_when_built():
    with pytest.raises(ValueError, match="job id"):
        PolicyRef("12", "protagonist")
    with pytest.raises(ValueError, match="slot"):
        PolicyRef(12, "a:b")
