"""The json-numpy codec: interoperable with the ``json_numpy`` package both ways, strict on
input (only PayloadError, whatever the bytes)."""

from __future__ import annotations

import base64
import contextlib
import json
import zlib
from typing import Any

import json_numpy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.policy.remote.json_arrays import MAX_DEPTH, PayloadError, dumps, loads

DTYPES = ["|b1", "|u1", "|i1", "<u2", "<i2", "<f2", "<u4", "<i4", "<f4", "<u8", "<i8", "<f8"]
SHAPES: list[tuple[int, ...]] = [(), (0,), (7,), (2, 3), (1, 7), (2, 0, 3), (1, 1, 1, 1, 2)]


def _sample(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(repr((dtype, shape)).encode()))
    dt = np.dtype(dtype)
    if dt.kind == "b":
        return rng.integers(0, 2, shape).astype(dt)
    if dt.kind == "f":
        return rng.normal(size=shape).astype(dt)
    info = np.iinfo(dt)
    return rng.integers(info.min, info.max, shape, dtype=dt, endpoint=True)


def _array_json(data: bytes, dtype: Any, shape: Any) -> bytes:
    return json.dumps(
        {"__numpy__": base64.b64encode(data).decode(), "dtype": dtype, "shape": shape}
    ).encode()


def _same(a: Any, b: Any) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(a, b)


# -- interoperability ---------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", SHAPES)
def test_ours_to_json_numpy_and_back(dtype: str, shape: tuple[int, ...]) -> None:
    arr = _sample(dtype, shape)
    ours = dumps({"a": arr, "list": [arr, 1, "x"]})
    theirs = json_numpy.loads(ours.decode())
    _same(theirs["a"], arr)
    _same(theirs["list"][0], arr)
    back = loads(json_numpy.dumps({"a": arr}).encode(), max_bytes=1 << 20)
    _same(back["a"], arr)
    assert isinstance(back["a"], np.ndarray) and not back["a"].flags.writeable


def test_non_contiguous_and_scalars_and_big_endian() -> None:
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)
    for view in (arr.T, arr[:, ::2], np.asfortranarray(arr)):
        _same(loads(dumps(view)), np.ascontiguousarray(view))
        _same(json_numpy.loads(dumps(view).decode()), view)
    scalar = loads(dumps(np.float32(2.5)))
    assert isinstance(scalar, np.ndarray) and scalar.shape == () and scalar.dtype == np.float32
    big = np.arange(5, dtype=">i4")
    decoded = loads(json_numpy.dumps(big).encode())
    assert decoded.dtype == np.dtype("int32") and decoded.dtype.isnative
    np.testing.assert_array_equal(decoded, big)


def test_decoded_arrays_are_copies() -> None:
    body = bytearray(dumps(np.arange(4, dtype=np.uint8)))
    arr = loads(body)
    body[:] = b" " * len(body)
    np.testing.assert_array_equal(arr, [0, 1, 2, 3])
    with pytest.raises(ValueError):
        arr[0] = 9


def test_dumps_plain_values_and_refusals() -> None:
    assert json.loads(dumps({"a": [1, 2.5, True, None, "é"]})) == {"a": [1, 2.5, True, None, "é"]}
    nan_inside = loads(dumps(np.array([np.nan, np.inf])))
    assert np.isnan(nan_inside[0]) and np.isinf(nan_inside[1])  # raw bytes: fine
    for bad in (
        float("nan"),
        {"x": float("inf")},
        np.array([1 + 2j]),
        np.array(["a"]),
        np.array([object()], dtype=object),
        np.zeros(2, dtype=[("a", "<f4")]),
        np.array(["2020-01-01"], dtype="datetime64[D]"),
        {1, 2},
        b"bytes",
    ):
        with pytest.raises(PayloadError):
            dumps(bad)


# -- strict decoding ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("body", "words"),
    [
        (b"x" * 101, "exceeds the limit"),
        (b"\xff\xfe{}", "not UTF-8"),
        (b"{'a': 1}", "not JSON"),
        (b"[1, 2", "not JSON"),
        (b"NaN", "NaN"),
        (b"[Infinity]", "Infinity"),
        (b"[1e400]", "overflows"),
        (b'{"a": 1, "a": 2}', "duplicate key"),
        (b'"\\ud800"', "surrogate"),
        (b"[" * 40 + b"]" * 40, "deeper"),
        (b"[" * 100_000, "deeper"),
        (b"1" * 5000, "not valid JSON"),
    ],
)
def test_loads_refuses_bad_bodies(body: bytes, words: str) -> None:
    with pytest.raises(PayloadError, match=words):
        loads(body, max_bytes=100 if len(body) == 101 else 1 << 20)


def test_depth_limit_is_exact() -> None:
    ok = b"[" * MAX_DEPTH + b"]" * MAX_DEPTH
    assert loads(ok) is not None
    with pytest.raises(PayloadError, match="deeper"):
        loads(b"[" * (MAX_DEPTH + 2) + b"]" * (MAX_DEPTH + 2))


