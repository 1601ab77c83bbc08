"""The committed prefix over the openpi wire: our server advertises a prefix-conditioned
checkpoint in its metadata, our client then sends the prefix under that key, and the chunk
continues it; openpi's own client (no prefix) is served exactly as before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from peers import openpi_observation
from vote_fixtures import INSTRUCTIONS, TINY_ARCH, write_dataset

from vote_ctrl.policy.base import Observation
from vote_ctrl.policy.remote.client import RemoteError, RemotePolicy, parse_endpoint, server_info
from vote_ctrl.policy.remote.openpi import OpenpiTransport
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.policy.vote.train import TrainConfig, train
from vote_ctrl.serve.openpi import OpenpiServer
from vote_ctrl.serve.policy import COMMITTED_KEY, ServedPolicy

pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)


@pytest.fixture(scope="module")
def conditioned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cond")
    data = write_dataset(root / "ds", episodes=4, length=12)
    cfg = TrainConfig.from_flat(
        dataset=str(data),
        out_dir=str(root / "out"),
        chunk_size=4,
        max_delay=2,
        steps=4,
        batch_size=8,
        val_every=4,
        save_every=4,
        **TINY_ARCH,
    )
    return train(cfg).last


def _obs(seed: int, committed: np.ndarray | None = None) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        0,
        0.0,
        INSTRUCTIONS[0],
        {"main": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)},
        rng.uniform(-0.5, 0.5, 7),
        committed=np.zeros((0, 0)) if committed is None else committed,
    )


def test_the_prefix_crosses_and_the_chunk_continues_it(conditioned: Path) -> None:
    served = ServedPolicy(conditioned)
    meta = served.metadata()
    assert meta["committed_key"] == COMMITTED_KEY and meta["max_delay"] == 2
    prefix = np.array([[0.01, -0.01, 0.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.01, 0.0, 0, 0, 0, 0.0]])
    remote = RemoteConfig(wrist_image_key="")
    with OpenpiServer(served, port=0) as server:
        ep = parse_endpoint(f"ws://127.0.0.1:{server.port}")
        client = RemotePolicy(OpenpiTransport(ep, remote), remote)
        try:
            assert client.info_.committed_key == COMMITTED_KEY
            with_prefix = client.predict(_obs(1, prefix))
            without = client.predict(_obs(1))
        finally:
            client.close()
        # the server's chunk starts with the committed actions it was sent (float32 wire)
        np.testing.assert_allclose(with_prefix[:2], prefix, atol=1e-6)
        assert not np.allclose(with_prefix[:2], without[:2])
        # openpi's own client sends no prefix: served as an unconditioned request
        peer = WebsocketClientPolicy("127.0.0.1", server.port)
        o = _obs(1)
        raw = openpi_observation(
            Observation(
                0,
                0.0,
                o.instruction,
                {"main": o.images["main"], "wrist": o.images["main"]},
                o.proprio,
            )
        )
        del raw["observation/wrist_image"]
        out = peer.infer(raw)["actions"]
        np.testing.assert_allclose(out, without, atol=1e-5)


def test_a_bad_prefix_is_refused_by_name(conditioned: Path) -> None:
    from vote_ctrl.serve.policy import PolicyRequest, RequestError

    served = ServedPolicy(conditioned)
    o = _obs(2)
    for bad in (np.full((2, 7), np.nan), np.zeros((2, 6)), np.zeros((100, 7)), "x"):
        with pytest.raises(RequestError, match="committed: expected finite float"):
            served.check(PolicyRequest(o.images["main"], None, o.proprio, o.instruction, bad))


def test_a_server_without_the_key_is_sent_nothing_extra() -> None:
    info = server_info({"chunk_size": 8}, RemoteConfig(), "openpi")
    assert info.committed_key is None
    with pytest.raises(RemoteError, match="committed_key must be a short string"):
        server_info({"chunk_size": 8, "committed_key": 7}, RemoteConfig(), "openpi")
