"""Fixtures of the remote-policy tests: the shipped WidowX policy served on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from vote_ctrl.serve.openpi import OpenpiServer
from vote_ctrl.serve.policy import ServedPolicy

CKPT = Path(__file__).resolve().parents[2] / "robots" / "widowx" / "policies" / "pick_cube"


@pytest.fixture(scope="session")
def served() -> ServedPolicy:
    policy = ServedPolicy(CKPT, robot="widowx", task="pick_cube")
    policy.warm_up()
    return policy


@pytest.fixture
def openpi_server(served: ServedPolicy) -> Iterator[OpenpiServer]:
    with OpenpiServer(served, port=0) as server:
        yield server
