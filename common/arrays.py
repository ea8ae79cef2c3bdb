"""Typed numpy array fields for the bus messages.

Every message in `common/messages.py` that carries bulk data (images, point clouds, grasp poses,
joint vectors) declares it with `Array(...)`: the dtype, the shape (``None`` for a free axis) and
an element bound. Validation is strict on purpose: a wrong dtype or shape, NaN/inf in a float
array or an array over its bound is a `ValueError` that the codec turns into `DecodeError`, so
nothing malformed reaches a service core or the robot.

Python lists are accepted and converted (handy in tests and tools); an ndarray must already have
the declared dtype, since a silent cast on the bus hides a producer bug.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import BeforeValidator, PlainSerializer, WithJsonSchema

Shape = tuple[int | None, ...]


def _make_validator(dtype: np.dtype, shape: Shape | None, max_elems: int, finite: bool):
    def validate(value: Any) -> np.ndarray:
        if isinstance(value, np.ndarray):
            arr = value
            if arr.dtype != dtype:
                raise ValueError(f"array dtype {arr.dtype} where {dtype} is required")
        elif isinstance(value, (list, tuple)):
            arr = np.asarray(value, dtype=dtype)
        else:
            raise ValueError(f"expected an ndarray of {dtype}, got {type(value).__name__}")
        if arr.size > max_elems:
            raise ValueError(f"array of {arr.size} elements is over its bound of {max_elems}")
        if shape is not None:
            if arr.ndim != len(shape) or any(
                want is not None and have != want for have, want in zip(arr.shape, shape)
            ):
                spec = "x".join("N" if s is None else str(s) for s in shape)
                raise ValueError(f"array shape {arr.shape} does not match {spec}")
        if finite and arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
            raise ValueError("array holds NaN or inf")
        return arr

    return validate


def Array(
    dtype: str | type,
    shape: Shape | None = None,
    max_elems: int = 50_000_000,
    finite: bool = True,
) -> Any:
    """An ndarray field of `dtype` and `shape`, at most `max_elems` elements.

    Decoded arrays are read-only views of the received bytes: copy before writing into one.
    """
    dt = np.dtype(dtype)
    spec = None if shape is None else ["N" if s is None else s for s in shape]
    schema = {
        "type": "object",
        "description": f"ndarray (msgpack ext type 1): dtype {dt.str}, shape {spec}, "
        f"at most {max_elems} elements",
        "x-ndarray": {"dtype": dt.str, "shape": spec, "max_elems": max_elems},
    }
    return Annotated[
        np.ndarray,
        BeforeValidator(_make_validator(dt, shape, max_elems, finite)),
        PlainSerializer(lambda a: a.tolist(), when_used="json"),
        WithJsonSchema(schema),
    ]
