"""Robot geometry read from the compiled MJCF, and analytic leg kinematics.

Every dimension used by the controller (hip positions, leg segment lengths, foot
radius, the joint speed cap) comes from the compiled ``mujoco.MjModel``; ids are
resolved by name.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import mujoco
import numpy as np

from mjxpend.choices import check_robot

# Package data (``mjxpend/assets/``), so a wheel install finds the MJCF as well as a checkout.
ASSETS: Traversable = resources.files("mjxpend") / "assets"
LEGS: tuple[str, ...] = ("FL", "FR", "RL", "RR")
LEG_JOINTS: tuple[str, ...] = ("abduction", "hip", "knee")


def model_path(robot: str) -> Path:
    """Path of the MJCF file for ``robot`` on disk; a clear error lists the valid names."""
    check_robot(robot)
    # pip installs packages as plain files, where files() is a real directory.
    return Path(str(ASSETS / f"{robot}.xml"))


def load_model(robot: str) -> mujoco.MjModel:
    """Compile the MJCF of ``robot`` from the package data."""
    check_robot(robot)
    # Read through importlib.resources rather than a path so any loader works; the
    # MJCF ``include``s the shared defaults, handed to MuJoCo as named assets.
    xml = (ASSETS / f"{robot}.xml").read_text(encoding="utf-8")
    includes = {f.name: f.read_bytes() for f in ASSETS.iterdir() if f.name.endswith(".xml")}
    return mujoco.MjModel.from_xml_string(xml, assets=includes)


@dataclasses.dataclass(frozen=True)
class RobotGeometry:
    """Numbers the controller needs, all read back from the compiled model."""

    hip_pos: np.ndarray  # (4, 3) hip positions in the torso frame
    upper_len: float
    lower_len: float
    foot_radius: float
    standing_height: float
    body_length: float
    body_width: float
    pole_length: float
    robot_mass: float  # everything except the pole
    max_joint_speed: float  # rad/s
    qpos_adr: np.ndarray  # (12,) qpos address of each leg joint, leg-major
    dof_adr: np.ndarray  # (12,) dof address of each leg joint
    actuator_ids: np.ndarray  # (12,) actuator driving each leg joint
    root_qpos_adr: int
    root_dof_adr: int
    pole_qpos_adr: int
    pole_dof_adr: int
    torso_body: int
    pole_body: int


def leg_joint_names() -> list[str]:
    """Leg joint names in the order the controller uses (leg-major)."""
    return [f"{leg}_{j}" for leg in LEGS for j in LEG_JOINTS]


def read_geometry(model: mujoco.MjModel) -> RobotGeometry:
    """Extract the robot's dimensions from a compiled model."""
    names = leg_joint_names()
    joints = [model.joint(n) for n in names]
    acts = []
    for n in names:
        matches = [i for i in range(model.nu) if model.actuator_trnid[i, 0] == model.joint(n).id]
        if len(matches) != 1:
            raise ValueError(f"joint {n} must be driven by exactly one actuator")
        acts.append(matches[0])
    lower = model.body("FL_lower")
    foot = model.geom("FL_foot")
    torso = model.body("torso")
    torso_geom = model.geom("torso")
    pole_geom = model.geom("pole")
    pole_body = model.body("pole")
    root = model.joint("root")
    pole = model.joint("pole")
    robot_mass = float(model.body_subtreemass[torso.id] - model.body_subtreemass[pole_body.id])
    speed = model.numeric("max_joint_speed_deg").data
    return RobotGeometry(
        hip_pos=np.stack([model.body(f"{leg}_upper").pos for leg in LEGS]),
        upper_len=float(-lower.pos[2]),
        lower_len=float(-foot.pos[2]),
        foot_radius=float(foot.size[0]),
        standing_height=float(torso.pos[2]),
        body_length=float(2 * torso_geom.size[0]),
        body_width=float(2 * torso_geom.size[1]),
        pole_length=float(2 * pole_geom.size[1]),
        robot_mass=robot_mass,
        max_joint_speed=float(np.deg2rad(speed[0])),
        qpos_adr=np.array([j.qposadr[0] for j in joints]),
        dof_adr=np.array([j.dofadr[0] for j in joints]),
        actuator_ids=np.array(acts),
        root_qpos_adr=int(root.qposadr[0]),
        root_dof_adr=int(root.dofadr[0]),
        pole_qpos_adr=int(pole.qposadr[0]),
        pole_dof_adr=int(pole.dofadr[0]),
        torso_body=int(torso.id),
        pole_body=int(pole_body.id),
    )


def leg_fk(q: jnp.ndarray, upper_len: float, lower_len: float) -> jnp.ndarray:
    """Foot position relative to its hip, in the torso frame, for joints (..., 3)."""
    ab, hip, knee = q[..., 0], q[..., 1], q[..., 2]
    # Planar leg in the abduction-rotated frame; hinge +y turns a downward link backwards.
    px = -(upper_len * jnp.sin(hip) + lower_len * jnp.sin(hip + knee))
    pz = -(upper_len * jnp.cos(hip) + lower_len * jnp.cos(hip + knee))
    return jnp.stack([px, -jnp.sin(ab) * pz, jnp.cos(ab) * pz], axis=-1)


def leg_ik(p: jnp.ndarray, upper_len: float, lower_len: float, xp: Any = jnp) -> jnp.ndarray:
    """Joint angles (..., 3) that put the foot at ``p`` (..., 3) relative to its hip.

    The knee bends backwards (negative angle) on every leg; unreachable targets are
    clipped to the leg's reach so the result is always finite. ``xp=numpy`` runs the
    same formulas on the host (the native benchmark peer).
    """
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    ab = xp.arctan2(py, -pz)
    pz_plane = -xp.sqrt(py**2 + pz**2)
    reach2 = px**2 + pz_plane**2
    cos_knee = (reach2 - upper_len**2 - lower_len**2) / (2 * upper_len * lower_len)
    knee = -xp.arccos(xp.clip(cos_knee, -1.0, 1.0))
    foot_angle = xp.arctan2(-px, -pz_plane)
    hip = foot_angle - xp.arctan2(lower_len * xp.sin(knee), upper_len + lower_len * xp.cos(knee))
    return xp.stack([ab, hip, knee], axis=-1)
