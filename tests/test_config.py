"""Configuration: schema, layer precedence, overrides, errors naming file + key + expectation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from vote_ctrl.config import (
    SECTIONS,
    Config,
    documented_defaults,
    file_layer,
    load_config,
    merge_layers,
    override_layer,
    schema_doc,
)
from vote_ctrl.errors import ConfigError


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_the_documented_defaults_are_the_schema_and_read_back_unchanged(tmp_path: Path) -> None:
    # A default lives in one place (its field); the documentation is generated from it.
    text = documented_defaults()
    for name, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f"{f.name} = " in text, f"{name}.{f.name}"
    path = write(tmp_path / "defaults.toml", text)
    config, _ = merge_layers([file_layer(path)])
    assert config == Config()
    assert "action ticks per second" in schema_doc()  # the field's description


def test_precedence_default_preset_robot_file_set(tmp_path: Path) -> None:
    preset = write(
        tmp_path / "p.toml",
        "[control]\naction_hz = 10.0\nservo_hz = 250.0\n[ensemble]\ntau = 0.1\n",
    )
    user = write(tmp_path / "u.toml", "[control]\nmax_committee = 4\n[ensemble]\ntau = 0.2\n")
    r = load_config(
        robot="widowx", preset=str(preset), config_file=user, overrides=["ensemble.tau=0.3"]
    )
    c = r.config
    assert c.control.action_hz == 5.0  # robot.toml beats the preset
    assert c.control.max_committee == 4  # --config beats default
    assert c.ensemble.tau == 0.3  # --set beats everything
    assert c.run.robot == "widowx"
    assert r.origin["ensemble.tau"] == "--set ensemble.tau=0.3"
    assert r.origin["control.action_hz"].endswith("robots/widowx/robot.toml")
    assert r.layers[0] == "defaults"


def test_task_layer_skips_the_task_description(tmp_path: Path) -> None:
    task = write(
        tmp_path / "t.toml", '[task]\nname = "pick"\nobjects = 3\n[control]\naction_hz = 8.0\n'
    )
    layer = file_layer(task, description_table="task")
    config, _ = merge_layers([layer])
    assert config.control.action_hz == 8.0 and "task" not in layer.tables
    with pytest.raises(ConfigError, match=r"a \[task\] table belongs in task files"):
        file_layer(task)  # a task table in a plain config file


def test_set_values_are_parsed_as_toml_with_bare_strings() -> None:
    c = load_config(
        overrides=[
            "ensemble.kind=temporal",
            "ensemble.dims=[0, 1, 2]",
            "realtime.sched_fifo=false",
            "control.action_hz=46",
            'run.runs_dir="/tmp/x y"',
            "planner.trigger = every",
        ]
    ).config
    assert c.ensemble.kind == "temporal" and c.ensemble.dims == [0, 1, 2]
    assert c.realtime.sched_fifo is False
    assert c.control.action_hz == 46.0 and isinstance(c.control.action_hz, float)
    assert c.run.runs_dir == "/tmp/x y" and c.planner.trigger == "every"


@pytest.mark.parametrize(
    "text, key, expected",
    [
        ("[control]\naction_hz = -5.0\n", "control.action_hz", "expected a number in (0, 10000]"),
        ("[control]\nservo_hz = 0\n", "control.servo_hz", "expected a number in (0, 20000]"),
        ("[ensemble]\ntau = 1.5\n", "ensemble.tau", "expected a number in [-1, 1], got 1.5"),
        ('[ensemble]\ntau = "high"\n', "ensemble.tau", "got 'high'"),
        ('[ensemble]\nkind = "voting"\n', "ensemble.kind", "expected one of 'vote'"),
        ("[control]\nmax_committee = 2.5\n", "control.max_committee", "expected an integer"),
        ("[control]\nmax_committee = true\n", "control.max_committee", "expected an integer"),
        ("[realtime]\nsched_fifo = 1\n", "realtime.sched_fifo", "expected true or false"),
        ("[ensemble]\ndims = []\n", "ensemble.dims", "non-empty list"),
        ("[ensemble]\ndims = [0, 0]\n", "ensemble.dims", "no repeated values"),
        ("[ensemble]\ndims = [0, 9]\n", "ensemble.dims", "dims < chunks.action_dim = 7"),
        ("[chunks]\nmax_abs = [1.0, 2.0]\n", "chunks.max_abs", "expected 7 numbers"),
        ("[control]\nrate = 5\n", "control.rate", "unknown key; [control] has: action_hz"),
        ("[contorl]\naction_hz = 5\n", "contorl", "unknown section; sections are: run"),
        ('[robot]\nname = "x"\n', "robot", "belongs in robot.toml files"),
        ("control = 5\n", "control", "expected a table [control]"),
    ],
)
def test_bad_values_name_the_file_the_key_and_the_expectation(
    tmp_path: Path, text: str, key: str, expected: str
) -> None:
    path = write(tmp_path / "bad.toml", text)
    with pytest.raises(ConfigError) as exc:
        load_config(config_file=path)
    msg = str(exc.value)
    assert "bad.toml" in msg and key in msg and expected in msg, msg
    assert exc.value.key == key


def test_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    path = write(tmp_path / "broken.toml", "[control\naction_hz = 5\n")
    with pytest.raises(ConfigError, match=r"broken.toml: invalid TOML"):
        load_config(config_file=path)
    with pytest.raises(ConfigError, match=r"nope\.toml: file not found"):
        load_config(config_file=tmp_path / "nope.toml")


def test_bad_override_syntax() -> None:
    for bad in ("ensemble.tau", "tau=0.3", "ensemble.=1", "a.b.c=1"):
        with pytest.raises(ConfigError, match=r"expected --set section\.key=value|unknown"):
            override_layer([bad])
    with pytest.raises(ConfigError, match=r"--set ensemble.tau=7: ensemble.tau"):
        load_config(overrides=["ensemble.tau=7"])


def test_unknown_robot_task_and_preset_are_clear() -> None:
    from vote_ctrl.errors import ResourceError

    with pytest.raises(ResourceError, match=r"unknown robot 'ur5'; known robots: .*widowx"):
        load_config(robot="ur5")
    with pytest.raises(ResourceError, match="unknown task 'fold_laundry'"):
        load_config(task="fold_laundry")
    with pytest.raises(ResourceError, match="unknown preset 'fast'"):
        load_config(preset="fast")


def test_resolved_toml_round_trips(tmp_path: Path) -> None:
    r = load_config(robot="widowx", overrides=["ensemble.tau=0.25", "ensemble.dims=[0,1,2]"])
    text = r.to_toml()
    assert "# from --set ensemble.tau=0.25" in text
    again = load_config(config_file=write(tmp_path / "resolved.toml", text)).config
    assert again == r.config


def test_rates_and_gains_are_cross_checked() -> None:
    """action_hz above servo_hz, or a filter gain above 1/dt, is a one-line ConfigError
    naming the key, before anything runs."""
    with pytest.raises(
        ConfigError,
        match=r"control\.action_hz: expected at most "
        r"control\.servo_hz = 500",
    ):
        load_config(overrides=["control.action_hz=1000"])
    with pytest.raises(ConfigError, match=r"safety\.kp_1_s: expected at most"):
        load_config(overrides=["control.servo_hz=10", "control.action_hz=5"])
    with pytest.raises(ConfigError, match=r"planner\.worker_cpus: CPUs \[1\]"):
        load_config(overrides=["planner.worker_cpus=[1]", "realtime.control_cpus=[0, 1]"])


def test_sections_built_in_python_are_validated_too() -> None:
    from vote_ctrl.control.settings import IKConfig, SafetyConfig
    from vote_ctrl.runtime.settings import PlannerConfig

    with pytest.raises(ValueError, match=r"ik\.max_iterations: expected an integer"):
        IKConfig(max_iterations=0)
    with pytest.raises(ValueError, match=r"planner\.mode: expected one of"):
        PlannerConfig(mode="fork")  # type: ignore[arg-type]
    assert SafetyConfig(kp_1_s=5).kp_1_s == 5.0 and isinstance(SafetyConfig(kp_1_s=5).kp_1_s, float)


def test_the_policy_keys_have_their_own_section_and_old_names_say_where_they_went() -> None:
    from vote_ctrl.config import ConfigError

    cfg = load_config(robot="widowx", overrides=["policy.name=scripted", "policy.chunk=4"])
    assert cfg.config.policy.name == "scripted" and cfg.config.policy.chunk == 4
    assert cfg.origin["policy.chunk"] == "--set policy.chunk=4"
    for old, new in (("sim.policy", "policy.name"), ("sim.camera", "policy.camera")):
        with pytest.raises(ConfigError, match=f"{old}: moved: it is {new} now"):
            load_config(overrides=[f"{old}=x"])


def test_each_section_is_declared_beside_its_component() -> None:
    """Config collects the sections; each but [run] lives in its component's package."""
    homes = {name: cls.__module__ for name, cls in SECTIONS.items()}
    assert homes.pop("run") == "vote_ctrl.config"
    assert homes == {
        "control": "vote_ctrl.control.settings",
        "ensemble": "vote_ctrl.ensemble",
        "chunks": "vote_ctrl.chunks",
        "planner": "vote_ctrl.runtime.settings",
        "execution": "vote_ctrl.runtime.settings",
        "latency": "vote_ctrl.runtime.settings",
        "lateness": "vote_ctrl.runtime.settings",
        "watchdog": "vote_ctrl.control.settings",
        "realtime": "vote_ctrl.timing.settings",
        "ik": "vote_ctrl.control.settings",
        "smoothing": "vote_ctrl.control.settings",
        "safety": "vote_ctrl.control.settings",
        "policy": "vote_ctrl.policy.settings",
        "sim": "vote_ctrl.sim.settings",
        "can": "vote_ctrl.drivers.can.settings",
        "dynamixel": "vote_ctrl.drivers.dynamixel.settings",
        "hw": "vote_ctrl.hw.settings",
        "remote": "vote_ctrl.policy.remote.settings",
        "scene": "vote_ctrl.sim.settings",
    }
