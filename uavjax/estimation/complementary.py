"""Complementary filter for attitude: gyro integration blended with accelerometer tilt and magnetometer yaw.

Pure single-world JAX functions following the dtype of their state (float32 in the simulation,
float64 in tests).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core.config import param
from uavjax.core.rotation import (
    euler_from_quat,
    quat_from_euler,
    quat_from_rotvec,
    quat_mul,
    quat_normalize,
    wrap_angle,
)

# --------------------------------------------------------------------------- config


@struct.dataclass
class CFConfig:
    """Complementary filter gains as time constants (rate-independent blend constants).

    At a step of ``dt`` the gyro-propagated angle keeps weight
    ``alpha = tau / (tau + dt)`` and the accelerometer (roll, pitch) or
    magnetometer (yaw) angle gets ``1 - alpha``.
    """

    tau_tilt_s: float = param(2.0, lo=0.0, doc="roll/pitch time constant (0: accelerometer only), s")
    tau_yaw_s: float = param(5.0, lo=0.0, doc="yaw time constant (0: magnetometer only), s")
    mag_declination_rad: float = param(
        0.0, lo=-math.pi, hi=math.pi, doc="assumed heading of the horizontal field from world +x, rad"
    )


# --------------------------------------------------------------------------- complementary filter


@struct.dataclass
class CFState:
    """Complementary filter state."""

    euler_rad: jax.Array  # (3,) rad, roll, pitch, yaw (z-y'-x'', body-to-world)
    quat_wxyz: jax.Array  # (4,) unit, body-to-world, same attitude as euler_rad
    gyro_prev_b: jax.Array  # (3,) rad/s, previous gyro sample (trapezoidal integration)
    gyro_bias_b: jax.Array  # (3,) rad/s, gyro bias removed before integration (at-rest alignment)


def tilt_from_accel(accel_b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Roll and pitch (rad) that make specific force ``accel_b (3,)`` point along body +z."""
    roll = jnp.arctan2(accel_b[1], accel_b[2])
    pitch = jnp.arctan2(-accel_b[0], jnp.sqrt(accel_b[1] ** 2 + accel_b[2] ** 2))
    return roll, pitch


def yaw_from_mag(mag_b: jax.Array, roll, pitch, declination_rad) -> jax.Array:
    """Tilt-compensated heading (rad) from a magnetometer sample ``(3,)`` and roll, pitch."""
    cr, sr, cp, sp = jnp.cos(roll), jnp.sin(roll), jnp.cos(pitch), jnp.sin(pitch)
    mx, my, mz = mag_b[0], mag_b[1], mag_b[2]
    lx = cp * mx + sp * (sr * my + cr * mz)
    ly = cr * my - sr * mz
    return wrap_angle(declination_rad - jnp.arctan2(ly, lx))


def _cf_cfg(cfg) -> CFConfig:
    return getattr(cfg, "cf", cfg)  # an EstimationConfig carries its CFConfig as ``cf``


def cf_init(
    cfg, accel_b: jax.Array, mag_b: jax.Array, gyro_b: jax.Array | None = None, gyro_bias_b: jax.Array | None = None
) -> CFState:
    """Attitude from one accelerometer and magnetometer sample (static alignment).

    Args:
      cfg: :class:`CFConfig` (or an :class:`EstimationConfig`, whose ``cf`` is used).
      accel_b (3,) m/s^2, mag_b (3,) uT, gyro_b (3,) rad/s (default zeros): body frame.
      gyro_bias_b (3,) rad/s: gyro bias to remove from every later sample (default zeros),
        e.g. the mean gyro over an at-rest alignment.
    """
    cfg = _cf_cfg(cfg)
    roll, pitch = tilt_from_accel(accel_b)
    yaw = yaw_from_mag(mag_b, roll, pitch, cfg.mag_declination_rad)
    gyro_b = jnp.zeros_like(accel_b) if gyro_b is None else gyro_b
    gyro_bias_b = jnp.zeros_like(accel_b) if gyro_bias_b is None else jnp.asarray(gyro_bias_b, accel_b.dtype)
    return CFState(
        euler_rad=jnp.stack([roll, pitch, yaw]),
        quat_wxyz=quat_normalize(quat_from_euler(roll, pitch, yaw)),
        gyro_prev_b=gyro_b,
        gyro_bias_b=gyro_bias_b,
    )


def cf_update(cfg, state: CFState, gyro_b, accel_b, mag_b, dt, mag_due=True) -> CFState:
    """One complementary filter step.

    The attitude is propagated by the gyro less ``state.gyro_bias_b`` (trapezoidal rate, quaternion
    exponential), then roll/pitch are pulled toward the accelerometer's with
    gain ``dt / (tau_tilt + dt)`` and yaw toward the tilt-compensated
    magnetometer heading with gain ``dt / (tau_yaw + dt)`` (zero where
    ``mag_due`` is false).

    Args:
      cfg: :class:`CFConfig` (or an :class:`EstimationConfig`).
      gyro_b (3,) rad/s, accel_b (3,) m/s^2 specific force, mag_b (3,) uT: body frame.
      dt: s since the previous update.
    """
    cfg = _cf_cfg(cfg)
    w = 0.5 * (state.gyro_prev_b + gyro_b) - state.gyro_bias_b
    q_pred = quat_mul(state.quat_wxyz, quat_from_rotvec(w * dt))
    roll_p, pitch_p, yaw_p = euler_from_quat(q_pred)
    roll_a, pitch_a = tilt_from_accel(accel_b)
    k_tilt = dt / (cfg.tau_tilt_s + dt)
    roll = wrap_angle(roll_p + k_tilt * wrap_angle(roll_a - roll_p))
    pitch = pitch_p + k_tilt * (pitch_a - pitch_p)
    yaw_m = yaw_from_mag(mag_b, roll, pitch, cfg.mag_declination_rad)
    k_yaw = dt / (cfg.tau_yaw_s + dt) * jnp.asarray(mag_due, jnp.result_type(dt, float))
    yaw = wrap_angle(yaw_p + k_yaw * wrap_angle(yaw_m - yaw_p))
    return CFState(
        euler_rad=jnp.stack([roll, pitch, yaw]),
        quat_wxyz=quat_normalize(quat_from_euler(roll, pitch, yaw)),
        gyro_prev_b=gyro_b,
        gyro_bias_b=state.gyro_bias_b,
    )
