"""What a hw run feeds its policy, by policy and camera source: a :class:`RunPlan`.

- ``scripted``, or a checkpoint with ``hw.policy_camera = "emulator"`` (chosen explicitly:
  ``--camera emulator``; the default ``none`` refuses a policy that sees a camera): the scene
  (``vote-ctrl emulate --task``) over loopback: proprio from the CAN driver, the scene state
  for rendering and the scripted expert (emulator-only), success from the scene.
- a checkpoint with ``opencv:`` cameras: proprio from the driver, images from the cameras
  (sources by name: :mod:`vote_ctrl.app.sources`), the instruction from ``hw.instruction``;
  no success check (nothing knows the objects).
- ``replay:FILE``: proprio only; the recorded actions; the run lasts the replay.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from vote_ctrl.app.sources import Camera, Source, parse_source
from vote_ctrl.config import Config
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.drivers.base import Driver
from vote_ctrl.emulate.scene_link import SceneClient, SceneLinkError
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.hw.host import checkpoint_spec, remote_spec, replay_spec
from vote_ctrl.policy.base import MAIN_CAMERA, WRIST_CAMERA, Observation
from vote_ctrl.policy.remote.client import is_remote
from vote_ctrl.policy.replay import load_actions
from vote_ctrl.policy.vote.meta import read_policy_info
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.host import HostSpec
from vote_ctrl.sim.expert import expert_config
from vote_ctrl.sim.host import host_spec
from vote_ctrl.sim.observe import snapshot_state
from vote_ctrl.sim.scene import build_scene, task_for_robot
from vote_ctrl.sim.tasks import SuccessChecker, load_task, sample_episode

DEFAULT_STEPS = 60
"""Action steps of a camera run without a task (12 s at 5 Hz), unless hw.max_steps says."""


class ArmObservations:
    """``observe(k, now_s)``: proprio from the driver plus what the plan adds."""

    def __init__(self, driver: Driver, instruction: str, extra: Callable[[], dict[str, Any]]):
        self.driver = driver
        self.instruction = instruction
        self.extra = extra

    def observe(self, k: int, now_s: float) -> Observation:
        state = self.driver.read()
        return Observation(
            step=k,
            t_obs_s=now_s,
            instruction=self.instruction,
            proprio=np.append(state.q, state.gripper),
            **self.extra(),
        )


@dataclass
class RunPlan:
    """What :func:`vote_ctrl.hw.app.hw_command` runs."""

    describe: str
    host: HostSpec
    instruction: str
    max_steps: int
    seed: int = 0
    task: str = ""
    extra: Callable[[], dict[str, Any]] = field(default=lambda: {})
    success: Callable[[float], bool] | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)

    def source(self, driver: Driver) -> ArmObservations:
        return ArmObservations(driver, self.instruction, self.extra)

    def close(self) -> None:
        for close in self.closers:
            close()


def emulator_plan(cfg: Config, robot: Robot, policy: str, scene_port: int) -> RunPlan:
    """Scripted or a checkpoint against an emulator's scene (see the module docstring)."""
    try:
        client = SceneClient(scene_port)
        info = client.info()
    except SceneLinkError as exc:
        raise VoteCtrlError(
            f"--policy {policy} with camera source 'emulator' needs an emulator's scene: {exc}"
        ) from None
    if info.get("robot") != robot.name:
        client.close()
        raise VoteCtrlError(f"the emulator emulates {info.get('robot')!r}, not {robot.name!r}")
    task = task_for_robot(load_task(str(info["task"])), robot)
    seed = int(info["seed"])
    episode = sample_episode(task, seed)
    image_size = wrist_size = None
    camera = cfg.policy.camera
    remote = is_remote(policy)
    space = ActionSpace.from_config(cfg.policy, robot)
    if policy != "scripted" and not remote:  # a server's sizes: its metadata, in the worker
        pinfo = read_policy_info(policy)
        image_size, wrist_size, camera = pinfo.image_size, pinfo.wrist_size, pinfo.camera or camera
    host = host_spec(
        robot=robot.ref,
        task=task.ref,
        policy=policy,
        chunk=cfg.policy.chunk,
        camera=camera,
        image_size=image_size,
        wrist_size=wrist_size,
        expert=expert_config(cfg),
        remote=cfg.remote if remote else None,
        action_space=space if policy == "scripted" and space.absolute else None,
        action_hz=cfg.control.action_hz,
    )
    scene = build_scene(robot, task)
    data = scene.new_data()
    checker = SuccessChecker(episode)

    def success(now_s: float) -> bool:
        scene.load_snapshot(data, client.snapshot())
        mujoco.mj_forward(scene.model, data)
        return checker.update_from(now_s, scene, data)

    return RunPlan(
        describe=f"task {task.name} (emulator scene, seed {seed})",
        host=host,
        instruction=episode.instruction,
        max_steps=cfg.hw.max_steps or task.step_limit,
        seed=seed,
        task=task.name,
        extra=lambda: {"state": snapshot_state(client.snapshot())},
        success=success,
        closers=[client.close],
    )


