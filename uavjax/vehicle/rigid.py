"""Analytic quadrotor physics (``sim.physics = "analytic"``): the MJCF's rigid body without MJX.

The same equations MuJoCo integrates for :func:`uavjax.vehicle.airframe.world_xml`, in closed
form for one free body whose centre of mass ``c`` (body frame) sits off the frame origin:

    rotor i:   force act_i * z_b at its site s_i, reaction torque k_i * act_i about z_b
    drag:      -k_d * v at the centre of mass (as ``xfrc_applied``), gravity m g there too
    angular:   I_c dw/dt = tau_c - w x (I_c w)                   (body frame, about the CoM)
    linear:    a_origin = F / m - R (dw/dt x c + w x (w x c))    (world frame)
    motors:    d act/dt = (clip(ctrl, 0, T_max) - act) / tau      (MuJoCo ``filter`` dynamics)

stepped like MuJoCo's Euler integrator: activations and velocities from the accelerations at the
start of the step, then the position with the new velocity and the orientation by the
exponential map of the new body rate. State names follow ``mjx.Data`` (``qpos`` = origin
position and wxyz quaternion, ``qvel`` = origin velocity in the world frame and body rate), so
the loop and the sensors read either physics the same way.

Contacts are hard, one-sided and inelastic on the hull sphere (radius
``airframe.COLLISION_RADIUS_M`` about the frame origin): after the step a hull below the floor or
inside a building / obstacle geom is moved out along the surface normal, the inward normal
velocity is removed and Coulomb friction (MuJoCo's default coefficient 1) takes off up to as much
tangential velocity. ``qacc`` reports the acceleration including that contact (what the IMU feels),
so a drone standing on the floor reads +g of specific force as in MJX. MJX's soft contacts let the
hull sink a few millimetres and push back over ~0.02 s; the analytic ones do not, which is where
the two modes differ (see ``tests/unit/vehicle/test_rigid.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from uavjax.core import geometry, rotation
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.vehicle import airframe

FRICTION = 1.0  # MuJoCo's default sliding friction coefficient


@struct.dataclass
class RigidBody:
    """Constants of the quadrotor body, read from the compiled ``MjModel`` (not per world)."""

    mass_kg: jax.Array  # ()
    com_b_m: jax.Array  # (3,) centre of mass in the body frame
    inertia_b: jax.Array  # (3, 3) kg m^2 about the CoM, body frame
    inertia_inv_b: jax.Array  # (3, 3)
    rotor_pos_b_m: jax.Array  # (4, 3) rotor sites in the body frame
    rotor_yaw_m: jax.Array  # (4,) reaction torque per newton of thrust (signed km)
    thrust_max_n: jax.Array  # ()
    motor_tau_s: jax.Array  # ()
    dt_s: float = struct.field(pytree_node=False)
    hull_radius_m: float = struct.field(pytree_node=False)


@struct.dataclass
class RigidState:
    """One world's body state, laid out like the ``mjx.Data`` fields the loop reads."""

    qpos: jax.Array  # (7,) origin position m (world), quaternion wxyz body->world
    qvel: jax.Array  # (6,) origin velocity m/s (world), body rate rad/s (body)
    act: jax.Array  # (4,) rotor thrusts N (motor-lag states)
    qacc: jax.Array  # (6,) acceleration of the last step, contact included
    geom_xpos: jax.Array | None = None  # (G, 3) static geom frames for ray casting (``mjx.ray``)
    geom_xmat: jax.Array | None = None  # (G, 3, 3)


def body_from_model(m: mujoco.MjModel, dt_s: float) -> RigidBody:
    """The quadrotor's :class:`RigidBody` from its compiled C model (MuJoCo's own mass and inertia)."""
    b = airframe.quad_body_id(m)
    rq = np.zeros(9)
    mujoco.mju_quat2Mat(rq, m.body_iquat[b])
    rq = rq.reshape(3, 3)
    inertia = rq @ np.diag(m.body_inertia[b]) @ rq.T
    sites = np.stack([m.site_pos[m.actuator_trnid[i, 0]] for i in range(m.nu)])
    return RigidBody(
        mass_kg=jnp.asarray(m.body_mass[b]),
        com_b_m=jnp.asarray(m.body_ipos[b]),
        inertia_b=jnp.asarray(inertia),
        inertia_inv_b=jnp.asarray(np.linalg.inv(inertia)),
        rotor_pos_b_m=jnp.asarray(sites),
        rotor_yaw_m=jnp.asarray(m.actuator_gear[:, 5]),
        thrust_max_n=jnp.asarray(m.actuator_ctrlrange[0, 1]),
        motor_tau_s=jnp.asarray(m.actuator_dynprm[0, 0]),
        dt_s=float(dt_s),
        hull_radius_m=airframe.COLLISION_RADIUS_M,
    )


