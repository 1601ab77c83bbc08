"""openpi's msgpack array encoding, written here and strict (docs/remote-protocols.md,
'Array encodings').

An array travels as a msgpack map with BYTES keys::

    {b"__ndarray__": True, b"data": <raw bytes>, b"dtype": <numpy dtype.str>, b"shape": [...]}

and a numpy scalar as ``{b"__npgeneric__": True, b"data": <value.item()>, b"dtype": ...}``.
This is what ``openpi-client`` sends and expects; that package is not a runtime dependency (it
pins numpy < 2), so the encoding is ours, with what a robot computer needs of a decoder that
reads a network peer:

- only plain numeric and boolean dtypes (``b``, ``i``, ``u``, ``f``; 1 to 8 bytes), never object,
  void, complex, datetime or strings: nothing is ever unpickled or evaluated;
- the data length must equal ``prod(shape) * itemsize``; at most :data:`MAX_NDIM` dimensions,
  non-negative sizes; a whole message at most ``max_bytes`` (default :data:`MAX_MESSAGE_BYTES`),
  nested at most :data:`MAX_DEPTH` levels;
- decoded arrays are read-only copies (never views into a buffer the peer can reuse).

Every violation is a :class:`PayloadError` naming what was wrong; a decoder never raises
anything else for any input (hypothesis-tested).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from vote_ctrl.errors import VoteCtrlError

MAX_MESSAGE_BYTES = 64 << 20
"""Largest message accepted, bytes (a 224x224 RGB pair is ~0.3 MB)."""
MAX_NDIM = 8
MAX_DEPTH = 32
_KINDS = "biuf"
_ND = b"__ndarray__"
_NG = b"__npgeneric__"


class PayloadError(VoteCtrlError):
    """A message that is not a valid openpi payload (names what was wrong)."""


def _dtype(value: Any, where: str) -> np.dtype[Any]:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str) or len(value) > 8:
        raise PayloadError(f"{where}: dtype must be a short numpy dtype string, got {value!r}")
    try:
        dt = np.dtype(value)
    except TypeError:
        raise PayloadError(f"{where}: unknown dtype {value!r}") from None
    if dt.kind not in _KINDS or not 1 <= dt.itemsize <= 8 or dt.str != np.dtype(dt.str).str:
        raise PayloadError(f"{where}: dtype {value!r} is not allowed (plain numbers only)")
    return dt


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _KINDS:
            raise PayloadError(f"cannot send an array of dtype {obj.dtype}")
        arr = (
            obj if obj.flags.c_contiguous else obj.copy(order="C")
        )  # (ascontiguousarray makes 0-d 1-d)
        return {_ND: True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": arr.shape}
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in _KINDS:
            raise PayloadError(f"cannot send a scalar of dtype {obj.dtype}")
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise PayloadError(f"cannot send a {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """One message (dicts, lists, str, numbers, bytes, numpy arrays and scalars)."""
    try:
        return bytes(msgpack.packb(obj, default=_pack, use_bin_type=True))
    except (TypeError, ValueError, OverflowError) as exc:
        raise PayloadError(f"cannot encode the message: {exc}") from None


def _array(obj: dict[Any, Any], where: str) -> Any:
    if _ND in obj:
        if set(obj) != {_ND, b"data", b"dtype", b"shape"}:
            raise PayloadError(f"{where}: an array must have exactly data, dtype and shape")
        data, shape = obj[b"data"], obj[b"shape"]
        dt = _dtype(obj[b"dtype"], where)
        if not isinstance(data, bytes):
            raise PayloadError(f"{where}: array data must be bytes")
        if (
            not isinstance(shape, (list, tuple))
            or len(shape) > MAX_NDIM
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
        ):
            raise PayloadError(f"{where}: bad shape {shape!r}")
        n = math.prod(shape)
        if n * dt.itemsize != len(data):
            raise PayloadError(
                f"{where}: {len(data)} bytes of data for shape {list(shape)} of {dt.str} "
                f"({n * dt.itemsize} expected)"
            )
        arr = np.frombuffer(data, dtype=dt, count=n).reshape(tuple(shape)).copy()
        arr.setflags(write=False)
        return arr
    if _NG in obj:
        if set(obj) != {_NG, b"data", b"dtype"}:
            raise PayloadError(f"{where}: a scalar must have exactly data and dtype")
        dt = _dtype(obj[b"dtype"], where)
        value = obj[b"data"]
        bad_bool = isinstance(value, bool) and dt.kind != "b"
        if bad_bool or not isinstance(value, (bool, int, float)):
            raise PayloadError(f"{where}: scalar data {value!r} does not fit {dt.str}")
        try:
            return dt.type(value)
        except (OverflowError, ValueError):
            raise PayloadError(f"{where}: scalar {value!r} does not fit {dt.str}") from None
    return obj


def _walk(obj: Any, depth: int, where: str) -> Any:
    if depth > MAX_DEPTH:
        raise PayloadError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, dict):
        if _ND in obj or _NG in obj:
            return _array(obj, where)
        out = {}
        for k, v in obj.items():
            if not isinstance(k, (str, bytes, int)):
                raise PayloadError(f"{where}: map keys must be strings, got {type(k).__name__}")
            out[k] = _walk(v, depth + 1, f"{where}.{k!s}")
        return out
    if isinstance(obj, list):
        return [_walk(v, depth + 1, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, (str, bytes, int, float, bool)) or obj is None:
        return obj
    raise PayloadError(f"{where}: unsupported value of type {type(obj).__name__}")


def unpackb(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Any:
    """The message in ``data``; PayloadError (only) for anything that is not a valid payload."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise PayloadError(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise PayloadError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=False,
            use_list=True,
        )
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise PayloadError(f"not one msgpack message: {exc}") from None
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise PayloadError(f"not a valid msgpack message: {exc}") from None
    if isinstance(obj, msgpack.ExtType):
        raise PayloadError("msgpack extension types are not accepted")
    return _walk(obj, 0, "message")
