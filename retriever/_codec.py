"""Serialization of message values: msgpack, numpy arrays as raw bytes + dtype + shape.

One codec serves hashing (the output hashes of step records) and the field log, so a
value hashes the same in memory and after a round trip through a log.

Guarantees:
- Never pickle: decoding builds only plain data, numpy arrays and registered message
  types, so reading a log cannot execute code.
- Canonical: ``encode(x) == encode(decode(encode(x)))``; dicts whose keys are all
  strings are written in sorted key order, so the hash of a dict does not depend on
  insertion order.
- numpy arrays keep dtype and shape (C order); numpy scalars become arrays of shape ().

Not supported (a ``TypeError`` naming the type): arbitrary objects, object arrays,
sets. Register a frozen dataclass with :func:`register_message` to send it.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any

import msgpack
import numpy as np

__all__ = ["decode", "encode", "hash_value", "register_message"]

_EXT_NDARRAY = 1
_EXT_MESSAGE = 2
_EXT_TUPLE = 3

# name -> class, class -> name. Filled by register_message (also by the core for
# ActionChunk). Decoding looks classes up here only; nothing is imported by name.
_REGISTRY: dict[str, type] = {}
_NAMES: dict[type, str] = {}


def register_message(cls: type | None = None, *, name: str | None = None) -> Any:
    """Register a dataclass so it can be a message value (usable as a decorator).

    The class is stored by ``name`` (default ``module.QualName``) and its fields are
    encoded in declaration order. Decoding calls ``cls(**fields)``.
    """

    def wrap(c: type) -> type:
        if not dataclasses.is_dataclass(c):
            raise TypeError(f"register_message: {c.__qualname__} is not a dataclass")
        key = name or f"{c.__module__}.{c.__qualname__}"
        other = _REGISTRY.get(key)
        if other is not None and other is not c:
            raise ValueError(f"register_message: name {key!r} is already used by {other!r}")
        _REGISTRY[key] = c
        _NAMES[c] = key
        return c

    return wrap(cls) if cls is not None else wrap


def _array_ext(a: np.ndarray) -> msgpack.ExtType:
    if a.dtype.hasobject:
        raise TypeError("cannot encode a numpy array of dtype object")
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    head = msgpack.packb([a.dtype.str, list(a.shape)])
    return msgpack.ExtType(_EXT_NDARRAY, head + a.tobytes())


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _array_ext(obj)
    if isinstance(obj, np.generic):
        return _array_ext(np.asarray(obj))
    if isinstance(obj, tuple):
        return msgpack.ExtType(_EXT_TUPLE, _pack([*obj]))
    if isinstance(obj, int):
        raise TypeError(f"integer {obj} does not fit in 64 bits; use a float or a string")
    name = _NAMES.get(type(obj))
    if name is not None:
        fields = [[f.name, getattr(obj, f.name)] for f in dataclasses.fields(obj)]
        return msgpack.ExtType(_EXT_MESSAGE, _pack([name, fields]))
    raise TypeError(
        f"cannot serialize a value of type {type(obj).__module__}.{type(obj).__qualname__}; "
        "use plain data (numbers, str, bytes, lists, dicts, numpy arrays) or register a "
        "dataclass with retriever.register_message"
    )


def _canon(obj: Any) -> Any:
    # Sort str-keyed dicts; recurse into containers msgpack walks itself.
    t = type(obj)
    if t is dict:
        items = [(k, _canon(v)) for k, v in obj.items()]
        if all(type(k) is str for k, _ in items):
            items.sort(key=lambda kv: kv[0])
        return dict(items)
    if t is list:
        return [_canon(v) for v in obj]
    return obj


def _pack(obj: Any) -> bytes:
    t = type(obj)
    if t is dict or t is list:
        obj = _canon(obj)
    return msgpack.packb(obj, default=_default, use_bin_type=True, strict_types=True)


def encode(value: Any) -> bytes:
    """Encode a message value to bytes (see module docstring for what is supported)."""
    return _pack(value)


def _ext_hook(code: int, data: bytes) -> Any:
    if code == _EXT_NDARRAY:
        unp = msgpack.Unpacker(raw=False)
        unp.feed(data)
        dtype, shape = unp.unpack()
        offset = unp.tell()
        arr = np.frombuffer(data, dtype=np.dtype(dtype), offset=offset)
        return arr.reshape(shape).copy()
    if code == _EXT_TUPLE:
        return tuple(decode(data))
    if code == _EXT_MESSAGE:
        name, fields = decode(data)
        cls = _REGISTRY.get(name)
        if cls is None:
            raise ValueError(f"unknown message type {name!r}: register it before decoding")
        return cls(**{k: v for k, v in fields})
    raise ValueError(f"unknown msgpack extension type {code}")


def decode(data: bytes) -> Any:
    """Inverse of :func:`encode`. Raises ``ValueError`` on malformed input."""
    try:
        return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as e:
        raise ValueError(f"malformed message payload: {e}") from e


_ND = b"\x00ndarray\x00"  # cannot begin a msgpack encoding of one value
# (dtype, shape) -> a hash fed with the prefix for arrays of that kind, copied per value.
_ND_HEADS: dict[tuple[np.dtype[Any], tuple[int, ...]], Any] = {}


def hash_value(value: Any) -> str:
    """Stable 64-bit content hash (hex) of a value's canonical encoding.

    numpy arrays (the common large output) are hashed from dtype, shape and raw
    bytes directly, without building the msgpack encoding; everything else from its
    encoding. Both are functions of content only, so a value hashes the same before
    and after a round trip through a log."""
    if type(value) is not np.ndarray:
        if not isinstance(value, np.generic):
            return hashlib.blake2b(_pack(value), digest_size=8).hexdigest()
        value = np.asarray(value)  # a numpy scalar decodes as a 0-d array
    head = (value.dtype, value.shape)
    base = _ND_HEADS.get(head)
    if base is None:
        if value.dtype.hasobject:
            _pack(value)  # raises the TypeError encode gives object arrays
        if len(_ND_HEADS) > 4096:  # many shapes (variable-length outputs): start over
            _ND_HEADS.clear()
        prefix = _ND + f"{value.dtype.str}{value.shape!r}".encode()
        base = _ND_HEADS[head] = hashlib.blake2b(prefix, digest_size=8)
    h = base.copy()
    h.update(value if value.flags.c_contiguous else value.tobytes())
    return h.hexdigest()
