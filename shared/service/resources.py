"""What a process holds, for its stats: resident memory, read from /proc (Linux), None elsewhere."""

from __future__ import annotations

import os

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def resident_mib() -> float | None:
    """This process's resident set size in MiB (/proc/self/statm's second field), or None."""
    try:
        with open("/proc/self/statm", "rb") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return round(pages * _PAGE / 2**20, 1)
