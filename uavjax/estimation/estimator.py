"""The estimator the simulation runs: complementary filter + inertial Kalman filter per tick.

Per tick the simulation calls :func:`estimator_step` with the tick's
:class:`uavjax.sensing.sensors.Readings`; it runs, in this order, the Kalman prediction
from the previous tick (with the previous tick's fused specific force and
attitude), the complementary filter, and the aiding updates switched on by
``use_baro``/``use_range``/``use_gps``/``use_pad``/``use_scan`` (0/1 floats) and due this tick.
Also the error measures (position error, NEES, attitude error) used by the metrics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core import geometry
from uavjax.core.config import ConfigError
from uavjax.core.rotation import (
    quat_conj,
    quat_mul,
)
from uavjax.estimation.complementary import CFState, cf_init, cf_update
from uavjax.estimation.inertial import IDX_POS, IDX_VEL, EstimationConfig, INSState, ins_init, ins_predict, ins_update
from uavjax.estimation.kalman import nees
from uavjax.sensing.sensors import (
    BuildingGeom,
    Readings,
    SensorsConfig,
    SensorState,
    fuse_imus,
    fused_accel_bias_b,
)

# --------------------------------------------------------------------------- full estimator (sim-facing)


@struct.dataclass
class EstimatorState:
    """Complementary filter + Kalman filter of one world."""

    cf: CFState
    ins: INSState
    accel_prev_b: jax.Array  # (3,) m/s^2, fused specific force of the previous tick (next prediction's input)
    quat_prev_wxyz: jax.Array  # (4,) attitude estimate of the previous tick
    dt_scale: jax.Array  # () 0 before the first step (no prediction), then 1

    @property
    def pos_w(self):
        """(3,) m, estimated position, world frame."""
        return self.ins.x[..., IDX_POS]

    @property
    def vel_w(self):
        """(3,) m/s, estimated velocity, world frame."""
        return self.ins.x[..., IDX_VEL]

    @property
    def quat_wxyz(self):
        """(4,) estimated attitude, body-to-world."""
        return self.cf.quat_wxyz

    @property
    def euler_rad(self):
        """(3,) rad, estimated roll, pitch, yaw."""
        return self.cf.euler_rad


def estimator_init(
    sens: SensorsConfig, cfg: EstimationConfig, readings: Readings, pos_w, vel_w=None, dtype=None, gyro_bias_b=None
) -> EstimatorState:
    """Estimator at a known start position (e.g. home) aligned from one tick's readings
    (or their mean over an at-rest alignment, with that mean's fused gyro as ``gyro_bias_b (3,)``)."""
    gyro, accel = fuse_imus(sens, readings.gyro_b, readings.accel_b)
    ins = ins_init(cfg, pos_w, vel_w, dtype)
    dtype = ins.x.dtype
    bias = None if gyro_bias_b is None else jnp.asarray(gyro_bias_b, dtype)
    cf = cf_init(cfg.cf, accel.astype(dtype), readings.mag_b.astype(dtype), gyro.astype(dtype), bias)
    return EstimatorState(
        cf=cf,
        ins=ins,
        accel_prev_b=accel.astype(dtype),
        quat_prev_wxyz=cf.quat_wxyz,
        dt_scale=jnp.zeros((), dtype),
    )


def estimator_step(
    sens: SensorsConfig,
    cfg: EstimationConfig,
    state: EstimatorState,
    readings: Readings,
    geom: BuildingGeom,
    dt,
    angacc_b=None,
) -> EstimatorState:
    """One control tick: predict from the previous tick, CF update, aiding updates.

    The returned estimate refers to the time of ``readings``.

    Args:
      sens: sensor config (lever arms and noise weights for the IMU fusion).
      readings: this tick's :class:`~uavjax.sensors.Readings`.
      geom: known building geometry (range updates).
      dt: tick period, s.
      angacc_b: optional (3,) rad/s^2 angular acceleration estimate for the lever-arm
        compensation (not needed with mounts symmetric about the CoM).
    """
    dtype = state.ins.x.dtype
    gyro, accel = fuse_imus(sens, readings.gyro_b.astype(dtype), readings.accel_b.astype(dtype), angacc_b)
    ins = ins_predict(cfg, state.ins, state.accel_prev_b, state.quat_prev_wxyz, dt * state.dt_scale)
    cf = cf_update(cfg.cf, state.cf, gyro, accel, readings.mag_b.astype(dtype), dt, readings.mag_due)
    ins = ins_update(cfg, ins, readings, cf.quat_wxyz, geom)
    return EstimatorState(cf=cf, ins=ins, accel_prev_b=accel, quat_prev_wxyz=cf.quat_wxyz, dt_scale=jnp.ones((), dtype))


# --------------------------------------------------------------------------- metrics

#: Position NEES (3 dof) of an error on the filter's 3-sigma ellipsoid: the chi-square quantile of the
#: probability a 1-D Gaussian lies within 3 sigma (0.9973), so a consistent filter is inside 99.73 %.
NEES_POS_3SIGMA = 14.1564


def true_ins_vector(sens: SensorsConfig, sstate: SensorState, pos_w, vel_w) -> jax.Array:
    """True value ``(10,)`` of the Kalman state from the truth and the sensor error state."""
    return jnp.concatenate(
        [jnp.asarray(pos_w), jnp.asarray(vel_w), fused_accel_bias_b(sens, sstate), sstate.baro_bias_m[None]]
    )


def position_error_m(est_pos_w, true_pos_w) -> jax.Array:
    """Euclidean position error (m), over the last axis."""
    return geometry.safe_norm(jnp.asarray(est_pos_w) - jnp.asarray(true_pos_w))


def ins_nees(state: INSState, x_true: jax.Array, block: str = "pos") -> jax.Array:
    """NEES of the Kalman filter against the true state vector (:func:`true_ins_vector`).

    ``block='pos'``: position only (chi-square with 3 dof when consistent);
    ``block='full'``: all 10 states (10 dof).
    """
    e = state.x - x_true
    if block == "pos":
        return nees(e[IDX_POS], state.P[IDX_POS, IDX_POS])
    if block == "full":
        return nees(e, state.P)
    raise ConfigError(f"nees.block: unknown block {block!r} (known: pos, full)")


def attitude_error_rad(q_a: jax.Array, q_b: jax.Array) -> jax.Array:
    """Angle (rad, in [0, pi]) of the rotation between two quaternions ``(..., 4)``."""
    q_a = q_a / jnp.linalg.norm(q_a, axis=-1, keepdims=True)
    q_b = q_b / jnp.linalg.norm(q_b, axis=-1, keepdims=True)
    d = quat_mul(quat_conj(q_a), q_b)
    return 2.0 * jnp.arctan2(geometry.safe_norm(d[..., 1:]), jnp.abs(d[..., 0]))
