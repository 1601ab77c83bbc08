"""A scripted expert Policy that solves the simulated tasks from privileged object state.

It reads ``obs.privileged`` (a :class:`vote_ctrl.sim.observe.SimState`: TCP pose, gripper
opening, cube and bowl poses, the target index), so it lives in the sim package, not in
``vote_ctrl.policy``.

Actions follow the BridgeData V2 convention of :mod:`vote_ctrl.control.ee`: per-step deltas
``[dx, dy, dz]`` (m, base axes) and ``[droll, dpitch, dyaw]`` (rad, ``R = Rz Ry Rx`` about the
target TCP point, applied to the previous commanded target), each within the per-axis clip
(0.05 m / 0.25 rad for the WidowX), and an absolute gripper command (1 open, 0 closed).

Asynchronous execution. A chunk predicted from the observation of step k is executed from step
k + d (d = the latency in steps); steps k .. k + d - 1 run the previous chunk's actions instead
of this chunk's first d. Hence:

- No step counter and no memory of earlier chunks: the phase (approach, descend, close, lift;
  raise, carry, lower, release, retreat; reopen after a miss) is a function of the OBSERVED
  state, and a chunk is a rollout of that phase machine on a predicted state (each action
  moves the predicted TCP and gripper, a grasped cube moves with the TCP, the next action is
  decided from the prediction). Any suffix of a chunk continues from where the arm will be;
  every observation re-plans from the truth.
- Motion toward a waypoint is a straight segment of equal steps lasting
  ``max(distance / speed, angle / turn, min_segment_steps)`` steps. Far from a waypoint that
  is a constant velocity, which consecutive chunks agree on whatever the delay. Near it the
  last correction is spread over ``min_segment_steps`` steps instead of being finished in the
  first step or two, which a delayed execution skips: a plan that front-loads its correction
  never executes it, and the arm creeps.
- The descent holds just above the cube until the fingers are aligned, and the lift starts
  slowly while the cube is near the table, so a close that lands a step late still grasps.

Noise models for ensemble comparisons (seeded, :class:`ExpertNoise`): Gaussian noise on the
deltas, and wrong-mode chunks (with probability p a chunk heads for a wrong cube, or carries
the opposite gripper command). Every emitted action is finite and within the clip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.config import Config
from vote_ctrl.policy.base import Observation
from vote_ctrl.robot.description import ActionSpec, Workspace
from vote_ctrl.robot.model import Robot
from vote_ctrl.sim.observe import SimState
from vote_ctrl.sim.tasks import TaskSpec, in_bowl

FloatArray = npt.NDArray[np.float64]
WrongMode = Literal["object", "gripper"]
POINT_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
"""Bridge's end-effector convention: ``euler(R_ee @ POINT_DOWN.T) = 0`` means pointing down."""
_OPEN = 1.0
_CLOSED = 0.0
# A rollout keeps its current segment while the decision's waypoint stays within this (m).
_SAME_WAYPOINT_M = 1e-3
# Below hover height by more than this (m), the TCP is low: it rises before moving sideways.
_HOVER_BAND_M = 0.01


