"""``vote-ctrl list robots|tasks|policies|sources``: what can be named on the command line, a
line each.

Robots and tasks are the shipped data folders (``robots/<name>/``, ``sim/tasks/<name>.toml``);
each description is the first sentence of the file's opening comment. A robot or a task of
your own is a path: ``--robot ./myrobot`` (a folder with robot.toml and its MJCF), ``--task
./mytask.toml``. Policies: the shipped checkpoints (``robots/<robot>/policies/<task>/``, what
``--policy default`` picks), ``scripted``, any checkpoint directory, a server URL. Sources:
the observation sources of :mod:`vote_ctrl.app.sources`.
"""

from __future__ import annotations

from pathlib import Path

from vote_ctrl.app.sources import source_rows
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.vote.meta import read_policy_info
from vote_ctrl.resources import data_dir
from vote_ctrl.robot import load_robot
from vote_ctrl.sim.tasks import load_task

KINDS = ("robots", "tasks", "policies", "sources")


def _first_sentence(path: Path) -> str:
    """The first sentence of a TOML file's opening comment block."""
    words: list[str] = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        text = line.lstrip("#").strip()
        if not text:
            break
        words.append(text)
    joined = " ".join(words)
    cut = joined.find(". ")
    return (joined[: cut + 1] if cut >= 0 else joined).rstrip()


def robots() -> list[tuple[str, str]]:
    out = []
    for d in sorted(p for p in data_dir("robots").iterdir() if (p / "robot.toml").is_file()):
        r = load_robot(d.name)
        desc = r.description
        bus = (
            " (CAN)"
            if desc.motors is not None
            else " (DYNAMIXEL)"
            if desc.servos is not None
            else ""
        )
        out.append(
            (d.name, f"{r.n_joints} joints + gripper{bus}: {_first_sentence(d / 'robot.toml')}")
        )
    return out


def tasks() -> list[tuple[str, str]]:
    out = []
    for f in sorted((data_dir("sim") / "tasks").glob("*.toml")):
        t = load_task(f.stem)
        out.append((f.stem, f"{_first_sentence(f)} ({t.step_limit} steps at most)"))
    return out


def policies() -> list[tuple[str, str]]:
    out = [
        ("default", "the shipped checkpoint of --robot and --task (below), else scripted"),
        ("scripted", "the scripted expert (reads the simulator's object state: sim and emulator)"),
        ("CKPT", "a checkpoint directory written by vote-ctrl train"),
        ("ws://HOST:PORT", "an openpi policy server (websocket + msgpack; [remote])"),
        ("http://HOST:PORT/act", "an OpenVLA server (HTTP + json-numpy; remote.variant)"),
        ("replay:FILE", "recorded actions played back (vote-ctrl hw)"),
    ]
    for robot in sorted(p for p in data_dir("robots").iterdir() if (p / "policies").is_dir()):
        for ckpt in sorted(p for p in (robot / "policies").iterdir() if p.is_dir()):
            info = read_policy_info(ckpt)
            h, w = info.image_size
            views = f"{w}x{h} image" + (" + wrist" if info.wrist_size else "")
            out.append(
                (
                    f"{robot.name}/{ckpt.name}",
                    f"shipped VOTE policy for --robot {robot.name} --task {ckpt.name}: "
                    f"{info.action_space}, chunk {info.chunk_size}, {views}, "
                    f"{info.proprio_dim} proprio values ({ckpt})",
                )
            )
    return out


def listing(kind: str) -> str:
    """The lines of ``vote-ctrl list KIND``."""
    table = {"robots": robots, "tasks": tasks, "policies": policies, "sources": source_rows}.get(
        kind
    )
    if table is None:
        raise VoteCtrlError(f"list {kind!r}: expected one of {', '.join(KINDS)}")
    rows = table()
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {text}" for name, text in rows)
