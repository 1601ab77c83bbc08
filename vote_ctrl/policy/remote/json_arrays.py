"""OpenVLA's json-numpy bodies, decoded strictly (docs/remote-protocols.md, 'Array encodings').

An array travels as a JSON object (the format of the ``json_numpy`` package, 2.x)::

    {"__numpy__": "<base64 of the raw C-order bytes>", "dtype": "<f4", "shape": [7]}

:func:`dumps` writes it with ``json_numpy``'s own encoder (what OpenVLA's server and clients
use); :func:`loads` is ours, with what a robot computer needs of a decoder that reads a network
peer (``json_numpy.loads`` trusts its input: any dtype numpy parses, no length or depth check):

- only plain numeric and boolean dtypes (``b``, ``i``, ``u``, ``f``; 1 to 8 bytes) written as
  numpy's canonical ``dtype.str`` (``"|u1"``, ``"<f4"``, ``">i8"``...); never object, void
  (structured), complex, datetime or strings: nothing is ever unpickled or evaluated;
  big-endian arrays are accepted and converted to the native byte order;
- an array object has exactly the keys ``__numpy__``, ``dtype`` and ``shape``; the base64 is
  strict (RFC 4648 alphabet, padded); its data length must equal ``prod(shape) * itemsize``;
  at most :data:`MAX_NDIM` dimensions, non-negative sizes;
- a whole body at most ``max_bytes``, UTF-8, standard JSON (``NaN``, ``Infinity`` and numbers
  that overflow a float are refused, as are duplicate keys and lone surrogates in strings),
  nested at most :data:`MAX_DEPTH` levels;
- decoded arrays are read-only copies; a 0-d array (``shape: []``, what ``json_numpy`` writes
  for a numpy scalar) decodes to a 0-d array, not a numpy scalar.

Every violation is a :class:`~vote_ctrl.policy.remote.msgpack_arrays.PayloadError` naming what
was wrong; :func:`loads` never raises anything else for any input (hypothesis-tested).

The ``{"encoded": "<json string>"}`` body form is the callers' business
(:mod:`~vote_ctrl.policy.remote.openvla`, :mod:`~vote_ctrl.serve.openvla`): they call
:func:`loads` once more on the string.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
from typing import Any

import json_numpy  # type: ignore[import-untyped]  # (no py.typed; pure Python, numpy only)
import numpy as np

from vote_ctrl.policy.remote.msgpack_arrays import PayloadError

__all__ = ["MAX_BODY_BYTES", "MAX_DEPTH", "MAX_NDIM", "PayloadError", "dumps", "loads"]

MAX_BODY_BYTES = 64 << 20
"""Default largest body accepted, bytes (a 224x224 RGB pair in base64 is ~0.4 MB)."""
MAX_NDIM = 8
MAX_DEPTH = 32
_KINDS = "biuf"
_ND = "__numpy__"
_ARRAY_KEYS = frozenset((_ND, "dtype", "shape"))
_DTYPE_RE = re.compile(r"[<>|][biuf][1248]")


class _Refused(Exception):
    """Raised inside the JSON parser's hooks; turned into a PayloadError."""


# -- encoding -----------------------------------------------------------------------------------
def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        if obj.dtype.kind not in _KINDS or not 1 <= obj.dtype.itemsize <= 8:
            raise PayloadError(f"cannot send an array of dtype {obj.dtype}")
        if obj.ndim > MAX_NDIM:
            raise PayloadError(f"cannot send an array of {obj.ndim} dimensions")
        return json_numpy.default(obj)
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def dumps(obj: Any) -> bytes:
    """``obj`` (dicts with string keys, lists, tuples, str, finite numbers, bool, None, numpy
    arrays and scalars of plain numeric dtypes) as a compact json-numpy JSON body, UTF-8.
    PayloadError for anything else (a NaN or infinite plain float included; inside an array
    they travel as raw bytes and are fine)."""
    try:
        text = _ENCODER.encode(obj)
    except PayloadError:
        raise
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise PayloadError(f"cannot encode the body: {exc}") from None
    return text.encode("utf-8")


# -- decoding -----------------------------------------------------------------------------------
def _constant(name: str) -> Any:
    raise _Refused(f"{name} is not JSON")


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _Refused(f"number {text[:40]} overflows a float")
    return value


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _Refused(f"duplicate key {key[:40]!r}")
        out[key] = value
    return out


def _text(value: str, where: str) -> str:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise PayloadError(f"{where}: a string with a lone surrogate") from None
    return value


