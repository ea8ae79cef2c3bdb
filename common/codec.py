"""Message <-> msgpack bytes, the wire format of every key on the bus and in every MCAP file.

A message is a msgpack map ``{"type": name, "v": schema_version, ...fields}``. numpy arrays are
msgpack ext type 1 whose payload is ``dtype-length, dtype string, ndim, shape (uint32 each),
raw C-order bytes``; decoding makes an ndarray over msgpack's ext buffer without another copy,
so decoded arrays are READ-ONLY (copy one before writing into it).

Anything wrong with the input (random or truncated bytes, another message type, an unknown
schema version, wrong dtype or shape, NaN/inf, arrays over their bound) raises `DecodeError`
with a message that says what was wrong; services count it and drop the message.
"""

from __future__ import annotations

import struct
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from common.errors import DecodeError
from common.messages import MESSAGE_TYPES, Message

ARRAY_EXT = 1
M = TypeVar("M", bound=Message)
_ALLOWED_KINDS = "biuf"  # bool, int, uint, float: never object arrays


def _pack_array(arr: np.ndarray) -> msgpack.ExtType:
    if arr.dtype.kind not in _ALLOWED_KINDS:
        raise TypeError(f"cannot encode an array of dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr)
    dt = arr.dtype.str.encode()
    head = struct.pack(f"<B{len(dt)}sB{arr.ndim}I", len(dt), dt, arr.ndim, *arr.shape)
    return msgpack.ExtType(ARRAY_EXT, head + arr.tobytes())


def _unpack_array(code: int, data: bytes) -> Any:
    if code != ARRAY_EXT:
        raise DecodeError(f"unknown msgpack ext type {code}")
    try:
        n = data[0]
        dt = np.dtype(data[1 : 1 + n].decode())
        ndim = data[1 + n]
        off = 2 + n
        shape = struct.unpack_from(f"<{ndim}I", data, off)
        off += 4 * ndim
    except (IndexError, struct.error, TypeError, ValueError, UnicodeDecodeError) as exc:
        raise DecodeError(f"corrupt array header: {exc}") from None
    if dt.kind not in _ALLOWED_KINDS:
        raise DecodeError(f"array dtype {dt} is not allowed on the bus")
    count = int(np.prod(shape, dtype=np.int64)) if ndim else 1
    if len(data) - off != count * dt.itemsize:
        raise DecodeError(
            f"array of shape {tuple(shape)} {dt} needs {count * dt.itemsize} bytes, got {len(data) - off}"
        )
    # frombuffer over the immutable bytes object: a read-only view, no copy.
    return np.frombuffer(data, dtype=dt, count=count, offset=off).reshape(shape)


def _plain(value: Any) -> Any:
    """Model tree -> msgpack-ready python objects, arrays kept as ndarrays."""
    if isinstance(value, BaseModel):
        return {name: _plain(getattr(value, name)) for name in type(value).model_fields}
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _pack_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: Message) -> bytes:
    body = _plain(msg)
    payload = {"type": type(msg).__name__, "v": type(msg).SCHEMA_VERSION, **body}
    return msgpack.packb(payload, default=_default, use_bin_type=True)


def _unpack(data: bytes | bytearray | memoryview) -> dict:
    try:
        obj = msgpack.unpackb(
            data, ext_hook=_unpack_array, raw=False, strict_map_key=True, max_bin_len=1 << 30,
            max_ext_len=1 << 30,
        )
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises many types for garbage input
        raise DecodeError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict) or "type" not in obj or "v" not in obj:
        raise DecodeError("msgpack data is not a handover message (no 'type'/'v' fields)")
    return obj


def decode(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Bytes -> a validated `cls`; raises DecodeError for anything else."""
    obj = _unpack(data)
    name, version = obj.pop("type"), obj.pop("v")
    if name != cls.__name__:
        raise DecodeError(f"got a {name!r} message where {cls.__name__} is expected")
    return _validate(cls, version, obj)


def decode_any(data: bytes | bytearray | memoryview) -> Message:
    """Bytes -> whichever message they hold (tools: echo, replay, inspect)."""
    obj = _unpack(data)
    name, version = obj.pop("type"), obj.pop("v")
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise DecodeError(f"unknown message type {name!r}")
    return _validate(cls, version, obj)


def _validate(cls: type[M], version: Any, obj: dict) -> M:
    if version != cls.SCHEMA_VERSION and version not in cls.READS_VERSIONS:
        raise DecodeError(
            f"{cls.__name__} schema version {version!r} is not the supported {cls.SCHEMA_VERSION}; "
            "upgrade the older side of the deployment"
        )
    try:
        return cls.model_validate(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise DecodeError(
            f"invalid {cls.__name__}: {where}: {first['msg']} ({exc.error_count()} error(s))"
        ) from None


def to_jsonable(msg: Message, max_array: int = 16) -> dict:
    """A JSON-ready dict for `handover echo`: big arrays summarised as shape/dtype/min/max."""

    def conv(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            if v.size <= max_array:
                return v.tolist()
            out = {"shape": list(v.shape), "dtype": v.dtype.str}
            if v.size and v.dtype.kind in "iuf":
                out.update(min=float(v.min()), max=float(v.max()))
            return out
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, list):
            return [conv(x) for x in v]
        return v

    return {"type": type(msg).__name__, **conv(_plain(msg))}
