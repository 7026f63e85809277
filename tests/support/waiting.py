"""Free ports and bounded waits: the only way a test waits for something to happen."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred: Callable[[], Any], timeout: float = 10.0, what: str = "", interval: float = 0.05) -> Any:
    """Poll `pred` every `interval` s until it returns something truthy (returned); fail the test with
    `what` once `timeout` s have passed."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what or pred}")
        time.sleep(interval)
