"""The message format between the control process and the policy worker: a small JSON header
and raw numpy arrays, never pickle.

One frame on the byte stream (a pipe)::

    magic  b"VCW1"                      4 bytes
    header_len, payload_len             2 x uint32, little-endian
    header                              UTF-8 JSON object, header_len bytes:
                                        {"kind": str, "fields": {str: JSON value},
                                         "arrays": [[name, dtype, shape], ...]}
    payload                             the arrays' bytes, C order, one after the other

``dtype`` is one of :data:`DTYPES` (little-endian float64/float32/int64, uint8, bool): no
object arrays, nothing executable. A decoder checks every size against the header and the
limits before it allocates anything; a malformed frame raises :class:`WireError` naming what
was wrong, and the stream is not trusted after that.

:func:`observation_message` / :func:`observation_from` carry an
:class:`~vote_ctrl.policy.base.Observation` (step, time, instruction in the header; proprio,
images and state arrays in the payload); :class:`Result` is one answer of the policy.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation

MAGIC = b"VCW1"
_PREFIX = struct.Struct("<4sII")
PREFIX_BYTES = _PREFIX.size
MAX_HEADER_BYTES = 64 * 1024
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
"""A frame larger than this is refused (a 1024 x 1024 RGB image is 3 MiB)."""
MAX_ARRAYS = 256
MAX_NDIM = 8
DTYPES: dict[str, np.dtype[Any]] = {
    "<f8": np.dtype("<f8"),
    "<f4": np.dtype("<f4"),
    "<i8": np.dtype("<i8"),
    "|u1": np.dtype("|u1"),
    "|b1": np.dtype("|b1"),
}
IMAGE = "image/"
STATE = "state/"
PROPRIO = "proprio"
COMMITTED = "committed"


class WireError(VoteCtrlError):
    """A frame that is not a valid message (bad magic, sizes, JSON, dtype, shape)."""


@dataclass(frozen=True)
class Message:
    """A decoded frame: ``kind``, JSON ``fields`` and named arrays (read-only views)."""

    kind: str
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def encode(
    kind: str,
    fields: Mapping[str, Any] | None = None,
    arrays: Mapping[str, np.ndarray] | None = None,
) -> bytes:
    """One frame. Arrays are converted to a :data:`DTYPES` dtype (float64 stays float64)."""
    specs: list[list[Any]] = []
    chunks: list[bytes] = []
    for name, value in (arrays or {}).items():
        arr = np.asarray(value)
        if arr.dtype.kind in "iu" and arr.dtype != np.uint8:
            arr = arr.astype("<i8")  # every integer array travels as int64
        key = arr.dtype.newbyteorder("<").str if arr.dtype.kind == "f" else arr.dtype.str
        if key not in DTYPES:
            raise WireError(
                f"array {name!r}: dtype {arr.dtype} cannot be sent (allowed: {', '.join(DTYPES)})"
            )
        arr = np.asarray(arr, dtype=DTYPES[key], order="C")  # (ascontiguousarray makes 0-d 1-d)
        specs.append([name, key, list(arr.shape)])
        chunks.append(arr.tobytes())
    header = json.dumps(
        {"kind": kind, "fields": dict(fields or {}), "arrays": specs},
        separators=(",", ":"),
        allow_nan=False,
    ).encode()
    payload = b"".join(chunks)
    if len(header) > MAX_HEADER_BYTES or len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(
            f"{kind} message too large: header {len(header)} B, payload "
            f"{len(payload)} B (limits {MAX_HEADER_BYTES}, {MAX_PAYLOAD_BYTES})"
        )
    return _PREFIX.pack(MAGIC, len(header), len(payload)) + header + payload


def frame_sizes(prefix: bytes) -> tuple[int, int]:
    """``(header_len, payload_len)`` from the first :data:`PREFIX_BYTES` bytes of a frame."""
    magic, h, p = _PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise WireError(
            f"bad frame magic {magic!r} (expected {MAGIC!r}): not a vote-ctrl "
            "worker stream, or out of step"
        )
    if h > MAX_HEADER_BYTES or p > MAX_PAYLOAD_BYTES:
        raise WireError(f"frame too large: header {h} B, payload {p} B")
    return h, p


def _shape(name: str, value: Any) -> tuple[int, ...]:
    if (
        not isinstance(value, list)
        or len(value) > MAX_NDIM
        or not all(
            isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_PAYLOAD_BYTES
            for d in value
        )
    ):
        raise WireError(f"array {name!r}: bad shape {value!r}")
    return tuple(value)


def decode(header: bytes, payload: bytes) -> Message:
    """The message of one frame's header and payload (see the module docstring)."""
    try:
        head = json.loads(header.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"frame header is not UTF-8 JSON: {exc}") from None
    if not isinstance(head, dict) or set(head) != {"kind", "fields", "arrays"}:
        raise WireError("frame header must be an object with kind, fields and arrays")
    kind, fields, specs = head["kind"], head["fields"], head["arrays"]
    if not isinstance(kind, str) or not isinstance(fields, dict) or not isinstance(specs, list):
        raise WireError("frame header: kind must be a string, fields an object, arrays a list")
    if len(specs) > MAX_ARRAYS:
        raise WireError(f"frame holds {len(specs)} arrays (at most {MAX_ARRAYS})")
    arrays: dict[str, np.ndarray] = {}
    offset = 0
    for spec in specs:
        if not (
            isinstance(spec, list)
            and len(spec) == 3
            and isinstance(spec[0], str)
            and isinstance(spec[1], str)
        ):
            raise WireError(f"bad array description {spec!r}")
        name, key, shape = spec[0], spec[1], _shape(spec[0], spec[2])
        if key not in DTYPES:
            raise WireError(f"array {name!r}: dtype {key!r} not allowed")
        if name in arrays:
            raise WireError(f"array {name!r} appears twice")
        dtype = DTYPES[key]
        nbytes = math.prod(shape) * dtype.itemsize
        if offset + nbytes > len(payload):
            raise WireError(
                f"array {name!r} {list(shape)} runs past the payload ({len(payload)} B)"
            )
        arr = np.frombuffer(payload, dtype=dtype, count=math.prod(shape), offset=offset)
        arrays[name] = arr.reshape(shape)
        offset += nbytes
    if offset != len(payload):
        raise WireError(f"payload has {len(payload) - offset} B beyond its arrays")
    return Message(kind, fields, arrays)


