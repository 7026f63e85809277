"""Time in a grid of runs (`der experiment`): how long the runs left should take at the median time of the
done ones, and `--until`: whether a run started now should end in time. Pure (no processes)."""

from __future__ import annotations

import datetime
import math
import re
import statistics
from typing import Any


def duration_text(seconds: float) -> str:
    """Seconds as `N min` (at least 1) or `H h MM min`."""
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


def _done_times(status: dict[str, dict[str, Any]]) -> list[float]:
    return [float(s["time_s"]) for s in status.values() if s.get("status") == "done"
            and type(s.get("time_s")) in (int, float) and math.isfinite(s["time_s"])]  # fmt: skip


def median_run_s(status: dict[str, dict[str, Any]]) -> float | None:
    """The median time_s of the done runs (from their summaries); None before any has one."""
    times = _done_times(status)
    return statistics.median(times) if times else None


def eta_text(status: dict[str, dict[str, Any]], total: int, parallel: int) -> str:
    """How long the runs not done yet should take, at the median time of the done ones (their summaries'
    time_s), `parallel` at a time; "" before any run is done or once all are."""
    times = _done_times(status)
    left = total - sum(1 for s in status.values() if s.get("status") == "done")
    if not times or left <= 0:
        return ""
    median = statistics.median(times)
    return (f"; about {duration_text(left * median / max(parallel, 1))} left: {left} run(s) at the median "
            f"{duration_text(median)} of the {len(times)} done")  # fmt: skip


def parse_until(text: str, now: datetime.datetime) -> datetime.datetime:
    """--until: HH:MM (the next such time after `now`) or an ISO date and time (2026-12-20T09:30), as
    local time without a zone like `now` (datetime.now()); ValueError naming the forms otherwise."""
    try:
        if re.fullmatch(r"\d{1,2}:\d{2}", text):
            hour, minute = (int(x) for x in text.split(":"))
            at = now.replace(hour=hour, minute=minute, second=0, microsecond=0)
            return at if at > now else at + datetime.timedelta(days=1)
        at = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(
            f"--until: expected HH:MM or an ISO date and time (2026-12-20T09:30), got {text!r}"
        ) from None
    return at.astimezone().replace(tzinfo=None) if at.tzinfo is not None else at  # local, as `now`


def may_start(until: datetime.datetime | None, now: datetime.datetime, median_s: float | None) -> bool:
    """A run may start now if it should end by `until` at the median time of the done runs (before any is
    done: if `until` has not passed)."""
    return until is None or now + datetime.timedelta(seconds=median_s or 0.0) <= until
