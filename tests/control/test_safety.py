"""SafetyFilter (real OSQP and DAQP): joint barrier, velocity cap, workspace walls, back-end
agreement, failures that brake, and measured joints already outside."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vote_ctrl.control.faults import ControlFault
from vote_ctrl.control.safety import SafetyFilter
from vote_ctrl.control.settings import SafetyBackend, SafetyConfig
from vote_ctrl.robot import Robot, load_robot

DT = 0.002
# wrist_rotate turns about the gripper axis: it moves neither the TCP nor the wrist point, so
# the workspace rows stay out of the joint tests.
WRIST_ROTATE = 5
BACKENDS: list[SafetyBackend] = ["osqp", "daqp"]
TOL = 1e-9


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


def make(robot: Robot, backend: SafetyBackend, **config: float | bool | int) -> SafetyFilter:
    f = SafetyFilter(robot, DT, SafetyConfig(backend=backend, **config))  # type: ignore[arg-type]
    f.warm_up(robot.home_q)
    return f


def points(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kin = robot.kinematics
    return kin.tcp_position(q), kin.wrist_position(q)


def push(
    f: SafetyFilter, q0: np.ndarray, v_ref_of_q, ticks: int
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Kinematic plant (measured q = the previous command) driven by a velocity reference
    ``v_ref_of_q(q)`` (q_ref = q, so v_ref = (1 - kp dt) qd_ref): returns q and v per tick."""
    q = np.array(q0, dtype=np.float64)
    f.reset(q)
    kp_dt = f.config.kp_1_s * DT
    qs, vs, status = [], [], []
    for _ in range(ticks):
        qd_ref = v_ref_of_q(q) / (1.0 - kp_dt)
        q_cmd, v = f.filter(q, q, qd_ref)
        q = q_cmd.copy()
        qs.append(q)
        vs.append(v.copy())
        status.append(f.stats.status)
    return np.array(qs), np.array(vs), status


def assert_accel_within(robot: Robot, vs: np.ndarray, v0: np.ndarray | None = None) -> None:
    prev = np.zeros(robot.n_joints) if v0 is None else v0
    dv = np.abs(np.diff(np.vstack([prev, vs]), axis=0))
    assert np.all(dv <= robot.acceleration_rad_s2 * DT + TOL), dv.max(axis=0) / DT


@pytest.mark.parametrize("backend", BACKENDS)
def test_reference_past_a_joint_limit_is_cut_at_the_barrier(
    robot: Robot, backend: SafetyBackend
) -> None:
    f = make(robot, backend)
    j = WRIST_ROTATE
    vmax = robot.velocity_rad_s[j]

    def v_ref(q: np.ndarray) -> np.ndarray:
        v = np.zeros(robot.n_joints)
        v[j] = vmax
        return v

    qs, vs, _ = push(f, robot.home_q, v_ref, 1000)
    assert qs[:, j].max() <= robot.upper_safe_rad[j] + TOL
    assert qs[-1, j] == pytest.approx(robot.upper_safe_rad[j], abs=1e-4)  # settles there
    assert np.abs(vs[:, j]).max() == pytest.approx(vmax)  # reached full speed first
    assert_accel_within(robot, vs)  # braked within the acceleration limit
    assert f.counters.accel_overrides == 0
    assert f.counters.interventions > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_velocity_is_capped(robot: Robot, backend: SafetyBackend) -> None:
    f = make(robot, backend)
    q = np.array(robot.home_q)
    f.reset(q)
    rng = np.random.default_rng(3)
    for i in range(300):
        qd_ref = rng.uniform(-50.0, 50.0, robot.n_joints)
        qd_ref[WRIST_ROTATE] = 10.0
        q_cmd, v = f.filter(q, q, qd_ref)
        assert np.all(np.abs(v) <= robot.velocity_rad_s + TOL), i
        q = q_cmd.copy()
    assert v[WRIST_ROTATE] == pytest.approx(robot.velocity_rad_s[WRIST_ROTATE])
    assert f.active.velocity[WRIST_ROTATE]


