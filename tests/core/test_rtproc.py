"""Shared-memory slot rings of ``realtime="process"`` flows (one writer, one reader)."""

from __future__ import annotations

import pytest

from retriever import ConfigError
from retriever._codec import decode
from retriever._records import tag_key
from retriever._rtproc import _SEQ, SLOTS, SlotRing


def ring_with(n: int) -> SlotRing:
    ring = SlotRing("cam.out", 64)
    for i in range(n):
        ring.write(i, tag_key(i * 10, 1), i * 10, bytes([i]) * (i + 1))
    return ring


def test_newest_takes_the_snapshot_rule_and_reads_back_payloads() -> None:
    ring = ring_with(6)  # slots now hold messages 2..5 (4 slots)
    assert ring.newest(tag_key(35, 0)) == (3, tag_key(30, 1), 30)
    assert ring.newest(tag_key(1000, 0)) == (5, tag_key(50, 1), 50)
    assert ring.newest(tag_key(15, 0)) is None  # 0 and 1 were overwritten
    assert decode(ring.payload(4)) == b"\x04" * 5  # the ring encodes what it is given
    assert ring.payload(1) is None  # its slot holds message 5 now


def test_a_slot_being_written_is_passed_over_not_waited_for() -> None:
    ring = ring_with(SLOTS)
    off = 3 * ring.stride  # message 3's slot: the writer is mid-write (odd seq)
    (seq,) = _SEQ.unpack_from(ring.mm, off)
    _SEQ.pack_into(ring.mm, off, seq + 1)
    assert ring.newest(tag_key(1000, 0)) == (2, tag_key(20, 1), 20)  # returns at once
    assert ring.payload(3) is None
    _SEQ.pack_into(ring.mm, off, seq)  # the write completes
    assert ring.newest(tag_key(1000, 0)) == (3, tag_key(30, 1), 30)
    assert decode(ring.payload(3)) == b"\x03" * 4


def test_a_message_larger_than_the_slot_is_refused_by_name() -> None:
    # 63 bytes encode to 65 (msgpack's bin 8 header: 2 bytes)
    with pytest.raises(ConfigError, match=r"65 B message does not fit the 64 B .* `slot_bytes`"):
        SlotRing("cam.out", 64).write(0, 0, 0, b"x" * 63)
