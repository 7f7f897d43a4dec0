"""Failpoints: named places in a task process where a fault test can freeze it, to kill it there.

A fault test must SIGKILL a worker *while* a learner updates, *while* rollouts run or *while* a
checkpoint set is being uploaded; timing a kill from outside cannot aim at one of those moments.
So the code marks them (`reached("update")`), and a test process started with

    PBRL_FAILPOINT=update:3             # the 3rd time a process of this worker reaches "update"
    PBRL_FAILPOINT_FILE=/tmp/x/hit      # ... it writes its pid here and sleeps until killed

can wait for the file and kill the worker from outside, as an operator or the OOM killer would.
The freeze is all a failpoint does: the kill itself is the test's, with a real signal, so the
coordinator sees exactly what a dead machine looks like. With PBRL_FAILPOINT unset (always, outside
the fault tests) `reached` is a dictionary lookup.

The points: "rollout" (a rollout is about to run), "update" (a PPO update is about to run),
"upload" (one policy's checkpoint was stored by the coordinator, the rest of the set not yet).
Counts are per process; a task process re-placed on another worker starts from zero there.
"""

from __future__ import annotations

import os
import time
from collections import Counter

ENV_POINT = "PBRL_FAILPOINT"
ENV_FILE = "PBRL_FAILPOINT_FILE"
POINTS = ("rollout", "update", "upload")


def _parse(value: str | None) -> tuple[str, int] | None:
    if not value:
        return None
    name, _, count = value.partition(":")
    if name not in POINTS or not count.isdigit() or int(count) < 1:
        raise ValueError(f"{ENV_POINT}={value!r}: expected NAME:COUNT with NAME one of {POINTS} and COUNT >= 1")
    return name, int(count)


_armed = _parse(os.environ.get(ENV_POINT))
_hits: Counter[str] = Counter()


def reached(name: str) -> None:
    """Mark failpoint `name`; freezes this process forever if it is the armed point's Nth hit."""
    if _armed is None or _armed[0] != name:
        return
    _hits[name] += 1
    if _hits[name] != _armed[1]:
        return
    path = os.environ.get(ENV_FILE)
    if path:
        with open(path, "w") as f:
            f.write(str(os.getpid()))
    while True:  # until the test's SIGKILL
        time.sleep(3600)
