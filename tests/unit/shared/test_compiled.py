"""shared/compiled.py: der's one numba decorator."""

from __future__ import annotations

import numba
import pytest

from shared import compiled

pytestmark = pytest.mark.unit


def test_jit_without_a_writable_cache_dir_still_compiles(monkeypatch: pytest.MonkeyPatch) -> None:
    """A read-only install with no writable cache dir: numba refuses cache=True, jit compiles uncached."""
    from numba.core import config

    monkeypatch.setattr(config, "CACHE_LOCATOR_CLASSES", "UserProvidedCacheLocator")
    monkeypatch.setattr(config, "CACHE_DIR", "/dev/null/numba-cache")  # under a file: not even root can

    def triple(x):
        return 3 * x

    with pytest.raises(RuntimeError, match="cannot cache"):
        numba.njit(cache=True)(triple)
    assert compiled.jit(triple)(7) == 21
