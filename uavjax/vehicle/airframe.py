"""Quadrotor model: MJCF of the world, physical constants, per-world model fields.

Physical parameters are AirSim's default quadrotor, ``setupFrameGenericQuad`` in
AirLib ``MultiRotorParams.hpp`` with ``RotorParams.hpp`` (the paper flew AirSim):
total mass 1.0 kg, arm length 0.2275 m (X frame), body box 0.180 x 0.110 x 0.040 m,
four motors of 0.055 kg each 0.025 m above the body centre, rotor C_T = 0.109919,
C_P = 0.040164, max 6396.667 rpm, propeller diameter 0.2286 m, air density
1.225 kg/m^3, control-signal filter time constant 0.005 s. Thrust and torque per
rotor at full speed (n = rpm / 60 rev/s):

    T_max = C_T rho n^2 D^4 = 4.179 N,   Q_max = C_P rho n^2 D^5 / (2 pi) = 0.0555 N m,

so the yaw reaction torque is ``km * thrust`` with km = Q_max / T_max = 0.01329 m.
MuJoCo computes the inertia from the body box and the motor masses, as AirSim does.

Each rotor is a MuJoCo ``general`` actuator on a site (force along the rotor
axis plus its reaction torque, gear ``0 0 1 0 0 +-km``) with first-order
``filter`` dynamics (the motor lag) and a ctrl range of [0, T_max] (saturation).
Linear drag is applied as an external force each step (``xfrc_applied``).

A single massless collision sphere of radius ``COLLISION_RADIUS_M`` (arm plus
propeller radius) stands for the airframe in contacts.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from uavjax.core.constants import GRAVITY_MPS2
from uavjax.world.scene import MAX_BOXES, Scene

MASS_KG = 1.0
ARM_M = 0.2275
BODY_BOX_M = (0.180, 0.110, 0.040)
MOTOR_MASS_KG = 0.055
ROTOR_Z_M = 0.025
C_T, C_P, MAX_RPM, PROP_D_M, RHO = 0.109919, 0.040164, 6396.667, 0.2286, 1.225
_N = MAX_RPM / 60.0
THRUST_MAX_N = C_T * RHO * _N**2 * PROP_D_M**4
TORQUE_MAX_NM = C_P * RHO * _N**2 * PROP_D_M**5 / (2 * math.pi)
KM_M = TORQUE_MAX_NM / THRUST_MAX_N
MOTOR_TAU_S = 0.005
COLLISION_RADIUS_M = 0.35
ROTOR_AREA_M2 = math.pi * (PROP_D_M / 2) ** 2

# Rotor layout (X frame, body frame x forward / y left): position and spin sign
# (+1: counter-clockwise seen from above, reaction torque -z... encoded in gear).
_A = ARM_M / math.sqrt(2)
ROTOR_XY_M = ((_A, -_A), (-_A, _A), (_A, _A), (-_A, -_A))  # front-right, back-left, front-left, back-right
ROTOR_YAW_SIGN = (1.0, 1.0, -1.0, -1.0)  # torque about +z per newton of thrust / km

FLOOR_GEOM = 0
FIRST_BOX_GEOM = 1

# The constraint solver's line-search steps (MuJoCo's default is 50). MJX runs them as a scan of
# exactly this many steps, and under vmap every world pays all of them while any world is in
# contact. This model's contacts (one sphere on a plane or a box) converge within 10 steps at rest,
# take-off and against a wall, and within 40 at a hard touchdown, where stopping at 10 moves the
# trajectory by under 1e-6 m; tests/unit/sim/test_loop.py checks both against MuJoCo's C mj_step.
LS_ITERATIONS = 10


def world_xml(n_obs_boxes: int, n_obs_cyls: int, dt_s: float, contacts: bool = True) -> str:
    """MJCF of one world with the maximum geom counts (sizes set per world later)."""
    hidden = 'pos="0 0 -1000" size="0.01 0.01 0.01"'
    boxes = "\n".join(f'    <geom name="bldg{k}" type="box" {hidden} material="wall"/>' for k in range(MAX_BOXES))
    obs_b = "\n".join(f'    <geom name="obsbox{k}" type="box" {hidden} material="obst"/>' for k in range(n_obs_boxes))
    obs_c = "\n".join(
        f'    <geom name="obscyl{k}" type="cylinder" pos="0 0 -1000" size="0.1 0.1" material="obst"/>'
        for k in range(n_obs_cyls)
    )
    hx, hy, hz = (s / 2 for s in BODY_BOX_M)
    motors = "\n".join(
        f'      <geom type="cylinder" size="0.02 0.01" pos="{x} {y} {ROTOR_Z_M}" mass="{MOTOR_MASS_KG}"'
        f' contype="0" conaffinity="0"/>\n'
        f'      <site name="rotor{i}" pos="{x} {y} {ROTOR_Z_M}"/>'
        for i, (x, y) in enumerate(ROTOR_XY_M)
    )
    acts = "\n".join(
        f'    <general site="rotor{i}" gear="0 0 1 0 0 {s * KM_M:.6f}" dyntype="filter"'
        f' dynprm="{MOTOR_TAU_S}" gainprm="1" ctrllimited="true" ctrlrange="0 {THRUST_MAX_N:.6f}"/>'
        for i, s in enumerate(ROTOR_YAW_SIGN)
    )
    flag = "" if contacts else '<flag contact="disable"/>'
    body_mass = MASS_KG - 4 * MOTOR_MASS_KG
    return f"""<mujoco model="uavjax_world">
  <option timestep="{dt_s}" gravity="0 0 -{GRAVITY_MPS2}" integrator="Euler"\
 ls_iterations="{LS_ITERATIONS}">{flag}</option>
  <asset>
    <material name="wall" rgba="0.7 0.7 0.68 1"/>
    <material name="obst" rgba="0.4 0.3 0.2 1"/>
    <material name="ground" rgba="0.3 0.4 0.3 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" material="ground"/>
{boxes}
{obs_b}
{obs_c}
    <body name="quad" pos="0 0 {COLLISION_RADIUS_M}">
      <freejoint name="root"/>
      <geom name="airframe" type="box" size="{hx} {hy} {hz}" mass="{body_mass}" contype="0" conaffinity="0"/>
      <geom name="hull" type="sphere" size="{COLLISION_RADIUS_M}" density="0" rgba="0 0 1 0.1"/>
{motors}
    </body>
  </worldbody>
  <actuator>
{acts}
  </actuator>