def jac_pinv_velocity(robot: Robot, q: np.ndarray, tcp_velocity: np.ndarray) -> np.ndarray:
    j = robot.kinematics.tcp_jacobian(q)[:3]
    return np.linalg.pinv(j) @ tcp_velocity


@pytest.mark.parametrize("backend", BACKENDS)
def test_reference_into_the_table_stops_at_the_floor(robot: Robot, backend: SafetyBackend) -> None:
    f = make(robot, backend)
    down = np.array([0.0, 0.0, -0.3])  # m/s, straight down through the table
    qs, vs, _ = push(f, robot.home_q, lambda q: jac_pinv_velocity(robot, q, down), 800)
    floor = max(robot.workspace.tcp.lo_m[2], robot.workspace.table_z_m)
    z = np.array([points(robot, q)[0][2] for q in qs])
    assert z.min() >= floor - 1e-6
    assert z[-1] == pytest.approx(floor + f.config.workspace_margin_m, abs=2e-4)
    assert f.counters.workspace_slack_uses == 0
    assert f.active.workspace_lower[2]  # the TCP floor row binds at the end
    assert_accel_within(robot, vs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_reference_out_of_the_box_stops_at_the_wall(robot: Robot, backend: SafetyBackend) -> None:
    f = make(robot, backend)
    out = np.array([0.4, 0.0, 0.0])  # m/s, forward through the box's x wall at 0.45 m
    qs, vs, _ = push(f, robot.home_q, lambda q: jac_pinv_velocity(robot, q, out), 800)
    x = np.array([points(robot, q)[0][0] for q in qs])
    hi = robot.workspace.tcp.hi_m[0]
    assert x.max() <= hi + 1e-6
    assert x[-1] == pytest.approx(hi - f.config.workspace_margin_m, abs=2e-4)
    assert f.active.workspace_upper[0]
    assert_accel_within(robot, vs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_workspace_outranks_acceleration(robot: Robot, backend: SafetyBackend) -> None:
    """Diving at the floor too fast to stop within the acceleration limit: stage 2 relaxes the
    acceleration (counted) and the floor holds."""
    f = make(robot, backend)
    floor = max(robot.workspace.tcp.lo_m[2], robot.workspace.table_z_m)
    q = np.array(robot.home_q)
    for _ in range(50):  # walk the TCP down to 8 mm above the filter's floor
        z = points(robot, q)[0][2]
        q = q + jac_pinv_velocity(robot, q, np.array([0.0, 0.0, floor + 0.009 - z]))
    assert points(robot, q)[0][2] == pytest.approx(floor + 0.009, abs=1e-6)
    dive = jac_pinv_velocity(robot, q, np.array([0.0, 0.0, -0.5]))  # 0.5 m/s down
    assert np.all(np.abs(dive) < robot.velocity_rad_s)
    f.reset(q, dive)
    kp_dt = f.config.kp_1_s * DT
    zs = []
    for _ in range(100):
        q_cmd, _ = f.filter(q, q, dive / (1.0 - kp_dt))
        q = q_cmd.copy()
        zs.append(points(robot, q)[0][2])
    assert min(zs) >= floor - 1e-6
    assert f.counters.relaxed_solves >= 1
    assert f.counters.accel_overrides >= 1
    assert f.counters.workspace_slack_uses == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_joint_barrier_outranks_acceleration(robot: Robot, backend: SafetyBackend) -> None:
    """At full speed 0.01 rad before the limit: the joint stops there, beyond a_max."""
    f = make(robot, backend)
    j = WRIST_ROTATE
    q = np.array(robot.home_q)
    q[j] = robot.upper_safe_rad[j] - 0.01
    v0 = np.zeros(robot.n_joints)
    v0[j] = robot.velocity_rad_s[j]
    f.reset(q, v0)
    for _ in range(20):
        q_cmd, _ = f.filter(q, q, v0)
        assert q_cmd[j] <= robot.upper_safe_rad[j] + TOL
        q = q_cmd.copy()
    assert f.counters.accel_overrides >= 1
    assert f.stats.accel_override is False  # at rest on the limit now
    assert q[j] == pytest.approx(robot.upper_safe_rad[j], abs=1e-6)


def inside(robot: Robot, f: SafetyFilter, q: np.ndarray) -> bool:
    tcp, wrist = points(robot, q)
    p = np.concatenate([tcp, wrist])
    return bool(np.all(p > f.box_lo_m) and np.all(p < f.box_hi_m))


def test_osqp_and_daqp_agree_on_random_feasible_problems(robot: Robot) -> None:
    filters = {b: make(robot, b, skip_qp_when_feasible=False) for b in BACKENDS}
    rng = np.random.default_rng(7)
    checked = 0
    worst = 0.0
    while checked < 300:
        q = np.clip(
            robot.home_q + rng.uniform(-0.6, 0.6, robot.n_joints),
            robot.lower_safe_rad,
            robot.upper_safe_rad,
        )
        if not inside(robot, filters["daqp"], q):
            continue
        v_prev = rng.uniform(-1.5, 1.5, robot.n_joints)
        q_ref = q + rng.uniform(-0.05, 0.05, robot.n_joints)
        qd_ref = rng.uniform(-4.0, 4.0, robot.n_joints)
        out = {}
        for b, f in filters.items():
            f.reset(q, v_prev)
            _, v = f.filter(q, q_ref, qd_ref)
            assert f.stats.status in ("solved", "relaxed"), (b, f.stats.status)
            out[b] = v.copy()
        worst = max(worst, float(np.abs(out["osqp"] - out["daqp"]).max()))
        checked += 1
    assert worst < 1e-3
    for f in filters.values():
        assert f.counters.brakes == 0
        assert f.counters.interventions == 300  # every random reference was infeasible


def test_jacobian_entries_at_exact_zero_keep_the_osqp_pattern(robot: Robot) -> None:
    """At the zero pose many Jacobian entries are exactly 0; OSQP's fixed pattern (built from a
    mask, not from a dense matrix) must keep taking them and agree with DAQP."""
    filters = {b: make(robot, b, skip_qp_when_feasible=False) for b in BACKENDS}
    zero = robot.pose("zero")
    assert np.sum(robot.kinematics.tcp_jacobian(zero)[:3] == 0.0) > 3
    nnz = filters["osqp"]._backend.nnz  # type: ignore[attr-defined]
    for q in (robot.home_q, zero, robot.home_q):
        out = {}
        for b, f in filters.items():
            f.reset(q)
            _, v = f.filter(q, q, np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]))
            out[b] = v.copy()
        np.testing.assert_allclose(out["osqp"], out["daqp"], atol=1e-3)
    assert filters["osqp"]._backend.nnz == nnz  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("backend", "config"),
    [("osqp", {"osqp_max_iter": 1}), ("daqp", {"daqp_iter_limit": 1})],
)
def test_solver_failure_brakes_and_is_counted(
    robot: Robot, backend: SafetyBackend, config: dict[str, int]
) -> None:
    f = SafetyFilter(robot, DT, SafetyConfig(backend=backend, **config))
    q = np.array(robot.home_q)
    v_prev = np.full(robot.n_joints, 0.5)
    f.reset(q, v_prev)
    q_cmd, v = f.filter(q, q, np.array([3.0, -3.0, 3.0, -3.0, 3.0, -3.0]))
    assert f.stats.status == "brake_solver"
    assert f.counters.brakes == 1 and f.counters.solver_failures == 1
    np.testing.assert_allclose(v, v_prev - robot.acceleration_rad_s2 * DT)  # decelerating
    np.testing.assert_allclose(q_cmd, q + v * DT)


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_reference_brakes(robot: Robot, backend: SafetyBackend) -> None:
    f = make(robot, backend)
    q = np.array(robot.home_q)
    f.reset(q, np.full(robot.n_joints, -0.2))
    qd_ref = np.zeros(robot.n_joints)
    qd_ref[4] = np.inf
    _, v = f.filter(q, q, qd_ref)
    assert f.stats.status == "brake_input"
    assert f.counters.invalid_references == 1 and f.counters.brakes == 1
    assert np.all(np.isfinite(v)) and np.all(np.abs(v) < 0.2)


