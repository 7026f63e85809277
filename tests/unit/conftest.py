"""Settings of the unit group: hypothesis's `too_slow` health check and per-example deadline measure
wall-clock time, and `make test` runs this group at the lowest CPU priority beside the integration and
system group (scripts/run_tests.py), where an example may wait seconds for a core. What the property
tests check does not depend on how fast the examples come."""

from __future__ import annotations

from hypothesis import HealthCheck, settings

settings.register_profile("der-unit", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("der-unit")
