"""Headless rendering of simulator snapshots (EGL), on the thread that asks for the image.

An OpenGL context can be current on one thread at a time, so a :class:`SnapshotRenderer`
creates its context lazily on the first :meth:`~SnapshotRenderer.render` call and is then
bound to that thread (another thread gets a clear RuntimeError). The context is current only
during a render, so closing (or garbage-collecting) the renderer from another thread after the
owner is done is safe (``mujoco.Renderer`` leaves its context current on the rendering thread
and then fails with EGL_BAD_ACCESS when freed elsewhere). The planner thread owns one through
:class:`vote_ctrl.sim.observe.SimInputs`; the control thread never renders.

Set ``MUJOCO_GL=egl`` before ``mujoco`` is first imported (the CLI and tests/conftest.py do):
without a display, the GLFW default fails. Without a GPU, Mesa's llvmpipe renders in
software, mostly per-frame overhead rather than pixels, plus a one-off cost for the GL context
on the first image of a renderer (``vote-ctrl bench loop`` runs it under the real load).
llvmpipe renders with several threads: on 2 cores they compete with the control thread
(LP_NUM_THREADS limits them).
Images larger than the model's offscreen buffer (``<visual><global offwidth offheight>``,
1024 x 1024 in sim/scenes/tabletop.xml) are refused.
"""

from __future__ import annotations

import threading
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from vote_ctrl.sim.scene import THIRD_PERSON_CAMERA, SimScene, SimSnapshot

ImageArray = npt.NDArray[np.uint8]
_MAX_GEOM = 2000  # the tabletop scene with a robot and a bowl has < 100 geoms
_FONT_SCALE = mujoco.mjtFontScale.mjFONTSCALE_100


def check_image_size(scene: SimScene, width: int, height: int) -> None:  # (named: no order)
    """ValueError unless 1 <= width <= offwidth and 1 <= height <= offheight of the model."""
    vis = scene.model.vis.global_
    if not (isinstance(width, int) and isinstance(height, int)) or width < 1 or height < 1:
        raise ValueError(f"image size must be positive integers, got {width} x {height}")
    if width > vis.offwidth or height > vis.offheight:
        raise ValueError(
            f"image {width} x {height} exceeds the offscreen buffer {vis.offwidth} x "
            f"{vis.offheight} of {scene.source} (<visual><global offwidth offheight>)"
        )


class SnapshotRenderer:
    """Renders :class:`~vote_ctrl.sim.scene.SimSnapshot` images of one scene on one thread.

    The GL context is created by the first :meth:`render` and bound to that thread; it is
    made current only inside each render (and released after it), so :meth:`close`, or
    garbage collection, may free it from any thread once the owner is done.

    Args:
        scene: the compiled scene (its model is only read).
        width, height: image size in pixels.
        camera: default camera: ``third_person`` (the scene's), ``wrist`` (the robot's wrist
            camera) or any camera name of the model.
    """

    def __init__(
        self, scene: SimScene, width: int, height: int, *, camera: str = THIRD_PERSON_CAMERA
    ) -> None:
        check_image_size(scene, width, height)
        self.scene = scene
        self.width = width
        self.height = height
        self.camera_id = scene.camera_id(camera)
        self._data = scene.new_data()
        self._gl: Any = None
        self._context: mujoco.MjrContext | None = None
        self._owner: int | None = None
        self._lock = threading.Lock()
        self._scene = mujoco.MjvScene(scene.model, maxgeom=_MAX_GEOM)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)

    def _ensure(self) -> Any:
        me = threading.get_ident()
        if self._gl is None:
            try:
                gl = mujoco.GLContext(self.width, self.height)
            except Exception as exc:
                raise RuntimeError(
                    f"cannot create an OpenGL context ({exc}); for headless rendering set "
                    "MUJOCO_GL=egl before mujoco is first imported"
                ) from exc
            with gl.as_current():
                context = mujoco.MjrContext(self.scene.model, _FONT_SCALE)
                mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, context)
            self._gl, self._context, self._owner = gl, context, me
        elif self._owner != me:
            raise RuntimeError(
                f"SnapshotRenderer renders on thread {self._owner} and cannot render on "
                f"thread {me}: make one renderer per thread"
            )
        return self._gl

    def render(self, snap: SimSnapshot, camera: str | None = None) -> ImageArray:
        """The camera image of ``snap``: a new uint8 array [height, width, 3] (RGB, top row
        first)."""
        with self._lock:
            gl = self._ensure()
            m = self.scene.model
            self._camera.fixedcamid = (
                self.camera_id if camera is None else self.scene.camera_id(camera)
            )
            self.scene.load_snapshot(self._data, snap)
            mujoco.mjv_updateScene(
                m,
                self._data,
                self._option,
                self._perturb,
                self._camera,
                mujoco.mjtCatBit.mjCAT_ALL,
                self._scene,
            )
            pixels = np.empty((self.height, self.width, 3), dtype=np.uint8)
            with gl.as_current():
                mujoco.mjr_render(self._rect, self._scene, self._context)
                mujoco.mjr_readPixels(pixels, None, self._rect, self._context)
            return np.flipud(pixels).copy()  # OpenGL's first row is the bottom one

    def close(self) -> None:
        """Free the GL context (any thread, once no render is running)."""
        with self._lock:
            gl, context = self._gl, self._context
            self._gl = self._context = self._owner = None
            if gl is None:
                return
            if context is not None:
                with gl.as_current():
                    context.free()
            gl.free()

    def __del__(self) -> None:
        # Not contextlib.suppress: at interpreter exit module globals may already be None.
        try:  # noqa: SIM105
            self.close()
        except Exception:
            pass


def render_snapshot(
    scene: SimScene,
    snap: SimSnapshot,
    width: int,
    height: int,
    camera: str = THIRD_PERSON_CAMERA,
) -> ImageArray:
    """One image of ``snap`` with a throw-away renderer (tests and scripts; a loop should keep
    a :class:`SnapshotRenderer`, creating the GL context costs tens of ms)."""
    renderer = SnapshotRenderer(scene, width, height, camera=camera)
    try:
        return renderer.render(snap)
    finally:
        renderer.close()
