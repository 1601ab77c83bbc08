"""The control path's configuration sections: ``[control]`` (rates, step grid), ``[watchdog]``,
``[ik]``, ``[smoothing]`` and ``[safety]``; collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import section

IKBackend = Literal["mink", "pinocchio"]
SafetyBackend = Literal["osqp", "daqp"]


@section("control")
class ControlConfig:
    """Rates and the step grid of the control loop (docs/design.md, 'Time')."""

    action_hz: Annotated[
        float,
        Field(gt=0.0, le=10000.0, description="action ticks per second (one ensemble vote each)"),
    ] = 5.0
    servo_hz: Annotated[
        float,
        Field(gt=0.0, le=20000.0, description="servo ticks per second (smoothing, safety, driver)"),
    ] = 500.0
    max_committee: Annotated[
        int,
        Field(ge=1, le=256, description="K+1: predictions per step drawn from the newest chunks"),
    ] = 8
    step_offset: Annotated[
        int, Field(ge=0, le=64, description="chunk action i is for step k_obs + i + step_offset")
    ] = 0
    max_joint_step_rad: Annotated[
        float,
        Field(
            gt=0.0,
            le=3.2,
            description=(
                "joint action spaces: the most a joint target moves in one action step, rad "
                "(a farther target is clipped toward it and counted)"
            ),
        ),
    ] = 0.15


@section("watchdog")
class WatchdogConfig:
    """Stale-policy watchdog: hold while nothing covers the current step; fault after a while."""

    stale_timeout_s: Annotated[
        float,
        Field(gt=0.0, le=3600.0, description="no prediction for this long -> stale-policy fault"),
    ] = 1.0
    first_chunk_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=3600.0,
            description="allowance for the first chunk (policy warm-up) before the fault",
        ),
    ] = 30.0
    on_fault: Annotated[
        Literal["hold", "stop"],
        Field(description="after a stale-policy fault: keep holding or end the run"),
    ] = "stop"
    feedback_timeout_s: Annotated[
        float, Field(gt=0.0, le=10.0, description="joint feedback older than this -> e-stop, s")
    ] = 0.05
    tracking_error_rad: Annotated[
        float, Field(gt=0.0, le=10.0, description="a joint this far from its command ...")
    ] = 0.5
    tracking_ticks: Annotated[
        int, Field(ge=1, le=1000000, description="... for this many servo ticks -> e-stop")
    ] = 50


@section("ik")
class IKConfig:
    """Inverse kinematics at action ticks (``vote_ctrl.control.ik``).

    The defaults keep one solve inside the 1 ms action-tick budget: a warm-started solve for
    one Bridge step needs about 2 iterations, and 6 bound the worst case (each back end's cost
    per solve: ``vote-ctrl bench pipeline``, stages ``ik-mink`` / ``ik-pinocchio``). Each
    solve moves a joint at most velocity limit / action_hz (the motion budget of one step)."""

    backend: Annotated[
        IKBackend,
        Field(description="pinocchio (damped least squares) or mink (QP on the MuJoCo model)"),
    ] = "pinocchio"
    solver: Annotated[Literal["daqp", "osqp"], Field(description="mink's QP solver")] = "daqp"
    max_iterations: Annotated[
        int, Field(ge=1, le=100, description="iterations per solve (bounds the action-tick cost)")
    ] = 6
    position_tolerance_m: Annotated[
        float, Field(gt=0.0, le=0.1, description="converged below this position error, m")
    ] = 1e-4
    rotation_tolerance_rad: Annotated[
        float, Field(gt=0.0, le=1.0, description="converged below this rotation error, rad")
    ] = 1e-3
    orientation_weight: Annotated[
        float,
        Field(
            gt=0.0,
            le=100.0,
            description="weight of 1 rad of orientation error against 1 m of position error",
        ),
    ] = 0.5
    posture_cost: Annotated[
        float,
        Field(
            ge=0.0,
            le=10.0,
            description=(
                "mink: cost of the posture task toward home, per rad (a regulariser: it biases the"
                " converged pose, keep it small)"
            ),
        ),
    ] = 1e-3
    lm_damping: Annotated[
        float,
        Field(
            ge=0.0,
            le=100.0,
            description="Levenberg-Marquardt damping scale on the squared weighted task error",
        ),
    ] = 1.0
    damping: Annotated[
        float,
        Field(
            ge=0.0,
            le=1.0,
            description="constant diagonal damping (mink global damping; DLS minimum)",
        ),
    ] = 1e-9


@section("smoothing")
class SmoothingConfig:
    """Ruckig smoothing at servo ticks (``vote_ctrl.control.smoothing``)."""

    pass_through: Annotated[
        bool,
        Field(
            description=(
                "pass consecutive targets through with a target velocity (false: stop at every "
                "target)"
            )
        ),
    ] = True
    resync_error_rad: Annotated[
        float,
        Field(
            gt=0.0,
            le=10.0,
            description=(
                "re-plan from the command when the filter held the reference back by more than "
                "this, rad"
            ),
        ),
    ] = 0.05


@section("safety")
class SafetyConfig:
    """The QP safety filter at servo ticks (``vote_ctrl.control.safety``)."""

    backend: Annotated[SafetyBackend, Field(description="QP solver of the filter")] = "osqp"
    base: Annotated[
        Literal["measured", "commanded"],
        Field(
            description=(
                "integrate commands from the measured joints or from the previous command "
                "(position-servoed arms)"
            )
        ),
    ] = "measured"
    kp_1_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=10000.0,
            description=(
                "position feedback gain of the reference velocity, 1/s (at most control.servo_hz)"
            ),
        ),
    ] = 20.0
    breach_tolerance_rad: Annotated[
        float,
        Field(gt=0.0, le=1.0, description="measured joints this far past a limit -> e-stop, rad"),
    ] = 0.02
    workspace_margin_m: Annotated[
        float,
        Field(
            ge=0.0,
            le=0.05,
            description=(
                "the workspace boxes shrink by this for the filter (linearization; plus the arm's "
                "tracking lag), m"
            ),
        ),
    ] = 0.001
    workspace_decel_m_s2: Annotated[
        float,
        Field(
            gt=0.0,
            le=100.0,
            description="deceleration the workspace barrier assumes toward a wall, m/s^2",
        ),
    ] = 2.0
    brake_fraction: Annotated[
        float,
        Field(
            gt=0.0,
            le=1.0,
            description="fraction of the acceleration limit the joint braking barrier assumes",
        ),
    ] = 0.9
    workspace_recover_m_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=10.0,
            description="speed at which a point outside its box is pushed back in, m/s",
        ),
    ] = 0.02
    workspace_weight: Annotated[
        float,
        Field(
            gt=0.0,
            le=1000000000.0,
            description="QP weight per (m/s)^2 of workspace slack (tracking: 1 per (rad/s)^2)",
        ),
    ] = 1e4
    workspace_slack_tolerance_m_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=10.0,
            description=(
                "workspace slack above this drops the acceleration window and counts as a slack "
                "use, m/s"
            ),
        ),
    ] = 0.05
    intervention_tolerance_rad_s: Annotated[
        float,
        Field(
            gt=0.0, le=10.0, description="|v - v_ref| above this counts as an intervention, rad/s"
        ),
    ] = 1e-4
    active_tolerance: Annotated[
        float,
        Field(
            gt=0.0,
            le=1.0,
            description="a row within this of its bound counts as active (rad/s or m/s)",
        ),
    ] = 1e-6
    skip_qp_when_feasible: Annotated[
        bool, Field(description="skip the QP when the reference satisfies every row")
    ] = True
    osqp_eps: Annotated[
        float, Field(gt=0.0, le=1.0, description="OSQP absolute and relative tolerance")
    ] = 1e-5
    osqp_max_iter: Annotated[
        int, Field(ge=1, le=1000000, description="OSQP iteration limit (a run that hits it brakes)")
    ] = 4000
    daqp_iter_limit: Annotated[
        int, Field(ge=1, le=1000000, description="DAQP iteration limit (a run that hits it brakes)")
    ] = 1000
