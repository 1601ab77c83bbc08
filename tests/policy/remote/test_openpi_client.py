"""Our openpi client against servers that misbehave (websockets servers written here), and the
pieces it is made of: endpoints, metadata, the action map, resize with padding (against
openpi-client's own ``image_tools``)."""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.server as ws_server
from openpi_client import image_tools
from peers import observation

from vote_ctrl.chunks import ChunkRejected
from vote_ctrl.policy.base import Observation
from vote_ctrl.policy.remote.action_map import ActionMap
from vote_ctrl.policy.remote.client import (
    RemoteError,
    RemotePolicy,
    RemoteTimeout,
    parse_endpoint,
    server_info,
    token_from_env,
)
from vote_ctrl.policy.remote.connect import connect_remote
from vote_ctrl.policy.remote.images import ImageError, as_uint8_rgb, resize_with_pad
from vote_ctrl.policy.remote.msgpack_arrays import packb, unpackb
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.robot import load_robot

META = {"chunk_size": 8, "image_size": [32, 32], "cameras": ["main"]}
CHUNK = np.tile(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], np.float32), (8, 1))

Handler = Callable[[ws_server.ServerConnection], None]


class Peer:
    """A websocket server on loopback running ``handler`` per connection."""

    def __init__(self, handler: Handler) -> None:
        self.connections = 0
        self.received: list[Any] = []

        def wrapped(ws: ws_server.ServerConnection) -> None:
            self.connections += 1
            with contextlib.suppress(websockets.exceptions.ConnectionClosed):
                handler(ws)

        self.server = ws_server.serve(wrapped, "127.0.0.1", 0, compression=None, max_size=None)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.server.socket.getsockname()[1]}"

    def close(self) -> None:
        self.server.shutdown()
        self.thread.join(5)


@pytest.fixture
def peer() -> Iterator[Callable[[Handler], Peer]]:
    made: list[Peer] = []

    def make(handler: Handler) -> Peer:
        made.append(Peer(handler))
        return made[-1]

    yield make
    for p in made:
        p.close()


def answering(answer: Callable[[dict[str, Any]], Any], meta: Any = None) -> Handler:
    """A handler sending ``meta`` then, per request, ``answer(request)`` (bytes or str are
    sent as they are, anything else msgpack-packed)."""

    def handle(ws: ws_server.ServerConnection) -> None:
        ws.send(packb(META if meta is None else meta))
        while True:
            req = unpackb(ws.recv())
            out = answer(req)
            ws.send(out if isinstance(out, bytes | str) else packb(out))

    return handle


def fast(**kw: Any) -> RemoteConfig:
    base = dict(connect_timeout_s=2.0, request_timeout_s=0.5, backoff_s=0.2, max_backoff_s=0.4)
    return RemoteConfig(**(base | kw))


def obs(size: int = 32, wrist: bool = False) -> Observation:
    rng = np.random.default_rng(0)
    images = {"main": rng.integers(0, 256, (size, size, 3), dtype=np.uint8)}
    if wrist:
        images["wrist"] = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return Observation(3, 0.6, "pick up the red cube", images, np.linspace(-0.3, 0.3, 7))


# -- a well-behaved server first -------------------------------------------------------------


def test_a_request_carries_the_configured_keys_and_the_answer_is_mapped(peer: Any) -> None:
    p = peer(answering(lambda req: (p.received.append(req), {"actions": CHUNK})[1]))
    pol = connect_remote(p.url, fast())
    assert (pol.chunk_size, pol.image_size, pol.wrist_size) == (8, (32, 32), None)
    actions = pol.predict(obs(size=48))  # resized with padding to the server's 32x32
    np.testing.assert_allclose(actions, CHUNK.astype(np.float64))
    req = p.received[0]
    assert set(req) == {"observation/image", "observation/state", "prompt"}
    assert req["observation/image"].shape == (32, 32, 3)
    assert req["observation/image"].dtype == np.uint8
    assert req["observation/state"].dtype == np.float32
    np.testing.assert_allclose(req["observation/state"], np.linspace(-0.3, 0.3, 7), atol=1e-7)
    assert req["prompt"] == "pick up the red cube"
    assert np.isnan(pol.server_infer_s)  # this server reports no timing
    assert pol.info()["answers"] == 1 and pol.info()["bytes_received"] > 0


