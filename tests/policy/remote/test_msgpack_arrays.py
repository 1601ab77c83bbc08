"""openpi's msgpack array encoding (vote_ctrl.policy.remote.msgpack_arrays): round trips,
the exact wire layout openpi-client uses, and hostile payloads that must only ever raise
PayloadError."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vote_ctrl.policy.remote.msgpack_arrays import MAX_NDIM, PayloadError, packb, unpackb

DTYPES = ["|u1", "<i4", "<i8", "<f4", "<f8", "|b1", "<u2", "<i2"]


@settings(max_examples=80, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from([np.dtype(d) for d in DTYPES]),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6),
    )
)
def test_arrays_round_trip_exactly(arr: np.ndarray) -> None:
    got = unpackb(packb({"observation/state": arr, "prompt": "pick"}))
    out = got["observation/state"]
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)
    assert not out.flags.writeable  # a copy, read-only
    assert got["prompt"] == "pick"


def test_the_wire_layout_is_openpis() -> None:
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    # (np.float64 is a Python float and travels as one, in openpi-client as here)
    raw = msgpack.unpackb(packb({"actions": arr, "t": np.float32(1.5)}), raw=False)
    assert raw["actions"] == {
        b"__ndarray__": True,
        b"data": arr.tobytes(),
        b"dtype": "<f4",
        b"shape": [2, 3],
    }
    assert raw["t"] == {b"__npgeneric__": True, b"data": 1.5, b"dtype": "<f4"}


def test_the_vendor_codec_reads_ours_and_we_read_the_vendors() -> None:
    """Cross-check with openpi-client's own msgpack_numpy (skipped where it is not installed:
    the package pins numpy < 2, so it is not a dependency)."""
    mn = pytest.importorskip("openpi_client.msgpack_numpy")
    obs = {"observation/image": np.zeros((4, 4, 3), np.uint8), "prompt": "x"}
    back = mn.unpackb(packb(obs))
    np.testing.assert_array_equal(back["observation/image"], obs["observation/image"])
    ours = unpackb(mn.packb({"actions": np.ones((10, 7), np.float32)}))
    assert ours["actions"].shape == (10, 7)


def _nd(**fields: object) -> bytes:
    base: dict[bytes, object] = {
        b"__ndarray__": True,
        b"data": bytes(8),
        b"dtype": "<f8",
        b"shape": [1],
    }
    base.update({k.encode(): v for k, v in fields.items()})
    return bytes(msgpack.packb({"a": base}, use_bin_type=True))


@pytest.mark.parametrize(
    ("payload", "problem"),
    [
        (_nd(dtype="|O"), "not allowed"),
        (_nd(dtype="|V8"), "not allowed"),
        (_nd(dtype="<c16"), "not allowed"),
        (_nd(dtype="<M8[s]"), "not allowed"),
        (_nd(dtype="no such"), "unknown dtype"),
        (_nd(shape=[2]), "8 bytes of data for shape [2]"),
        (_nd(shape=[-1]), "bad shape"),
        (_nd(shape=[1] * (MAX_NDIM + 1)), "bad shape"),
        (_nd(shape=[10**12, 10**12]), "bytes of data"),
        (_nd(data="text"), "data must be bytes"),
        (bytes(msgpack.packb({"a": {b"__ndarray__": True}}, use_bin_type=True)), "exactly"),
        (b"\xc1", "msgpack"),
        (bytes(msgpack.packb(1)) + b"\x01", "one msgpack message"),
        (bytes(msgpack.packb(msgpack.ExtType(5, b"x"))), "extension"),
    ],
)
def test_hostile_payloads_are_named_errors(payload: bytes, problem: str) -> None:
    with pytest.raises(PayloadError, match=problem.replace("[", r"\[").replace("]", r"\]")):
        unpackb(payload)


def test_oversized_messages_are_refused_before_parsing() -> None:
    with pytest.raises(PayloadError, match="exceeds the limit of 100"):
        unpackb(bytes(200), max_bytes=100)


def test_what_cannot_be_sent_is_refused() -> None:
    with pytest.raises(PayloadError, match="dtype object"):
        packb({"a": np.array([object()])})
    with pytest.raises(PayloadError, match="cannot send a set"):
        packb({"a": {1, 2}})


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_random_bytes_raise_only_payload_errors(data: bytes) -> None:
    with contextlib.suppress(PayloadError):
        unpackb(data)


@settings(max_examples=200, deadline=None)
@given(
    st.recursive(
        st.none()
        | st.booleans()
        | st.integers(-(2**63), 2**63 - 1)
        | st.binary(max_size=16)
        | st.text(max_size=8),
        lambda inner: (
            st.lists(inner, max_size=4)
            | st.dictionaries(st.binary(max_size=12) | st.text(max_size=12), inner, max_size=4)
        ),
        max_leaves=20,
    )
)
def test_random_structures_raise_only_payload_errors(obj: object) -> None:
    with contextlib.suppress(PayloadError):
        unpackb(bytes(msgpack.packb(obj, use_bin_type=True)))
