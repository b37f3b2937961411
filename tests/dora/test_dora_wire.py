"""The data messages between dora nodes (``retriever._dora_node.pack_bundle`` and
``unpack_bundle``): every kind of value comes back equal, numeric arrays as read-only
views of the received buffer, with the promise and the events the message carries.
No dora process: the payload is the Arrow array dora would carry."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from retriever._dora_node import INLINE_MAX, NO_EXTRA, pack_bundle, unpack_bundle
from retriever._edges import Stream

VALUES = [
    np.zeros(1),
    np.arange(12, dtype=np.int32).reshape(3, 4),
    np.array(2.5, dtype=np.float32),  # 0-d
    np.zeros((0, 3)),
    np.arange(10.0)[::2],  # not contiguous
    np.arange(4, dtype=">i4"),  # not native order: travels as codec bytes
    np.array([True, False]),
    np.arange(INLINE_MAX + 1, dtype=np.uint8),  # just past inline
    np.arange(100_000, dtype=np.float64).reshape(1000, 100),
    np.arange(2000.0)[::2],  # large, not contiguous: sent as a contiguous copy
    np.arange(6.0).reshape(2, 3).T,  # Fortran-ordered: contiguous, but not C order
    np.arange(2000.0).reshape(40, 50).T,  # large, Fortran-ordered
    np.arange(1000, dtype=">f8"),  # large codec bytes
    1234567890123456,  # a Python int, float or bool travels as itself
    -1.5,
    True,
    (1 << 64) - 1,  # the 64-bit edges
    -(1 << 63),
    "grasp",
    {"pose": [0.1, 0.2], "ok": True},
    list(range(200)),  # codec bytes past inline
]


def _bundle(values: list[object]) -> list[tuple[Stream, str, int]]:
    out = []
    for j, v in enumerate(values):
        st = Stream(f"f.o{j}")
        st.append((1000 + j) << 20, 1000 + j, v)
        out.append((st, f"m{j}", 0))
    return out


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return (
            isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and np.array_equal(a, b)
        )
    return type(a) is type(b) and bool(a == b)


@pytest.mark.parametrize("values", [[v] for v in VALUES] + [VALUES], ids=lambda v: f"{len(v)}")
def test_every_value_comes_back_equal(values: list[object]) -> None:
    extra = (77 << 20, [3, 0, 1, 1], [2, 55 << 20, "sent"])
    payload, head = pack_bundle(pa, _bundle(values), extra)
    assert isinstance(head, str)  # dora carries it as one metadata string
    msgs, got_extra = unpack_bundle(payload, head)
    assert got_extra == (extra[0], extra[1], extra[2])
    assert [m[:4] for m in msgs] == [
        (f"m{j}", 0, (1000 + j) << 20, 1000 + j) for j in range(len(values))
    ]
    for v, m in zip(values, msgs, strict=True):
        assert _same(v, m[4]), (v, m[4])
        if isinstance(m[4], np.ndarray):
            assert not m[4].flags.writeable


def test_large_arrays_are_views_of_the_payload_not_copies() -> None:
    big = [np.arange(50_000, dtype=np.float64), np.ones((300, 40), dtype=np.int16)]
    payload, head = pack_bundle(pa, _bundle([big[0], 7, big[1]]), NO_EXTRA)
    assert isinstance(payload, pa.StructArray)  # two large values: a field each
    msgs, extra = unpack_bundle(payload, head)
    assert extra == (None, None, None)
    data = [np.frombuffer(b, dtype=np.uint8) for b in payload.buffers() if b is not None]
    for m in (msgs[0][4], msgs[2][4]):
        assert any(np.shares_memory(m, d) for d in data)
    one, head1 = pack_bundle(pa, _bundle([big[0]]), NO_EXTRA)
    assert one.type == pa.uint8() and len(one) == big[0].nbytes  # one: the array itself
    assert np.shares_memory(unpack_bundle(one, head1)[0][0][4], big[0])


def test_small_values_travel_in_the_header_alone() -> None:
    values = [np.arange(4.0), 3, "x"]
    payload, head = pack_bundle(pa, _bundle(values), NO_EXTRA)
    assert len(payload) == 0
    msgs, _ = unpack_bundle(payload, head)
    assert all(_same(v, m[4]) for v, m in zip(values, msgs, strict=True))


def test_a_message_inlines_values_while_its_inline_bytes_last() -> None:
    half = np.arange(INLINE_MAX // 2 + 1, dtype=np.uint8)
    values = [half, half + 1, 7]  # the second no longer fits: it is the payload
    payload, head = pack_bundle(pa, _bundle(values), NO_EXTRA)
    assert len(payload) == half.nbytes
    msgs, _ = unpack_bundle(payload, head)
    assert all(_same(v, m[4]) for v, m in zip(values, msgs, strict=True))
    assert np.shares_memory(msgs[1][4], np.asarray(payload.buffers()[1]))


def test_a_malformed_dtype_is_refused() -> None:
    import msgpack

    head = msgpack.packb(([("m0", 0, 1, 1, "O", [1], b"\x00" * 8)], None, None, None)).hex()
    with pytest.raises(RuntimeError, match="malformed dora message: dtype 'O'"):
        unpack_bundle(pa.array(np.zeros(0, dtype=np.uint8)), head)
