"""``vote-ctrl emulate`` in a child process, ready when it says so.

The bench (``vote-ctrl bench can``) and the cross-process tests start an emulator and then
talk to it over a bus. Sleeping a fixed time after the start is a guess that a loaded machine
loses; polling the bus hides a child that died. :class:`EmulatorProcess` waits for the
emulator's ready banner on its stderr (printed once its bus and firmware threads run), keeps
reading stderr so the pipe never fills and blocks the child, and names the child's last words
when it exits before it is ready.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.errors import VoteCtrlError

READY_MARK = "Ctrl-C stops"
"""The end of ``vote-ctrl emulate``'s ready banner (``vote_ctrl.emulate.app`` prints it)."""
READY_TIMEOUT_S = 120.0
"""Longest wait for the banner, s: the child imports MuJoCo and Pinocchio first."""
_PORT_RE = re.compile(r" on (/\S+?)(?: \(link (.+?)\))?; ")
"""A DYNAMIXEL emulator's banner: `` on /dev/pts/N (link PATH); ``."""


class EmulatorStartError(VoteCtrlError):
    """The emulator process exited, or said nothing, before it was ready."""


def emulate_argv(
    robot: str,
    interface: str = "",
    channel: str = "",
    *,
    port: str | Path | None = None,
    baud: int | None = None,
    bus: CanConfig | None = None,
    duration_s: float | None = None,
    task: str | None = None,
    scene_port: int | None = None,
    faults: Sequence[str] = (),
    json: bool = False,
) -> list[str]:
    """The ``vote-ctrl emulate`` command line for ``robot`` on ``interface``/``channel`` (a
    CAN arm) or with a link to its pty at ``port`` (a DYNAMIXEL arm; ``baud``: the bus's
    rate, None the robot's).

    ``bus``: a driver's ``[can]`` whose bit rates and FD setting the emulator's wire timeline
    must model too (None: the robot's own, as ``vote-ctrl hw`` uses them).
    """
    cmd = [sys.executable, "-m", "vote_ctrl.cli", "emulate", "--robot", robot]
    if interface:
        cmd += ["--interface", interface]
    if channel:
        cmd += ["--can", channel]
    if port is not None:
        cmd += ["--port", str(port)]
    if baud is not None:
        cmd += ["--set", f"dynamixel.baud={baud}"]
    if bus is not None:
        cmd += ["--set", f"can.fd={str(bus.fd).lower()}", "--set", f"can.bitrate={bus.bitrate}"]
        cmd += ["--set", f"can.data_bitrate={bus.data_bitrate}"]
    if duration_s is not None:
        cmd += ["--seconds", f"{duration_s:g}"]
    if task is not None:
        cmd += ["--task", task]
    if scene_port is not None:
        cmd += ["--scene-port", str(scene_port)]
    for f in faults:
        cmd += ["--fault", f]
    if json:
        cmd.append("--json")
    return cmd


def dxl_emulate_argv(
    robot: str,
    port: str | Path,
    *,
    baud: int | None = None,
    duration_s: float | None = None,
    task: str | None = None,
    scene_port: int | None = None,
    faults: Sequence[str] = (),
    json: bool = False,
) -> list[str]:
    """The ``vote-ctrl emulate`` command line of a DYNAMIXEL arm with a link to its pty at
    ``port`` (see :func:`emulate_argv`)."""
    return emulate_argv(
        robot,
        port=port,
        baud=baud,
        duration_s=duration_s,
        task=task,
        scene_port=scene_port,
        faults=faults,
        json=json,
    )


def banner_port(line: str) -> tuple[str, str | None] | None:
    """(pty, link or None) from a DYNAMIXEL emulator's ready banner; None if it names none."""
    m = _PORT_RE.search(line)
    return (m.group(1), m.group(2)) if m else None


class EmulatorProcess:
    """A running ``vote-ctrl emulate`` child (a context manager: ready on enter, stopped on
    exit).

    Args:
        cmd: its command line (:func:`emulate_argv`).
        cwd: its working directory (None: this process's).
        ready_timeout_s: longest wait for the ready banner, s.
    """

    def __init__(
        self, cmd: list[str], *, cwd: Path | None = None, ready_timeout_s: float = READY_TIMEOUT_S
    ) -> None:
        self.cmd = cmd
        self.cwd = cwd
        self.ready_timeout_s = ready_timeout_s
        self.returncode: int | None = None
        self.stdout = ""
        self.port: str | None = None
        """A DYNAMIXEL emulator's port from its banner: the link when it made one, else its
        pty (None: a CAN emulator, or not ready yet)."""
        self.pty: str | None = None
        """A DYNAMIXEL emulator's pty slave (/dev/pts/N) from its banner."""
        self._lines: deque[str] = deque(maxlen=200)
        self._ready = threading.Event()
        self._banner = False
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    @property
    def stderr(self) -> str:
        """What the child printed on stderr so far (its last 200 lines)."""
        return "".join(self._lines)

    @property
    def running(self) -> bool:
        """The child was started and has not exited."""
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> EmulatorProcess:
        """Start the child and wait until it is ready; :class:`EmulatorStartError` naming its
        stderr when it exits or stays silent first (the child is stopped then)."""
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self._proc = subprocess.Popen(
            self.cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=self.cwd,
            env=env,
        )
        self._reader = threading.Thread(target=self._read, name="emulator-stderr", daemon=True)
        self._reader.start()
        closed = self._ready.wait(self.ready_timeout_s)
        if not self._banner:
            code = None
            if closed:  # stderr ended without the banner: the child is exiting
                with contextlib.suppress(subprocess.TimeoutExpired):
                    code = self._proc.wait(timeout=10.0)
            why = (
                f"was not ready within {self.ready_timeout_s:g} s"
                if code is None
                else f"exited with code {code} before it was ready"
            )
            self.stop()
            tail = self.stderr.strip()[-2000:] or "(nothing on stderr)"
            raise EmulatorStartError(f"vote-ctrl emulate {why}: {tail}")
        return self

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stderr is not None
        for line in self._proc.stderr:
            self._lines.append(line)
            if READY_MARK in line:
                found = banner_port(line)
                if found is not None:
                    self.pty, link = found
                    self.port = link or self.pty
                self._banner = True
                self._ready.set()
        self._ready.set()  # EOF: the child is gone

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 20.0) -> int:
        """Ask the child to stop (``sig``; SIGINT: it disables and prints its stats), wait up to
        ``timeout_s``, then kill it; its exit code."""
        proc = self._proc
        if proc is None:
            raise RuntimeError("the emulator was never started")
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if self._reader is not None:
            self._reader.join(timeout=5.0)
        assert proc.stdout is not None
        self.stdout = proc.stdout.read()
        proc.stdout.close()
        self.returncode = proc.returncode
        return proc.returncode

    def __enter__(self) -> EmulatorProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._proc is not None and self.returncode is None:
            self.stop()