@pytest.mark.parametrize(
    ("dtype", "shape", "data", "words"),
    [
        ("|O", [1], b"\0" * 8, "not allowed"),
        ("<c8", [1], b"\0" * 8, "not allowed"),
        ("<U1", [1], b"\0" * 4, "not allowed"),
        ("|S4", [1], b"abcd", "not allowed"),
        ("|V4", [1], b"abcd", "not allowed"),
        ("<M8[D]", [1], b"\0" * 8, "not allowed"),
        ("<m8", [1], b"\0" * 8, "not allowed"),
        ([["a", "<f4"]], [1], b"\0" * 4, "not allowed"),
        ("<f16", [1], b"\0" * 16, "not allowed"),
        ("|f4", [1], b"\0" * 4, "canonical"),
        ("<u1", [1], b"\0", "canonical"),
        (None, [1], b"\0", "not allowed"),
        ("<f4", [3], b"\0" * 8, "base64 chars|bytes"),
        ("<f4", [-1], b"", "bad shape"),
        ("<f4", [1.0], b"\0" * 4, "bad shape"),
        ("<f4", [True], b"\0" * 4, "bad shape"),
        ("<f4", "7", b"\0" * 28, "bad shape"),
        ("|u1", [1] * 9, b"\0", "bad shape"),
        ("|u1", [10**30], b"", "base64 chars"),
        ("|u1", [0, 10**30], b"", "shape"),
    ],
)
def test_loads_refuses_bad_arrays(dtype: Any, shape: Any, data: bytes, words: str) -> None:
    with pytest.raises(PayloadError, match=words):
        loads(_array_json(data, dtype, shape))


def test_loads_refuses_bad_array_objects() -> None:
    good = json.loads(json_numpy.dumps(np.arange(3, dtype=np.uint8)))
    for change, words in [
        ({"__numpy__": "AAE"}, "base64"),  # missing padding
        ({"__numpy__": "AA!C"}, "base64"),
        ({"__numpy__": "AAé="}, "base64"),
        ({"__numpy__": 5}, "base64 string"),
        ({"extra": 1}, "exactly"),
    ]:
        obj = good | change
        with pytest.raises(PayloadError, match=words):
            loads(json.dumps(obj).encode())
    missing = {k: v for k, v in good.items() if k != "shape"}
    with pytest.raises(PayloadError, match="exactly"):
        loads(json.dumps({"a": [missing]}).encode())


def test_loads_accepts_str_and_counts_its_utf8_bytes() -> None:
    assert loads('{"a": "é"}') == {"a": "é"}
    with pytest.raises(PayloadError, match="exceeds"):
        loads('"' + "é" * 600 + '"', max_bytes=1024)
    with pytest.raises(PayloadError, match="expected bytes"):
        loads(123, max_bytes=10)  # type: ignore[arg-type]


# -- property tests -----------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_raise_only_payload_error(data: bytes) -> None:
    with contextlib.suppress(PayloadError):
        loads(data, max_bytes=200)


_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
)
_array_like = st.fixed_dictionaries(
    {
        "__numpy__": st.text(alphabet="AQIDBAUGBwg=+/!é", max_size=16) | st.integers() | st.none(),
        "dtype": st.sampled_from(["<f4", "|u1", "|b1", "|O", "<c8", "|V2", "<U2", ">i8", "xx"])
        | st.lists(st.text(max_size=3), max_size=2)
        | st.integers(),
        "shape": st.lists(st.integers(-3, 2**40) | st.floats() | st.booleans(), max_size=10)
        | st.integers()
        | st.text(max_size=3),
    },
    optional={"extra": _scalars},
)
_jsonish = st.recursive(
    _scalars | _array_like,
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(_jsonish)
def test_arbitrary_json_structures_raise_only_payload_error(value: Any) -> None:
    try:
        text = json.dumps(value)  # NaN/Infinity allowed here: loads must refuse them
    except (ValueError, RecursionError):
        return
    with contextlib.suppress(PayloadError):
        loads(text.encode("utf-8", "surrogatepass"), max_bytes=1 << 20)


@settings(max_examples=100, deadline=None)
@given(
    st.sampled_from(DTYPES),
    st.lists(st.integers(0, 4), max_size=4).map(tuple),
)
def test_roundtrip_property(dtype: str, shape: tuple[int, ...]) -> None:
    arr = _sample(dtype, shape)
    _same(loads(dumps([arr]))[0], arr)
    _same(json_numpy.loads(dumps(arr).decode()), arr)


def test_strict_even_when_json_numpy_patched_the_json_module() -> None:
    saved = (json.dumps, json.loads, json.dump, json.load)
    json_numpy.patch()
    try:
        with pytest.raises(PayloadError):
            dumps(np.array([object()], dtype=object))
        with pytest.raises(PayloadError, match="not allowed"):
            loads(_array_json(b"\0" * 8, "<c8", [1]))
        _same(loads(dumps(np.arange(3))), np.arange(3))
    finally:
        json.dumps, json.loads, json.dump, json.load = saved
