"""der's compiled loops share one decorator: numba's njit with its on-disk cache, so a process compiles a
loop once per install and later processes load it (the replay shard's sum tree and ingest, the
peg-in-hole arm's inverse kinematics)."""

from __future__ import annotations

import numba


def jit(fn):
    """njit with an on-disk cache when one can be written; without one (read-only install, no writable
    cache directory: numba then refuses cache=True at decoration time) it compiles on first use."""
    # The GIL stays held (no nogil): a call runs whole before another Python thread touches its arrays
    # (the replay shard relies on it for its sum tree).
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(cache=False)(fn)