def test_non_finite_measured_joints_raise_a_control_fault(robot: Robot) -> None:
    f = make(robot, "daqp")
    q = np.array(robot.home_q)
    q[1] = np.nan
    with pytest.raises(ControlFault, match="invalid_feedback"):
        f.filter(q, np.array(robot.home_q), np.zeros(6))


@pytest.mark.parametrize("backend", BACKENDS)
def test_measured_joints_outside_are_never_pushed_further_out(
    robot: Robot, backend: SafetyBackend
) -> None:
    f = make(robot, backend)
    j = WRIST_ROTATE
    up, up_safe, vmax = robot.upper_rad[j], robot.upper_safe_rad[j], robot.velocity_rad_s[j]
    outward = np.zeros(robot.n_joints)
    outward[j] = 2.0
    for beyond_safe, expect in ((0.02, "band"), (0.05 + 0.002, "near"), (0.05 + 0.3, "far")):
        q = np.array(robot.home_q)
        q[j] = up_safe + beyond_safe
        f.reset(q)
        q_cmd, v = f.filter(q, q, outward)  # the reference pushes further out
        assert v[j] <= TOL
        if expect == "band":  # inside the hard limit: hold there (never further out)
            assert v[j] == pytest.approx(0.0, abs=TOL)
        elif expect == "near":  # just past the hard limit: back onto it in one tick
            assert q_cmd[j] == pytest.approx(up, abs=1e-12)
        else:  # far past it: back at full speed
            assert v[j] == pytest.approx(-vmax)