@dataclass(frozen=True)
class ExpertConfig:
    """Motion and decision parameters (m, rad, per action step; heights in the base frame)."""

    speed_m: float = 0.03
    """Translation per step in free motion (0.15 m/s at 5 Hz)."""
    slow_speed_m: float = 0.015
    """Translation per step while descending onto a cube or lowering into the bowl."""
    lift_start_speed_m: float = 0.01
    """Lift speed while the grasped cube's bottom is within ``lift_start_height_m`` of the
    table: a close that arrives a step late still grasps before the cube leaves the pads."""
    lift_start_height_m: float = 0.01
    turn_rad: float = 0.15
    """Rotation per step (angle of the relative rotation)."""
    min_segment_steps: int = 4
    """A move toward a waypoint takes at least this many equal steps (see the module)."""
    hover_m: float = 0.07
    """TCP height above the cube centre where the fingers align before descending."""
    above_cube_m: float = 0.035
    """TCP height above the cube centre where a misaligned descent waits (fingertips ~8 mm
    above the cube top)."""
    lift_clearance_m: float = 0.03
    """pick: lift the TCP to the cube's start height + the success lift + this."""
    carry_clearance_m: float = 0.03
    """put_in_bowl: the carried cube's bottom stays this far above the rim."""
    release_gap_m: float = 0.01
    """put_in_bowl: the cube's bottom is this far above the bowl floor when released."""
    align_xy_m: float = 0.006
    """Horizontal TCP-to-cube (or bowl) error below which the descent starts."""
    track_xy_m: float = 0.012
    """Horizontal error tolerated once the descent has started (hysteresis)."""
    align_yaw_rad: float = 0.08
    """Yaw error below which the descent starts."""
    reach_z_m: float = 0.008
    """Height error that counts as arrived (grasp, release, carry heights)."""
    grasp_xy_m: float = 0.015
    """A cube centre this close to the TCP axis (and within ``grasp_z_m`` of the TCP height)
    lies between the fingers."""
    grasp_z_m: float = 0.02
    closed_fraction: float = 0.75
    """A measured open fraction below this is a closed gripper. On a 3 cm cube the WidowX
    fingers stop at ~0.41 when they close on two faces and at ~0.66 when they close across
    the diagonal (an unsquared cube turned ~45 degrees: the pads jam on two edges, and that
    grip lifts the cube). Open is 1.0. A threshold under 0.66 (it was 0.6) read the jammed
    diagonal grip as "still closing", and without latency the expert then waited forever."""
    square_up: bool = True
    """Turn the fingers square to the cube's faces before descending. False keeps the current
    yaw: a 3 cm cube fits between the open WidowX fingers at any yaw (50 of 50 held-out pick
    episodes succeed, with latency 0 as in `vote-ctrl collect` and with 50 ms), and a policy
    that cannot see a 4 px cube's yaw can imitate such demonstrations."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ExpertConfig.{f.name} must be a finite number > 0, got {value}")
        if not isinstance(self.min_segment_steps, int):
            raise ValueError(f"min_segment_steps must be an int, got {self.min_segment_steps!r}")
        if self.closed_fraction >= 1.0:
            raise ValueError(f"closed_fraction must be < 1, got {self.closed_fraction}")
        if self.track_xy_m < self.align_xy_m:
            raise ValueError("track_xy_m must be >= align_xy_m")


@dataclass(frozen=True)
class ExpertNoise:
    """Seeded noise for ensemble comparisons (all off by default).

    ``translation_sigma_m`` / ``rotation_sigma_rad``: Gaussian noise added to each delta
    component (then re-clipped). ``wrong_mode_prob``: per chunk, the probability that the whole
    chunk follows a wrong mode, drawn uniformly from ``wrong_modes``: ``object`` heads for
    another cube, ``gripper`` carries the opposite gripper command.
    """

    translation_sigma_m: float = 0.0
    rotation_sigma_rad: float = 0.0
    wrong_mode_prob: float = 0.0
    wrong_modes: tuple[WrongMode, ...] = ("object", "gripper")

    def __post_init__(self) -> None:
        for name in ("translation_sigma_m", "rotation_sigma_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"ExpertNoise.{name} must be finite and >= 0, got {value}")
        if not 0.0 <= self.wrong_mode_prob <= 1.0:
            raise ValueError(f"wrong_mode_prob must be in [0, 1], got {self.wrong_mode_prob}")
        if not self.wrong_modes or any(m not in ("object", "gripper") for m in self.wrong_modes):
            raise ValueError(
                f"wrong_modes must be 'object' and/or 'gripper', got {self.wrong_modes}"
            )


@dataclass
class _State:
    """Observed or predicted state of one rollout step (base frame)."""

    p: FloatArray  # TCP position (3,), m
    r: FloatArray  # TCP rotation (3, 3)
    g: float  # gripper open fraction
    cubes: FloatArray  # cube centres (n, 3), m
    cube_yaw: FloatArray  # cube yaw about z (n,), rad; meaningful modulo pi/2
    bowl: FloatArray | None  # bowl base centre (3,), m


@dataclass(frozen=True)
class _Decision:
    """What the phase machine wants now: go to ``waypoint`` with ``gripper`` set."""

    phase: str
    waypoint: FloatArray
    gripper: float
    speed_m: float
    yaw_rad: float | None = None  # None: keep the current yaw (pointing down)


@dataclass
class _Segment:
    """A straight move of equal steps toward a decision's waypoint (and orientation)."""

    decision: _Decision
    waypoint: FloatArray
    steps_left: int
    step_m: FloatArray  # (3,) translation per step
    step_rpy: FloatArray  # (3,) rotation per step


