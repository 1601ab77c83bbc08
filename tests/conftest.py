"""Shared test set-up: headless MuJoCo; the helpers (``doubles``, ``cli_runner``, ``watch``,
``peers``, ``emulated_bus``, ``vote_fixtures``) imported one way, by their bare names; the
shipped WidowX policy served on loopback for the remote-policy, serve, app and hw tests."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "policy"))

if TYPE_CHECKING:
    from vote_ctrl.serve.openpi import OpenpiServer
    from vote_ctrl.serve.policy import ServedPolicy

CKPT = Path(__file__).resolve().parents[1] / "robots" / "widowx" / "policies" / "pick_cube"


@pytest.fixture(scope="session")
def served() -> ServedPolicy:
    from vote_ctrl.serve.policy import ServedPolicy

    policy = ServedPolicy(CKPT, robot="widowx", task="pick_cube")
    policy.warm_up()
    return policy


@pytest.fixture
def openpi_server(served: ServedPolicy) -> Iterator[OpenpiServer]:
    from vote_ctrl.serve.openpi import OpenpiServer

    with OpenpiServer(served, port=0) as server:
        yield server