def camera_plan(cfg: Config, robot: Robot, policy: str, main: Source, wrist: Source) -> RunPlan:
    """A checkpoint or a server fed by device cameras (see the module docstring)."""
    if main.kind.opener is None:
        raise VoteCtrlError(f"hw.policy_camera = {main.name!r}: a camera run needs opencv:DEVICE")
    if is_remote(policy):
        # The server's sizes are known once connected (in the worker): the cameras hand out
        # their own frames and the client resizes them with padding.
        cams = {MAIN_CAMERA: main.open(None, MAIN_CAMERA)}
        if wrist.kind.opener is not None:
            cams[WRIST_CAMERA] = wrist.open(None, WRIST_CAMERA)
        host = remote_spec(policy, cfg.remote, robot.ref, WRIST_CAMERA in cams)
        return _camera_run(cfg, cams, host)
    pinfo = read_policy_info(policy)
    if pinfo.image_size is None:
        raise VoteCtrlError(f"{policy}: the checkpoint takes no image; nothing to show it")
    cams = {MAIN_CAMERA: main.open(pinfo.image_size, MAIN_CAMERA)}
    if pinfo.wrist_size is not None:
        if wrist.kind.opener is None:
            for c in cams.values():
                c.close()
            raise VoteCtrlError(
                f"{policy}: the checkpoint also takes a wrist view: set hw.wrist_camera = "
                '"opencv:DEVICE"'
            )
        cams[WRIST_CAMERA] = wrist.open(pinfo.wrist_size, WRIST_CAMERA)
    return _camera_run(cfg, cams, checkpoint_spec(policy))


def _camera_run(cfg: Config, cams: dict[str, Camera], host: HostSpec) -> RunPlan:
    def images() -> dict[str, Any]:
        return {"images": {name: cam.latest()[0] for name, cam in cams.items()}}

    labels = ", ".join(f"{n} {c.label}" for n, c in cams.items())
    return RunPlan(
        describe=f"cameras {labels}",
        host=host,
        instruction=cfg.hw.instruction,
        max_steps=cfg.hw.max_steps or DEFAULT_STEPS,
        extra=images,
        closers=[c.close for c in cams.values()],
    )


def replay_plan(cfg: Config, path: Path) -> RunPlan:
    """``replay:FILE`` (see the module docstring)."""
    actions = load_actions(path)  # checked before anything moves
    return RunPlan(
        describe=f"replay of {len(actions)} actions from {path}",
        host=replay_spec(str(path), cfg.policy.chunk),
        instruction="replay",
        max_steps=cfg.hw.max_steps or len(actions),
    )


def plan_for(cfg: Config, robot: Robot, scene_port: int) -> RunPlan:
    """The plan of ``cfg.policy.name`` and the ``[hw]`` camera sources."""
    from vote_ctrl.app.policy import check_action_space, checkpoint_space, resolve_policy
    from vote_ctrl.policy.replay import replay_path

    replay = replay_path(cfg.policy.name)
    if replay is not None:
        check_action_space(cfg, cfg.policy.name)
        return replay_plan(cfg, replay)
    policy = resolve_policy(cfg)
    check_action_space(cfg, policy, checkpoint_space(policy), robot)
    main = parse_source(cfg.hw.policy_camera, "hw.policy_camera", "hw")
    wrist = parse_source(cfg.hw.wrist_camera, "hw.wrist_camera", "hw")
    if policy == "scripted" or main.kind.renders:  # the expert reads an emulator's scene
        return emulator_plan(cfg, robot, policy, scene_port)
    if not main.sees:
        raise VoteCtrlError(
            f"--policy {cfg.policy.name}: the policy sees a camera and none is configured: give "
            "--camera opencv:/dev/video0 (a camera), or --camera emulator for an emulated "
            "arm's scene (vote-ctrl emulate --task)"
        )
    return camera_plan(cfg, robot, policy, main, wrist)


__all__ = ["RunPlan", "camera_plan", "emulator_plan", "plan_for", "replay_plan"]
