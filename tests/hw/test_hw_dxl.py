"""``vote-ctrl hw --robot widowx --port PATH`` against ``vote-ctrl emulate --robot widowx --port
PATH``: the WidowX's DYNAMIXEL path end to end, each command its own process as a user runs
them (the emulator makes a pty and a link to it at PATH)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import run_cli
from emulated_bus import DXL_SLACK, dxl_emulator
from watch import LineWatcher

from vote_ctrl.drivers.dynamixel import protocol as p
from vote_ctrl.drivers.dynamixel import table as t
from vote_ctrl.drivers.dynamixel.buslog import read_bus_log
from vote_ctrl.emulate.dynamixel.emulator import DxlEmulator
from vote_ctrl.emulate.faults import Fault
from vote_ctrl.emulate.scene_link import SceneServer
from vote_ctrl.robot import load_robot
from vote_ctrl.sim.tasks import load_task

ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _scene_port(k: int) -> str:
    return str(48100 + (os.getpid() * 7 + k) % 600)


def _hw(link: Path, cwd: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "vote_ctrl.cli", "hw", "--robot", "widowx", "--port", str(link)]
    cmd += [*extra, "--yes", "--json", *DXL_SLACK]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=ENV, timeout=240)


def _summary(res: subprocess.CompletedProcess[str] | str) -> dict:  # type: ignore[type-arg]
    text = res if isinstance(res, str) else res.stdout
    return json.loads(text.strip().splitlines()[-1])


def _run_dir(summary: dict, cwd: Path) -> Path:  # type: ignore[type-arg]
    run_dir = Path(summary["run_dir"])
    return run_dir if run_dir.is_absolute() else cwd / run_dir


def test_check_reads_every_servo_and_writes_nothing(tmp_path: Path) -> None:
    link, record = tmp_path / "ttyDXL", tmp_path / "emulator.log"
    with DxlEmulator(load_robot("widowx"), link=link, record_path=record) as emu:
        res = run_cli("hw", "--robot", "widowx", "--port", str(link), "--check", "--json")
        assert res.returncode == 0, res.stderr
        rows = _summary(res.stdout)["joints"]
        assert [r["id"] for r in rows] == list(range(1, 10))
        assert [r["joint"] for r in rows][2] == "shoulder (shadow)"
        assert all(r["error"] is None and not r["torque"] for r in rows)
        text = run_cli("hw", "--robot", "widowx", "--port", str(link), "--check")
        assert "9 servos answered; nothing written" in text.stdout, text.stdout
        assert not any(emu.servo(i).read("torque_enable") for i in range(1, 10))
    # what the emulator received: pings and reads, no write of any kind
    seen = b"".join(
        bytes.fromhex(hex_)
        for _, way, hex_ in (ln.split() for ln in record.read_text().splitlines())
        if way == "rx"
    )
    insts = {pk.inst for pk in p.parse(seen, "instruction")}
    assert insts == {p.Inst.PING, p.Inst.READ}, insts


def test_no_port_or_a_bad_one_is_one_line_and_exit_2(tmp_path: Path) -> None:
    res = run_cli("hw", "--robot", "widowx", "--check")
    assert res.returncode == 2 and "no DYNAMIXEL port: give --port" in res.stderr
    res = run_cli("hw", "--robot", "widowx", "--port", str(tmp_path / "nope"), "--check")
    assert res.returncode == 2 and "cannot open the DYNAMIXEL port" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.slow
def test_the_scripted_pick_through_the_dynamixel_path(tmp_path: Path) -> None:
    link, port = tmp_path / "ttyDXL", _scene_port(1)
    with dxl_emulator(link, tmp_path, task="pick_cube", scene_port=port):
        res = _hw(link, tmp_path, "--policy", "scripted", "--scene-port", port)
    summary = _summary(res)
    assert res.returncode == 0, res.stderr
    assert summary["success"] and summary["homed"] and not summary["faults"], summary
    assert summary["dynamixel"]["ticks"] > 100
    log = read_bus_log(_run_dir(summary, tmp_path) / "bus.log")
    tx = p.parse(b"".join(d for _, way, d in log if way == "tx"), "instruction")
    torque_off = [
        pk
        for pk in tx
        if pk.inst == p.Inst.SYNC_WRITE and pk.params[:2] == p.u16(t.addr("torque_enable"))
    ]
    assert torque_off and tx[-1] == torque_off[-1]  # the run ends with every torque off


@pytest.mark.slow
def test_the_learned_policy_picks_through_hw_with_the_emulator_scene(tmp_path: Path) -> None:
    """The done criterion: ``vote-ctrl hw --robot widowx --port PATH --policy default --yes``
    (its camera: the emulator's scene) against ``vote-ctrl emulate --robot widowx --port PATH
    --task pick_cube``."""
    link, port = tmp_path / "ttyDXL", _scene_port(2)
    with dxl_emulator(link, tmp_path, task="pick_cube", scene_port=port):
        res = _hw(
            link, tmp_path, "--policy", "default", "--camera", "emulator", "--scene-port", port
        )
    summary = _summary(res)
    assert res.returncode == 0, res.stderr
    assert summary["success"] and not summary["faults"], summary


@pytest.mark.slow
def test_sigint_ends_at_rest_with_torque_off_and_a_record(tmp_path: Path) -> None:
    link, port = tmp_path / "ttyDXL", _scene_port(3)
    with dxl_emulator(link, tmp_path, task="pick_cube", scene_port=port):
        cmd = [sys.executable, "-m", "vote_ctrl.cli", "hw", "--robot", "widowx"]
        cmd += ["--port", str(link), "--policy", "scripted", "--scene-port", port]
        cmd += ["--yes", "--json", *DXL_SLACK]
        hw = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=ENV
        )
        assert hw.stderr is not None and hw.stdout is not None
        lines = LineWatcher(hw, hw.stderr)
        lines.wait_for("policy ready: running")
        hw.send_signal(signal.SIGINT)
        out = hw.stdout.read()
        assert hw.wait(timeout=60) == 130, lines.close()
    summary = _summary(out)
    assert summary["interrupted"] and summary["stopped_by"] == "SIGINT", summary
    assert summary["rested"], summary
    run_dir = _run_dir(summary, tmp_path)
    assert (run_dir / "summary.json").is_file() and (run_dir / "episode_000").is_dir()
    tx = p.parse(
        b"".join(d for _, way, d in read_bus_log(run_dir / "bus.log") if way == "tx"),
        "instruction",
    )
    last = tx[-1]
    assert last.inst == p.Inst.SYNC_WRITE and last.params[:2] == p.u16(t.addr("torque_enable"))
    assert last.params[4:] == b"".join(bytes([i, 0]) for i in range(1, 10))


@pytest.mark.slow
def test_a_servo_fault_during_a_run_estops_it(tmp_path: Path) -> None:
    """The emulator in this process, so the overload comes once the policy runs (whenever a
    loaded machine gets there): the run e-stops, names the servo, and exits 1."""
    link, port = tmp_path / "ttyDXL", _scene_port(4)
    task = load_task("pick_cube")
    with DxlEmulator(load_robot("widowx"), link=link, task=task) as emu:
        assert emu.episode is not None
        info = {"robot": "widowx", "task": "pick_cube", "seed": 0, "emulator_only": True}
        info["instruction"] = emu.episode.instruction
        server = SceneServer(emu.physics.snapshot, info, port=int(port))
        try:
            cmd = [sys.executable, "-m", "vote_ctrl.cli", "hw", "--robot", "widowx"]
            cmd += ["--port", str(link), "--policy", "scripted", "--scene-port", port]
            cmd += ["--yes", "--json", *DXL_SLACK]
            hw = subprocess.Popen(
                cmd,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=tmp_path,
                env=ENV,
            )
            assert hw.stderr is not None and hw.stdout is not None
            lines = LineWatcher(hw, hw.stderr)
            lines.wait_for("policy ready: running")
            emu.faults.add(Fault("overload", motor=4, at_s=emu.time_s))
            out = hw.stdout.read()
            assert hw.wait(timeout=120) == 1, lines.close()
        finally:
            server.close()
        assert not any(emu.servo(i).read("torque_enable") for i in range(1, 10))
    summary = _summary(out)
    assert any("motor fault" in f for f in summary["faults"]), summary
    assert any("servo 4" in m and "overload" in m for m in summary["motor_faults"]), summary
