"""The replay shard's compiled helpers. `jit` is der's one numba decorator (shared/compiled.py), with its
on-disk cache: a shard compiles once per install (`warm_up` in buffer.py fills the cache) and never at
its first insert."""

from __future__ import annotations

import numpy as np
from numba import literal_unroll

from shared.compiled import jit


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