def test_droid_keys_and_server_timing(peer: Any) -> None:
    def answer(req: dict[str, Any]) -> dict[str, Any]:
        assert set(req) == {
            "observation/exterior_image_1_left",
            "observation/wrist_image_left",
            "observation/joint_position",
            "prompt",
        }
        return {"actions": np.zeros((10, 8), np.float32), "server_timing": {"infer_ms": 42.5}}

    p = peer(answering(answer, meta={"action_horizon": 10}))
    cfg = fast(
        image_key="observation/exterior_image_1_left",
        wrist_image_key="observation/wrist_image_left",
        state_key="observation/joint_position",
        image_width=24,
        image_height=16,
        action_skip=2,
    )
    pol = connect_remote(p.url, cfg)
    assert pol.chunk_size == 8 and pol.image_size == (16, 24) and pol.wrist_size == (16, 24)
    assert pol.predict(obs(wrist=True)).shape == (8, 7)
    assert pol.server_infer_s == pytest.approx(0.0425)


def test_a_token_from_the_environment_is_sent_and_never_recorded(
    peer: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[str | None] = []

    def handle(ws: ws_server.ServerConnection) -> None:
        seen.append(ws.request.headers.get("Authorization") if ws.request else None)
        answering(lambda r: {"actions": CHUNK})(ws)

    p = peer(handle)
    monkeypatch.setenv("MY_TOKEN", "t0ps3cret")
    cfg = fast(token_env="MY_TOKEN")
    assert token_from_env(cfg) == "t0ps3cret"
    connect_remote(p.url, cfg).predict(obs())
    assert seen == ["Bearer t0ps3cret"]
    assert "t0ps3cret" not in repr(dataclasses.asdict(cfg))  # config records the name only


# -- misbehaving servers ---------------------------------------------------------------------


def test_a_server_that_sends_no_metadata_is_a_timeout_at_connect(peer: Any) -> None:
    p = peer(lambda ws: time.sleep(3))
    t0 = time.monotonic()
    with pytest.raises(RemoteTimeout, match="no metadata within"):
        connect_remote(p.url, fast(connect_timeout_s=0.3))
    assert time.monotonic() - t0 < 2.5


def test_nothing_listening_is_a_clear_error_at_connect() -> None:
    with pytest.raises(RemoteError, match="cannot connect"):
        connect_remote("ws://127.0.0.1:9", fast())


def test_metadata_without_a_chunk_size_learns_it_from_the_first_answer(peer: Any) -> None:
    """openpi's own server sends its train config's metadata, usually without a horizon: the
    first answer says it, and an answer of another length later is refused (shape)."""
    answers = [CHUNK, CHUNK, CHUNK[:6]]
    p = peer(answering(lambda r: {"actions": answers.pop(0)}, meta={}))
    policy = connect_remote(p.url, fast())
    assert policy.chunk_size == 0 and policy.learns_chunk_size
    o = obs(wrist=True)  # the default [remote] keys ask for a wrist image
    assert policy.predict(o).shape == (8, 7) and policy.chunk_size == 8
    assert policy.predict(o).shape == (8, 7)
    with pytest.raises(ChunkRejected, match="its first answer had 8") as err:
        policy.predict(o)
    assert err.value.reason == "shape"
    assert connect_remote(p.url, fast(chunk_size=8)).chunk_size == 8  # remote.chunk_size wins


@pytest.mark.parametrize(
    ("meta", "words"),
    [
        ({"chunk_size": "8"}, "chunk_size must be an int"),
        ({"chunk_size": 8, "image_size": [64]}, "image_size must be"),
        ({"chunk_size": 8, "image_size": [4096, 64]}, "image_size must be"),
        ({"chunk_size": 8, "cameras": "main"}, "cameras must be a list"),
        ([1, 2], "metadata must be a map"),
    ],
)
def test_unusable_metadata_is_refused_before_anything_runs(
    peer: Any, meta: Any, words: str
) -> None:
    p = peer(answering(lambda r: {"actions": CHUNK}, meta=meta))
    with pytest.raises(RemoteError, match=words):
        connect_remote(p.url, fast())


def test_a_server_that_never_answers_times_out_and_the_connection_is_renewed(
    peer: Any,
) -> None:
    calls = {"n": 0}

    def answer(req: dict[str, Any]) -> Any:
        calls["n"] += 1
        if calls["n"] == 1:
            time.sleep(1.0)  # the answer comes after the deadline: it must not be taken
            return {"actions": CHUNK * 0 + 9}
        return {"actions": CHUNK}

    p = peer(answering(answer))
    pol = connect_remote(p.url, fast(request_timeout_s=0.3, backoff_s=0.05))
    t0 = time.monotonic()
    with pytest.raises(RemoteTimeout, match=r"no answer within 0\.3 s"):
        pol.predict(obs())
    assert time.monotonic() - t0 < 1.3
    time.sleep(0.1)  # past the backoff
    np.testing.assert_allclose(pol.predict(obs()), CHUNK)  # not the late answer
    assert p.connections == 2 and pol.info()["failures"] == {"timeout": 1}


def test_a_server_that_closes_mid_request_then_comes_back(peer: Any) -> None:
    calls = {"n": 0}

    def handle(ws: ws_server.ServerConnection) -> None:
        ws.send(packb(META))
        ws.recv()
        calls["n"] += 1
        if calls["n"] == 1:
            ws.close(1011, "boom")
            return
        ws.send(packb({"actions": CHUNK}))

    p = peer(handle)
    pol = connect_remote(p.url, fast(backoff_s=0.3))
    with pytest.raises(RemoteError, match=r"closed the connection \(code 1011: boom"):
        pol.predict(obs())
    with pytest.raises(RemoteError, match="next attempt in"):
        pol.predict(obs())  # within the backoff: no reconnect storm
    time.sleep(0.35)
    assert pol.predict(obs()).shape == (8, 7)
    assert pol.info()["connects"] == 2


def test_reconnect_backoff_doubles_up_to_its_limit(peer: Any) -> None:
    p = peer(answering(lambda r: {"actions": CHUNK}))
    pol = connect_remote(p.url, fast(backoff_s=0.1, max_backoff_s=0.25))
    p.close()
    waits = []
    for _ in range(4):
        with contextlib.suppress(RemoteError):
            pol.predict(obs())
        waits.append(pol._next_try - time.monotonic())
        time.sleep(max(0.0, waits[-1]) + 0.02)
    assert waits[0] == pytest.approx(0.1, abs=0.05)
    assert waits[1] == pytest.approx(0.2, abs=0.05)
    assert all(w <= 0.26 for w in waits)


def test_a_server_error_text_frame_is_an_error_naming_it(peer: Any) -> None:
    p = peer(answering(lambda r: "Traceback (most recent call last):\n  ...\nValueError: bad"))
    with pytest.raises(RemoteError, match="server error: ValueError: bad"):
        connect_remote(p.url, fast()).predict(obs())


@pytest.mark.parametrize(
    ("answer", "words"),
    [
        (b"\xc1 garbage", "bad answer"),
        ({"no_actions": 1}, "has no 'actions'"),
        ({"actions": [[0.0] * 7] * 8}, "'actions' must be an array"),
        ([1, 2, 3], "has no 'actions'"),
    ],
)
def test_a_malformed_answer_is_an_error(peer: Any, answer: Any, words: str) -> None:
    p = peer(answering(lambda r: answer))
    with pytest.raises(RemoteError, match=words):
        connect_remote(p.url, fast()).predict(obs())


def test_an_answer_larger_than_the_limit_is_refused(peer: Any) -> None:
    p = peer(answering(lambda r: {"actions": np.zeros((8, 7)), "pad": b"x" * (2 << 20)}))
    with pytest.raises(RemoteError, match="max_response_bytes"):
        connect_remote(p.url, fast(max_response_bytes=1 << 20)).predict(obs())


@pytest.mark.parametrize(
    ("actions", "reason"),
    [
        (np.zeros((8, 3), np.float32), "shape"),  # fewer dims than the map needs
        (np.zeros((5, 7), np.float32), "shape"),  # fewer actions than the chunk
        (np.zeros((8, 7), np.bool_), None),  # booleans are numbers: mapped
    ],
)
def test_wrong_shapes_are_rejected_as_invalid_chunks(
    peer: Any, actions: np.ndarray, reason: str | None
) -> None:
    p = peer(answering(lambda r: {"actions": actions}))
    pol = connect_remote(p.url, fast())
    if reason is None:
        assert pol.predict(obs()).shape == (8, 7)
        return
    with pytest.raises(ChunkRejected) as err:
        pol.predict(obs())
    assert err.value.reason == reason


def test_nan_actions_pass_the_client_and_are_the_planners_to_reject(peer: Any) -> None:
    from vote_ctrl.chunks import check_actions

    p = peer(answering(lambda r: {"actions": np.full((8, 7), np.nan, np.float32)}))
    out = connect_remote(p.url, fast()).predict(obs())
    with pytest.raises(ChunkRejected) as err:
        check_actions(out, 7, chunk_size=8)
    assert err.value.reason == "nonfinite"


def test_a_server_wanting_a_wrist_view_gets_one_or_a_clear_error(peer: Any) -> None:
    meta = {"chunk_size": 8, "image_size": [32, 32], "cameras": ["main", "wrist"]}
    p = peer(answering(lambda r: {"actions": CHUNK}, meta=meta))
    pol = connect_remote(p.url, fast())
    with pytest.raises(RemoteError, match="wants a wrist image"):
        pol.predict(obs(wrist=False))
    assert pol.predict(obs(wrist=True)).shape == (8, 7)


# -- the pieces --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "url", "protocol"),
    [
        ("ws://127.0.0.1:8000", "ws://127.0.0.1:8000/", "openpi"),
        ("ws://gpu-box", "ws://gpu-box:8000/", "openpi"),
        ("http://10.0.0.2:8777/act", "http://10.0.0.2:8777/act", "openvla"),
        ("http://10.0.0.2:8000", "http://10.0.0.2:8000/act", "openvla"),
        ("ws://[::1]:9000", "ws://[::1]:9000/", "openpi"),
    ],
)
def test_endpoints(text: str, url: str, protocol: str) -> None:
    ep = parse_endpoint(text)
    assert (ep.url, ep.protocol) == (url, protocol)


