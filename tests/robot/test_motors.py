"""The [robot.motors] table of robot.toml (vote_ctrl/robot/motors.py): the shipped tables parse,
bad ones raise RobotDescriptionError naming the key."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from vote_ctrl.resources import robot_dir
from vote_ctrl.robot import RobotDescriptionError, load_description
from vote_ctrl.robot.motors import DAMIAO_MODELS


def copy(tmp_path: Path, name: str) -> Path:
    dst = tmp_path / name
    shutil.copytree(robot_dir(name), dst)
    return dst


def edit(folder: Path, old: str, new: str) -> None:
    path = folder / "robot.toml"
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def expect_error(folder: Path, *fragments: str) -> str:
    with pytest.raises(RobotDescriptionError) as info:
        load_description(folder)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_widowx_has_no_motors_table() -> None:
    assert load_description(robot_dir("widowx")).motors is None


def test_openarm_motors_parse() -> None:
    motors = load_description(robot_dir("openarm")).motors
    assert motors is not None
    assert [m.motor_id for m in motors.all] == list(range(0x01, 0x09))
    assert [m.reply_id for m in motors.all] == list(range(0x11, 0x19))
    for m in motors.all:
        assert m.model in DAMIAO_MODELS
        rng = m.mit
        assert rng is not None and m.torque_limit_nm <= rng.t_max
        assert m.kp <= rng.kp_max and m.kd <= rng.kd_max
    assert [m.joint for m in motors.all] == [f"joint{i}" for i in range(1, 8)] + ["gripper"]


def test_piper_motors_parse() -> None:
    motors = load_description(robot_dir("piper")).motors
    assert motors is not None and motors.protocol == "piper_v2"
    assert [m.motor_id for m in motors.all] == [1, 2, 3, 4, 5, 6, 7]
    assert all(m.model == "piper" and m.mit is None for m in motors.all)


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        # unknown Damiao model
        ('models = ["DM8009", "DM8009"', 'models = ["DM9999", "DM8009"', "robot.motors.models[0]"),
        # duplicate command id
        ("ids = [0x01, 0x02, 0x03", "ids = [0x01, 0x01, 0x03", "robot.motors.ids"),
        # the J5 DM4310 gets 12 N.m: beyond its 10 N.m range
        (
            "torque_limit_nm = [40.0, 40.0, 27.0, 27.0, 7.0",
            "torque_limit_nm = [40.0, 40.0, 27.0, 27.0, 12.0",
            "robot.motors.torque_limit_nm[4]",
        ),
        # the J1 DM8009 gets 60 N.m: beyond its 54 N.m range
        (
            "torque_limit_nm = [40.0,",
            "torque_limit_nm = [60.0,",
            "robot.motors.torque_limit_nm[0]",
        ),
        # six motors for seven joints
        (
            "ids = [0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07]",
            "ids = [1, 2, 3, 4, 5, 6]",
            "robot.motors.ids",
        ),
        ("kd = [3.0, 3.0, 2.0, 2.0, 1.0, 1.0, 1.0]", "kd = [3.0, 3.0]", "robot.motors.kd"),
        # the gripper's id collides with J1's
        ("id = 0x08", "id = 0x01", "robot.motors.ids"),
        # a reply id equal to a command id
        ("reply_ids = [0x11,", "reply_ids = [0x02,", "robot.motors.reply_ids"),
        # kp beyond the MIT range
        ("kp = [150.0,", "kp = [600.0,", "robot.motors.kp"),
        # the gripper needs two distinct motor angles
        ("open_rad = -1.0", "open_rad = 0.0", "robot.motors.gripper.open_rad"),
        ("direction = [1, 1,", "direction = [0, 1,", "robot.motors.direction[0]"),
        ('protocol = "damiao_mit"', 'protocol = "canopen"', "robot.motors.protocol"),
        ("torque_limit_nm = 5.0", "torque_limit_nm = 11.0", "robot.motors.gripper.torque_limit_nm"),
    ],
)
def test_bad_openarm_motors(tmp_path: Path, old: str, new: str, key: str) -> None:
    folder = copy(tmp_path, "openarm")
    edit(folder, old, new)
    expect_error(folder, key)


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('models = ["piper", "piper"', 'models = ["DM4310", "piper"', "robot.motors.models[0]"),
        ("ids = [1, 2, 3, 4, 5, 6]", "ids = [1, 2, 3, 4, 5, 5]", "robot.motors.ids"),
        ("reply_ids = [0, 0, 0, 0, 0, 0]", "reply_ids = [0, 0, 0]", "robot.motors.reply_ids"),
        ("id = 7", "id = 6", "robot.motors.ids"),
        ('model = "piper"', 'model = "DM4310"', "robot.motors.gripper.model"),
    ],
)
def test_bad_piper_motors(tmp_path: Path, old: str, new: str, key: str) -> None:
    folder = copy(tmp_path, "piper")
    edit(folder, old, new)
    expect_error(folder, key)
