"""The learner's registry of global worker indices: blocks per actor id, kept in a file, never reused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.learner.worker_slots import SlotsError, WorkerSlots

pytestmark = pytest.mark.unit


def test_each_actor_gets_its_own_block_in_order_and_the_same_one_again(tmp_path: Path) -> None:
    slots = WorkerSlots(tmp_path / "s.json")
    assert slots.assign("a", 2) == (0, 2)
    assert slots.assign("b", 3) == (2, 3)
    assert slots.assign("a", 2) == (0, 2)  # a restarted actor keeps its indices
    assert slots.assign("a", 1) == (0, 1)  # fewer workers: the start of its block
    assert slots.stats() == {"actors": 2, "handed_out": 5, "regrown": 0}


def test_an_actor_with_more_workers_gets_a_new_block_and_indices_are_never_reused(tmp_path: Path) -> None:
    slots = WorkerSlots(tmp_path / "s.json")
    slots.assign("a", 2)
    slots.assign("b", 2)
    assert slots.assign("a", 4) == (4, 4)
    assert slots.assign("c", 1) == (8, 1)  # 0 and 1, a's old block, stay unused
    again = WorkerSlots(tmp_path / "s.json")
    assert again.assign("c", 1) == (8, 1) and again.assign("d", 1) == (9, 1)
    assert slots.stats()["regrown"] == 1


def test_blocks_survive_a_restart_of_the_learner(tmp_path: Path) -> None:
    path = tmp_path / "s.json"
    first = WorkerSlots(path)
    first.assign("a", 2)
    first.assign("b", 2)
    again = WorkerSlots(path)
    assert again.blocks == {"a": (0, 2), "b": (2, 2)}
    assert again.assign("b", 2) == (2, 2) and again.assign("c", 2) == (4, 2)


def test_the_run_has_a_bound_and_bad_requests_name_the_field(tmp_path: Path) -> None:
    slots = WorkerSlots(tmp_path / "s.json", max_slots=5)
    slots.assign("a", 4)
    with pytest.raises(SlotsError, match="slots_request.workers: 2 more workers would pass the run's 5"):
        slots.assign("b", 2)
    with pytest.raises(SlotsError, match="slots_request.actor_id"):
        slots.assign("a/b", 1)
    with pytest.raises(SlotsError, match="slots_request.workers: 0 not in"):
        slots.assign("c", 0)
    assert slots.assign("c", 1) == (4, 1)  # what was refused took nothing


@pytest.mark.parametrize("body,says", [
    ("{not json", "not a readable slots file"),
    (json.dumps({"blocks": []}), "'blocks' must be an object"),
    (json.dumps({"blocks": {"a": [0, 0]}}), "blocks['a']"),
    (json.dumps({"blocks": {"a": [0, 2.5]}}), "blocks['a']"),
    (json.dumps({"blocks": {"a/b": [0, 1]}}), "blocks['a/b']"),
    (json.dumps({"blocks": {"a": [0, 3], "b": [2, 1]}}), "overlap at index 2"),
    (json.dumps({"blocks": {"a": [5000, 1]}}), "within 4096 slots"),
])  # fmt: skip
def test_a_corrupt_file_is_refused_with_what_is_wrong(tmp_path: Path, body: str, says: str) -> None:
    path = tmp_path / "s.json"
    path.write_text(body)
    with pytest.raises(SlotsError, match=says.replace("[", r"\[").replace("]", r"\]")):
        WorkerSlots(path)
