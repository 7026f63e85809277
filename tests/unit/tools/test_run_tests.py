"""scripts/run_tests.py (`make test`): both groups' statuses count, pytest's exit 5 (no tests collected)
fails, and the unit group's processes run at the lowest CPU priority."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

from tests.support.paths import REPO

pytestmark = pytest.mark.unit

_PATH = REPO / "scripts" / "run_tests.py"
_spec = importlib.util.spec_from_file_location("run_tests", _PATH)
rt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rt)


def test_the_overall_status_is_the_first_failure_and_no_tests_is_a_failure(capsys):
    assert rt.overall_status({"unit": 0, "integration and system": 0}) == 0
    assert rt.overall_status({"unit": 0, "integration, system and multihost": 5}) == 5
    assert "no tests collected" in capsys.readouterr().err
    assert rt.overall_status({"unit": 1, "integration, system and multihost": 5}) == 1


def test_both_groups_get_the_extra_arguments_and_only_the_unit_group_runs_on_every_core():
    unit, runs = rt.groups("3", ["-x"])
    assert unit[:3] == runs[:3] == [sys.executable, "-m", "pytest"]
    marker = lambda cmd: cmd[cmd.index("-m", 3) + 1]  # noqa: E731 (after `python -m pytest`)
    assert marker(unit) == "unit" and unit[unit.index("-n") + 1] == "3" and unit[-1] == "-x"
    assert marker(runs) == "integration or system or multihost" and "-n" not in runs and runs[-1] == "-x"


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_a_child_started_at_the_lowest_priority_runs_under_sched_idle():
    code = "import os; print(os.sched_getscheduler(0) == os.SCHED_IDLE)"
    out = subprocess.run([sys.executable, "-c", code], preexec_fn=rt.lowest_priority, capture_output=True,
                         text=True, timeout=120, check=True)  # fmt: skip
    assert out.stdout.strip() == "True"


def test_a_run_that_collects_no_test_exits_non_zero(tmp_path):
    # Both groups on one small file with every test deselected (no xdist workers): pytest exits 5 in each.
    out = subprocess.run(
        [sys.executable, str(_PATH), "--workers", "0", "--unit-log", str(tmp_path / "unit.log"), "--",
         "tests/unit/shared/test_wire.py",
         "-k", "no_such_test", "-p", "no:cacheprovider"],
        cwd=REPO, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert out.returncode == 5, out.stdout[-2000:] + out.stderr[-2000:]
    assert "the unit group failed (pytest exit 5: no tests collected)" in out.stderr
    assert "the integration, system and multihost group failed" in out.stderr
    assert "deselected" in (tmp_path / "unit.log").read_text()  # the unit group's report, kept apart
