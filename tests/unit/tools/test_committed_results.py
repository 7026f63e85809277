"""The results committed under docs/results/ hold together: each grid's results.json (what results.md and
the figures were drawn from) equals what `der plot`, with the options its command records, computes from
the committed run files now, so a table in the docs cannot drift from its data."""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

import pytest

from der.results.cli import add_plot_command
from der.results.factors import factor_table
from der.results.load import curves, load_results
from der.results.runs import runs_table
from der.results.table import results_document, summary_table
from tests.support.paths import REPO

pytestmark = pytest.mark.unit

GRIDS = sorted(p.parent for p in (REPO / "docs" / "results").glob("*/results.json"))


def test_there_are_committed_results_to_check() -> None:
    assert GRIDS, "no docs/results/*/results.json"


@pytest.mark.parametrize("grid", GRIDS, ids=[g.name for g in GRIDS])
def test_a_committed_table_equals_der_plot_of_the_committed_runs(grid: Path, monkeypatch) -> None:
    doc = json.loads((grid / "results.json").read_text())
    argv = shlex.split(doc["command"])
    assert argv[:2] == ["der", "plot"], doc["command"]
    parser = argparse.ArgumentParser(prog="der")
    add_plot_command(parser.add_subparsers())
    args = parser.parse_args(argv[1:])
    monkeypatch.chdir(REPO)  # the command's results directory is relative to the repository
    assert Path(args.results_dir).resolve() == grid
    results = load_results(grid, args.rows, args.lines)
    x_axes = ["env_steps", "iteration"] if args.x == "both" else [args.x]
    curves_by_x = {x: curves(results, x, args.points) for x in x_axes}
    table = summary_table(results, args.smooth)
    factors = factor_table(results, args.smooth) if args.one_factor else None
    now = results_document(results, curves_by_x, table, doc["command"], args.smooth,
                           runs_table(results, args.smooth), factors)  # fmt: skip
    # run_dir paths name the machine that drew it; the rest must be equal.
    for d in (now, doc):
        for arm in d["arms"].values():
            for run in arm["runs"]:
                run.pop("run_dir")
    now = json.loads(json.dumps(now))
    assert now["table"] == doc["table"]
    assert now["runs"] == doc["runs"]
    assert now == doc
    md = (grid / "results.md").read_text()
    assert f"Made with `{doc['command']}`" in md
    for x in x_axes:
        assert (grid / f"results_{x}.png").is_file() and (grid / f"results_{x}.svg").is_file()