def rest_state(pos_w: jax.Array) -> RigidState:
    """At rest, level, motors off, frame origin at ``pos_w`` (3,)."""
    return RigidState(
        qpos=jnp.concatenate([pos_w, jnp.array([1.0, 0.0, 0.0, 0.0])]),
        qvel=jnp.zeros(6),
        act=jnp.zeros(4),
        qacc=jnp.zeros(6),
    )


def accelerations(rb: RigidBody, s: RigidState, drag_n_s_m) -> tuple[jax.Array, jax.Array]:
    """Free-flight ``(a_origin_w (3,), dw/dt_b (3,))`` of state ``s`` (forces from ``s.act``)."""
    quat, vel_w, w_b = s.qpos[3:7], s.qvel[0:3], s.qvel[3:6]
    rot = rotation.quat_to_rotmat(quat)
    thrust = jnp.sum(s.act)
    arm = rb.rotor_pos_b_m - rb.com_b_m
    # (r x (0, 0, f)) = (r_y f, -r_x f, 0), summed over the rotors, plus the reaction torques.
    tau_b = jnp.array([arm[:, 1] @ s.act, -arm[:, 0] @ s.act, rb.rotor_yaw_m @ s.act])
    dw_b = rb.inertia_inv_b @ (tau_b - jnp.cross(w_b, rb.inertia_b @ w_b))
    force_w = rot[:, 2] * thrust - drag_n_s_m * vel_w + rb.mass_kg * jnp.array([0.0, 0.0, -GRAVITY_MPS2])
    c = rb.com_b_m
    a_w = force_w / rb.mass_kg - rot @ (jnp.cross(dw_b, c) + jnp.cross(w_b, jnp.cross(w_b, c)))
    return a_w, dw_b


def _resolve(pos_w, vel_w, gap_m, normal_w):
    """Hard contact: ``(pos, vel)`` pushed out by the penetration ``-gap_m`` along ``normal_w`` (unit).

    Inelastic in the normal direction; Coulomb friction removes up to ``FRICTION`` times the
    removed normal speed from the tangential velocity.
    """
    hit = gap_m < 0.0
    vn = jnp.dot(vel_w, normal_w)
    dvn = jnp.where(hit, jnp.maximum(-vn, 0.0), 0.0)
    v_t = vel_w - vn * normal_w
    speed_t = geometry.safe_norm(v_t)
    cut = jnp.minimum(speed_t, FRICTION * dvn) / jnp.maximum(speed_t, 1e-12)
    vel = vel_w + dvn * normal_w - cut * v_t
    pos = jnp.where(hit, pos_w - gap_m * normal_w, pos_w)
    return pos, vel, hit


def step(rb: RigidBody, s: RigidState, ctrl_n: jax.Array, drag_n_s_m, clearance_fn=None, floor: bool = True):
    """One physics step. Returns ``(state, touching)``.

    Args:
      ctrl_n: (4,) rotor thrust commands N (clipped to ``[0, T_max]``, as the actuators' ctrlrange).
      drag_n_s_m: () linear drag coefficient, N s/m.
      clearance_fn: ``pos_w (3,) -> ()`` hull-surface distance m to the static geoms (not the floor),
        or None without geoms; touching () bool is ``clearance < 0`` after the step, before the push-out.
      floor: the ground plane z = 0 is a contact (static; off with ``sim.contacts = false``, as in MJX).
    """
    dt = rb.dt_s
    a_w, dw_b = accelerations(rb, s, drag_n_s_m)
    ctrl = jnp.clip(ctrl_n, 0.0, rb.thrust_max_n)
    act = s.act + dt * (ctrl - s.act) / rb.motor_tau_s
    vel0 = s.qvel[0:3]
    vel_w = vel0 + dt * a_w
    w_b = s.qvel[3:6] + dt * dw_b
    pos_w = s.qpos[0:3] + dt * vel_w
    quat = rotation.quat_normalize(rotation.quat_mul(s.qpos[3:7], rotation.quat_from_rotvec(w_b * dt)))

    if floor:
        pos_w, vel_w, _ = _resolve(pos_w, vel_w, pos_w[2] - rb.hull_radius_m, jnp.array([0.0, 0.0, 1.0]))
    touching = jnp.array(False)
    if clearance_fn is not None:
        gap, grad = jax.value_and_grad(clearance_fn)(pos_w)
        normal = grad / jnp.maximum(jnp.linalg.norm(grad), 1e-12)
        pos_w, vel_w, touching = _resolve(pos_w, vel_w, gap, normal)
    qacc = jnp.concatenate([(vel_w - vel0) / dt, dw_b])
    out = s.replace(qpos=jnp.concatenate([pos_w, quat]), qvel=jnp.concatenate([vel_w, w_b]), act=act, qacc=qacc)
    return out, touching
