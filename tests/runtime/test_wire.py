"""The worker message format: exact round trips, any byte stream decoded without surprises."""

from __future__ import annotations

import contextlib
import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.wire import (
    MAGIC,
    MAX_PAYLOAD_BYTES,
    FrameReader,
    Result,
    WireError,
    encode,
    observation_from,
    observation_message,
    output_result,
    result_from,
    result_message,
)

DTYPES = [np.float64, np.float32, np.int64, np.uint8, np.bool_]


def one(frame: bytes):  # type: ignore[no-untyped-def]
    msgs = FrameReader().feed(frame)
    assert len(msgs) == 1
    return msgs[0]


arrays = st.dictionaries(
    st.text(min_size=1, max_size=12),
    st.sampled_from(DTYPES).flatmap(
        lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, max_side=5))
    ),
    max_size=5,
)
fields = st.dictionaries(
    st.text(max_size=8),
    st.one_of(
        st.integers(-(2**40), 2**40),
        st.floats(allow_nan=False, allow_infinity=False),
        st.text(max_size=20),
        st.booleans(),
        st.none(),
    ),
    max_size=4,
)


@settings(max_examples=200, deadline=None)
@given(kind=st.text(max_size=10), f=fields, a=arrays)
def test_any_message_round_trips_exactly(kind: str, f: dict, a: dict) -> None:  # type: ignore[type-arg]
    msg = one(encode(kind, f, a))
    assert msg.kind == kind and msg.fields == f
    assert set(msg.arrays) == set(a)
    for name, value in a.items():
        got = msg.arrays[name]
        assert got.shape == value.shape and got.dtype == value.dtype
        np.testing.assert_array_equal(got, value)  # bit for bit (NaN included)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(0, 400), max_size=6))
def test_garbage_raises_only_wire_errors(data: bytes, cuts: list[int]) -> None:
    reader = FrameReader()
    prev = 0
    try:
        for c in [*sorted(cuts), len(data)]:
            reader.feed(data[prev:c])
            prev = c
    except WireError:
        pass


@settings(max_examples=200, deadline=None)
@given(a=arrays, noise=st.binary(min_size=1, max_size=64), at=st.integers(0, 10_000))
def test_a_corrupted_frame_is_refused_or_decoded_never_a_crash(
    a: dict,
    noise: bytes,  # type: ignore[type-arg]
    at: int,
) -> None:
    frame = bytearray(encode("x", {}, a))
    i = at % len(frame)
    frame[i : i + len(noise)] = noise
    with contextlib.suppress(WireError):
        FrameReader().feed(bytes(frame))


def test_frames_split_anywhere_reassemble_in_order() -> None:
    frames = [encode("a", {"i": i}, {"v": np.arange(i, dtype=np.float64)}) for i in range(20)]
    stream = b"".join(frames)
    reader = FrameReader()
    got = []
    for i in range(0, len(stream), 7):
        got += reader.feed(stream[i : i + 7])
    assert [m.fields["i"] for m in got] == list(range(20)) and reader.pending_bytes == 0
    np.testing.assert_array_equal(got[5].arrays["v"], np.arange(5.0))


def test_malformed_frames_name_what_is_wrong() -> None:
    with pytest.raises(WireError, match="magic"):
        FrameReader().feed(b"XXXX" + struct.pack("<II", 0, 0))
    with pytest.raises(WireError, match="too large"):
        FrameReader().feed(MAGIC + struct.pack("<II", 10, MAX_PAYLOAD_BYTES + 1))

    def frame(header: object, payload: bytes = b"") -> bytes:
        h = json.dumps(header).encode()
        return MAGIC + struct.pack("<II", len(h), len(payload)) + h + payload

    with pytest.raises(WireError, match="JSON"):
        FrameReader().feed(MAGIC + struct.pack("<II", 3, 0) + b"{x}")
    with pytest.raises(WireError, match="kind, fields and arrays"):
        FrameReader().feed(frame({"kind": "x"}))
    with pytest.raises(WireError, match="dtype '<c16' not allowed"):
        FrameReader().feed(
            frame({"kind": "x", "fields": {}, "arrays": [["a", "<c16", [1]]]}, b"\0" * 16)
        )
    with pytest.raises(WireError, match=r"'\|O8'"):  # object arrays (pickles) never decode
        FrameReader().feed(
            frame({"kind": "x", "fields": {}, "arrays": [["a", "|O8", [1]]]}, b"\0" * 8)
        )
    with pytest.raises(WireError, match="runs past the payload"):
        FrameReader().feed(
            frame({"kind": "x", "fields": {}, "arrays": [["a", "<f8", [4]]]}, b"\0" * 8)
        )
    with pytest.raises(WireError, match="beyond its arrays"):
        FrameReader().feed(frame({"kind": "x", "fields": {}, "arrays": []}, b"\0"))
    with pytest.raises(WireError, match="bad shape"):
        FrameReader().feed(frame({"kind": "x", "fields": {}, "arrays": [["a", "<f8", [-1]]]}))
    with pytest.raises(WireError, match="cannot be sent"):
        encode("x", {}, {"a": np.array(["text"])})


