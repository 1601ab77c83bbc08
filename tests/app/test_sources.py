"""app.sources: the registry of observation sources, parsed by name and checked per command."""

from __future__ import annotations

import numpy as np
import pytest

from vote_ctrl.app.catalog import listing
from vote_ctrl.app.sources import (
    EMULATOR,
    OPENCV,
    SIM,
    SOURCES,
    SourceKind,
    parse_source,
    register,
)
from vote_ctrl.errors import VoteCtrlError


def test_each_form_parses_to_its_kind() -> None:
    assert parse_source("emulator", "k", "hw").kind is EMULATOR
    cam = parse_source("opencv:/dev/video2", "k", "hw")
    assert cam.kind is OPENCV and cam.device == "/dev/video2" and cam.sees
    assert parse_source("opencv:0", "k", "hw").device == "0"
    none = parse_source("none", "k", "hw")
    assert not none.sees and none.kind.opener is None
    assert SIM.renders and EMULATOR.renders and not OPENCV.renders


@pytest.mark.parametrize("text", ["usb:0", "opencv", "opencv:", "emulator:1", "none:x", ""])
def test_a_malformed_source_names_the_key_and_the_forms(text: str) -> None:
    with pytest.raises(VoteCtrlError) as e:
        parse_source(text, "hw.wrist_camera", "hw")
    assert str(e.value) == (
        f"hw.wrist_camera = {text!r}: expected one of emulator, opencv:DEVICE, none"
    )


def test_a_source_of_another_command_is_refused() -> None:
    with pytest.raises(VoteCtrlError, match="is for sim, eval, collect, bench; hw takes"):
        parse_source("sim", "hw.policy_camera", "hw")
    with pytest.raises(VoteCtrlError, match=r"sim takes sim$"):
        parse_source("emulator", "k", "sim")


def test_a_kind_without_a_device_has_nothing_to_open() -> None:
    with pytest.raises(VoteCtrlError, match="no device to open"):
        parse_source("emulator", "k", "hw").open((64, 64), "main")


class _Still:
    """A device that always shows one grey frame of the asked size."""

    def __init__(self, device: str, size: tuple[int, int] | None, name: str) -> None:
        self.label = f"still:{device}"
        self.image = np.full((*(size or (4, 4)), 3), int(device), dtype=np.uint8)

    def latest(self) -> tuple[np.ndarray, float]:
        return self.image, 0.0

    def close(self) -> None:
        pass


def test_a_registered_kind_is_parsed_opened_and_listed() -> None:
    kind = SourceKind("still", "a still frame", ("hw",), opener=_Still)
    register(kind)
    try:
        with pytest.raises(ValueError, match="registered already"):
            register(kind)
        cam = parse_source("still:7", "hw.policy_camera", "hw").open((2, 3), "main")
        image, _ = cam.latest()
        assert image.shape == (2, 3, 3) and int(image[0, 0, 0]) == 7
        assert "still:DEVICE" in listing("sources")
        with pytest.raises(VoteCtrlError, match="opencv:DEVICE, none, still:DEVICE"):
            parse_source("nope", "k", "hw")
    finally:
        del SOURCES["still"]


def test_list_sources_names_every_kind_with_its_commands() -> None:
    lines = listing("sources").splitlines()
    assert [line.split()[0] for line in lines] == ["sim", "emulator", "opencv:DEVICE", "none"]
    assert lines[0].endswith("(sim, eval, collect, bench)") and lines[2].endswith("(hw)")
