"""`der plot --one-factor` (der/results/factors.py): a synthetic one-factor-at-a-time study, its
defaults, table and figure against a naive loop over the per-seed lists it was written from."""

from __future__ import annotations

import json
import math
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from der.results.factors import factor_defaults, factor_table
from der.results.load import ResultsError, bootstrap_ratio, load_results
from tests.support.result_runs import naive_rank, plot, write_run

pytestmark = pytest.mark.unit

SHARDS, INTERVAL = "replay.num_shards", "der.refresh_interval"
ARGS = ["--rows", SHARDS, "--lines", INTERVAL, "--smooth", "1", "--one-factor"]
# (num_shards, refresh_interval) -> per seed: (env_steps, success_rate) per iteration. The default setting
# (2, 1000) is in both "blocks": refresh intervals at 2 shards, shard counts at 1000.
STUDY = {
    (2, 250): [
        ([100, 200, 300, 400], [0.1, 0.5, 0.7, 0.9]),
        ([100, 200, 300], [0.2, 0.6, 0.85]),
        ([150, 300, 450], [0.0, 0.3, 0.4]),
    ],
    (2, 1000): [
        ([100, 200, 300, 400, 500], [0.0, 0.2, 0.5, 0.6, 0.8]),
        ([120, 240, 360, 480], [0.1, 0.3, 0.55, 0.9]),
        ([110, 220, 330, 440], [0.0, 0.6, 0.7, 0.85]),
    ],
    (2, 4000): [
        ([100, 200, 300, 400, 500, 600], [0.0, 0.1, 0.2, 0.5, 0.6, 0.7]),
        ([100, 200, 300, 400], [0.0, 0.2, 0.6, 0.8]),
        ([100, 200, 300, 400, 500], [0.1, 0.1, 0.3, 0.5, 0.9]),
    ],
    (1, 1000): [
        ([100, 200, 300, 400, 500, 600, 700], [0.0, 0.0, 0.1, 0.3, 0.5, 0.6, 0.7]),
        ([100, 200, 300, 400, 500], [0.0, 0.2, 0.4, 0.5, 0.8]),
        ([100, 200, 300], [0.0, 0.1, 0.2]),
    ],
    (4, 1000): [
        ([100, 200, 300], [0.3, 0.6, 0.9]),
        ([100, 200, 300, 400], [0.2, 0.5, 0.8, 0.95]),
    ],
}


def write_study(root: Path, study: dict = STUDY) -> Path:
    for (shards, interval), seeds in study.items():
        for seed, (steps, success) in enumerate(seeds):
            write_run(root / f"shards{shards}-every{interval}-s{seed}", "none", True, seed, steps, success,
                      settings={SHARDS: shards, INTERVAL: interval})  # fmt: skip
    return root


def naive(seeds: list[tuple[list[int], list[float]]], threshold: float) -> list[int]:
    """Env steps of each seed's first iteration at >= threshold (each iteration's own rate), if any."""
    out = []
    for steps, success in seeds:
        hit = [s for s, p in zip(steps, success, strict=True) if p is not None and p >= threshold]
        if hit:
            out.append(hit[0])
    return out


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = write_study(tmp_path_factory.mktemp("study"))
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--points", "5", *ARGS]) == 0
    return root, out, json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


def test_the_defaults_are_the_values_most_runs_have(study):
    root = study[0]
    assert factor_defaults(load_results(root, SHARDS, INTERVAL)) == {SHARDS: 2, INTERVAL: 1000}