@dataclass(frozen=True)
class ChunkInfo:
    """What the last chunk was (for tests and logs): the phase of each action, the wrong mode
    drawn for it (empty when none) and the cube it headed for."""

    phases: tuple[str, ...] = ()
    wrong_mode: str = ""
    target_index: int = -1


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def square_up_offset(cube_yaw_rad: float, gripper_yaw_rad: float) -> float:
    """The smallest turn about z (rad, in [-pi/4, pi/4]) that squares the fingers with a cube's
    side faces (a cube repeats every quarter turn)."""
    quarter = 0.5 * math.pi
    offset = _wrap(cube_yaw_rad - gripper_yaw_rad)
    return offset - quarter * round(offset / quarter)


def gripper_yaw(r: npt.ArrayLike) -> float:
    """Yaw (rad) of a TCP rotation about the base z axis in Bridge's convention:
    ``R = Rz(yaw) @ POINT_DOWN`` for a gripper pointing down."""
    m = np.asarray(r, dtype=np.float64) @ POINT_DOWN.T
    return math.atan2(m[1, 0], m[0, 0])


def cube_yaw(quat: npt.ArrayLike) -> float:
    """Yaw (rad) of a cube's side faces from its (w, x, y, z) quaternion.

    Takes the first cube axis that is not the most vertical one, so a cube resting on any of
    its faces gives the yaw of its side faces (meaningful modulo pi/2).
    """
    w, x, y, z = (float(v) for v in np.asarray(quat, dtype=np.float64))
    # pin.Quaternion takes (w, x, y, z) (its coeffs() are (x, y, z, w)).
    axes = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    j = 1 if int(np.argmax(np.abs(axes[2]))) == 0 else 0
    return math.atan2(axes[1, j], axes[0, j])


