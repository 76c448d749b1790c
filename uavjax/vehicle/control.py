"""Cascaded flight control: the paper's PID position loop and the loops under it.

    position PID (paper: error = distance to target, Kp 1.0, Kd 0.5, Ki 0.0001)
      -> velocity setpoint (clamped to max speed)              [outer rate]
    velocity PI -> acceleration setpoint -> thrust vector      [outer rate]
      -> desired attitude (tilt-limited) and collective thrust
    attitude P (geometric, SO(3) error) -> body-rate setpoint  [physics rate]
    rate P + gyroscopic feed-forward -> torques
      -> mixer -> rotor thrusts, saturated to [0, T_max]      [physics rate]

Anti-windup: the position and velocity integrators are clamped and stop
integrating while the velocity or tilt setpoint saturates. Every gain is a
per-world leaf of ``ControlConfig``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core import geometry
from uavjax.core.config import param
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.vehicle import airframe

INERTIA_B = np.array([0.00672, 0.00804, 0.01428], np.float32)  # kg m^2, from quad.build_model (MuJoCo's)


@struct.dataclass
class PidConfig:
    """The paper's position PID (output: velocity setpoint)."""

    kp: float = param(1.0, lo=0.0, doc="position P gain, 1/s")
    kd: float = param(0.5, lo=0.0, doc="position D gain (on -velocity), dimensionless")
    ki: float = param(0.0001, lo=0.0, doc="position I gain, 1/s^2")
    i_limit_mps: float = param(1.0, lo=0.0, doc="clamp of the integral term, m/s")


@struct.dataclass
class ControlConfig:
    pid: PidConfig = param(PidConfig())
    max_speed_mps: float = param(2.0, lo=0.0, lo_open=True, doc="velocity setpoint clamp (horizontal), m/s")
    max_climb_mps: float = param(1.5, lo=0.0, lo_open=True, doc="vertical velocity setpoint clamp, m/s")
    vel_kp: float = param(3.0, lo=0.0, doc="velocity loop P gain, 1/s")
    # Off by default: under the position loop a velocity integrator adds a slow
    # (~10 s) mode; the paper's position Ki handles steady offsets.
    vel_ki: float = param(0.0, lo=0.0, doc="velocity loop I gain, 1/s^2")
    max_accel_mps2: float = param(4.0, lo=0.0, lo_open=True, doc="horizontal acceleration clamp, m/s^2")
    max_tilt_deg: float = param(30.0, lo=1.0, hi=80.0, doc="tilt limit, deg")
    att_kp: float = param(8.0, lo=0.0, doc="attitude P gain, rad/s per rad")
    yaw_kp: float = param(3.0, lo=0.0, doc="yaw attitude P gain, rad/s per rad")
    rate_kp: float = param(25.0, lo=0.0, doc="body-rate P gain, 1/s")
    max_rate_rad_s: float = param(6.0, lo=0.0, lo_open=True, doc="body-rate setpoint clamp, rad/s")
    max_yaw_rate_rad_s: float = param(1.0, lo=0.0, lo_open=True, doc="yaw-rate setpoint clamp, rad/s")
    drag_n_s_m: float = param(0.30, lo=0.0, doc="linear drag coefficient of the airframe, N s/m")


@struct.dataclass
class ControlState:
    pos_int_mps: jax.Array  # (3,) position-error integral (already times ki), m/s
    vel_int_mps2: jax.Array  # (3,) velocity-error integral (already times vel_ki), m/s^2

    @classmethod
    def zeros(cls):
        return cls(pos_int_mps=jnp.zeros(3), vel_int_mps2=jnp.zeros(3))


@struct.dataclass
class AttitudeCmd:
    """Output of the outer loop, held over the inner steps."""

    rot_des: jax.Array  # (3,3) desired body->world rotation
    thrust_w: jax.Array  # (3,) desired thrust force, world frame, N


def _clamp_norm(v: jax.Array, limit: jax.Array) -> tuple[jax.Array, jax.Array]:
    n = geometry.safe_norm(v)
    scale = jnp.minimum(1.0, limit / jnp.maximum(n, 1e-9))
    return v * scale, scale < 1.0


def position_pid(cfg: ControlConfig, st: ControlState, pos_w, vel_w, target_w, target_vel_w, dt_s):
    """The paper's PID: velocity setpoint (3,) m/s from the position error (3,) m.

    D acts on the error rate ``target_vel - vel`` (no derivative kick at waypoint switches).
    """
    err = target_w - pos_w
    d_err = target_vel_w - vel_w
    v_raw = cfg.pid.kp * err + cfg.pid.kd * d_err + st.pos_int_mps
    v_xy, sat_xy = _clamp_norm(v_raw[:2], cfg.max_speed_mps)
    v_z = jnp.clip(v_raw[2], -cfg.max_climb_mps, cfg.max_climb_mps)
    saturated = sat_xy | (jnp.abs(v_raw[2]) > cfg.max_climb_mps)
    new_int = st.pos_int_mps + jnp.where(saturated, 0.0, cfg.pid.ki * err * dt_s)
    new_int = jnp.clip(new_int, -cfg.pid.i_limit_mps, cfg.pid.i_limit_mps)
    return jnp.concatenate([v_xy, v_z[None]]), st.replace(pos_int_mps=new_int)