def test_each_key_at_the_others_default_by_hand(study):
    _, _, doc, _ = study
    by_key = {f["key"]: f for f in doc["factors"]}
    assert by_key[SHARDS]["at"] == {INTERVAL: 1000} and by_key[INTERVAL]["at"] == {SHARDS: 2}
    assert [e["value"] for e in by_key[SHARDS]["values"]] == [1, 2, 4]
    assert [e["value"] for e in by_key[INTERVAL]["values"]] == [250, 1000, 4000]
    for key, arms in (
        (SHARDS, [(1, 1000), (2, 1000), (4, 1000)]),
        (INTERVAL, [(2, 250), (2, 1000), (2, 4000)]),
    ):
        for entry, arm in zip(by_key[key]["values"], arms, strict=True):
            seeds = STUDY[arm]
            assert entry["default"] == (arm == (2, 1000)) and entry["summary"]["seeds"] == len(seeds)
            assert entry["final_values"] == pytest.approx([s[1][-1] for s in seeds])
            for thr in (0.5, 0.8):
                reached = naive(seeds, thr)
                assert entry["summary"][f"steps_to_{thr:g}"]["values"] == reached
                ratio = entry[f"ratio_{thr:g}"]
                if arm == (2, 1000):
                    assert ratio is None
                    continue
                base = naive(STUDY[(2, 1000)], thr)
                slow = [math.inf]  # a seed that never reached it: slower than any that did
                censored = (reached + slow * (len(seeds) - len(reached)), base + slow * (3 - len(base)))
                assert (ratio["first"], ratio["p"]) == pytest.approx(naive_rank(*censored))
                if len(reached) < 2 or len(base) < 2:
                    assert (ratio["ratio"], ratio["low"], ratio["high"]) == (None, None, None)
                else:
                    assert ratio["ratio"] == pytest.approx(np.mean(reached) / np.mean(base))
                    assert (ratio["ratio"], ratio["low"], ratio["high"]) == pytest.approx(
                        bootstrap_ratio(np.array(reached, float), np.array(base, float)))  # fmt: skip


def test_the_markdown_table_and_the_figure(study):
    root, out, doc, md = study
    assert f"| {SHARDS} ({INTERVAL}=1000) | final success |" in md
    assert f"| {INTERVAL} ({SHARDS}=2) | final success |" in md
    four = next(ln for ln in md.splitlines() if ln.startswith("| 4 |"))
    cells = four.strip("| ").split(" | ")
    assert cells[1] == "0.93 ± 0.32 (n=2)"  # t(1) = 12.706: 12.706 * 0.025 = 0.32
    base_50 = (300 + 360 + 220) / 3  # the default's seeds, to 50%
    assert cells[2] == "200 ± 0 (2/2 reached)" and cells[4].startswith(f"{200 / base_50:.2f} [")
    assert next(ln for ln in md.splitlines() if ln.startswith("| 1000 (default) |")).endswith("reference |")
    assert "Every setting:" in md and "--one-factor" in doc["command"]
    assert (out / "results_factors.png").stat().st_size > 10_000
    svg = (out / "results_factors.svg").read_text()
    # k/n above each value in the env-steps panels: 1 shard's seeds reached 50% 2 of 3 times, 80% once.
    assert len(re.findall(r"<!-- 2/3 -->", svg)) >= 1 and "<!-- 1 (default) -->" not in svg
    assert plot(shlex.split(doc["command"])[2:]) == 0  # the recorded command makes the same outputs
    assert json.loads((out / "results.json").read_text()) == doc


def test_a_tie_for_the_default_or_no_default_setting_is_refused(tmp_path, capsys):
    tie = write_study(tmp_path / "tie", {(2, 250): STUDY[(2, 250)], (2, 1000): STUDY[(2, 1000)]})
    assert plot([str(tie), *ARGS]) == 2
    assert f"cannot tell the default of {INTERVAL}: 250, 1000 have 3 runs each" in capsys.readouterr().err
    # 2 shards and 1000 are the values most runs have, but no run has both.
    gap = {(2, 250): STUDY[(2, 250)], (2, 4000): STUDY[(2, 4000)], (4, 1000): STUDY[(4, 1000)] * 2}
    gap = write_study(tmp_path / "gap", gap)
    with pytest.raises(ResultsError, match=f"no runs at the default setting {SHARDS}=2, {INTERVAL}=1000"):
        factor_table(load_results(gap, SHARDS, INTERVAL), 1)


def test_an_env_steps_panel_ends_above_its_highest_seed_and_names_the_intervals_it_cuts(study):
    _, out, doc, _ = study
    t95 = {1: 12.706, 2: 4.303}  # Student t, two-sided 95%, by degrees of freedom
    expected = []
    for factor in doc["factors"]:
        for measure in ("steps_to_0.5", "steps_to_0.8"):
            seeds = [[float(v) for v in e["summary"][measure]["values"]] for e in factor["values"]]
            top = 1.25 * max(v for vs in seeds for v in vs)
            for vs in seeds:
                if len(vs) >= 2:
                    upper = np.mean(vs) + t95[len(vs) - 1] * np.std(vs, ddof=1) / math.sqrt(len(vs))
                    if upper > top:
                        expected.append(f"{upper:,.0f}")
    assert expected, "the synthetic study should have an interval past its panel's top"
    svg = (out / "results_factors.svg").read_text()
    assert sorted(re.findall(r"<!-- ↑ ([\d,]+) -->", svg)) == sorted(expected)
