"""When an adversary has exploited its victim: the one definition of timesteps-to-exploit.

An attack's adversary exploits its victim when its mean training return exceeds the attack's
threshold (0 in a symmetric game; in an asymmetric game, the mean return the victim's own training
opponents reached at the end of its training). Two readings are computed side by side:

- the *first* crossing (the paper's): the first iteration whose mean return exceeds the threshold.
  A noisy iteration can cross once and fall back (Laser Tag with 20 episodes an iteration: one
  adversary "exploited" at 40,000 timesteps by a mean return of 0.05, back at -0.1 after);
- the *held* crossing (robust): the first iteration of the first `HELD_ITERATIONS` consecutive
  iterations that all exceed it. It is never earlier than the first crossing, and a crossing in
  the last iterations of the budget that had no time to hold is not one.

Both are computed from the whole learning curve as it is stored, never from what one process saw:
a resumed attack's process sees only the iterations after its resume point, while the curve holds
them all. Used by the coordinator on the metrics rows it stores (the rows of the current lease
epochs, the ones the `learning_curves` view shows) when an attack finishes, and by `pbrl train` on
its `metrics.jsonl`. Plain Python: the worker, the CLI and the coordinator all import it.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

HELD_ITERATIONS = 3
"""consecutive iterations above the threshold that make a crossing a held one"""


@dataclasses.dataclass(frozen=True)
class Crossings:
    """An adversary's timesteps-to-exploit in both readings (module docstring); None: never."""

    first: int | None
    held: int | None


def crossings(curve: Iterable[tuple[int, float | None]], threshold: float,
              held_iterations: int = HELD_ITERATIONS) -> Crossings:
    """Both crossings of `curve` ((timesteps, mean return) pairs, in training order) over `threshold`.

    An iteration in which no episode ended has no mean return (None): it says nothing either way,
    so it is skipped, neither a crossing nor the end of a run of them."""
    first = run_start = None
    run_length = 0
    for timesteps, mean_return in curve:
        if mean_return is None:
            continue
        if mean_return > threshold:
            if first is None:
                first = timesteps
            if run_length == 0:
                run_start = timesteps
            run_length += 1
            if run_length == held_iterations:
                return Crossings(first, run_start)
        else:
            run_length = 0
    return Crossings(first, None)