@pytest.mark.parametrize("backend", BACKENDS)
def test_stats_tell_pass_from_intervention(robot: Robot, backend: SafetyBackend) -> None:
    f = make(robot, backend)
    q = np.array(robot.home_q)
    f.reset(q)
    qd = np.full(robot.n_joints, 0.01)
    _, v = f.filter(q, q, qd)
    assert f.stats.status == "pass"
    assert not f.stats.intervened and f.stats.delta_norm_rad_s == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(v, qd * (1 - f.config.kp_1_s * DT))
    _, v = f.filter(q + v * DT, q, np.full(robot.n_joints, 3.0))  # far more than a_max dt
    assert f.stats.status == "solved" and f.stats.intervened
    assert f.active.acceleration.all()
    assert f.stats.delta_norm_rad_s > 1.0


def test_the_filter_uses_its_own_kinematics_workspace(robot: Robot) -> None:
    f = make(robot, "daqp")
    other = robot.kinematics
    q = np.array(robot.home_q)
    pin.forwardKinematics(other.model, other.data, robot.pose("zero"))
    f.reset(q)
    f.filter(q, q, np.zeros(6))
    assert f._data is not other.data


def test_bad_configuration_is_rejected_with_its_name(robot: Robot) -> None:
    with pytest.raises(ValueError, match="kp_1_s \\* dt_s must be <= 1"):
        SafetyFilter(robot, DT, SafetyConfig(backend="daqp", kp_1_s=1000.0))
    with pytest.raises(ValueError, match=r"safety\.backend"):
        SafetyConfig(backend="qp")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="brake_fraction"):
        SafetyConfig(brake_fraction=1.5)
    with pytest.raises(ValueError, match="workspace_margin_m"):
        SafetyConfig(workspace_margin_m=0.2)
    # The filter's own check stands behind the schema's (a robot with a small box): force a
    # margin past the schema's bound to reach it.
    wide = SafetyConfig(backend="daqp")
    object.__setattr__(wide, "workspace_margin_m", 0.2)
    with pytest.raises(ValueError, match="empty workspace box"):
        SafetyFilter(robot, DT, wide)