class FrameReader:
    """Reassembles frames from chunks of a byte stream (``feed`` what ``os.read`` returned)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Message]:
        """Every complete message in the stream so far; WireError on a malformed frame."""
        self._buf += data
        out: list[Message] = []
        while len(self._buf) >= PREFIX_BYTES:
            h, p = frame_sizes(bytes(self._buf[:PREFIX_BYTES]))
            end = PREFIX_BYTES + h + p
            if len(self._buf) < end:
                break
            frame = bytes(self._buf[PREFIX_BYTES:end])
            del self._buf[:end]
            out.append(decode(frame[:h], frame[h:]))
        return out

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)


# -- what crosses the boundary -----------------------------------------------------------------


def observation_message(request_id: int, obs: Observation, *, kind: str = "obs") -> bytes:
    """An ``obs`` message (or another ``kind`` carrying an observation, e.g. ``warm``):
    request id, step, time and instruction in the header; proprio, the images
    (``image/<camera>``) and the state arrays (``state/<name>``) in the payload. The
    privileged state never crosses: the worker makes it from the state."""
    arrays: dict[str, np.ndarray] = {PROPRIO: np.asarray(obs.proprio, dtype=np.float64)}
    if obs.committed.size:
        arrays[COMMITTED] = np.asarray(obs.committed, dtype=np.float64)
    for name, value in obs.images.items():
        arrays[IMAGE + name] = value
    for name, value in obs.state.items():
        arrays[STATE + name] = value
    return encode(
        kind,
        {
            "id": request_id,
            "step": int(obs.step),
            "t_obs_s": float(obs.t_obs_s),
            "instruction": obs.instruction,
            "delay_steps": int(obs.delay_steps),
            "rolled_forward": bool(obs.rolled_forward),
        },
        arrays,
    )


def observation_from(msg: Message) -> tuple[int, Observation]:
    """``(request id, observation)`` of an ``obs`` message; WireError naming a missing or
    wrongly typed field."""
    f = msg.fields
    try:
        rid, step, t_obs, text = f["id"], f["step"], f["t_obs_s"], f["instruction"]
        proprio = msg.arrays[PROPRIO]
    except KeyError as exc:
        raise WireError(f"obs message lacks {exc}") from None
    if not (
        isinstance(rid, int)
        and isinstance(step, int)
        and isinstance(t_obs, int | float)
        and isinstance(text, str)
    ):
        raise WireError(
            "obs message: id and step must be integers, t_obs_s a number, instruction a string"
        )
    delay, rolled = f.get("delay_steps", 0), f.get("rolled_forward", False)
    if not isinstance(delay, int) or isinstance(delay, bool) or delay < 0:
        raise WireError(f"obs message: delay_steps must be an integer >= 0, got {delay!r}")
    if not isinstance(rolled, bool):
        raise WireError(f"obs message: rolled_forward must be a boolean, got {rolled!r}")
    committed = msg.arrays.get(COMMITTED, np.zeros((0, 0)))
    if committed.ndim != 2 or not np.issubdtype(committed.dtype, np.floating):
        raise WireError(
            f"obs message: committed must be a float [n, d] array, got {committed.shape}"
        )
    images = {k[len(IMAGE) :]: v for k, v in msg.arrays.items() if k.startswith(IMAGE)}
    state = {k[len(STATE) :]: v for k, v in msg.arrays.items() if k.startswith(STATE)}
    return rid, Observation(
        step=step,
        t_obs_s=float(t_obs),
        instruction=text,
        images=images,
        proprio=proprio,
        state=state,
        delay_steps=delay,
        committed=committed,
        rolled_forward=rolled,
    )


@dataclass(frozen=True)
class Result:
    """One answer of the policy side for request ``request_id``.

    ``status``: ``ok`` (``actions`` set, not yet validated), ``error`` (the policy raised;
    ``detail`` says what), ``invalid`` (its output is not a real-valued numpy array:
    ``reason`` ``not_array``), ``superseded`` (a newer observation replaced it before it ran).
    Times are ``time.perf_counter()`` seconds of the process that ran it (CLOCK_MONOTONIC on
    Linux: one time axis for every process of the machine, the WallClock's).
    """

    request_id: int
    status: str
    actions: np.ndarray | None = None
    detail: str = ""
    t_start_s: float = math.nan
    t_done_s: float = math.nan
    compute_s: float = 0.0
    reason: str = ""
    server_s: float = math.nan
    """A remote policy's own inference time as its server reports it, s (NaN: none)."""


RESULT_STATUSES = ("ok", "error", "invalid", "superseded")


def output_result(
    request_id: int,
    actions: object,
    t_start_s: float,
    t_done_s: float,
    server_s: float = math.nan,
) -> Result:
    """The result of a host's output, checked the same way wherever it ran: a real-valued
    numpy array is ``ok`` (shape and values are the planner's to judge), anything else is
    ``invalid`` (``not_array``) and never crosses the wire."""
    compute = t_done_s - t_start_s
    if (
        not isinstance(actions, np.ndarray)
        or not (np.issubdtype(actions.dtype, np.number) or actions.dtype == np.bool_)
        or (np.iscomplexobj(actions))
    ):
        got = (
            f"dtype {actions.dtype}" if isinstance(actions, np.ndarray) else type(actions).__name__
        )
        return Result(
            request_id,
            "invalid",
            None,
            f"expected a real numpy array, got {got}",
            t_start_s,
            t_done_s,
            compute,
            "not_array",
            server_s,
        )
    return Result(request_id, "ok", actions, "", t_start_s, t_done_s, compute, "", server_s)


def result_message(res: Result) -> bytes:
    arrays = {"actions": res.actions} if res.actions is not None else {}
    return encode(
        "result",
        {
            "id": res.request_id,
            "status": res.status,
            "detail": res.detail,
            "reason": res.reason,
            "t_start_s": _finite(res.t_start_s),
            "t_done_s": _finite(res.t_done_s),
            "compute_s": _finite(res.compute_s),
            "server_s": _finite(res.server_s),
        },
        arrays,
    )


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _time(value: Any) -> float:
    return float(value) if isinstance(value, int | float) else math.nan


def result_from(msg: Message) -> Result:
    """The :class:`Result` of a ``result`` message; WireError when malformed."""
    f = msg.fields
    rid, status, detail = f.get("id"), f.get("status"), f.get("detail", "")
    reason = f.get("reason", "")
    if (
        not isinstance(rid, int)
        or status not in RESULT_STATUSES
        or not isinstance(detail, str)
        or not isinstance(reason, str)
    ):
        raise WireError(f"bad result message fields {sorted(f)}")
    actions = msg.arrays.get("actions")
    if status == "ok" and actions is None:
        raise WireError("an ok result without actions")
    return Result(
        rid,
        status,
        actions,
        detail,
        _time(f.get("t_start_s")),
        _time(f.get("t_done_s")),
        _time(f.get("compute_s")),
        reason,
        _time(f.get("server_s")),
    )