@pytest.mark.parametrize(
    "text", ["ws://", "ftp://host:1", "ws://host:99999", "ws://u:p@host:1", "http://h:1/act?x=1"]
)
def test_bad_endpoints_are_named(text: str) -> None:
    with pytest.raises(RemoteError, match="--policy"):
        parse_endpoint(text)


def test_server_info_reads_metadata_and_config_wins() -> None:
    info = server_info({"chunk_size": 10, "image_size": [96, 128]}, RemoteConfig(), "openpi")
    assert (info.chunk_size, info.image_size, info.wrist_size) == (10, (96, 128), (96, 128))
    info = server_info({"chunk_size": 10}, RemoteConfig(chunk_size=4), "openpi")
    assert info.chunk_size == 4 and info.image_size == (224, 224)
    assert server_info({}, RemoteConfig(), "openvla").chunk_size == 1  # one action per POST
    # nothing says: 0, learned from the first answer
    assert server_info({}, RemoteConfig(variant="oft"), "openvla").chunk_size == 0
    assert server_info({}, RemoteConfig(), "openpi").chunk_size == 0
    with pytest.raises(RemoteError, match="leaves nothing"):
        server_info({"chunk_size": 2}, RemoteConfig(action_skip=2), "openpi")


def test_the_action_map_reorders_scales_and_converts_the_gripper() -> None:
    server = np.array([[1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 1.0], [0, 0, 0, 0, 0, 0, -1.0]])
    m = ActionMap(
        chunk_size=2, dims=(2, 1, 0, 5, 4, 3, 6), scale=(0.01,) * 3 + (1.0,) * 3, gripper="signed"
    )
    out = m(server)
    np.testing.assert_allclose(out[0], [0.03, 0.02, 0.01, 0.3, 0.2, 0.1, 0.0])  # +1 = closed
    assert out[1, 6] == 1.0  # -1 = open
    inv = ActionMap(chunk_size=1, gripper="inverted")(np.array([[0, 0, 0, 0, 0, 0, 0.25]]))
    assert inv[0, 6] == 0.75
    one = ActionMap(chunk_size=1)(np.arange(7.0))  # a bare (7,) action: a chunk of one
    assert one.shape == (1, 7)
    skip = ActionMap(chunk_size=1, skip=1)(np.vstack([np.zeros(7), np.ones(7)]))
    np.testing.assert_allclose(skip, np.ones((1, 7)))


