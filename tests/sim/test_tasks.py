"""Task files: strict parsing, seeded episodes, success criteria (pure and from MjData)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.config import load_config
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.resources import task_file
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.sim.scene import build_scene, task_for_robot
from vote_ctrl.sim.tasks import (
    BOWL_NAME,
    Episode,
    SuccessChecker,
    TaskError,
    TaskSpec,
    check_reachable,
    in_bowl,
    lifted,
    load_task,
    sample_episode,
)

TASKS = ("pick_cube", "put_in_bowl")


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def pick() -> TaskSpec:
    return load_task("pick_cube")


@pytest.fixture(scope="module")
def bowl_task() -> TaskSpec:
    return load_task("put_in_bowl")


# Loading --------------------------------------------------------------------------------------


def test_pick_cube_file(pick: TaskSpec) -> None:
    assert pick.name == "pick_cube" and pick.kind == "pick"
    assert pick.source == task_file("pick_cube")
    assert [c.color for c in pick.cubes.cubes] == ["red", "green", "blue"]
    assert pick.object_names == ("red_cube", "green_cube", "blue_cube")
    assert pick.cubes.half_size_m == pytest.approx(0.015)
    assert pick.bowl is None
    assert pick.success.lift_m == pytest.approx(0.05)
    assert pick.success.hold_s == pytest.approx(0.5)
    assert math.isnan(pick.success.rest_speed_m_s)
    assert pick.step_limit == 60
    assert all("{color}" in t for t in pick.instructions)


def test_put_in_bowl_file(bowl_task: TaskSpec) -> None:
    assert bowl_task.kind == "put_in_bowl"
    assert bowl_task.bowl is not None
    assert bowl_task.object_names[-1] == BOWL_NAME
    assert bowl_task.bowl.outer_radius_m == pytest.approx(0.056)
    assert bowl_task.success.rest_speed_m_s > 0 and math.isnan(bowl_task.success.lift_m)


def test_load_by_path(pick: TaskSpec) -> None:
    assert load_task(task_file("pick_cube")).name == pick.name
    assert load_task(str(task_file("pick_cube"))).cubes == pick.cubes


@pytest.mark.parametrize("name", TASKS)
def test_task_file_is_a_valid_config_layer(name: str) -> None:
    # The config loader skips [task]; whatever else the file holds must be valid config.
    resolved = load_config(robot="widowx", task=name)
    assert resolved.config.run.task == name


def test_unknown_task_name() -> None:
    with pytest.raises(VoteCtrlError, match="unknown task 'no_such_task'"):
        load_task("no_such_task")


# Strict errors --------------------------------------------------------------------------------


@pytest.fixture
def task_copy(tmp_path: Path) -> tuple[Path, Path]:
    """Copies of both task files in a temporary folder."""
    pick = tmp_path / "pick_cube.toml"
    put = tmp_path / "put_in_bowl.toml"
    shutil.copy(task_file("pick_cube"), pick)
    shutil.copy(task_file("put_in_bowl"), put)
    return pick, put


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def expect_error(path: Path, *fragments: str) -> TaskError:
    with pytest.raises(TaskError) as info:
        load_task(path)
    message = str(info.value)
    assert str(path) in message, message
    for fragment in fragments:
        assert fragment in message, message
    return info.value


@pytest.mark.parametrize(
    ("old", "new", "fragments"),
    [
        ('name = "pick_cube"', 'name = "pick_cube"\ncolour = 1', ("task.colour", "unknown key")),
        ("mass_kg = 0.03", "mass_kg = 0.03\nmass_g = 30", ("task.cubes.mass_g", "unknown key")),
        ("mass_kg = 0.03", 'mass_kg = "heavy"', ("task.cubes.mass_kg", "number > 0, got 'heavy'")),
        ("mass_kg = 0.03", "mass_kg = -0.03", ("task.cubes.mass_kg", "> 0")),
        ("half_size_m = 0.015", "half_size_m = true", ("task.cubes.half_size_m",)),
        ("step_limit = 60", "step_limit = 0", ("task.step_limit", "integer in [1,")),
        ("step_limit = 60", "step_limit = 60.5", ("task.step_limit", "expected an integer")),
        ('kind = "pick"', 'kind = "push"', ("task.kind", "one of 'pick', 'put_in_bowl'")),
        ("x_m = [0.20, 0.38]", "x_m = [0.38, 0.20]", ("task.placement.x_m", "lo <= hi")),
        ("x_m = [0.20, 0.38]", "x_m = [0.20]", ("task.placement.x_m", "expected 2 numbers")),
        ("yaw_rad = [-0.785398, 0.785398]", "yaw_rad = [-4.0, 0.0]", ("task.placement.yaw_rad",)),
        ("max_attempts = 1000", "max_attempts = 0", ("task.placement.max_attempts",)),
        ("min_gap_m = 0.03", "min_gap_m = -0.01", ("task.placement.min_gap_m",)),
        (
            "red = [0.85, 0.12, 0.10, 1.0]",
            "red = [0.85, 0.12, 1.5, 1.0]",
            ("task.cubes.colors.red", "every value in [0, 1]"),
        ),
        (
            "red = [0.85, 0.12, 0.10, 1.0]",
            "Red = [0.85, 0.12, 0.10, 1.0]",
            ("task.cubes.colors.Red", "lower-case"),
        ),
        (
            "friction = [1.0, 0.005, 0.0001]",
            "friction = [0.0, 0.005, 0.0001]",
            ("task.cubes.friction", "sliding friction"),
        ),
        ('"lift the {color} cube"', '"lift the cube"', ("task.instructions", "{color}")),
        (
            '"lift the {color} cube"',
            '"lift the {color} {size} cube"',
            ("task.instructions", "no other field"),
        ),
        ('"lift the {color} cube"', '"lift the {color cube"', ("task.instructions",)),
        ("instructions = [", "instructions = [] #", ("task.instructions", "non-empty list")),
        (
            "lift_m = 0.05",
            "lift_m = 0.05\nrest_speed_m_s = 0.02",
            ("task.success.rest_speed_m_s", "unknown key"),
        ),
        ("lift_m = 0.05", "", ("task.success.lift_m", "missing required key")),
        (
            "[task.success]",
            "[task.bowl]\ninner_radius_m = 0.05\n[task.success]",
            ("task.bowl", "put_in_bowl"),
        ),
    ],
)
def test_bad_pick_file(
    task_copy: tuple[Path, Path], old: str, new: str, fragments: tuple[str, ...]
) -> None:
    path = task_copy[0]
    edit(path, old, new)
    err = expect_error(path, *fragments)
    assert err.source == str(path)


@pytest.mark.parametrize(
    ("old", "new", "fragments"),
    [
        ("segments = 16", "segments = 3", ("task.bowl.segments", "[6, 64]")),
        ("height_m = 0.04", "height_m = 0.02", ("task.bowl.height_m", "not below the rim")),
        ("floor_m = 0.005", "floor_m = 0.05", ("task.bowl.floor_m", "thinner")),
        ("inner_radius_m = 0.05", "inner_radius_m = 0.02", ("task.bowl.inner_radius_m", "room")),
        ("rest_speed_m_s = 0.02", "rest_speed_m_s = 0.0", ("task.success.rest_speed_m_s",)),
        ("hold_s = 0.5", "hold_s = 0.5\nlift_m = 0.05", ("task.success.lift_m", "unknown key")),
    ],
)
def test_bad_put_in_bowl_file(
    task_copy: tuple[Path, Path], old: str, new: str, fragments: tuple[str, ...]
) -> None:
    edit(task_copy[1], old, new)
    expect_error(task_copy[1], *fragments)


def test_put_in_bowl_needs_a_bowl(task_copy: tuple[Path, Path]) -> None:
    path = task_copy[1]
    text = path.read_text()
    start = text.index("[task.bowl]")
    end = text.index("[task.placement]")
    path.write_text(text[:start] + text[end:])
    expect_error(path, "task.bowl", "missing required key")


def test_not_toml_and_no_task_table(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[task]\nname = "x\n')
    expect_error(bad, "invalid TOML")
    empty = tmp_path / "empty.toml"
    empty.write_text("[control]\naction_hz = 5.0\n")
    expect_error(empty, "missing required table [task]")
    expect_error(tmp_path / "missing.toml", "file not found")


def test_placement_outside_the_workspace(task_copy: tuple[Path, Path], robot: Robot) -> None:
    path = task_copy[0]
    edit(path, "x_m = [0.20, 0.38]", "x_m = [0.20, 0.60]")
    task = load_task(path)
    with pytest.raises(TaskError, match=r"task\.placement\.x_m.*TCP workspace"):
        build_scene(robot, task)
    ws = robot.workspace.tcp
    with pytest.raises(TaskError, match=str(path)):
        check_reachable(task, ws.lo_m, ws.hi_m)


def test_impossible_layout_names_the_placement(task_copy: tuple[Path, Path]) -> None:
    path = task_copy[1]
    edit(path, "x_m = [0.20, 0.38]", "x_m = [0.20, 0.22]")
    edit(path, "y_m = [-0.12, 0.20]", "y_m = [0.0, 0.02]")
    with pytest.raises(TaskError, match=r"task\.placement: no non-overlapping layout"):
        sample_episode(load_task(path), 0)


def test_a_layout_that_leaves_no_room_starts_over() -> None:
    """Seed 410424 on the OpenArm's small rectangle: the first two cubes leave no room for the
    third in 1000 draws; the layout is drawn again instead of failing the run."""
    task = task_for_robot(load_task("pick_cube"), load_robot("openarm"))
    check_layout(task, sample_episode(task, 410424))


# Episodes -------------------------------------------------------------------------------------


def poses(episode: Episode) -> np.ndarray:
    return np.stack([np.r_[o.pos_m, o.quat] for o in episode.objects])


def check_layout(task: TaskSpec, episode: Episode) -> None:
    p = task.placement
    radii = [task.cubes.footprint_radius_m] * len(task.cubes.cubes)
    if task.bowl is not None:
        radii.append(task.bowl.outer_radius_m)
    assert tuple(o.name for o in episode.objects) == task.object_names
    for i, obj in enumerate(episode.objects):
        x, y, z = obj.pos_m
        assert p.x_m[0] <= x <= p.x_m[1] and p.y_m[0] <= y <= p.y_m[1]
        assert p.yaw_rad[0] <= obj.yaw_rad <= p.yaw_rad[1]
        expected_z = task.cubes.half_size_m if obj.name != BOWL_NAME else 0.0
        assert z == pytest.approx(expected_z)
        assert np.linalg.norm(obj.quat) == pytest.approx(1.0)
        assert not obj.pos_m.flags.writeable
        for j in range(i):
            gap = np.linalg.norm(obj.pos_m[:2] - episode.objects[j].pos_m[:2])
            assert gap >= radii[i] + radii[j] + p.min_gap_m - 1e-12


@pytest.mark.parametrize("name", TASKS)
def test_sampling_is_deterministic(name: str) -> None:
    task = load_task(name)
    a, b = sample_episode(task, 7), sample_episode(task, 7)
    np.testing.assert_array_equal(poses(a), poses(b))
    assert (a.target_index, a.instruction) == (b.target_index, b.instruction)
    c = sample_episode(task, 8)
    assert not np.array_equal(poses(a), poses(c))


@pytest.mark.parametrize("name", TASKS)
def test_many_seeds_valid_and_varied(name: str) -> None:
    task = load_task(name)
    targets = set()
    instructions = set()
    for seed in range(200):
        episode = sample_episode(task, seed)
        check_layout(task, episode)
        targets.add(episode.target_color)
        instructions.add(episode.instruction)
        assert episode.target_color in episode.instruction
        assert episode.target.name == episode.target_name
        assert episode.pose(episode.target_name) is episode.objects[episode.target_index]
    assert targets == {c.color for c in task.cubes.cubes}
    assert len(instructions) == len(task.instructions) * len(task.cubes.cubes)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**63 - 1))
def test_any_seed_gives_a_valid_layout(seed: int) -> None:
    task = load_task("put_in_bowl")
    check_layout(task, sample_episode(task, seed))


def test_bad_seed(pick: TaskSpec) -> None:
    with pytest.raises(ValueError, match="seed"):
        sample_episode(pick, -1)


# Success criteria -----------------------------------------------------------------------------


def test_lifted_and_in_bowl_predicates(bowl_task: TaskSpec) -> None:
    start = np.array([0.3, 0.0, 0.015])
    assert lifted([0.3, 0.0, 0.065], start, 0.05)
    assert not lifted([0.3, 0.0, 0.0649], start, 0.05)
    b = bowl_task.bowl
    assert b is not None
    bowl = np.array([0.3, 0.1, 0.0])
    inside = [0.31, 0.12, 0.02]
    assert in_bowl(inside, 0.0, bowl, b, 0.02)
    assert not in_bowl(inside, 0.03, bowl, b, 0.02)  # still moving
    assert not in_bowl(inside, 0.0, bowl, b, 0.02, touching_robot=True)  # not released
    assert not in_bowl([0.3, 0.1 + b.inner_radius_m + 1e-3, 0.02], 0.0, bowl, b, 0.02)
    assert not in_bowl([0.3, 0.1, b.height_m + 1e-3], 0.0, bowl, b, 0.02)  # above the rim
    assert not in_bowl([0.3, 0.1, -0.01], 0.0, bowl, b, 0.02)


def test_checker_needs_the_hold_time(pick: TaskSpec) -> None:
    episode = sample_episode(pick, 0)
    start = episode.objects[episode.target_index].pos_m
    up = start + np.array([0.0, 0.0, 0.06])
    checker = SuccessChecker(episode)
    assert not checker.update(0.0, up)
    assert not checker.update(0.2, up)
    assert not checker.update(0.4, start)  # dropped: the timer restarts
    assert not checker.update(0.6, up)
    assert not checker.update(1.0, up)
    assert checker.update(1.1, up)
    assert checker.success_time_s == pytest.approx(1.1)
    assert checker.update(1.3, start)  # latched
    assert checker.succeeded and not checker.last_condition
    checker.reset()
    assert not checker.succeeded and checker.holding_since_s is None


def test_checker_put_in_bowl_needs_the_bowl(bowl_task: TaskSpec) -> None:
    checker = SuccessChecker(sample_episode(bowl_task, 0))
    with pytest.raises(ValueError, match="bowl position"):
        checker.update(0.0, [0.3, 0.0, 0.02])


def test_pick_success_from_mjdata(robot: Robot, pick: TaskSpec) -> None:
    scene = build_scene(robot, pick)
    episode = sample_episode(pick, 3)
    data = scene.new_data()
    scene.reset(data, episode)
    checker = SuccessChecker(episode)
    assert not checker.update_from(0.0, scene, data)
    # Hand-made state: the target cube held 6 cm above its start, at rest.
    obj = scene.object(episode.target_name)
    data.qpos[obj.qpos_adr + 2] += 0.06
    mujoco.mj_forward(scene.model, data)
    results = [checker.update_from(t, scene, data) for t in (0.2, 0.4, 0.6, 0.8)]
    assert results == [False, False, False, True]


def test_put_in_bowl_success_from_physics(robot: Robot, bowl_task: TaskSpec) -> None:
    scene = build_scene(robot, bowl_task)
    episode = sample_episode(bowl_task, 5)
    data = scene.new_data()
    scene.reset(data, episode)
    checker = SuccessChecker(episode)
    # Drop the target cube into the bowl and let it settle, checking at 5 Hz.
    obj = scene.object(episode.target_name)
    bowl = scene.object_position(data, BOWL_NAME)
    data.qpos[obj.qpos_adr : obj.qpos_adr + 3] = bowl + np.array([0.005, -0.005, 0.04])
    results = []
    steps_per_tick = round(0.2 / scene.model.opt.timestep)
    for _ in range(8):
        mujoco.mj_step(scene.model, data, steps_per_tick)
        results.append(checker.update_from(data.time, scene, data))
    cube = scene.object_position(data, episode.target_name)
    assert cube[2] == pytest.approx(bowl_task.bowl.floor_m + 0.015, abs=2e-3)  # type: ignore[union-attr]
    assert results[-1] and not results[0]
    assert checker.success_time_s is not None and checker.success_time_s <= 1.2
    # The same cube on the table beside the bowl never succeeds.
    scene.reset(data, episode)
    other = SuccessChecker(episode)
    for t in (0.0, 0.2, 0.4, 0.6, 0.8):
        assert not other.update_from(t, scene, data)