</mujoco>
"""


def build_model(n_obs_boxes: int, n_obs_cyls: int, dt_s: float, contacts: bool = True):
    """The C ``MjModel`` and its ``mjx.Model`` (shared by all worlds before per-world fields).

    The ``mjx.Model`` arrays are left uncommitted (not pinned to device 0, as
    ``mjx.put_model`` does), so jitted code can combine them with world-sharded inputs. They are
    made on this process's first device: under ``jax.distributed`` the global device 0 belongs to
    process 0 only.
    """
    m = mujoco.MjModel.from_xml_string(world_xml(n_obs_boxes, n_obs_cyls, dt_s, contacts))
    mx = mjx.put_model(m, device=jax.local_devices()[0])
    # device_put, not jnp.asarray: the latter compiles a staging program per leaf shape (~40 here).
    mx = jax.tree_util.tree_map(lambda x: jax.device_put(np.asarray(x)) if isinstance(x, jax.Array) else x, mx)
    return m, mx


def quad_body_id(m: mujoco.MjModel) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "quad")


def hull_geom_id(m: mujoco.MjModel) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "hull")


def scene_geoms(scene: Scene):
    """Per-world geom (pos, size, rbound, aabb) for the static geoms 1.. of the MJCF.

    Order: building boxes, obstacle boxes, obstacle cylinders. Unused geoms sit
    1 km under the floor. Shapes: ``pos (G,3)``, ``size (G,3)``, ``rbound (G,)``, ``aabb (G,6)``.
    """
    far = jnp.array([0.0, 0.0, -1000.0])
    b_pos = jnp.where(scene.box_mask[:, None], scene.box_center_w, far)
    b_size = scene.box_half_m
    ob_pos = jnp.where(scene.obs_box_mask[:, None], scene.obs_box_center_w, far)
    ob_size = scene.obs_box_half_m
    oc_pos = jnp.where(scene.obs_cyl_mask[:, None], scene.obs_cyl_center_w, far)
    oc_size = jnp.stack([scene.obs_cyl_radius_m, scene.obs_cyl_half_h_m, jnp.zeros_like(scene.obs_cyl_radius_m)], -1)
    pos = jnp.concatenate([b_pos, ob_pos, oc_pos])
    size = jnp.concatenate([b_size, ob_size, oc_size])
    box_rb = jnp.linalg.norm(jnp.concatenate([b_size, ob_size]), axis=-1)
    cyl_rb = jnp.sqrt(scene.obs_cyl_radius_m**2 + scene.obs_cyl_half_h_m**2)
    rbound = jnp.concatenate([box_rb, cyl_rb])
    cyl_aabb = jnp.stack([oc_size[:, 0], oc_size[:, 0], oc_size[:, 1]], -1)
    half = jnp.concatenate([b_size, ob_size, cyl_aabb])
    aabb = jnp.concatenate([jnp.zeros_like(half), half], -1)
    return pos, size, rbound, aabb


@jax.jit
def _world_geom_fields(fields: dict, scenes: Scene) -> dict:
    """The geom fields ``{name: (NG, ...)}`` of the shared model with each world's static geoms put in:
    ``{name: (W, NG, ...)}``. Jitted: as eager code, every process traced and lowered its ~25 small ops."""
    pos, size, rbound, aabb = jax.vmap(scene_geoms)(scenes)
    sl = slice(FIRST_BOX_GEOM, FIRST_BOX_GEOM + pos.shape[1])
    w = pos.shape[0]
    vals = {"geom_pos": pos, "geom_size": size, "geom_rbound": rbound, "geom_aabb": aabb}
    return {k: jnp.broadcast_to(f, (w,) + f.shape).at[:, sl].set(vals[k].astype(f.dtype)) for k, f in fields.items()}


def world_models(mx: mjx.Model, scenes: Scene):
    """Batched ``mjx.Model`` (per-world geoms) and its ``in_axes`` tree for ``jax.vmap``."""
    fields = {k: getattr(mx, k) for k in ("geom_pos", "geom_size", "geom_rbound", "geom_aabb")}
    batched = mx.tree_replace(_world_geom_fields(fields, scenes))
    in_axes = jax.tree_util.tree_map(lambda _: None, mx)
    in_axes = in_axes.tree_replace({"geom_pos": 0, "geom_size": 0, "geom_rbound": 0, "geom_aabb": 0})
    return batched, in_axes


def mixer_matrix() -> jnp.ndarray:
    """(4,4) map from rotor thrusts (N) to [collective N, tau_x, tau_y, tau_z N m] in the body frame."""
    rows = []
    for (x, y), s in zip(ROTOR_XY_M, ROTOR_YAW_SIGN, strict=True):
        rows.append([1.0, y, -x, s * KM_M])
    return jnp.array(rows).T


def rotor_power_w(thrust_n: jax.Array) -> jax.Array:
    """Ideal (momentum theory) induced power of rotors at ``thrust_n`` (..., 4) -> (...) W."""
    t = jnp.maximum(thrust_n, 0.0)
    return jnp.sum(t**1.5, axis=-1) / math.sqrt(2 * RHO * ROTOR_AREA_M2)