def test_the_action_map_takes_one_arm_of_a_wider_joint_answer() -> None:
    """A joint-space server with more dims than the robot (a second arm, ALOHA's 14): the
    map picks the robot's joints and gripper, scales the joints, converts the gripper."""
    server = np.arange(14.0)[None].repeat(3, axis=0) / 20.0
    remote = RemoteConfig(
        action_dims=[7, 8, 9, 10, 11, 12, 13], action_scale=[2.0] * 6, gripper="inverted"
    )
    out = ActionMap.from_config(remote, 3)(server)
    np.testing.assert_allclose(out[:, :6], np.tile(np.arange(7, 13) / 10.0, (3, 1)))
    np.testing.assert_allclose(out[:, 6], 1.0 - 13 / 20.0)
    ones = ActionMap.from_config(RemoteConfig(action_dims=[0, 1, 2], action_scale=[]), 1)
    np.testing.assert_allclose(ones(np.array([[0.1, 0.2, 1.0]])), [[0.1, 0.2, 1.0]])


def test_droid_sends_the_gripper_on_its_own_in_the_servers_convention(peer: Any) -> None:
    p = peer(answering(lambda req: (p.received.append(req), {"actions": np.zeros((10, 8))})[1]))
    cfg = fast(
        state_key="observation/joint_position",
        gripper_state_key="observation/gripper_position",
        gripper="inverted",
        action_dims=[0, 1, 2, 3, 4, 5, 6, 7],
        action_scale=[3.0] * 7,
    )
    pol = connect_remote(p.url, cfg)
    o = obs()
    o = Observation(o.step, o.t_obs_s, o.instruction, o.images, np.append(np.zeros(7), 0.25))
    assert pol.predict(o).shape == (8, 8)  # the metadata's chunk of 8, 8 numbers each
    req = p.received[0]
    assert req["observation/joint_position"].shape == (7,)
    np.testing.assert_allclose(req["observation/gripper_position"], [0.75])  # 1 - open 0.25


