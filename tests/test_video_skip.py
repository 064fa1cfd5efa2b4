"""--video without an OpenGL backend: the one skip line on stderr, and nothing else."""

from __future__ import annotations

import contextlib
import gc
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import EVAL_SHAPE

from mjxpend import video
from mjxpend.robot import load_model

ROOT = Path(__file__).resolve().parent.parent
# Runs eval.py as if Debian's libosmesa6 were not installed: loading libOSMesa fails
# the way dlopen does for a missing file (the test machine may well have it).
NO_OSMESA = """
import ctypes, os, runpy, sys
real_init = ctypes.CDLL.__init__
def init(self, name, *args, **kwargs):
    if name and "OSMesa" in str(name):
        raise OSError(f"{name}: cannot open shared object file: No such file or directory")
    real_init(self, name, *args, **kwargs)
ctypes.CDLL.__init__ = init
script = sys.argv.pop(1)
sys.argv[0] = script
sys.path.insert(0, os.path.dirname(script))  # as `python eval.py` does
runpy.run_path(script, run_name="__main__")
"""


def test_eval_video_without_gl_prints_only_the_skip_line(tmp_path: Path) -> None:
    """eval.py --video, osmesa without libOSMesa: exit 0, stderr is exactly the skip line."""
    out = tmp_path / "out.json"
    # EVAL_SHAPE: the rollout the in-process evaluations compiled (the cache serves it).
    args = ["--controller", "lqr", "--robot", "model1", *EVAL_SHAPE, "--no-plots"]
    proc = subprocess.run(
        ["timeout", "300", sys.executable, "-c", NO_OSMESA, str(ROOT / "eval.py"), *args,
         "--video", "--json", str(out), "--out-dir", str(tmp_path / "e")],
        capture_output=True,
        text=True,
        env={**os.environ, "MUJOCO_GL": "osmesa"},
        cwd=tmp_path,
        check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    # MJX's optional Warp backend may log its absence (as tests/test_eval.py allows).
    lines = [ln for ln in proc.stderr.splitlines() if "warp" not in ln.lower()]
    assert lines == [video.NO_GL], proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    result = json.loads(out.read_text())
    assert result["video"] is None and result["success_rate"] >= 0.9
    assert not (tmp_path / "e" / "episode.mp4").exists()


class GLContext:
    """Stand-in for MuJoCo's osmesa GLContext: __init__ fails before setting _context."""

    def __init__(self, width: int, height: int) -> None:
        raise RuntimeError(f"no GL library for a {width}x{height} context")

    def free(self) -> None:
        """Release the context (AttributeError when __init__ failed, as in MuJoCo)."""
        if self._context:
            self._context = None

    def __del__(self) -> None:
        self.free()


def test_half_built_gl_context_is_defused(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """open_renderer returns None and the failed context's destructor raises nothing."""
    unraisable: list[object] = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)

    def renderer(model: object, height: int, width: int) -> object:
        GLContext(width, height)
        raise AssertionError("unreachable")

    monkeypatch.setattr(video.mujoco, "Renderer", renderer)
    model = load_model("model1")
    assert video.open_renderer(model, 64, 48) is None
    gc.collect()
    assert unraisable == []
    # The same failure without the fix does reach the hook: the test can see it.
    with contextlib.suppress(RuntimeError):
        GLContext(64, 48)
    gc.collect()
    assert len(unraisable) == 1
    assert isinstance(unraisable[0].exc_value, AttributeError)
    qpos = np.tile(model.qpos0, (2, 1))
    assert video.record(qpos, model, 0.02, tmp_path / "v.mp4") == video.NO_GL
