"""`worker.lease.Lease`: how a task process's requests meet the coordinator's answers, with a fake client."""

import pytest

from contract.protocol import Ack, CheckpointUpload, Error, ErrorCode
from worker.lease import Backoff, Lease, StaleLease, TaskError


class FakeClient:
    """Answers each request with the next of `replies`, and keeps what it was sent."""

    def __init__(self, *replies):
        self.replies = list(replies)
        self.sent = []

    def request(self, message, timeout_s):
        self.sent.append(message)
        return self.replies.pop(0)


def upload(lease):
    return lease.upload_checkpoint(b"weights", {"policy_id": "shared", "timesteps": 200, "iteration": 1})


def test_an_upload_answered_busy_is_sent_again_until_it_is_taken():
    busy = Error(ErrorCode.BUSY, "the coordinator is busy (...): try again in a moment")
    client = FakeClient(busy, busy, Ack("leased"))
    lease = Lease(client, 7, 3, backoff=Backoff(0.01, 0.02))
    upload(lease)
    assert len(client.sent) == 3 and all(isinstance(m, CheckpointUpload) for m in client.sent)
    assert len({m.sha256 for m in client.sent}) == 1


@pytest.mark.parametrize("reply, raised", [(Error(ErrorCode.STALE_LEASE, "gone"), StaleLease),
                                           (Error(ErrorCode.STORE_FULL, "full"), TaskError)])
def test_other_refusals_are_raised_at_once(reply, raised):
    client = FakeClient(reply)
    with pytest.raises(raised):
        upload(Lease(client, 7, 3, backoff=Backoff(0.01, 0.02)))
    assert len(client.sent) == 1
