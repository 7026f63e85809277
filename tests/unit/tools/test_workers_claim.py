"""scripts/workers_claim.py, the test of docs/results/many-workers/PROTOCOL.md: its figures against naive
references (U counted pair by pair, medians by hand), censored runs slower than any that got there, and
the claim's verdict on arms made to hold it and to fail it; the table and figure from run directories."""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import sys

import pytest
import yaml

from tests.support.paths import REPO

pytestmark = pytest.mark.unit

_spec = importlib.util.spec_from_file_location("workers_claim", REPO / "scripts" / "workers_claim.py")
wc = importlib.util.module_from_spec(_spec)
sys.modules["workers_claim"] = wc  # its dataclass looks its module up
_spec.loader.exec_module(wc)


def _runs(workers: int, steps: list[float | None], budget: float = 60_000) -> list:
    return [wc.Run(f"w{workers}s{i}", workers, i, budget if s is None else s, s is not None, "x")
            for i, s in enumerate(steps)]  # fmt: skip


def _naive_u(a: list[float], b: list[float]) -> float:
    """Mann-Whitney U of a: pairs where a's value is larger, ties counting half."""
    return sum(1.0 if x > y else 0.5 if x == y else 0.0 for x, y in itertools.product(a, b))


def test_u_and_medians_match_a_pair_by_pair_count_with_censored_runs_slowest() -> None:
    few = _runs(2, [20_000, 15_000, 30_000, 25_000])
    many = _runs(30, [27_000, None, 33_000, 18_000, 41_000])
    out = wc.claim(few, many)
    a = [27_000, math.inf, 33_000, 18_000, 41_000]
    b = [2 * s for s in (20_000, 15_000, 30_000, 25_000)]
    assert out["mann_whitney_u"] == pytest.approx(_naive_u(a, b))
    assert out["median_steps"] == {"few": 22_500.0, "many": 33_000.0}
    assert out["median_ratio"] == pytest.approx(33_000 / 22_500)
    assert out["reached"] == {"few": 4, "many": 4}
    assert out["runs_within_factor_of_few_median"] == 4  # 41,000 <= 45,000; the censored one is not


def test_the_claim_holds_for_a_similar_arm_and_fails_for_one_three_times_slower() -> None:
    few = _runs(2, [18_000, 21_000, 24_000, 19_000, 26_000, 22_000, 20_000, 23_000])
    like = _runs(30, [s * 1.2 for s in (18_000, 21_000, 24_000, 19_000, 26_000, 22_000, 20_000, 23_000)])
    slow = _runs(30, [s * 3.0 for s in (18_000, 21_000, 24_000, 19_000, 26_000, 22_000, 20_000, 23_000)])
    held = wc.claim(few, like)
    assert held["holds"] and held["p_within_factor"] < 0.001
    lo, hi = held["median_ratio_ci95"]
    assert lo <= held["median_ratio"] <= hi < 2.0
    failed = wc.claim(few, slow)
    assert not failed["holds"] and failed["median_ratio_ci95"][0] > 2.0
    assert failed["logrank_p"] < 0.001  # three times slower: the curves differ, whatever the factor


def test_run_directories_give_the_table_and_censor_a_run_stopped_by_its_budget(tmp_path, capsys) -> None:
    made = [
        (2, 0, 17_000, "success_rate 0.81 >= 0.8"), (2, 1, 23_000, "success_rate 0.85 >= 0.8"),
        (30, 0, 30_000, "success_rate 0.8 >= 0.8"), (30, 1, 60_012, "env_steps 60012 >= 60000"),
    ]  # fmt: skip
    for workers, seed, steps, reason in made:
        d = tmp_path / f"w{workers}-s{seed}"
        d.mkdir()
        (d / "config.yaml").write_text(yaml.safe_dump({"actor": {"workers": workers}, "seed": seed,
                                                       "stop": {"env_steps": 60_000}}))  # fmt: skip
        (d / "summary.json").write_text(json.dumps({"reason": reason, "env_steps": steps}))
    (tmp_path / "w30-s0" / "eval.json").write_text(json.dumps({"success_rate": 0.95}))
    runs = {r.name: r for r in (wc.read_run(d) for d in tmp_path.iterdir())}
    assert runs["w30-s1"].steps == 60_000 and not runs["w30-s1"].reached
    assert runs["w30-s0"].greedy == 0.95 and runs["w2-s0"].greedy is None
    out_json, out_png = tmp_path / "claim.json", tmp_path / "km.png"
    argv = sys.argv
    sys.argv = ["workers_claim.py", str(tmp_path), "--json", str(out_json), "--plot", str(out_png)]
    try:
        assert wc.main() == 0
    finally:
        sys.argv = argv
    text = capsys.readouterr().out
    assert "> 60,000 (censored)" in text and "| 30 | 0 | 30,000 |" in text
    assert json.loads(out_json.read_text())["reached"] == {"few": 2, "many": 1}
    assert out_png.stat().st_size > 10_000
