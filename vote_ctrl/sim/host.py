"""The policy host of a simulated run: the policy plus :class:`~vote_ctrl.sim.observe.SimInputs`
(its camera images rendered from the state snapshot, with its own copy of the scene).

It runs where the policy runs: in the worker process by default (built there from
:func:`host_spec`'s JSON description by :func:`build`), or on the planner thread. Either way the
control process sends only the snapshot. Per episode, :meth:`SimPolicyHost.reset` draws the
episode from its seed (the same draw the control process made) and, for the scripted expert,
builds a fresh expert seeded for it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.policy.base import Observation, Policy, check_policy
from vote_ctrl.policy.remote.client import RemoteError, is_remote
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.robot import load_robot
from vote_ctrl.runtime.host import HostSpec
from vote_ctrl.sim.expert import ExpertConfig, ExpertNoise, ScriptedExpert
from vote_ctrl.sim.observe import SimInputs
from vote_ctrl.sim.render import check_image_size
from vote_ctrl.sim.scene import SimScene, build_scene, task_for_robot
from vote_ctrl.sim.settings import SceneVariationConfig
from vote_ctrl.sim.tasks import TaskSpec, load_task, sample_episode
from vote_ctrl.sim.variation import SceneVariation, varied_task

SCRIPTED = "scripted"


class SimPolicyHost:
    """A :class:`~vote_ctrl.runtime.host.PolicyHost` for a simulated task: ``policy`` with
    :class:`~vote_ctrl.sim.observe.SimInputs` on ``scene``.

    Built in the process that runs it: by :func:`build` from JSON (the worker), or directly
    with a policy object of this process (thread mode, e.g. a policy under test).

    Args:
        scene: a scene of ``task`` (its own copy: a renderer is bound to one thread).
        task: the task (episodes are drawn from it by seed, as the control process does).
        policy: the policy (``reset`` with each episode's seed).
        camera: the scene camera of ``obs.image``.
        image_size: ``(height, width)`` of ``obs.image``; None: no image.
        wrist_size: ``(height, width)`` of the wrist image; None: none.
    """

    def __init__(
        self,
        scene: SimScene,
        task: TaskSpec,
        policy: Policy,
        *,
        camera: str = "policy",
        image_size: tuple[int, int] | None = None,
        wrist_size: tuple[int, int] | None = None,
        variation: SceneVariation | None = None,
    ) -> None:
        self.scene = scene
        self.task = task_for_robot(task, scene.robot)
        self.inputs = SimInputs(
            scene,
            camera=camera,
            image_size=image_size,
            wrist_size=wrist_size,
            variation=variation,
        )
        self.policy = check_policy(policy)
        self.chunk_size = policy.chunk_size

    def reset(self, episode: Mapping[str, Any]) -> None:
        """Start the episode of ``episode["seed"]`` (drawn as the control process drew it; the
        policy resets with the seed)."""
        seed = int(episode.get("seed", 0))
        self.inputs.set_episode(sample_episode(self.task, seed))
        self.policy.reset(seed)

    def prepare(self, obs: Observation) -> Observation:
        """The policy's view of ``obs`` (images rendered, privileged state added)."""
        return self.inputs(obs)

    def warm_up(self, obs: Observation) -> None:
        """Create the renderers' GL contexts and run the model's first forward passes on
        ``obs``; a scripted expert's state (its noise stream) is left untouched."""
        prepared = self.inputs(obs)
        warm = getattr(self.policy, "warm_up", None)
        if callable(warm):
            warm(prepared)

    def infer(self, obs: Observation) -> np.ndarray:
        return self.policy.predict(self.inputs(obs))

    def close(self) -> None:
        self.inputs.close()
        close = getattr(self.policy, "close", None)
        if callable(close):
            close()


def build(
    *,
    robot: str,
    task: str,
    policy: str,
    camera: str = "policy",
    image_size: list[int] | None = None,
    wrist_size: list[int] | None = None,
    chunk: int = 8,
    expert: Mapping[str, Any] | None = None,
    noise: Mapping[str, Any] | None = None,
    torch_threads: int = 1,
    remote: Mapping[str, Any] | None = None,
    scene_variation: Mapping[str, Any] | None = None,
    action_space: Mapping[str, Any] | None = None,
    action_hz: float = 5.0,
) -> SimPolicyHost:
    """The host :func:`host_spec` describes, built in this process (the worker).

    ``policy``: ``"scripted"`` (the scripted expert, reseeded per episode; ``chunk``,
    ``expert`` (ExpertConfig fields) and ``noise`` (ExpertNoise fields) apply), a server
    (``ws://...`` or ``http://...``: connected here with ``remote``, the ``[remote]`` fields;
    its metadata sets the image sizes) or a checkpoint directory (loaded once; torch limited to
    ``torch_threads``). ``action_space`` (ActionSpace fields, a joint space or ``ee_pose``):
    the scripted expert answers in it (:class:`~vote_ctrl.sim.joint_expert.JointSpaceExpert`,
    :class:`~vote_ctrl.sim.pose_expert.PoseSpaceExpert`)."""
    r = load_robot(robot)
    variation = SceneVariation(SceneVariationConfig(**dict(scene_variation or {})))
    t = varied_task(load_task(task), variation.config)
    scene = build_scene(r, t, variation=variation)
    source: Policy
    if is_remote(policy):
        from vote_ctrl.policy.remote.connect import connect_remote

        server = connect_remote(policy, RemoteConfig(**dict(remote or {})), robot=r)
        image_size, wrist_size = list(server.image_size), None
        if server.wrist_size is not None:
            wrist_size = list(server.wrist_size)
        for what, hw in (("image", image_size), ("wrist image", wrist_size)):
            if hw is not None:
                try:
                    check_image_size(scene, width=hw[1], height=hw[0])
                except ValueError as exc:
                    server.close()
                    raise RemoteError(f"{policy}: the server's {what} size: {exc}") from None
        source = server
    elif policy == SCRIPTED:
        motion = ExpertConfig(**dict(expert or {}))
        noise_model = None
        if noise:
            args = dict(noise)
            if "wrong_modes" in args:
                args["wrong_modes"] = tuple(args["wrong_modes"])
            noise_model = ExpertNoise(**args)

        source = ScriptedExpert.from_robot(
            t, r, chunk_size=int(chunk), config=motion, noise=noise_model
        )
        if action_space:
            from vote_ctrl.control.action_space import ActionSpace
            from vote_ctrl.sim.joint_expert import JointSpaceExpert
            from vote_ctrl.sim.pose_expert import PoseSpaceExpert

            clean = None
            if noise_model is not None:  # its noise-free twin carries the chain of starts
                clean = ScriptedExpert.from_robot(t, r, chunk_size=int(chunk), config=motion)
            space = ActionSpace(**dict(action_space))
            if space.pose:
                source = PoseSpaceExpert(source, r, space, clean=clean)
            else:
                source = JointSpaceExpert(source, r, space, action_hz, clean=clean)
    else:
        from vote_ctrl.policy.vote.policy import VotePolicy

        source = VotePolicy(policy, num_threads=torch_threads)
    size = (int(image_size[0]), int(image_size[1])) if image_size else None
    wrist = (int(wrist_size[0]), int(wrist_size[1])) if wrist_size else None
    return SimPolicyHost(
        scene, t, source, camera=camera, image_size=size, wrist_size=wrist, variation=variation
    )


def host_spec(
    *,
    robot: str,
    task: str,
    chunk: int,
    policy: str = SCRIPTED,
    camera: str = "policy",
    image_size: tuple[int, int] | None = None,
    wrist_size: tuple[int, int] | None = None,
    expert: ExpertConfig | None = None,
    noise: ExpertNoise | None = None,
    torch_threads: int = 1,
    remote: RemoteConfig | None = None,
    scene_variation: SceneVariationConfig | None = None,
    action_space: ActionSpace | None = None,
    action_hz: float = 5.0,
) -> HostSpec:
    """The JSON description of a :class:`SimPolicyHost` (sizes are ``(height, width)``; the
    defaults: the scripted expert with its default motion, no noise, no images)."""
    noise_args = None
    if noise is not None:
        noise_args = asdict(noise)
        noise_args["wrong_modes"] = list(noise_args["wrong_modes"])
    return HostSpec(
        f"{__name__}:build",
        {
            "robot": robot,
            "task": task,
            "policy": policy,
            "camera": camera,
            "image_size": list(image_size) if image_size else None,
            "wrist_size": list(wrist_size) if wrist_size else None,
            "chunk": chunk,
            "expert": asdict(expert or ExpertConfig()),
            "noise": noise_args,
            "torch_threads": torch_threads,
            "remote": asdict(remote) if remote is not None else None,
            "scene_variation": asdict(scene_variation) if scene_variation is not None else None,
            "action_space": asdict(action_space) if action_space is not None else None,
            "action_hz": action_hz,
        },
    )