def test_observations_and_results_cross_unchanged() -> None:
    rng = np.random.default_rng(0)
    obs = Observation(
        step=12,
        t_obs_s=3.25,
        instruction="lift the green cube",
        images={
            "main": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (4, 6, 3), dtype=np.uint8),
        },
        proprio=np.linspace(0, 1, 7),
        state={
            "sim/qpos": np.arange(29.0),
            "sim/t_s": np.array(3.25),
            "target_index": np.array(2, dtype=np.int32),
        },
        privileged=object(),
    )
    rid, back = observation_from(one(observation_message(7, obs)))
    assert rid == 7 and back.step == 12 and back.t_obs_s == 3.25
    assert back.instruction == obs.instruction
    assert sorted(back.images) == ["main", "wrist"] and sorted(back.state) == sorted(obs.state)
    for cam in obs.images:
        np.testing.assert_array_equal(back.images[cam], obs.images[cam])
    np.testing.assert_array_equal(back.proprio, obs.proprio)
    np.testing.assert_array_equal(back.state["sim/qpos"], obs.state["sim/qpos"])
    assert back.state["sim/t_s"].shape == () and float(back.state["sim/t_s"]) == 3.25
    assert back.state["target_index"].dtype == np.int64  # integers travel as int64
    assert back.privileged is None  # ground truth never crosses: the worker makes its own
    actions = np.random.default_rng(1).normal(size=(8, 7))
    res = result_from(one(result_message(Result(7, "ok", actions, "", 1.0, 1.5, 0.5))))
    np.testing.assert_array_equal(res.actions, actions)
    assert (res.request_id, res.status, res.t_done_s, res.compute_s) == (7, "ok", 1.5, 0.5)
    bad = output_result(3, [[0.0] * 7], 0.0, 1.0)
    assert bad.status == "invalid" and bad.reason == "not_array" and "list" in bad.detail
    assert output_result(3, np.zeros((2, 7), dtype=complex), 0.0, 1.0).status == "invalid"
    with pytest.raises(WireError, match="lacks"):
        observation_from(one(encode("obs", {"id": 1}, {})))
    with pytest.raises(WireError, match="without actions"):
        result_from(one(encode("result", {"id": 1, "status": "ok"}, {})))


def test_the_committed_prefix_and_the_delay_cross_to_the_worker() -> None:
    committed = np.random.default_rng(2).normal(size=(3, 7))
    obs = Observation(
        step=4,
        t_obs_s=0.8,
        proprio=np.zeros(7),
        delay_steps=3,
        committed=committed,
        rolled_forward=True,
    )
    _, back = observation_from(one(observation_message(1, obs)))
    assert back.delay_steps == 3 and back.rolled_forward
    np.testing.assert_array_equal(back.committed, committed)
    # nothing committed travels as nothing
    _, plain = observation_from(one(observation_message(2, Observation(step=0, t_obs_s=0.0))))
    assert plain.committed.size == 0 and plain.delay_steps == 0 and not plain.rolled_forward
    bad = encode(
        "obs",
        {"id": 1, "step": 0, "t_obs_s": 0.0, "instruction": "", "delay_steps": -1},
        {"proprio": np.zeros(7)},
    )
    with pytest.raises(WireError, match="delay_steps must be an integer >= 0"):
        observation_from(one(bad))
    bad = encode(
        "obs",
        {"id": 1, "step": 0, "t_obs_s": 0.0, "instruction": ""},
        {"proprio": np.zeros(7), "committed": np.zeros((2, 7), dtype=np.uint8)},
    )
    with pytest.raises(WireError, match="committed must be a float"):
        observation_from(one(bad))
