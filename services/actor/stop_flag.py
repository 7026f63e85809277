"""The stop signal an actor gives each worker process: one byte of shared memory, set without waiting.

multiprocessing's Event would do, but its set() waits for every process blocked in wait() to wake up and
say so: a worker that cannot (stopped by SIGSTOP, or hung in native code) held the actor's set() for
good, so the actor never got to terminate, or kill, any worker, and hung itself (tests/system/
test_actor_workers.py). This flag's set() is one store, and wait() sleeps and looks.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from typing import Any

POLL_S = 0.05  # the longest a wait() sleeps between looks


class StopFlag:
    def __init__(self, ctx: Any = None):
        self._value = (ctx or mp.get_context("spawn")).RawValue("b", 0)

    def set(self) -> None:
        self._value.value = 1

    def is_set(self) -> bool:
        return bool(self._value.value)

    def wait(self, timeout: float) -> bool:
        """Sleep up to `timeout` s, looking every POLL_S; True once set."""
        deadline = time.monotonic() + max(0.0, timeout)
        while not self._value.value:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(left, POLL_S))
        return True
