"""Scene variation as data (``[scene]``, ``--shift``): drawn per episode from its seed, the
same in every process, changing what the policy camera sees and nothing it should not."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest
from cli_runner import run_cli

from vote_ctrl.robot import load_robot
from vote_ctrl.sim.host import build
from vote_ctrl.sim.observe import SimInputs
from vote_ctrl.sim.scene import build_scene, task_for_robot
from vote_ctrl.sim.settings import SceneVariationConfig
from vote_ctrl.sim.tasks import load_task, sample_episode
from vote_ctrl.sim.variation import (
    COLOR_CLEARANCE,
    DISTRACTOR_GAP_M,
    DISTRACTOR_MARGIN_M,
    SceneBase,
    SceneDraw,
    SceneVariation,
    SceneVariationError,
    named_shifts,
    shift_overrides,
    varied_task,
)

SIZE = (48, 48)


def _scene(variation: SceneVariation | None = None, task_name: str = "pick_cube"):  # type: ignore[no-untyped-def]
    robot = load_robot("widowx")
    task = load_task(task_name)
    return build_scene(robot, task, variation=variation), task


def _image(
    variation: SceneVariation | None, seed: int = 3, *, built: SceneVariation | None = None
) -> np.ndarray:
    """The policy image of episode ``seed`` under ``variation``, in a scene built with
    ``built`` (default: ``variation`` itself)."""
    scene, task = _scene(variation if built is None else built)
    inputs = SimInputs(scene, image_size=SIZE, camera="policy", variation=variation)
    episode = sample_episode(task_for_robot(task, scene.robot), seed)
    inputs.set_episode(episode)
    data = scene.new_data()
    scene.reset(data, episode)
    try:
        return inputs.renderer.render(scene.snapshot(data, 0.0))  # type: ignore[union-attr]
    finally:
        inputs.close()


def fixed(**values: float) -> SceneVariation:
    return SceneVariation(SceneVariationConfig(**{k: [v, v] for k, v in values.items()}))


def test_the_defaults_change_nothing_not_a_pixel() -> None:
    assert SceneVariation().is_identity and SceneVariation().draw(5) == SceneDraw()
    np.testing.assert_array_equal(_image(None), _image(SceneVariation()))


def test_dimmer_lights_give_a_darker_image_and_draws_do_not_accumulate() -> None:
    base = _image(None).astype(float).mean()
    dim = _image(fixed(light_scale=0.6)).astype(float).mean()
    bright = _image(fixed(light_scale=1.25)).astype(float).mean()
    assert dim < 0.85 * base and bright > base
    scene, _ = _scene()
    ref = SceneBase.of(scene.model)
    draw = fixed(light_scale=0.6).draw(1)
    draw.apply(scene.model, ref, scene.camera_id("policy"))
    draw.apply(scene.model, ref, scene.camera_id("policy"))  # twice: the same, not 0.36
    np.testing.assert_allclose(scene.model.light_diffuse, np.clip(ref.light_diffuse * 0.6, 0, 1))
    SceneDraw().apply(scene.model, ref, scene.camera_id("policy"))  # back to the file
    np.testing.assert_array_equal(scene.model.light_diffuse, ref.light_diffuse)


def test_the_policy_camera_moves_and_turns_by_exactly_the_shift() -> None:
    scene, _ = _scene()
    cid = scene.camera_id("policy")
    ref = SceneBase.of(scene.model)
    var = fixed(camera_shift_m=0.035, camera_rotate_deg=3.0, camera_fovy_deg=-4.0)
    draws = [var.draw(seed) for seed in range(5)]
    for d in draws:
        d.apply(scene.model, ref, cid)
        assert np.linalg.norm(scene.model.cam_pos[cid] - ref.cam_pos[cid]) == pytest.approx(0.035)
        dot = abs(float(np.dot(scene.model.cam_quat[cid], ref.cam_quat[cid])))
        assert math.degrees(2 * math.acos(min(1.0, dot))) == pytest.approx(3.0, abs=1e-6)
        assert scene.model.cam_fovy[cid] == pytest.approx(ref.cam_fovy[cid] - 4.0)
        others = [i for i in range(scene.model.ncam) if i != cid]
        np.testing.assert_array_equal(scene.model.cam_pos[others], ref.cam_pos[others])
    # the directions differ by seed, the same seed gives the same draw
    assert len({d.camera_shift for d in draws}) == 5
    assert var.draw(3) == var.draw(3)


def test_ranges_are_drawn_per_episode_inside_them() -> None:
    var = SceneVariation(SceneVariationConfig(light_scale=[0.6, 1.25], table_tint=[0.0, 0.2]))
    scales = [var.draw(s).light_scale for s in range(200)]
    assert 0.6 <= min(scales) < 0.7 and 1.15 < max(scales) <= 1.25
    tints = np.array([var.draw(s).table_tint for s in range(50)])
    assert np.all(np.abs(tints - 1.0) <= 0.2 + 1e-12)


def test_the_variation_leaves_the_episode_draw_alone() -> None:
    task = load_task("pick_cube")
    a = sample_episode(task, 11)
    var = SceneVariation(SceneVariationConfig(light_scale=[0.5, 1.5], camera_shift_m=[0, 0.05]))
    var.draw(11)
    b = sample_episode(task, 11)
    assert [o.name for o in a.objects] == [o.name for o in b.objects]
    for oa, ob in zip(a.objects, b.objects, strict=True):
        np.testing.assert_array_equal(oa.pos_m, ob.pos_m)


def test_the_placement_scale_narrows_or_widens_the_rectangle() -> None:
    robot = load_robot("widowx")
    task = task_for_robot(load_task("pick_cube"), robot)
    half = task_for_robot(
        varied_task(
            load_task("pick_cube"),
            dataclasses.replace(SceneVariationConfig(), placement_scale=[0.8, 0.8]),
        ),
        robot,
    )
    (x0, x1), (hx0, hx1) = task.placement.x_m, half.placement.x_m
    assert hx1 - hx0 == pytest.approx((x1 - x0) * 0.8) and (hx0 + hx1) == pytest.approx(x0 + x1)
    assert task_for_robot(half, robot).placement == half.placement  # idempotent
    for seed in range(20):
        for obj in sample_episode(half, seed).objects[:3]:
            assert hx0 - 1e-9 <= obj.pos_m[0] <= hx1 + 1e-9


@pytest.mark.parametrize(
    ("values", "words"),
    [
        ({"light_scale": [1.2, 0.8]}, "lo <= hi"),
        ({"light_scale": [5.0, 5.0]}, r"leaves \[0\.0, 4\.0\]"),
        ({"camera_rotate_deg": [0.0, 90.0]}, "leaves"),
        ({"distractors": [0.0, 2.5]}, "whole numbers"),
        ({"distractors": [0.0, 9.0]}, r"scene.distractors: \[0.0, 9.0\] leaves \[0.0, 6.0\]"),
    ],
)
def test_bad_ranges_are_named(values: dict[str, list[float]], words: str) -> None:
    with pytest.raises(SceneVariationError, match=words):
        SceneVariation(SceneVariationConfig(**values))


def test_the_worker_draws_what_the_control_process_draws() -> None:
    """The policy host built from its JSON description (as in the worker) renders the same
    varied image as a SimInputs of this process for the same episode seed."""
    cfg = SceneVariationConfig(
        light_scale=[0.6, 1.2],
        camera_shift_m=[0.0, 0.03],
        distractors=[2, 3],
        table_textures=["checker", "grain"],
        object_tint=[0.0, 0.1],
    )
    host = build(
        robot="widowx",
        task="pick_cube",
        policy="scripted",
        image_size=list(SIZE),
        scene_variation=dataclasses.asdict(cfg),
    )
    try:
        host.reset({"seed": 4})
        scene, task = _scene()
        episode = sample_episode(task_for_robot(task, scene.robot), 4)
        data = scene.new_data()
        scene.reset(data, episode)
        snap = scene.snapshot(data, 0.0)
        assert host.inputs.renderer is not None
        theirs = host.inputs.renderer.render(snap)
        np.testing.assert_array_equal(theirs, _image(SceneVariation(cfg), seed=4))
        assert not np.array_equal(theirs, _image(None, seed=4))
    finally:
        host.close()


@pytest.mark.slow
def test_shift_runs_and_is_recorded(tmp_path: Path) -> None:
    res = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--shift",
        "light_scale=0.8",
        "--shift",
        "camera_shift_m=0.035",
        "--json",
        "--quiet",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    run_dir = tmp_path / json.loads(res.stdout.strip().splitlines()[-1])["run_dir"]
    text = (run_dir / "config.toml").read_text()
    assert "from --set scene.light_scale=[0.8, 0.8]" in text
    res = run_cli(
        "eval",
        "--robot",
        "widowx",
        "--shift",
        "light_scale=0.8",
        "--ensembles",
        "vote",
        "--episodes",
        "1",
        "--quiet",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    res = run_cli("sim", "--robot", "widowx", "--shift", "light_scale", cwd=tmp_path)
    assert res.returncode == 2 and "light_scale needs a value: light_scale=VALUE" in res.stderr
    _ = mujoco  # the model fields the draws write are MuJoCo's own


def _episode(seed: int, task_name: str = "pick_cube"):  # type: ignore[no-untyped-def]
    return sample_episode(task_for_robot(load_task(task_name), load_robot("widowx")), seed)


def test_distractors_stand_clear_on_the_table_in_colours_unlike_the_task() -> None:
    var = SceneVariation(SceneVariationConfig(distractors=[1, 4]))
    counts = []
    for task_name in ("pick_cube", "put_in_bowl"):
        for seed in range(40):
            ep = _episode(seed, task_name)
            draw = var.draw(seed, ep)
            counts.append(len(draw.distractors))
            task = ep.task
            p = task.placement
            taken = [(o.pos_m[0], o.pos_m[1], 0.015) for o in ep.objects]
            colours = [np.array(c.rgba[:3]) for c in task.cubes.cubes]
            if task.bowl is not None:
                colours.append(np.array(task.bowl.rgba[:3]))
            for d in draw.distractors:
                x, y = d.xy_m
                assert p.x_m[0] - DISTRACTOR_MARGIN_M <= x <= p.x_m[1] + DISTRACTOR_MARGIN_M
                assert p.y_m[0] - DISTRACTOR_MARGIN_M <= y <= p.y_m[1] + DISTRACTOR_MARGIN_M
                for tx, ty, _ in taken:  # clear of every object's centre and the others
                    assert math.hypot(x - tx, y - ty) > d.half_size_m + DISTRACTOR_GAP_M
                assert all(np.linalg.norm(np.array(d.rgb) - c) >= COLOR_CLEARANCE for c in colours)
                assert 0.012 <= d.half_size_m <= 0.022 and d.shape in ("box", "cylinder", "sphere")
                taken.append((x, y, d.half_size_m))
            # the draw without its episode places none (nothing to keep clear of)
            assert var.draw(seed).distractors == ()
    assert set(counts) == {1, 2, 3, 4}
    # put_in_bowl's off-white bowl rules the white distractor out
    bowl = [var.draw(s, _episode(s, "put_in_bowl")) for s in range(40)]
    assert all(d.rgb != (0.92, 0.92, 0.92) for b in bowl for d in b.distractors)


def test_distractors_are_seen_and_hidden_slots_are_not() -> None:
    two = fixed(distractors=2)
    seen = _image(two)
    assert np.abs(seen.astype(int) - _image(None).astype(int)).max() > 60
    # the scene built with slots, none drawn: not a pixel differs from the scene as written
    np.testing.assert_array_equal(_image(SceneVariation(), built=two), _image(None))
    scene, _ = _scene(SceneVariation(SceneVariationConfig(distractors=[0, 1])))
    ref = SceneBase.of(scene.model)
    with pytest.raises(SceneVariationError, match="2 drawn but the scene has 1 slots"):
        two.draw(3, _episode(3)).apply(scene.model, ref, scene.camera_id("policy"))


def test_distractor_slots_do_not_touch_the_physics() -> None:
    """The same episode steps to the same state with and without the slots (and textures)."""
    ep = _episode(5)
    finals = []
    for var in (
        None,
        SceneVariation(
            SceneVariationConfig(distractors=[0, 6], table_textures=["checker", "grain"])
        ),
    ):
        scene, _ = _scene(var)
        data = scene.new_data()
        scene.reset(data, ep)
        data.ctrl[scene.arm_actuator_ids] = data.qpos[scene.arm_qpos_adr] + 0.2  # move the arm
        for _ in range(400):
            mujoco.mj_step(scene.model, data)
        finals.append(scene.snapshot(data, 0.0).qpos.copy())
    np.testing.assert_array_equal(finals[0], finals[1])


def test_table_textures_and_object_tint_change_what_is_seen() -> None:
    plain = _image(None)
    for texture in ("checker", "grain"):
        var = SceneVariation(SceneVariationConfig(table_textures=[texture]))
        assert var.draw(3).table_texture == texture
        assert np.abs(_image(var).astype(int) - plain.astype(int)).mean() > 2.0
    both = SceneVariation(SceneVariationConfig(table_textures=["plain", "checker", "grain"]))
    assert {both.draw(s).table_texture for s in range(30)} == {"plain", "checker", "grain"}
    scene, _ = _scene()
    ref = SceneBase.of(scene.model, tuple(o.body_id for o in scene.objects))
    fixed(object_tint=0.3).draw(2).apply(scene.model, ref, scene.camera_id("policy"))
    for obj in scene.objects:
        g = int(scene.model.body_geomadr[obj.body_id])
        got, was = scene.model.geom_rgba[g, :3], ref.geom_rgba[g, :3]
        ups = np.isclose(got, np.clip(was * 1.3, 0, 1), atol=1e-6)
        downs = np.isclose(got, was * 0.7, atol=1e-6)
        assert np.all(ups | downs) and not np.allclose(got, was)
    # a scene built without the textures refuses to draw one
    with pytest.raises(SceneVariationError, match="built without it"):
        SceneVariation(SceneVariationConfig(table_textures=["checker"])).draw(1).apply(
            scene.model, ref, scene.camera_id("policy")
        )


def test_named_and_keyed_shifts_become_overrides() -> None:
    shifts = named_shifts()
    for name in ("dim60", "dim80", "bright125", "camera", "distractors2", "wide20"):
        assert name in shifts
    assert shift_overrides(["camera", "light_scale=0.8", "table_textures=checker"]) == [
        "scene.camera_shift_m=[0.035, 0.035]",
        "scene.camera_rotate_deg=[3.0, 3.0]",
        "scene.light_scale=[0.8, 0.8]",
        'scene.table_textures=["checker"]',
    ]
    assert shift_overrides(["distractors2"]) == ["scene.distractors=[2.0, 2.0]"]
    for bad, words in (
        ("dim70", "no shift named 'dim70'.*known: dim60"),
        ("light=0.8", "no scene key 'light'"),
        ("light_scale=bright", "takes a number"),
        ("light_scale=nan", "takes a number"),
        ("table_textures=3", "takes a word"),
        ("=3", "expected KEY=VALUE"),
    ):
        with pytest.raises(SceneVariationError, match=words):
            shift_overrides([bad])


def test_collect_randomize_is_the_randomized_preset(tmp_path: Path) -> None:
    res = run_cli(
        "collect",
        "--randomize",
        "--preset",
        "mine.toml",
        "--out",
        str(tmp_path / "d"),
        cwd=tmp_path,
    )
    assert res.returncode != 0 and "--randomize is --preset randomized" in res.stderr
    assert not (tmp_path / "d").exists()
    res = run_cli("config", "show", "--preset", "randomized", "--robot", "widowx", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert re.search(r"\ndistractors = \[  # from \S*config/randomized.toml\n", res.stdout)
    # the randomized preset's wider placement fits the WidowX's workspace for both tasks
    from vote_ctrl.config import load_config

    cfg = load_config(preset="randomized", robot="widowx").config.scene
    var = SceneVariation(cfg)
    for task_name in ("pick_cube", "put_in_bowl"):
        scene = build_scene(
            load_robot("widowx"), varied_task(load_task(task_name), cfg), variation=var
        )
        assert scene.task is not None and scene.task.placement_scale == 1.0  # applied once


@pytest.mark.slow
def test_a_randomized_collection_records_its_ranges_and_renders_under_them(tmp_path: Path) -> None:
    def collect(out: str, *extra: str) -> dict:  # type: ignore[type-arg]
        res = run_cli(
            "collect", "--episodes", "1", "--seed", "7", "--out", out, *extra, cwd=tmp_path
        )
        assert res.returncode == 0, res.stderr
        return json.loads((tmp_path / out / "meta.json").read_text())

    plain, varied = collect("plain"), collect("varied", "--randomize")
    assert "scene" not in plain["info"]
    from vote_ctrl.config import load_config

    preset = load_config(preset="randomized").config.scene
    assert varied["info"]["scene"] == dataclasses.asdict(preset)
    a = np.load(tmp_path / "plain" / "episode_00000.npz", allow_pickle=False)
    b = np.load(tmp_path / "varied" / "episode_00000.npz", allow_pickle=False)
    key = next(k for k in a.files if "image" in k)
    assert a[key].shape[1:] == b[key].shape[1:] and not np.array_equal(a[key][0], b[key][0])
