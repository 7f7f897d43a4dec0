"""Process helpers shared by the worker's main process, its task processes and their rollout
processes: one log format, and one bounded way to stop processes.

Standard library only: every worker module may import it without pulling in anything else.
"""

from __future__ import annotations

import time

LOG_FORMAT = "%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s"
"""One format for the main process and the task processes, which each log to stderr."""


def join_or_kill(processes, grace_s: float) -> None:
    """Wait for `processes` (multiprocessing) to exit, all within one `grace_s`; kill and reap
    whichever still runs then, so that no stop can hang on a stuck process."""
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()
