"""resident_mib against the kernel's own account of this process (/proc/self/status, VmRSS)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.service.resources import resident_mib

pytestmark = pytest.mark.unit


def _vmrss_mib() -> float:
    line = next(ln for ln in Path("/proc/self/status").read_text().splitlines() if ln.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def test_resident_memory_matches_vmrss_and_grows_with_what_is_touched() -> None:
    before = resident_mib()
    assert before is not None and abs(before - _vmrss_mib()) < 8
    block = np.ones(64 * 2**20 // 8)  # 64 MiB, written
    after = resident_mib()
    assert after is not None and after - before > 50
    del block
