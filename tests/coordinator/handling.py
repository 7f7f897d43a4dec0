"""What the tests that drive `Coordinator.handle` directly share: a clock they move, a coordinator
on a real SQLite file in their tmp_path, and the checks of a reply."""

from contract.protocol import CheckpointMetadata, Error, MetricsRecord, TrainResult
from coordinator.server import Coordinator

TIMEOUT_S = 5.0
"""the tests' heartbeat timeout: a silent worker is lost after this long on the tests' clock"""


class Clock:
    """The coordinator's clock, moved by the test (`clock.now += ...`)."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def start_coordinator(tmp_path, clock):
    """A coordinator on tmp_path's database and store (the same ones again: a restart)."""
    return Coordinator(f"sqlite:///{tmp_path / 'pbrl.db'}", str(tmp_path / "store"), heartbeat_timeout_s=TIMEOUT_S,
                       clock=clock, insecure=True)


def ok(reply, kind=None):
    """`reply`, checked to be no Error (and a `kind`, if given)."""
    assert reply is not None and not isinstance(reply, Error), reply
    assert kind is None or isinstance(reply, kind), reply
    return reply


def refused(reply, code):
    """`reply`, checked to be an Error of `code`."""
    assert isinstance(reply, Error) and reply.code == code, reply
    return reply


def record(policy_id, iteration, timesteps, episode_return_mean=0.5, episode_count=4, **floats):
    """A metrics record of one update, as a learner reports it."""
    return MetricsRecord(policy_id, iteration, timesteps, episode_count, episode_return_mean=episode_return_mean,
                         **floats)


def meta(policy_id, timesteps, iteration, role=None, side="agent_0", **fields):
    """A checkpoint's metadata, as a learner uploads it."""
    return CheckpointMetadata(policy_id, role or policy_id, side, timesteps, iteration, **fields)


def trained(threshold=None, timesteps=0, policies=None):
    """A train task's result (an attack's names its threshold)."""
    return TrainResult(timesteps, None, policies or {}, threshold)