class ScriptedExpert:
    """Policy: chunks of Bridge actions that solve ``task`` from privileged state.

    Args:
        task: the task (kind, cube size, bowl geometry, success lift).
        action: the robot's action convention (per-step clip limits, gripper sense).
        workspace: the robot's workspace (waypoints are kept inside the TCP box).
        chunk_size: actions per chunk (default 8).
        config: motion and decision parameters.
        noise: noise models (off by default).
        seed: seeds the noise stream (deterministic given the sequence of predict calls).
    """

    def __init__(
        self,
        task: TaskSpec,
        action: ActionSpec,
        workspace: Workspace,
        *,
        chunk_size: int = 8,
        config: ExpertConfig | None = None,
        noise: ExpertNoise | None = None,
        seed: int = 0,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.task = task
        self.chunk_size = chunk_size
        self.config = config or ExpertConfig()
        self.noise = noise or ExpertNoise()
        self.max_step_m = action.max_step_m
        self.max_step_rad = action.max_step_rad
        self.open_value = action.gripper_open_value
        self.lo_m = np.array(workspace.tcp.lo_m, dtype=np.float64)
        self.hi_m = np.array(workspace.tcp.hi_m, dtype=np.float64)
        self.table_z_m = workspace.table_z_m
        self.half_m = task.cubes.half_size_m
        self.n_cubes = len(task.cubes.cubes)
        cfg = self.config
        # Per-axis components never exceed the norms, so these keep every action in the clip
        # of either mode (per_axis or norm).
        if max(cfg.speed_m, cfg.slow_speed_m, cfg.lift_start_speed_m) > self.max_step_m:
            raise ValueError(
                f"expert speeds ({cfg.speed_m}, {cfg.slow_speed_m}, {cfg.lift_start_speed_m} "
                f"m/step) exceed the per-step clip {self.max_step_m} m"
            )
        if cfg.turn_rad > self.max_step_rad:
            raise ValueError(
                f"turn_rad {cfg.turn_rad} exceeds the per-step clip {self.max_step_rad} rad"
            )
        self.reset(seed)

    def reset(self, seed: int = 0) -> None:
        """Start an episode: the noise stream restarts from ``seed`` (the expert keeps no
        other memory: every chunk is planned from the observed state)."""
        self._rng = np.random.default_rng(seed)
        self.last = ChunkInfo()

    @classmethod
    def from_robot(
        cls,
        task: TaskSpec,
        robot: Robot,
        *,
        chunk_size: int = 8,
        config: ExpertConfig | None = None,
        noise: ExpertNoise | None = None,
        seed: int = 0,
    ) -> ScriptedExpert:
        """An expert with the robot's action convention and workspace."""
        return cls(
            task,
            robot.action,
            robot.workspace,
            chunk_size=chunk_size,
            config=config,
            noise=noise,
            seed=seed,
        )

    # Policy ----------------------------------------------------------------------------------

    def predict(self, obs: Observation) -> np.ndarray:
        """A chunk ``[chunk_size, 7]`` for ``obs``; ``actions[i]`` is for step obs.step + i."""
        state, target = self._observed(obs)
        wrong = ""
        if self.noise.wrong_mode_prob > 0.0 and self._rng.random() < self.noise.wrong_mode_prob:
            modes = self.noise.wrong_modes
            wrong = modes[int(self._rng.integers(len(modes)))]
            if wrong == "object" and self.n_cubes == 1:
                wrong = "gripper"  # no other cube to head for
            if wrong == "object":
                others = [i for i in range(self.n_cubes) if i != target]
                target = others[int(self._rng.integers(len(others)))]
        actions = np.zeros((self.chunk_size, ACTION_DIM))
        phases: list[str] = []
        segment: _Segment | None = None
        for i in range(self.chunk_size):
            decision = self._decide(state, target)
            phases.append(decision.phase)
            if not self._continues(segment, decision):
                segment = self._segment(state, decision)
            assert segment is not None
            self._act(state, target, segment, actions[i])
        if wrong == "gripper":
            actions[:, 6] = 1.0 - actions[:, 6]
        self._add_noise(actions)
        self.last = ChunkInfo(phases=tuple(phases), wrong_mode=wrong, target_index=target)
        return actions

    # Observation -> state --------------------------------------------------------------------

    def _observed(self, obs: Observation) -> tuple[_State, int]:
        st = obs.privileged
        if not isinstance(st, SimState):
            raise KeyError(
                "ScriptedExpert needs the simulator's privileged state "
                "(Observation.privileged, a SimState made by "
                "vote_ctrl.sim.observe.SimInputs)"
            )
        if self.task.bowl is not None and st.bowl_pos is None:
            raise KeyError("ScriptedExpert: the task has a bowl but the state has no bowl_pos")
        pose = np.asarray(st.tcp_pose, dtype=np.float64)
        g = float(st.gripper)
        pos = np.asarray(st.object_pos, dtype=np.float64)
        quat = np.asarray(st.object_quat, dtype=np.float64)
        target = int(st.target_index)
        bowl = np.array(st.bowl_pos, dtype=np.float64) if self.task.bowl else None
        if not 0 <= target < self.n_cubes:
            raise ValueError(f"target_index {target} out of range for {self.n_cubes} cubes")
        state = _State(
            p=np.array(pose[:3, 3]),
            r=np.array(pose[:3, :3]),
            g=g,
            cubes=np.array(pos[: self.n_cubes]),
            cube_yaw=np.array([cube_yaw(q) for q in quat[: self.n_cubes]]),
            bowl=bowl,
        )
        return state, target

    # The phase machine -----------------------------------------------------------------------

    def _between(self, s: _State, i: int) -> bool:
        """The cube's centre lies between the fingers."""
        c = s.cubes[i]
        cfg = self.config
        return (
            math.hypot(c[0] - s.p[0], c[1] - s.p[1]) < cfg.grasp_xy_m
            and abs(c[2] - s.p[2]) < cfg.grasp_z_m
        )

    def _goal_yaw(self, s: _State, i: int) -> float:
        """The yaw aligning the fingers with the cube's side faces nearest the current yaw."""
        current = gripper_yaw(s.r)
        if not self.config.square_up:
            return current
        return current + square_up_offset(float(s.cube_yaw[i]), current)

    def _lift_speed(self, c: FloatArray) -> float:
        cfg = self.config
        near_table = c[2] - self.half_m - self.table_z_m < cfg.lift_start_height_m
        return cfg.lift_start_speed_m if near_table else cfg.speed_m

    def _decide(self, s: _State, i: int) -> _Decision:
        cfg = self.config
        c = s.cubes[i]
        p = s.p
        closed = s.g < cfg.closed_fraction
        between = self._between(s, i)
        held = closed and between

        if self.task.kind == "put_in_bowl":
            decision = self._decide_place(s, c, held)
            if decision is not None:
                return decision
        elif held:
            start_z = self.half_m + self.table_z_m
            z_lift = start_z + self.task.success.lift_m + cfg.lift_clearance_m
            return _Decision("lift", _xyz(p[0], p[1], z_lift), _CLOSED, self._lift_speed(c))

        z_hover = c[2] + cfg.hover_m
        z_grasp = max(c[2], self.lo_m[2])
        dxy = math.hypot(c[0] - p[0], c[1] - p[1])
        arrived = abs(p[2] - z_grasp) < cfg.reach_z_m
        if between and not closed and arrived and dxy < cfg.track_xy_m:
            return _Decision("close", p.copy(), _CLOSED, cfg.slow_speed_m)
        if closed:
            # Missed or dropped: open while rising to hover height, then approach again.
            return _Decision("reopen", _xyz(p[0], p[1], max(p[2], z_hover)), _OPEN, cfg.speed_m)
        yaw = self._goal_yaw(s, i)
        yaw_err = abs(_wrap(yaw - gripper_yaw(s.r)))
        low = p[2] < z_hover - _HOVER_BAND_M
        if dxy < cfg.track_xy_m and yaw_err < cfg.align_yaw_rad:
            if dxy < cfg.align_xy_m:
                return _Decision("descend", _xyz(c[0], c[1], z_grasp), _OPEN, cfg.slow_speed_m, yaw)
            # Still centring: hold the height, kept between just above the cube and hover.
            z_wait = min(max(p[2], c[2] + cfg.above_cube_m), z_hover)
            return _Decision("align", _xyz(c[0], c[1], z_wait), _OPEN, cfg.slow_speed_m, yaw)
        if low and dxy > cfg.track_xy_m:
            return _Decision("rise", _xyz(p[0], p[1], z_hover), _OPEN, cfg.speed_m, yaw)
        return _Decision("approach", _xyz(c[0], c[1], z_hover), _OPEN, cfg.speed_m, yaw)

    def _decide_place(self, s: _State, c: FloatArray, held: bool) -> _Decision | None:
        """put_in_bowl phases once the cube is grasped or in the bowl; None: go grasp it."""
        cfg = self.config
        bowl = s.bowl
        b = self.task.bowl
        assert bowl is not None and b is not None
        p = s.p
        z_carry = bowl[2] + b.height_m + cfg.carry_clearance_m + self.half_m
        if not held:
            # The success test's geometry only (a prediction has no speed and no contacts).
            if in_bowl(c, 0.0, bowl, b, rest_speed_m_s=math.inf):
                return _Decision(
                    "retreat", _xyz(p[0], p[1], max(p[2], z_carry)), _OPEN, cfg.speed_m
                )
            return None
        z_release = bowl[2] + b.floor_m + cfg.release_gap_m + self.half_m
        dxy = math.hypot(bowl[0] - p[0], bowl[1] - p[1])
        low = p[2] < z_carry - cfg.reach_z_m
        if dxy < (cfg.track_xy_m if low else cfg.align_xy_m):
            if p[2] - z_release < cfg.reach_z_m:
                return _Decision("release", p.copy(), _OPEN, cfg.slow_speed_m)
            return _Decision("lower", _xyz(bowl[0], bowl[1], z_release), _CLOSED, cfg.slow_speed_m)
        if low:
            return _Decision("raise", _xyz(p[0], p[1], z_carry), _CLOSED, self._lift_speed(c))
        return _Decision("carry", _xyz(bowl[0], bowl[1], z_carry), _CLOSED, cfg.speed_m)

    # Segments, actions and the prediction ----------------------------------------------------

    def _continues(self, segment: _Segment | None, d: _Decision) -> bool:
        """The rollout keeps its segment while the decision stays the same."""
        if segment is None:
            return False
        prev = segment.decision
        return (
            prev.phase == d.phase
            and prev.gripper == d.gripper
            and prev.speed_m == d.speed_m
            and prev.yaw_rad == d.yaw_rad
            and float(np.abs(np.clip(d.waypoint, self.lo_m, self.hi_m) - segment.waypoint).max())
            < _SAME_WAYPOINT_M
        )

    def _segment(self, s: _State, d: _Decision) -> _Segment:
        cfg = self.config
        wp = np.clip(d.waypoint, self.lo_m, self.hi_m)
        delta = wp - s.p
        yaw = gripper_yaw(s.r) if d.yaw_rad is None else d.yaw_rad
        goal = pin.rpy.rpyToMatrix(0.0, 0.0, yaw) @ POINT_DOWN
        w = pin.log3(goal @ s.r.T)  # base-frame rotation vector from s.r to goal
        steps = max(
            math.ceil(float(np.linalg.norm(delta)) / d.speed_m - 1e-9),
            math.ceil(float(np.linalg.norm(w)) / cfg.turn_rad - 1e-9),
            cfg.min_segment_steps,
        )
        return _Segment(
            decision=d,
            waypoint=wp,
            steps_left=steps,
            step_m=delta / steps,
            step_rpy=pin.rpy.matrixToRpy(pin.exp3(w / steps)),
        )

    def _act(self, s: _State, i: int, seg: _Segment, out: FloatArray) -> None:
        """Write the next action of ``seg`` into ``out`` (7,) and advance ``s`` by it."""
        if seg.steps_left > 0:
            out[0:3] = np.clip(seg.step_m, -self.max_step_m, self.max_step_m)
            out[3:6] = np.clip(seg.step_rpy, -self.max_step_rad, self.max_step_rad)
            seg.steps_left -= 1
        else:
            out[0:6] = 0.0
        grip = seg.decision.gripper
        out[6] = grip if self.open_value == 1.0 else 1.0 - grip

        # Predict: the EE stage integrates exactly this; the gripper settles within a step.
        held_before = s.g < self.config.closed_fraction and self._between(s, i)
        between = self._between(s, i)
        s.p = s.p + out[0:3]
        s.r = pin.rpy.rpyToMatrix(float(out[3]), float(out[4]), float(out[5])) @ s.r
        if grip == _OPEN:
            if held_before:
                self._drop(s, i)
            s.g = 1.0
        else:
            s.g = 0.5 * self.config.closed_fraction if between else 0.0
            if held_before:
                s.cubes[i] = s.cubes[i] + out[0:3]

    def _drop(self, s: _State, i: int) -> None:
        """A released cube falls: into the bowl when above it, else onto the table."""
        c = s.cubes[i]
        rest = self.table_z_m + self.half_m
        b = self.task.bowl
        bowl = s.bowl
        if (
            bowl is not None
            and b is not None
            and math.hypot(c[0] - bowl[0], c[1] - bowl[1]) < b.inner_radius_m
        ):
            rest = bowl[2] + b.floor_m + self.half_m
        s.cubes[i] = _xyz(c[0], c[1], rest)

    def _add_noise(self, actions: FloatArray) -> None:
        n = self.noise
        if n.translation_sigma_m > 0.0:
            actions[:, 0:3] += self._rng.normal(0.0, n.translation_sigma_m, (len(actions), 3))
        if n.rotation_sigma_rad > 0.0:
            actions[:, 3:6] += self._rng.normal(0.0, n.rotation_sigma_rad, (len(actions), 3))
        np.clip(actions[:, 0:3], -self.max_step_m, self.max_step_m, out=actions[:, 0:3])
        np.clip(actions[:, 3:6], -self.max_step_rad, self.max_step_rad, out=actions[:, 3:6])


def _xyz(x: float, y: float, z: float) -> FloatArray:
    return np.array([x, y, z], dtype=np.float64)


def expert_noise(config: Config) -> ExpertNoise | None:
    """The expert's noise from ``[sim]`` (None: a clean expert)."""
    s = config.sim
    if s.noise_translation_m == 0 and s.noise_rotation_rad == 0 and s.wrong_mode_prob == 0:
        return None
    return ExpertNoise(
        translation_sigma_m=s.noise_translation_m,
        rotation_sigma_rad=s.noise_rotation_rad,
        wrong_mode_prob=s.wrong_mode_prob,
    )


def expert_config(config: Config) -> ExpertConfig:
    """The scripted expert's motion parameters from ``[sim]``."""
    return ExpertConfig(square_up=config.sim.expert_square_up)
