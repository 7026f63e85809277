"""The trainer <-> feeder record pipes (services/learner/feed/records.py): packing, and real pipes."""

from __future__ import annotations

import multiprocessing as mp

import pytest

from services.learner.feed.records import (
    MAX_ROWS,
    MAX_SHARD,
    MAX_SLOTS,
    RecordReader,
    RecordWriter,
    pack_ready,
    pack_returned,
    unpack_ready,
    unpack_returned,
)

pytestmark = pytest.mark.unit


@pytest.mark.parametrize(
    "slot,rows,shard",
    [(0, 0, 0), (1, 512, 3), (MAX_SLOTS - 1, MAX_ROWS - 1, MAX_SHARD - 1), (192, 65_536, 255)],
)
def test_a_ready_record_unpacks_to_what_was_packed(slot: int, rows: int, shard: int) -> None:
    assert unpack_ready(pack_ready(slot, rows, shard)) == (slot, rows, shard)
    assert 0 <= pack_ready(slot, rows, shard) < 1 << 64


@pytest.mark.parametrize("slot,done", [(0, True), (0, False), (MAX_SLOTS - 1, True), (77, False)])
def test_a_returned_record_unpacks_to_what_was_packed(slot: int, done: bool) -> None:
    assert unpack_returned(pack_returned(slot, done)) == (slot, done)


@pytest.mark.parametrize(
    "args", [(-1, 1, 0), (MAX_SLOTS, 1, 0), (0, MAX_ROWS, 0), (0, -1, 0), (0, 1, MAX_SHARD), (0, 1, -1)]
)
def test_a_ready_record_out_of_range_is_refused(args: tuple[int, int, int]) -> None:
    with pytest.raises(ValueError, match="ready record out of range"):
        pack_ready(*args)
    with pytest.raises(ValueError, match="returned record out of range"):
        pack_returned(MAX_SLOTS, True)


def test_records_cross_a_real_pipe_whole_in_order_without_blocking_and_eof_is_seen() -> None:
    r, w = mp.Pipe(duplex=False)
    reader, writer = RecordReader(r), RecordWriter(w)
    assert reader.take() == []  # nothing there: no wait
    sent = [pack_ready(i, 256 + i, i % 3) for i in range(40)]
    writer.put(sent[0])
    writer.put(*sent[1:])
    got: list[int] = []
    while len(got) < len(sent):
        more = reader.take()
        assert more is not None
        got.extend(more)
    assert got == sent and [unpack_ready(x)[0] for x in got] == list(range(40))
    assert reader.take() == []
    with pytest.raises(ValueError, match="at most 512"):
        writer.put(*range(513))
    writer.close()
    assert reader.take() is None  # the writer's end is closed
    reader.close()


def test_writing_to_a_pipe_whose_reader_is_gone_raises_oserror() -> None:
    r, w = mp.Pipe(duplex=False)
    reader, writer = RecordReader(r), RecordWriter(w)
    reader.close()
    with pytest.raises(OSError):
        writer.put(pack_returned(1, True))
    writer.close()