def velocity_loop(cfg: ControlConfig, st: ControlState, vel_w, vel_sp_w, yaw_sp_rad, dt_s):
    """Velocity PI -> thrust vector and desired attitude (tilt-limited)."""
    err = vel_sp_w - vel_w
    acc = cfg.vel_kp * err + st.vel_int_mps2
    acc_xy, sat = _clamp_norm(acc[:2], cfg.max_accel_mps2)
    acc = jnp.concatenate([acc_xy, acc[2:]])
    # Thrust vector: gravity compensation plus drag feed-forward.
    f_w = airframe.MASS_KG * (acc + jnp.array([0.0, 0.0, GRAVITY_MPS2])) + cfg.drag_n_s_m * vel_w
    f_w = f_w.at[2].set(jnp.maximum(f_w[2], 0.1 * airframe.MASS_KG * GRAVITY_MPS2))
    tilt_max = jnp.deg2rad(cfg.max_tilt_deg)
    horiz = geometry.safe_norm(f_w[:2])
    max_h = f_w[2] * jnp.tan(tilt_max)
    tilt_sat = horiz > max_h
    f_w = f_w.at[:2].multiply(jnp.minimum(1.0, max_h / jnp.maximum(horiz, 1e-9)))
    new_int = st.vel_int_mps2 + jnp.where(sat | tilt_sat, 0.0, cfg.vel_ki * err * dt_s)
    new_int = jnp.clip(new_int, -2.0, 2.0)
    z_b = f_w / jnp.linalg.norm(f_w)
    x_c = jnp.array([jnp.cos(yaw_sp_rad), jnp.sin(yaw_sp_rad), 0.0])
    y_b = jnp.cross(z_b, x_c)
    y_b = y_b / jnp.maximum(jnp.linalg.norm(y_b), 1e-9)
    x_b = jnp.cross(y_b, z_b)
    rot_des = jnp.stack([x_b, y_b, z_b], axis=1)
    return AttitudeCmd(rot_des=rot_des, thrust_w=f_w), st.replace(vel_int_mps2=new_int)


def attitude_rate_control(cfg: ControlConfig, cmd: AttitudeCmd, rot: jax.Array, angvel_b: jax.Array):
    """Geometric attitude P + rate P -> rotor thrusts (4,) N, saturated.

    Args:
      rot: (3,3) attitude (body->world) the loop believes.
      angvel_b: (3,) body rates, rad/s.
    """
    e_mat = cmd.rot_des.T @ rot - rot.T @ cmd.rot_des
    e_rot = 0.5 * jnp.array([e_mat[2, 1], e_mat[0, 2], e_mat[1, 0]])
    gains = jnp.array([cfg.att_kp, cfg.att_kp, cfg.yaw_kp])
    rate_sp = -gains * e_rot
    rate_sp = jnp.clip(rate_sp, -cfg.max_rate_rad_s, cfg.max_rate_rad_s)
    rate_sp = rate_sp.at[2].set(jnp.clip(rate_sp[2], -cfg.max_yaw_rate_rad_s, cfg.max_yaw_rate_rad_s))
    torque = INERTIA_B * (cfg.rate_kp * (rate_sp - angvel_b)) + jnp.cross(angvel_b, INERTIA_B * angvel_b)
    collective = jnp.dot(cmd.thrust_w, rot[:, 2])
    return mix(jnp.concatenate([collective[None], torque]))


def mix(wrench: jax.Array) -> jax.Array:
    """[collective N, tau_xyz N m] (4,) -> rotor thrusts (4,) N in [0, T_max].

    Saturation keeps roll/pitch authority first: the yaw torque is scaled
    down, then the collective is shifted into the feasible range.
    """
    a_inv = jnp.linalg.inv(airframe.mixer_matrix())
    f_rp = a_inv @ wrench.at[3].set(0.0)
    f_yaw = a_inv @ jnp.array([0.0, 0.0, 0.0, wrench[3]])
    # Headroom for yaw without leaving [0, T_max] after the roll/pitch/collective part.
    tmax = airframe.THRUST_MAX_N
    room = jnp.where(f_yaw > 0, (tmax - f_rp) / jnp.maximum(f_yaw, 1e-9), -f_rp / jnp.minimum(f_yaw, -1e-9))
    k_yaw = jnp.clip(jnp.min(jnp.where(jnp.abs(f_yaw) > 1e-9, room, 1.0)), 0.0, 1.0)
    f = f_rp + k_yaw * f_yaw
    # Shift the collective so that the spread fits, then clip.
    shift = jnp.where(f.max() > tmax, tmax - f.max(), 0.0) + jnp.where(f.min() < 0, -f.min(), 0.0)
    return jnp.clip(f + shift, 0.0, tmax)
