"""Observation sources by name: where a run's policy gets what it sees besides the joints.

A source is named in the configuration (``hw.policy_camera``, ``hw.wrist_camera``,
``--camera``) and looked up here, in one registry that every command checks against:

- ``sim``: the simulated scene, rendered where the policy runs (the worker) from the state
  snapshot each observation carries; what ``sim``, ``eval`` and ``collect`` use.
- ``emulator``: an emulated arm's scene (``vote-ctrl emulate --task``): its state snapshot,
  fetched over the emulator's scene link, rendered the same way (``hw`` on an emulator).
- ``opencv:DEVICE``: an OpenCV camera (``/dev/video0``, an index, a video file); its newest
  frame travels in the observation, resized to the policy's image size (``hw``).
- ``none``: no camera; a policy that sees one is refused before anything moves.

A remote policy takes its images from whichever of these the run has. A new kind is one
:func:`register` call: a name, what it is, the commands that take it and, for a device, how to
open one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from vote_ctrl.drivers.camera import OpenCVCamera
from vote_ctrl.errors import VoteCtrlError


class Camera(Protocol):
    """An opened device source: the newest image and its age."""

    label: str

    def latest(self) -> tuple[npt.NDArray[np.uint8], float]:
        """The newest image ``[H, W, 3]`` uint8 RGB and its age, s."""
        ...

    def close(self) -> None: ...


Opener = Callable[[str, "tuple[int, int] | None", str], Camera]
"""``(device, (height, width) or None for the device's own, name) -> Camera``."""


@dataclass(frozen=True)
class SourceKind:
    """One registered kind of source.

    Attributes:
        name: the name, or the prefix before ``:DEVICE`` when ``opener`` is set.
        summary: what it is, for ``vote-ctrl list sources`` and errors.
        commands: the commands that take it.
        renders: the policy's images are rendered from a scene state where the policy runs.
        opener: opens a device (``name:DEVICE`` forms); None: nothing to open here.
    """

    name: str
    summary: str
    commands: tuple[str, ...]
    renders: bool = False
    opener: Opener | None = None

    @property
    def form(self) -> str:
        """How it is written: ``name`` or ``name:DEVICE``."""
        return f"{self.name}:DEVICE" if self.opener is not None else self.name


@dataclass(frozen=True)
class Source:
    """A parsed source: its kind and, for a device kind, the device."""

    kind: SourceKind
    device: str = ""

    @property
    def name(self) -> str:
        return self.kind.name

    @property
    def sees(self) -> bool:
        """Whether the policy gets images from it."""
        return self.kind.name != NONE

    def open(self, size: tuple[int, int] | None, name: str) -> Camera:
        """Open a device source (``size``: ``(height, width)``; None: the device's own)."""
        if self.kind.opener is None:
            raise VoteCtrlError(f"source {self.kind.name!r} has no device to open")
        return self.kind.opener(self.device, size, name)


SOURCES: dict[str, SourceKind] = {}
"""The registry: name -> kind, in registration order."""


def register(kind: SourceKind) -> SourceKind:
    """Add a kind to the registry (a name is registered once)."""
    if kind.name in SOURCES:
        raise ValueError(f"observation source {kind.name!r} is registered already")
    SOURCES[kind.name] = kind
    return kind


SIM = register(
    SourceKind(
        "sim",
        "the simulated scene, rendered where the policy runs",
        ("sim", "eval", "collect", "bench"),
        renders=True,
    )
)
EMULATOR = register(
    SourceKind(
        "emulator",
        "an emulated arm's scene (vote-ctrl emulate --task), rendered where the policy runs",
        ("hw",),
        renders=True,
    )
)
OPENCV = register(
    SourceKind(
        "opencv",
        "an OpenCV camera: /dev/videoN, a device index or a video file",
        ("hw",),
        opener=OpenCVCamera,
    )
)
NONE = "none"
register(SourceKind(NONE, "no camera (a policy that sees one is refused)", ("hw",)))


def parse_source(text: str, key: str, command: str) -> Source:
    """The source ``text`` names, checked against the registry and ``command`` (``key``
    names the setting in errors)."""
    name, colon, device = text.partition(":")
    kind = SOURCES.get(name)
    if kind is None or (kind.opener is not None) != bool(colon) or (colon and not device):
        forms = ", ".join(k.form for k in SOURCES.values() if command in k.commands)
        raise VoteCtrlError(f"{key} = {text!r}: expected one of {forms}")
    if command not in kind.commands:
        takes = ", ".join(k.form for k in SOURCES.values() if command in k.commands)
        raise VoteCtrlError(
            f"{key} = {text!r}: {kind.summary} is for {', '.join(kind.commands)}; "
            f"{command} takes {takes}"
        )
    return Source(kind, device)


def source_rows() -> list[tuple[str, str]]:
    """``vote-ctrl list sources``: each kind's form and what it is, with its commands."""
    return [(k.form, f"{k.summary} ({', '.join(k.commands)})") for k in SOURCES.values()]


__all__ = [
    "EMULATOR",
    "NONE",
    "OPENCV",
    "SIM",
    "SOURCES",
    "Camera",
    "Source",
    "SourceKind",
    "parse_source",
    "register",
    "source_rows",
]
