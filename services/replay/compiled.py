"""The replay shard's compiled loops share one decorator: numba's njit with its on-disk cache, so a
service compiles once per install (`warm_up` in buffer.py fills the cache) and never at its first insert.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import literal_unroll


def jit(fn):
    """njit with an on-disk cache when one can be written; without one (read-only install, no writable
    cache directory: numba then refuses cache=True at decoration time) it compiles on first use."""
    # The GIL stays held (no nogil): a call then runs whole before another Python thread touches the tree.
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(cache=False)(fn)


@jit
def all_finite(arrays):  # pragma: no cover - compiled
    """True when every element of every array in the tuple is finite."""
    ok = True
    for a in literal_unroll(arrays):
        for v in a.ravel():
            if not np.isfinite(v):
                ok = False
                break
    return ok