def _dtype(value: Any, where: str) -> np.dtype[Any]:
    if not isinstance(value, str) or not _DTYPE_RE.fullmatch(value):
        shown = value[:16] if isinstance(value, str) else type(value).__name__
        raise PayloadError(
            f"{where}: dtype {shown!r} is not allowed (plain bool, int, uint or float only)"
        )
    try:
        dt = np.dtype(value)
    except TypeError:
        raise PayloadError(f"{where}: unknown dtype {value!r}") from None
    if dt.kind not in _KINDS or dt.str != value:
        raise PayloadError(f"{where}: dtype {value!r} is not allowed (canonical forms only)")
    return dt


def _array(obj: dict[str, Any], where: str) -> np.ndarray:
    if set(obj) != _ARRAY_KEYS:
        extra = sorted(set(obj) ^ _ARRAY_KEYS)[:4]
        raise PayloadError(
            f"{where}: an array must have exactly __numpy__, dtype and shape (not {extra})"
        )
    dt = _dtype(obj["dtype"], where)
    shape = obj["shape"]
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        shown = shape[: MAX_NDIM + 1] if isinstance(shape, list) else type(shape).__name__
        raise PayloadError(f"{where}: bad shape {shown!r} (at most {MAX_NDIM} sizes >= 0)"[:200])
    b64 = obj[_ND]
    if not isinstance(b64, str):
        raise PayloadError(f"{where}: __numpy__ must be a base64 string")
    n = math.prod(shape)
    want = n * dt.itemsize
    if len(b64) != 4 * ((want + 2) // 3):  # cheap length check before decoding
        raise PayloadError(
            f"{where}: {len(b64)} base64 chars for shape {shape} of {dt.str} "
            f"({want} bytes expected)"
        )
    try:
        data = base64.b64decode(b64, validate=True)
    except (binascii.Error, ValueError):
        raise PayloadError(f"{where}: __numpy__ is not valid base64") from None
    if len(data) != want:
        raise PayloadError(
            f"{where}: {len(data)} bytes of data for shape {shape} of {dt.str} ({want} expected)"
        )
    try:
        arr = np.frombuffer(data, dtype=dt, count=n).reshape(tuple(shape))
    except (ValueError, OverflowError) as exc:
        raise PayloadError(f"{where}: shape {shape}: {exc}") from None
    arr = arr.astype(dt.newbyteorder("="), copy=True)
    arr.setflags(write=False)
    return arr


def _walk(obj: Any, depth: int, where: str) -> Any:
    if depth > MAX_DEPTH:
        raise PayloadError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, dict):
        if _ND in obj:
            return _array(obj, where)
        return {_text(k, where): _walk(v, depth + 1, f"{where}.{k[:40]}") for k, v in obj.items()}
    if isinstance(obj, list):
        return [_walk(v, depth + 1, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, str):
        return _text(obj, where)
    if isinstance(obj, bool | int | float) or obj is None:
        return obj
    raise PayloadError(f"{where}: unsupported value of type {type(obj).__name__}")


# The classes, not json.dumps/json.loads: json_numpy.patch() replaces those two process-wide
# (with versions that would bypass the checks here).
_ENCODER = json.JSONEncoder(default=_default, allow_nan=False, separators=(",", ":"))
_DECODER = json.JSONDecoder(parse_float=_float, parse_constant=_constant, object_pairs_hook=_pairs)


def loads(data: bytes | bytearray | memoryview | str, *, max_bytes: int = MAX_BODY_BYTES) -> Any:
    """The value of the JSON body ``data`` (bytes, UTF-8; a ``str`` is taken as already
    decoded text, e.g. the string of an ``{"encoded": ...}`` body), json-numpy arrays as
    read-only numpy arrays. ``max_bytes``: largest body accepted, bytes (a ``str`` counts its
    UTF-8 length). PayloadError (only) for anything that is not a valid body."""
    if isinstance(data, str):
        try:
            size = len(data.encode("utf-8"))
        except UnicodeEncodeError:
            raise PayloadError("body: a string with a lone surrogate") from None
        text = data
    elif isinstance(data, bytes | bytearray | memoryview):
        size = memoryview(data).nbytes
        text = ""
    else:
        raise PayloadError(f"expected bytes, got {type(data).__name__}")
    if size > max_bytes:
        raise PayloadError(f"body of {size} bytes exceeds the limit of {max_bytes}")
    if not isinstance(data, str):
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise PayloadError(f"body is not UTF-8 (byte {exc.start})") from None
    try:
        obj = _DECODER.decode(text)
    except _Refused as exc:
        raise PayloadError(f"body is not valid JSON: {exc}") from None
    except json.JSONDecodeError as exc:
        raise PayloadError(
            f"body is not JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise PayloadError(f"body: nested deeper than {MAX_DEPTH} levels") from None
    except (ValueError, TypeError, OverflowError) as exc:  # e.g. an int of 5000 digits
        raise PayloadError(f"body is not valid JSON: {str(exc)[:120]}") from None
    return _walk(obj, 0, "body")
