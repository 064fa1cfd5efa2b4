"""The Gymnasium envs (``mjxpend.envs.gymnasium_env``): Gymnasium's own checks, seeding, errors.

Compiled shapes: one env of each robot with the default task (``check_env``), and model1
with 16-step episodes from starts tilted up to 3.9 deg, one env and ``SMALL`` (the
vector env against ``SyncVectorEnv``), so 40 steps cross both kinds of episode end.
"""

from __future__ import annotations

import ctypes.util
import os
import warnings

import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, SMALL, run_script

gymnasium = pytest.importorskip("gymnasium", reason="the gym extra (pip install -e '.[gym]')")

from gymnasium.error import InvalidAction, NameNotFound, ResetNeeded  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode, SyncVectorEnv  # noqa: E402

from mjxpend.choices import UnknownRobotError  # noqa: E402
from mjxpend.envs import GYM_IDS, MjxpendEnv, MjxpendVectorEnv  # noqa: E402

SHORT = {"max_steps": 16, "init_angle_deg": 3.9}
STEPS = 40
# The batched and the one-env MJX programs round apart (test_env's vmap-vs-loop bound is
# 1e-6 after one step); over a 16-step episode the rates drift apart by up to ~1.5e-6.
BATCH_ATOL = 1e-5


@pytest.mark.timeout(MJX_TIMEOUT_S)
@pytest.mark.parametrize("robot", sorted(GYM_IDS))
def test_check_env_passes_without_warnings(robot: str) -> None:
    """Gymnasium's ``check_env`` and passive checker accept the env, and nothing warns.

    Its render checks run in ``test_render_rgb_array``, where MuJoCo can render.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gymnasium.make(GYM_IDS[robot])
        check_env(env.unwrapped, skip_render_check=True)
        # Through gymnasium.make's wrappers (passive checker, order enforcing) as well.
        obs, info = env.reset(seed=0)
        step = env.step(env.action_space.sample())
        env.close()
    assert isinstance(env.unwrapped, MjxpendEnv) and obs.dtype == np.float32 and info == {}
    assert step[0] in env.observation_space and step[1:4] == (1.0, False, False)


@pytest.fixture(scope="module")
def short_env() -> MjxpendEnv:
    """One model1 env with short episodes (its programs are the SyncVectorEnv's)."""
    return MjxpendEnv("model1", **SHORT)


def trajectory(env: MjxpendEnv, seed: int, actions: np.ndarray) -> list[tuple]:
    """(obs, reward, terminated, truncated) of each step from ``reset(seed)``, reset on ends."""
    out = [(env.reset(seed=seed)[0], 0.0, False, False)]
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(int(a))
        out.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            out.append((env.reset()[0], 0.0, False, False))
    return out


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_same_seed_same_episode(short_env: MjxpendEnv) -> None:
    """``reset(seed=s)`` replays the same episodes, the auto-drawn next starts included."""
    actions = np.random.default_rng(0).integers(0, 2, STEPS)
    first, again = trajectory(short_env, 5, actions), trajectory(short_env, 5, actions)
    other = trajectory(short_env, 6, actions)
    assert len(first) == len(again) and len(first) > STEPS + 2  # episodes ended and restarted
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    assert not np.array_equal(first[0][0], other[0][0])
    assert all(obs.flags.writeable and obs.dtype == np.float32 for obs, *_ in first)


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_vector_env_matches_sync_vector_env(short_env: MjxpendEnv) -> None:
    """``make_vec`` is one MJX program, step for step ``SyncVectorEnv`` of the single env."""
    vec = gymnasium.make_vec(GYM_IDS["model1"], num_envs=SMALL, **SHORT)
    assert isinstance(vec, MjxpendVectorEnv)
    assert vec.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    sync = SyncVectorEnv(
        [lambda: MjxpendEnv("model1", **SHORT) for _ in range(SMALL)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    assert vec.single_observation_space == sync.single_observation_space
    assert vec.action_space == sync.action_space
    obs_v, _ = vec.reset(seed=7)
    obs_s, _ = sync.reset(seed=7)
    np.testing.assert_allclose(obs_v, obs_s, atol=BATCH_ATOL, rtol=0)
    actions = np.random.default_rng(1).integers(0, 2, (STEPS, SMALL))
    ends = {"terminated": 0, "truncated": 0}
    for a in actions:
        (ov, rv, tv, uv, iv), (os_, rs, ts, us, is_) = vec.step(a), sync.step(a)
        np.testing.assert_allclose(ov, os_, atol=BATCH_ATOL, rtol=0)
        assert ov.dtype == os_.dtype and rv.dtype == rs.dtype
        assert ov.flags.writeable and rv.flags.writeable  # numpy's, not views of device arrays
        np.testing.assert_array_equal(rv, rs)
        np.testing.assert_array_equal(tv, ts)
        np.testing.assert_array_equal(uv, us)
        assert iv.keys() == is_.keys()
        if iv:
            np.testing.assert_array_equal(iv["_final_obs"], tv | uv)
            np.testing.assert_array_equal(iv["_final_obs"], is_["_final_obs"])
            for i in np.flatnonzero(iv["_final_obs"]):
                np.testing.assert_allclose(iv["final_obs"][i], is_["final_obs"][i], atol=BATCH_ATOL)
                assert iv["final_obs"][i] in vec.single_observation_space
            assert iv["final_info"] == is_["final_info"] == {}
        ends["terminated"] += int(tv.sum())
        ends["truncated"] += int(uv.sum())
    assert ends["terminated"] > 0 and ends["truncated"] > 0, ends
    vec.close()
    sync.close()


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_bad_input_is_one_clear_error(short_env: MjxpendEnv) -> None:
    """Wrong actions, step before reset, unknown ids and robots: Gymnasium's errors, one line."""
    fresh = MjxpendEnv("model1", **SHORT)
    vec = MjxpendVectorEnv(SMALL, "model1", **SHORT)
    cases = [
        (lambda: fresh.step(0), ResetNeeded, "before calling env.reset"),
        (lambda: vec.step(np.zeros(SMALL, int)), ResetNeeded, "before calling env.reset"),
        (lambda: gymnasium.make("mjxpend/Model3-v0"), NameNotFound, "Model3"),
        (lambda: MjxpendEnv("model3"), UnknownRobotError, "unknown robot 'model3'"),
        (lambda: MjxpendEnv("model1", render_mode="human"), ValueError, "render_mode"),
    ]
    for call, err, message in cases:
        with pytest.raises(err, match=message) as info:
            call()
        assert "\n" not in str(info.value), str(info.value)
    short_env.reset(seed=0)
    vec.reset(seed=0)
    cases = []
    for bad in (2, -1, 1.0, np.array([1]), "1"):
        cases.append((lambda a=bad: short_env.step(a), InvalidAction, r"is not in Discrete\(2\)"))
    for bad, message in [
        (np.zeros(SMALL - 1, int), "shape"),
        (np.zeros(SMALL), "integers"),
        (np.full(SMALL, 2), "0 or 1, got 2 for env 0"),
    ]:
        cases.append((lambda a=bad: vec.step(a), InvalidAction, message))
    for call, err, message in cases:
        with pytest.raises(err, match=message) as info:
            call()
        assert "\n" not in str(info.value), str(info.value)


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_step_after_the_end_needs_reset(short_env: MjxpendEnv) -> None:
    """The single env does not step past an episode's end: ``reset()`` starts the next one."""
    short_env.reset(seed=1)
    for _ in range(SHORT["max_steps"]):  # truncated at the last one if nothing earlier
        _, _, terminated, truncated, _ = short_env.step(1)
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(ResetNeeded, match="episode has ended"):
        short_env.step(1)
    obs, _ = short_env.reset()
    assert obs in short_env.observation_space


# Run with MUJOCO_GL=osmesa in a fresh interpreter: MuJoCo picks its GL backend when it is
# first imported, and this one imported it before any test could choose (conftest).
RENDER_SCRIPT = """
import ctypes.util
import os
import warnings
import numpy as np
import gymnasium
import mjxpend.envs
from gymnasium.utils.env_checker import check_env
from mjxpend.envs import MjxpendVectorEnv
warnings.simplefilter("error")
env = gymnasium.make("mjxpend/Model1-v0", render_mode="rgb_array", width=64, height=48)
check_env(env.unwrapped)  # with its render checks: a new env for every render mode
env.reset(seed=0)
first = env.render()
env.step(1)
frame = env.render()
env.close()
env.close()
vec = MjxpendVectorEnv(2, "model1", render_mode="rgb_array", width=32, height=24)
vec.reset(seed=0)
frames = vec.render()
vec.close()
print(frame.shape, frame.dtype, float(frame.std()) > 0, not np.array_equal(first, frame))
print(len(frames), frames[0].shape, env.unwrapped.metadata["render_fps"])
"""


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_render_rgb_array() -> None:
    """``render_mode='rgb_array'`` draws through the offscreen renderer; check_env's checks pass."""
    if ctypes.util.find_library("OSMesa") is None:
        pytest.skip("no OSMesa (Debian libosmesa6): MuJoCo cannot render offscreen")
    proc = run_script(
        ["-c", RENDER_SCRIPT], timeout=MJX_TIMEOUT_S, env={**os.environ, "MUJOCO_GL": "osmesa"}
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()[-2:]
    assert lines == ["(48, 64, 3) uint8 True True", "2 (24, 32, 3) 200.00000447034847"], lines


@pytest.mark.slow
def test_gymnasium_agent_example_runs() -> None:
    """``examples/gymnasium_agent.py`` drives the vector env through Gymnasium's API."""
    args = ["examples/gymnasium_agent.py", "--robot", "model1", "--num-envs", "8",
            "--generations", "2", "--steps", "20"]  # fmt: skip
    proc = run_script(args, timeout=MJX_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert (
        lines[0].startswith("generation 0: best ") and "fresh episodes held 20 steps" in lines[-1]
    )
