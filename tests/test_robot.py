"""Robot models: Table 1 values read back, IK round trip, unknown names."""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxpend import controller
from mjxpend.choices import UnknownRobotError
from mjxpend.env import EnvConfig, settle
from mjxpend.robot import leg_fk, leg_ik, load_model, model_path, read_geometry

TABLE1 = {
    "model1": dict(body_length=0.37, body_width=0.25, standing_height=0.52, upper_len=0.25,
                   lower_len=0.32, robot_mass=20.0, max_joint_speed_deg=15.0, pole_length=0.60),
    "model2": dict(body_length=0.40, body_width=0.30, standing_height=0.58, upper_len=0.30,
                   lower_len=0.27, robot_mass=25.0, max_joint_speed_deg=17.0, pole_length=0.80),
}  # fmt: skip


@pytest.mark.parametrize("robot", sorted(TABLE1))
def test_table1_values_read_back(robot: str) -> None:
    """Every Table 1 number comes back from the compiled model."""
    g = read_geometry(load_model(robot))
    want = TABLE1[robot]
    for name in ("body_length", "body_width", "standing_height", "upper_len", "lower_len"):
        assert getattr(g, name) == pytest.approx(want[name], abs=1e-9), name
    assert g.pole_length == pytest.approx(want["pole_length"], abs=1e-9)
    assert g.robot_mass == pytest.approx(want["robot_mass"], abs=1e-6)
    assert np.rad2deg(g.max_joint_speed) == pytest.approx(want["max_joint_speed_deg"])


def test_unknown_robot_lists_valid_names() -> None:
    """A wrong robot name is a clear error naming the valid ones."""
    with pytest.raises(UnknownRobotError, match="model1, model2"):
        model_path("model3")
    with pytest.raises(UnknownRobotError, match="valid robots"):
        EnvConfig(robot="laikago")


def test_ik_round_trip_analytic() -> None:
    """FK of the IK solution hits the target over a grid of reachable feet."""
    rng = np.random.default_rng(0)
    p = np.stack(
        [
            rng.uniform(-0.08, 0.08, 200),
            rng.uniform(-0.05, 0.05, 200),
            rng.uniform(-0.52, -0.4, 200),
        ],
        axis=-1,
    )
    q = leg_ik(jnp.asarray(p), 0.25, 0.32)
    np.testing.assert_allclose(np.asarray(leg_fk(q, 0.25, 0.32)), p, atol=1e-5)


@pytest.mark.parametrize("robot", ["model1", "model2"])
def test_ik_matches_mujoco_kinematics(robot: str) -> None:
    """MuJoCo's own forward kinematics puts each foot where the IK aimed it."""
    model = load_model(robot)
    g = read_geometry(model)
    data = mujoco.MjData(model)
    shift = 0.03
    feet = controller.nominal_feet(g) - np.array([shift, 0.0, 0.0])
    q = np.asarray(leg_ik(jnp.asarray(feet), g.upper_len, g.lower_len)).reshape(-1)
    data.qpos[g.qpos_adr] = q
    mujoco.mj_kinematics(model, data)
    torso = model.body("torso").id
    for i, leg in enumerate(("FL", "FR", "RL", "RR")):
        foot_world = data.geom(f"{leg}_foot").xpos
        rel = data.xmat[torso].reshape(3, 3).T @ (foot_world - data.xpos[torso]) - g.hip_pos[i]
        np.testing.assert_allclose(rel, feet[i], atol=1e-6)


@pytest.mark.parametrize("robot", ["model1", "model2"])
def test_robot_stands_ten_seconds(robot: str) -> None:
    """Holding the stand targets for 10 s: no fall, no slide, no NaN."""
    model = load_model(robot)
    g = read_geometry(model)
    data = settle(model, g, 1.5)
    x0, z0 = data.qpos[0], data.qpos[2]
    data.ctrl[g.actuator_ids] = controller.stand_targets(g)
    for _ in range(round(10.0 / model.opt.timestep)):
        data.qpos[g.pole_qpos_adr] = 0.0
        data.qvel[g.pole_dof_adr] = 0.0
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    assert abs(data.qpos[0] - x0) < 1e-3  # no sliding
    assert abs(data.qpos[2] - z0) < 2e-3  # no sagging or falling
    assert data.qpos[2] > 0.9 * g.standing_height