def test_an_action_map_that_does_not_fit_is_a_config_error() -> None:
    from vote_ctrl.config import load_config
    from vote_ctrl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"remote\.action_scale: expected 7 factors"):
        load_config(overrides=["remote.action_dims=[0,1,2,3,4,5,6,7]"])
    with pytest.raises(ConfigError, match=r"remote\.frame: 'tool' is for end-effector deltas"):
        load_config(
            overrides=[
                "remote.action_dims=[0,1,2]",
                "remote.action_scale=[]",
                'remote.frame="tool"',
            ]
        )


def test_tool_frame_deltas_are_rotated_into_the_base_frame() -> None:
    yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    m = ActionMap(chunk_size=1, tool_frame=True)
    out = m(np.array([[0.01, 0, 0, 0.1, 0, 0, 1.0]]), yaw90)
    np.testing.assert_allclose(out[0, :6], [0, 0.01, 0, 0, 0.1, 0], atol=1e-12)
    # with the robot: the tool's orientation from the proprio joints (Pinocchio FK)
    robot = load_robot("widowx")
    q = np.array([0.4, 0.1, 0.2, 0.0, 0.3, 0.0])[: robot.n_joints]
    rot = robot.tcp_pose(q)[:3, :3]
    out = m(np.array([[0.0, 0, 0.01, 0, 0, 0, 1.0]]), rot)
    np.testing.assert_allclose(out[0, :3], rot @ [0, 0, 0.01], atol=1e-12)


def test_resize_with_pad_matches_openpi_clients() -> None:
    rng = np.random.default_rng(1)
    for h, w, th, tw in [
        (480, 640, 224, 224),
        (300, 100, 64, 64),
        (64, 64, 64, 64),
        (50, 80, 224, 320),
    ]:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        ours = resize_with_pad(img, th, tw)
        theirs = image_tools.resize_with_pad(img, th, tw)
        assert ours.shape == (th, tw, 3)
        np.testing.assert_array_equal(ours, theirs)


def test_resize_with_pad_keeps_a_sliver_image_visible() -> None:
    # openpi's own rounds a 7x300 image to height 0 (PIL raises); ours keeps one row
    out = resize_with_pad(np.full((7, 300, 3), 200, np.uint8), 32, 32)
    assert out.shape == (32, 32, 3) and out.max() == 200


def test_images_must_be_rgb_numbers() -> None:
    assert as_uint8_rgb(np.full((2, 2, 3), 0.5)).max() == 127
    for bad in (np.zeros((4, 4)), np.zeros((4, 4, 3), np.int64), np.full((2, 2, 3), np.nan), [1]):
        with pytest.raises(ImageError):
            as_uint8_rgb(bad)


def test_a_remote_policy_satisfies_the_policy_protocol(peer: Any) -> None:
    from vote_ctrl.policy.base import check_policy

    p = peer(answering(lambda r: {"actions": CHUNK}))
    pol = connect_remote(p.url, fast())
    assert isinstance(pol, RemotePolicy) and check_policy(pol) is pol
    pol.reset(3)
    pol.close()
    _ = observation  # the served-policy helpers are for the server tests
