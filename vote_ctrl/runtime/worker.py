"""The policy worker process: runs a :class:`~vote_ctrl.runtime.host.PolicyHost` (the policy
and, in simulation, the rendering of its camera images) beside the control process.

Started by :class:`vote_ctrl.runtime.inference.ProcessInference` as
``python -m vote_ctrl.runtime.worker FD_IN FD_OUT`` with two inherited pipe ends; it speaks the
frames of :mod:`vote_ctrl.runtime.wire`:

=========== ======================== ============================================================
from parent fields                   the worker
=========== ======================== ============================================================
``setup``   host (HostSpec), cpus    pins itself, builds the host; replies ``ready`` (chunk
                                     size, pid, cpus) or ``fatal`` (the error)
``reset``   episode                  ``host.reset``; replies ``reset_done`` (error or "")
``warm``    an observation           ``host.warm_up``; replies ``warm_done`` (error or "")
``obs``     an observation (id)      ``host.infer``; replies ``result`` (ok + actions, error)
``stop``                             exits 0
=========== ======================== ============================================================

Latest wins: before each inference the worker drains the pipe; of several waiting ``obs``
messages only the newest runs, the others are answered ``superseded``. A ``reset`` drops a
waiting observation of the old episode the same way.

Signals: the worker ignores SIGINT (Ctrl-C reaches the whole foreground process group; the
control process decides when the worker stops) and runs in its own session; it dies with its
parent (``PR_SET_PDEATHSIG``) and exits when the parent's end of the pipe closes.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import time
import traceback
from typing import Any

from vote_ctrl.runtime.host import HostSpec, PolicyHost, describe_error, infer_result
from vote_ctrl.runtime.pipe import Channel, ChannelClosed
from vote_ctrl.runtime.wire import (
    Message,
    Result,
    WireError,
    encode,
    observation_from,
    result_message,
)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except OSError:  # not Linux: the closed pipe still ends the worker
        pass


def _pin(cpus: Any) -> list[int] | None:
    if not cpus or not hasattr(os, "sched_setaffinity"):
        return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    os.sched_setaffinity(0, [int(c) for c in cpus])
    return sorted(os.sched_getaffinity(0))


def _infer(host: PolicyHost, rid: int, msg: Message) -> Result:
    t0 = time.perf_counter()
    try:
        _, obs = observation_from(msg)
    except Exception as exc:  # a bad frame is reported, the worker keeps serving
        t1 = time.perf_counter()
        return Result(rid, "error", None, describe_error(exc), t0, t1, t1 - t0)
    return infer_result(host, rid, obs)


def _result_frame(res: Result) -> bytes:
    """The frame of ``res``; a policy output that cannot be sent (not numbers, too large) is
    answered as an error naming why (the control side would reject it anyway)."""
    try:
        return result_message(res)
    except (WireError, TypeError, ValueError) as exc:
        return result_message(
            Result(
                res.request_id,
                "error",
                None,
                f"policy output cannot be sent: {exc}",
                res.t_start_s,
                res.t_done_s,
                res.compute_s,
            )
        )


def serve(channel: Channel, host: PolicyHost) -> None:
    """Answer messages until ``stop`` or the parent closes the pipe."""
    pending: Message | None = None
    while True:
        first = channel.recv(None)
        batch = [first, *channel.poll()] if first is not None else channel.poll()
        for msg in batch:
            kind = msg.kind
            if kind == "obs":
                if pending is not None:
                    channel.send(result_message(Result(int(pending.fields["id"]), "superseded")))
                pending = msg
            elif kind == "reset":
                if pending is not None:
                    channel.send(result_message(Result(int(pending.fields["id"]), "superseded")))
                    pending = None
                try:
                    host.reset(msg.fields.get("episode") or {})
                    err = ""
                except Exception as exc:
                    err = describe_error(exc)
                channel.send(encode("reset_done", {"error": err}))
            elif kind == "warm":
                try:
                    _, obs = observation_from(msg)
                    host.warm_up(obs)
                    err = ""
                except Exception as exc:
                    err = describe_error(exc)
                channel.send(encode("warm_done", {"error": err}))
            elif kind == "stop":
                return
            else:
                channel.send(encode("fatal", {"error": f"unknown message kind {kind!r}"}))
                return
        if pending is not None:
            msg, pending = pending, None
            channel.send(_result_frame(_infer(host, int(msg.fields["id"]), msg)))


TRACEBACK_ENV = "VOTE_CTRL_TRACEBACK"
"""Set (to anything) to have the worker print the stack of a policy that cannot start."""


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m vote_ctrl.runtime.worker FD_IN FD_OUT", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    channel = Channel(int(args[0]), int(args[1]))
    host: PolicyHost | None = None
    try:
        setup = channel.recv(None)
        if setup is None or setup.kind != "setup":
            return 2
        try:
            cpus = _pin(setup.fields.get("cpus"))
            host = HostSpec.from_json(setup.fields.get("host")).build()
            channel.send(
                encode(
                    "ready", {"chunk_size": int(host.chunk_size), "pid": os.getpid(), "cpus": cpus}
                )
            )
        except Exception as exc:
            # the control process prints the one line; the stack only when asked for
            if os.environ.get(TRACEBACK_ENV):
                traceback.print_exc(file=sys.stderr)
            channel.send(encode("fatal", {"error": describe_error(exc)}))
            return 1
        serve(channel, host)
        return 0
    except ChannelClosed:
        return 0  # the control process went away: nothing left to serve
    finally:
        if host is not None:
            try:
                host.close()
            except Exception as exc:
                print(f"vote-ctrl worker: host.close() failed: {exc}", file=sys.stderr)
        channel.close()


if __name__ == "__main__":
    sys.exit(main())
