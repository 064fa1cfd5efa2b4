"""Render one greedy MJX episode to MP4 with MuJoCo's offscreen renderer.

The trajectory comes from MJX itself (``physics_step``, the dynamics the policy was
evaluated on); native MuJoCo only draws it: each frame sets ``qpos`` and calls
``mj_forward``. Replaying the actions natively would drift from the MJX episode.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path
from types import TracebackType
from typing import Any

import jax
import mujoco
import numpy as np

from mjxpend import env as envlib
from mjxpend import evaluate
from mjxpend.cli import one_line
from mjxpend.evaluate import PolicyApply

NO_GL = "video skipped: no OpenGL backend (install Debian libosmesa6 and set MUJOCO_GL=osmesa)"
NO_FFMPEG = "video skipped: imageio-ffmpeg is not installed (pip install 'mjxpend[video]')"


def _qpos(state: envlib.State) -> jax.Array:
    """The pose (nq,) a frame draws."""
    return state.data.qpos


@functools.partial(jax.jit, static_argnames="policy")
def collect_qpos(
    policy: PolicyApply,
    policy_params: Any,
    params: envlib.EnvParams,
    key: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """(qpos (T + 1, nq), length ()) of one greedy episode from ``reset(key, params)``.

    ``policy(policy_params, obs)`` must be hashable by value so reruns reuse the
    compilation; poses after the episode's end repeat its last one.
    """
    act = functools.partial(policy, policy_params)
    res = evaluate.episode(act, params, key, params.max_steps, record=_qpos)
    return res.trajectory, res.length


def open_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer | None:
    """An offscreen renderer, or None when no OpenGL backend can be created."""
    try:
        with warnings.catch_warnings():
            # GLFW warns once per failed call before raising; the caller reports once.
            warnings.simplefilter("ignore")
            return mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # GL backends fail with many types (ImportError, RuntimeError, ...)
        _defuse_gl_contexts(err.__traceback__)
        return None


@functools.cache
def _inert(cls: type) -> type:
    """A subclass of ``cls`` whose destructor does nothing."""
    return type(cls.__name__, (cls,), {"__del__": lambda self: None, "__module__": __name__})


def _defuse_gl_contexts(tb: TracebackType | None) -> None:
    """Free the GL contexts a failed ``mujoco.Renderer`` left behind, so no destructor raises.

    MuJoCo's osmesa and glfw ``GLContext.__init__`` can fail before they set
    ``self._context`` (osmesa without libOSMesa raises NullFunctionError on its first
    call), and their ``__del__`` then raises AttributeError, which Python prints as an
    "Exception ignored in" traceback when the failure's frames are released. A context
    that cannot be freed is given a no-op destructor instead (it holds no GL resource).
    """
    while tb is not None:
        obj = tb.tb_frame.f_locals.get("self")
        if type(obj).__name__ == "GLContext" and hasattr(type(obj), "__del__"):
            try:
                obj.free()
            except Exception:
                obj.__class__ = _inert(type(obj))
        tb = tb.tb_next


def _camera(model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjvCamera:
    """Side view of the sagittal plane (where the pole swings), feet to pole tip in frame."""
    pole = model.geom("pole").id
    top = float(data.geom_xpos[pole][2] + model.geom_size[pole][1])  # pole tip height
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.azimuth = 90.0  # look along +y: x runs left to right, the pole tilts in view
    cam.elevation = -5.0
    half_fov = np.deg2rad(model.vis.global_.fovy) / 2
    cam.distance = (0.5 * top + 0.15) / np.tan(half_fov)
    cam.lookat[:] = (0.0, 0.0, 0.5 * top)
    return cam


def render_frames(
    renderer: mujoco.Renderer, model: mujoco.MjModel, qpos: np.ndarray
) -> list[np.ndarray]:
    """RGB frames (H, W, 3) of the poses ``qpos`` (T, nq), the camera following the torso."""
    data = mujoco.MjData(model)
    torso = model.body("torso").id
    frames = []
    cam = None
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        if cam is None:
            cam = _camera(model, data)
        cam.lookat[0] = data.xpos[torso][0]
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
    control_dt: float,
    path: Path,
    width: int = 640,
    height: int = 480,
) -> str | None:
    """Render ``qpos`` (T, nq), one pose per control step, to ``path``; None or why skipped.

    ``model`` should be a copy for drawing only: its headlight is brightened.
    """
    # The models' single light leaves the side view dim.
    model.vis.headlight.ambient[:] = 0.35
    model.vis.headlight.diffuse[:] = 0.6
    renderer = open_renderer(model, width, height)
    if renderer is None:
        return NO_GL
    try:
        frames = render_frames(renderer, model, qpos)
    finally:
        renderer.close()
    try:
        write_mp4(frames, path, fps=1.0 / control_dt)
    except ImportError:
        return NO_FFMPEG
    except (RuntimeError, OSError) as err:  # e.g. no ffmpeg binary, or a broken pipe to it
        return f"video skipped: MP4 encoding failed ({one_line(err, 200)})"
    return None
