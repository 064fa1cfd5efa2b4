"""Render one greedy MJX episode to MP4 with MuJoCo's offscreen renderer.

The trajectory comes from MJX itself (``physics_step``, the dynamics the policy was
evaluated on); native MuJoCo only draws it: each frame sets ``qpos`` and calls
``mj_forward``. Replaying the actions natively would drift from the MJX episode.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxpend import env as envlib

NO_GL = "video skipped: no OpenGL backend (install Debian libosmesa6 and set MUJOCO_GL=osmesa)"
NO_FFMPEG = "video skipped: imageio-ffmpeg is not installed (pip install 'mjxpend[video]')"


def make_collect(
    policy: Callable[[jax.Array], jax.Array], params: envlib.EnvParams
) -> Callable[[jax.Array], tuple[jax.Array, jax.Array]]:
    """Jitted ``key -> (qpos (T + 1, nq), length ())`` of one episode from ``reset(key)``."""

    def collect(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        state = envlib.reset(key, params)

        def one_step(carry: tuple[envlib.State, jax.Array], _: None):
            state, alive = carry
            nxt = envlib.physics_step(state, policy(state.obs), params)
            # After the end keep the last pose so the caller can cut at ``length``.
            nxt = jax.tree.map(lambda a, b: jnp.where(alive, a, b), nxt, state)
            still = alive & ~nxt.terminated & ~nxt.truncated
            return (nxt, still), (nxt.data.qpos, alive)

        (_, _), (qpos, alive) = jax.lax.scan(
            one_step, (state, jnp.array(True)), None, params.max_steps
        )
        qpos = jnp.concatenate([state.data.qpos[None], qpos])  # (T + 1, nq)
        return qpos, jnp.sum(alive)

    return jax.jit(collect)


def open_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer | None:
    """An offscreen renderer, or None when no OpenGL backend can be created."""
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception:  # GL backends fail with many types (ImportError, RuntimeError, ...)
        return None


def _camera(model: mujoco.MjModel, data: mujoco.MjData, torso: int) -> mujoco.MjvCamera:
    """Side view of the robot's sagittal plane, where the pole swings."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = torso
    cam.distance = 2.0
    cam.azimuth = 90.0  # look along +y: x runs left to right, the pole tilts in view
    cam.elevation = -6.0
    cam.lookat[:] = data.xpos[torso] + np.array([0.0, 0.0, 0.15])
    return cam


def render_frames(
    renderer: mujoco.Renderer, model: mujoco.MjModel, qpos: np.ndarray, torso: int
) -> list[np.ndarray]:
    """RGB frames (H, W, 3) of the poses ``qpos`` (T, nq)."""
    data = mujoco.MjData(model)
    frames = []
    cam = None
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        if cam is None:
            cam = _camera(model, data, torso)
        renderer.update_scene(data, camera=cam)
        frames.append(renderer.render().copy())
    return frames


def write_mp4(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """Encode frames as H.264 MP4 (raises ImportError without imageio-ffmpeg)."""
    import imageio.v2 as imageio  # optional dependency: only needed for --video
    import imageio_ffmpeg  # noqa: F401  (fail early with ImportError if missing)

    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # imageio spawns ffmpeg via subprocess, which execs right after the fork, so
        # JAX's threads cannot deadlock the child.
        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        imageio.mimwrite(path, frames, fps=fps, codec="libx264", quality=7, macro_block_size=1)


def record(
    qpos: np.ndarray,
    model: mujoco.MjModel,
    torso: int,
    control_dt: float,
    path: Path,
    width: int = 640,
    height: int = 480,
) -> str | None:
    """Render ``qpos`` (T, nq), one pose per control step, to ``path``; None or why skipped."""
    # The models' single light leaves the side view dim; brighten only this render copy.
    model.vis.headlight.ambient[:] = 0.35
    model.vis.headlight.diffuse[:] = 0.6
    renderer = open_renderer(model, width, height)
    if renderer is None:
        return NO_GL
    try:
        frames = render_frames(renderer, model, qpos, torso)
    finally:
        renderer.close()
    try:
        write_mp4(frames, path, fps=1.0 / control_dt)
    except ImportError:
        return NO_FFMPEG
    return None
