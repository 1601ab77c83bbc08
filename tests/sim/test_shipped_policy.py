"""The shipped WidowX checkpoints: small, complete, loadable, the default of `sim` for their
task, and they do the task (robots/widowx/policies/<task>/, see their README.md). pick_cube
runs with the default ensemble (vote); put_in_bowl with `none`, the default its task file
sets (with vote it succeeds in 11 of 50 held-out episodes, see the README)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_runner import run_cli

from vote_ctrl.app.policy import default_checkpoint, resolve_policy
from vote_ctrl.config import load_config
from vote_ctrl.policy.vote.checkpoint import OPTIMIZER_FILE, WEIGHTS_FILE, load_checkpoint
from vote_ctrl.resources import robot_dir

SHIPPED = robot_dir("widowx") / "policies" / "pick_cube"
TASKS = ("pick_cube", "put_in_bowl")


@pytest.mark.parametrize("task", TASKS)
def test_shipped_checkpoint_is_small_complete_and_loads(task: str) -> None:
    shipped = robot_dir("widowx") / "policies" / task
    assert default_checkpoint("widowx", task) == shipped
    size = sum(f.stat().st_size for f in shipped.iterdir())
    assert size <= 20 * 2**20, f"{size} bytes: the issue allows 20 MB"
    assert not (shipped / OPTIMIZER_FILE).exists()  # inference weights only
    assert sorted(p.name for p in shipped.iterdir()) == ["README.md", "config.json", WEIGHTS_FILE]
    ckpt = load_checkpoint(shipped)  # checks the sha256 of the weights, keys and shapes
    cfg = ckpt.config
    assert cfg.head == "bottleneck" and cfg.chunk_size == 8 and cfg.num_views == 2
    assert ckpt.training["dataset_info"]["task"] == task
    command = ckpt.training["command"]
    assert command.startswith("vote-ctrl train --data ")
    readme = (shipped / "README.md").read_text()
    # the README reproduces it with the same flags
    flags = command.split(" --head ")[1]
    assert flags in " ".join(readme.replace("\\\n", " ").split())


def test_sim_uses_the_shipped_checkpoint_by_default_and_scripted_on_request() -> None:
    def policy(*overrides: str) -> str:
        r = load_config(
            robot="widowx",
            task="pick_cube",
            preset=None,
            config_file=None,
            overrides=list(overrides),
        )
        return resolve_policy(r.config)

    assert policy() == str(SHIPPED)
    assert policy('policy.name="scripted"') == "scripted"
    bowl = load_config(robot="widowx", task="put_in_bowl").config
    assert resolve_policy(bowl) == str(robot_dir("widowx") / "policies" / "put_in_bowl")
    # each task's default ensemble: the one its shipped policy was measured best with
    assert load_config(robot="widowx", task="pick_cube").config.ensemble.kind == "fresh"
    assert bowl.ensemble.kind == "none"
    voted = load_config(robot="widowx", task="put_in_bowl", overrides=['ensemble.kind="vote"'])
    assert voted.config.ensemble.kind == "vote"  # still selectable


@pytest.mark.slow
@pytest.mark.parametrize(
    ("task", "seed", "ensemble"),
    # in distribution, held-out seeds (docs/execution.md: pick_cube 50 of 50 with fresh,
    # put_in_bowl 47 of 50 with none)
    [("pick_cube", 7, "fresh"), ("put_in_bowl", 2003, "none")],
)
def test_shipped_policy_does_its_task_by_default(
    tmp_path: Path, task: str, seed: int, ensemble: str
) -> None:
    p = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--task",
        task,
        "--seed",
        str(seed),
        "--episodes",
        "2",
        "--json",
        "--quiet",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["policy"] == str(robot_dir("widowx") / "policies" / task)
    assert res["policy_errors"] == 0 and res["success_rate"] == 1.0
    assert f"ensemble {ensemble}," in p.stderr + p.stdout  # the banner names the default
