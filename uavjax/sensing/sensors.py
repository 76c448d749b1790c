"""Sensor models: two IMUs, magnetometer, barometer, GPS with multipath, laser range.

Every function here is a pure single-world JAX function (``vmap`` over worlds;
a sweep over noise settings is a ``vmap`` over a batched :class:`SensorsConfig`).

Frames and conventions: world ``w`` is z-up (MuJoCo), body ``b`` is x forward,
y left, z up; quaternions as in :mod:`uavjax.core.rotation`. Both IMUs' axes are aligned with the body axes; only
their mount points (lever arms from the centre of mass) differ.

Multi-rate: the simulation calls :func:`sensors_step` once per control tick
(period ``dt``). The IMUs and the magnetometer (when its rate is not lower) are
sampled every call; slower sensors are flagged by ``*_due`` booleans in
:class:`Readings` computed from the tick counter and their static rates. Every
reading is computed every tick (it is cheap, and under ``vmap`` a branch would
cost as much); the consumer (the estimator) uses a reading only where its
``due`` flag is set.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core.config import ConfigError, param
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.core.geometry import wall_frames
from uavjax.core.rotation import quat_to_rotmat
from uavjax.world.scene import Scene


def _vec3(t) -> jax.Array:
    """A 3-tuple config field (floats or per-world scalars) as a ``(3,)`` array."""
    return jnp.stack([jnp.asarray(v) for v in t])


# --------------------------------------------------------------------------- config


def _check_nonneg(path: str, obj, names) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, (int, float)) and not v >= 0:
            raise ConfigError(f"{path}{name}: must be >= 0 (a standard deviation), got {v!r}")


@struct.dataclass
class ImuConfig:
    """One IMU (accelerometer + gyroscope), axes aligned with the body axes."""

    accel_noise_mps2_rthz: float = param(0.004, lo=0.0, doc="accelerometer white noise density, m/s^2/sqrt(Hz)")
    accel_bias_sigma_mps2: float = param(0.02, lo=0.0, doc="sigma of the per-world constant accelerometer bias, m/s^2")
    accel_bias_rw_mps3_rthz: float = param(1e-4, lo=0.0, doc="accelerometer bias random walk density, m/s^3/sqrt(Hz)")
    gyro_noise_rps_rthz: float = param(1e-4, lo=0.0, doc="gyroscope white noise density, rad/s/sqrt(Hz)")
    gyro_bias_sigma_rps: float = param(0.002, lo=0.0, doc="sigma of the per-world constant gyro bias, rad/s")
    gyro_bias_rw_rps2_rthz: float = param(1e-5, lo=0.0, doc="gyro bias random walk density, rad/s^2/sqrt(Hz)")
    lever_arm_b_m: tuple = param((0.06, 0.03, 0.01), doc="mount point relative to the centre of mass, body frame, m")

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        _check_nonneg(p, self, [f.name for f in self.__dataclass_fields__.values() if f.name != "lever_arm_b_m"])


@struct.dataclass
class MagConfig:
    """Three-axis magnetometer in a uniform Earth field."""

    noise_uT: float = param(0.3, lo=0.0, doc="white noise sigma per sample and axis, uT")
    hard_iron_sigma_uT: float = param(
        0.5,
        lo=0.0,
        doc="sigma of the per-world residual hard-iron offset (after calibration), body frame, uT",
    )
    field_uT: float = param(50.0, lo=0.0, lo_open=True, doc="Earth field magnitude, uT")
    inclination_rad: float = param(
        1.047, lo=-math.pi / 2, hi=math.pi / 2, doc="field dip below the horizontal (positive: down), rad"
    )
    declination_rad: float = param(
        0.0,
        lo=-math.pi,
        hi=math.pi,
        doc="heading of the horizontal field, counter-clockwise from world +x, rad",
    )
    rate_hz: float = param(100.0, lo=0.0, lo_open=True, static=True, doc="sample rate, Hz")


@struct.dataclass
class BaroConfig:
    """Barometric altimeter: altitude above the world z = 0 plane."""

    noise_m: float = param(0.1, lo=0.0, doc="white noise sigma per sample, m")
    bias_sigma_m: float = param(1.0, lo=0.0, doc="sigma of the per-world constant altitude bias, m")
    bias_rw_m_rthz: float = param(0.005, lo=0.0, doc="altitude bias random walk density, m/sqrt(Hz)")
    rate_hz: float = param(20.0, lo=0.0, lo_open=True, static=True, doc="sample rate, Hz")


@struct.dataclass
class GpsConfig:
    """GPS position fix with multipath errors growing near the building.

    At distance ``d`` (m) from the building the fix is
    ``pos_w + bias_mp * exp(-d / multipath_scale_m) * dir + noise`` with
    per-axis noise sigma ``sqrt(noise_h_m^2 + (multipath_noise_m * exp(-d / scale))^2)``
    (``noise_v_m`` for z) and ``dir`` a per-world random unit vector.
    The estimator's ``use_gps`` switch (off by default) decides whether it is used.
    """

    noise_h_m: float = param(1.0, lo=0.0, doc="horizontal white noise sigma per sample and axis (open sky), m")
    noise_v_m: float = param(2.0, lo=0.0, doc="vertical white noise sigma per sample (open sky), m")
    multipath_bias_m: float = param(4.0, lo=0.0, doc="multipath bias magnitude at the wall, m")
    multipath_noise_m: float = param(3.0, lo=0.0, doc="extra multipath noise sigma at the wall, m")
    multipath_scale_m: float = param(5.0, lo=0.0, lo_open=True, doc="e-folding distance of the multipath terms, m")
    rate_hz: float = param(5.0, lo=0.0, lo_open=True, static=True, doc="fix rate, Hz")


@struct.dataclass
class RangeConfig:
    """Laser rangefinder along body +x, against the known building (walls, roof) and the ground."""

    noise_m: float = param(0.02, lo=0.0, doc="white noise sigma per sample, m")
    max_range_m: float = param(40.0, lo=0.0, lo_open=True, doc="maximum range; no hit beyond, m")
    rate_hz: float = param(20.0, lo=0.0, lo_open=True, static=True, doc="sample rate, Hz")


@struct.dataclass
class ScanConfig:
    """Horizontal laser scan against the known building (the estimator's scan matching).

    ``n_beams`` beams at body-frame angles ``2 pi k / n_beams`` about body +z, cast from the
    true pose with :func:`beam_range` (walls, roof, ground): the laserscan's returns from the
    building, thinned to what the estimator uses.
    """

    n_beams: int = param(32, lo=0, hi=1024, static=True, doc="beams per scan (0: no scan)")
    noise_m: float = param(0.02, lo=0.0, doc="white noise sigma per return, m")
    max_range_m: float = param(30.0, lo=0.0, lo_open=True, doc="maximum range; no return beyond, m")
    rate_hz: float = param(10.0, lo=0.0, lo_open=True, static=True, doc="scan rate, Hz")


def scan_angles(n_beams: int) -> jax.Array:
    """Body-frame beam angles ``(n_beams,)`` rad of the scan, CCW from body +x."""
    return 2.0 * jnp.pi * jnp.arange(n_beams) / max(n_beams, 1)


def scan_dirs(quat_wxyz: jax.Array, n_beams: int) -> jax.Array:
    """World directions ``(n_beams, 3)`` of the scan's beams at attitude ``quat_wxyz``."""
    a = scan_angles(n_beams)
    b = jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], axis=-1)
    return b @ quat_to_rotmat(quat_wxyz).T


@struct.dataclass
class PadConfig:
    """Landing-pad marker seen by a downward camera (precision landing at home).

    Reports the marker's position relative to the drone in the body frame,
    with per-axis noise ``noise_m + noise_per_m * range``, while the marker is
    inside the camera's cone (``half_fov_rad`` about body -z) and within ``max_range_m``.
    """

    noise_m: float = param(0.01, lo=0.0, doc="white noise sigma per axis at zero range, m")
    noise_per_m: float = param(0.01, lo=0.0, doc="extra noise sigma per metre of range to the marker, m/m")
    half_fov_rad: float = param(0.6, lo=0.0, lo_open=True, hi=1.5, doc="half field of view about body -z, rad")
    max_range_m: float = param(8.0, lo=0.0, lo_open=True, doc="farthest detection, m")
    rate_hz: float = param(10.0, lo=0.0, lo_open=True, static=True, doc="detection rate, Hz")


@struct.dataclass
class SensorsConfig:
    """All sensors of one world (per-world floats; rates static)."""

    imu1: ImuConfig = param(ImuConfig())
    imu2: ImuConfig = param(ImuConfig(lever_arm_b_m=(-0.06, -0.03, -0.01)))
    mag: MagConfig = param(MagConfig())
    baro: BaroConfig = param(BaroConfig())
    gps: GpsConfig = param(GpsConfig())
    range: RangeConfig = param(RangeConfig())
    scan: ScanConfig = param(ScanConfig())
    pad: PadConfig = param(PadConfig())

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        for name in ("imu1", "imu2"):
            getattr(self, name).check(p + name)
        for name in ("mag", "baro", "gps", "range", "scan", "pad"):
            sub = getattr(self, name)
            _check_nonneg(f"{p}{name}.", sub, [n for n in sub.__dataclass_fields__ if n.endswith(("_m", "_uT"))])


# --------------------------------------------------------------------------- true state, geometry


@struct.dataclass
class TrueState:
    """True rigid-body state of one world at a control tick (from MJX)."""

    pos_w: jax.Array  # (3,) m, centre of mass, world frame
    vel_w: jax.Array  # (3,) m/s, world frame
    quat_wxyz: jax.Array  # (4,) body-to-world
    angvel_b: jax.Array  # (3,) rad/s, body frame
    acc_w: jax.Array  # (3,) m/s^2, linear acceleration of the CoM, world frame (from qacc)
    angacc_b: jax.Array  # (3,) rad/s^2, angular acceleration, body frame


@struct.dataclass
class BuildingGeom:
    """Known building geometry used by the range and GPS models (and the estimator)."""

    wall_p0_xy: jax.Array  # (V, 2) m, first end point of each wall, world frame
    wall_tangent_xy: jax.Array  # (V, 2) unit direction along the wall
    wall_normal_xy: jax.Array  # (V, 2) unit outward normal
    wall_len_m: jax.Array  # (V,) m
    wall_mask: jax.Array  # (V,) bool
    height_m: jax.Array  # () m, roof height
    box_center_w: jax.Array  # (K, 3) m, footprint boxes (span z in [0, height])
    box_half_m: jax.Array  # (K, 3) m
    box_mask: jax.Array  # (K,) bool
    pad_w: jax.Array  # (3,) m, landing-pad marker at home, world frame


def building_geom(scene: Scene) -> BuildingGeom:
    """Known geometry of one world's building from its :class:`~uavjax.scene.Scene` (vmap-able)."""
    p0, _, length, tangent, normal, mask = wall_frames(scene.fp_xy_w, scene.fp_mask)
    return BuildingGeom(
        wall_p0_xy=p0,
        wall_tangent_xy=tangent,
        wall_normal_xy=normal,
        wall_len_m=length,
        wall_mask=mask,
        height_m=scene.height_m,
        box_center_w=scene.box_center_w,
        box_half_m=scene.box_half_m,
        box_mask=scene.box_mask,
        pad_w=jnp.asarray(scene.home_w),
    )


def building_distance(pos_w: jax.Array, geom: BuildingGeom) -> jax.Array:
    """Signed distance (m) from ``pos_w (3,)`` to the union of the building's boxes.

    Exact outside the building (positive); inside it is the negative distance to
    the nearest face of the box containing the point (a bound of the true value).
    """
    q = jnp.abs(pos_w - geom.box_center_w) - geom.box_half_m  # (K, 3)
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    d = jnp.where(geom.box_mask, outside + inside, jnp.inf)
    return jnp.min(d)


def _inside_footprint(xy: jax.Array, geom: BuildingGeom) -> jax.Array:
    in_box = jnp.all(jnp.abs(xy - geom.box_center_w[:, :2]) <= geom.box_half_m[:, :2], axis=-1)
    return jnp.any(in_box & geom.box_mask)


def beam_range(pos_w: jax.Array, dir_w: jax.Array, geom: BuildingGeom, max_range_m=jnp.inf):
    """Range of a beam from ``pos_w`` along unit ``dir_w`` to the known surfaces.

    Surfaces: the outer walls (front faces only), the roof (top of the
    footprint boxes) and the ground plane z = 0 outside the building.

    Returns:
      range_m (): distance to the first hit (``max_range_m`` where none),
      grad_pos_w (3,): d range / d pos_w at fixed direction (zeros where none),
      hit (): bool, a surface within ``max_range_m``.
    """
    dtype = jnp.result_type(pos_w, dir_w)
    n = geom.wall_normal_xy
    denom = n @ dir_w[:2]  # (V,) cosine between beam and outward normal
    front = denom < -1e-9
    dist_out = jnp.sum((pos_w[:2] - geom.wall_p0_xy) * n, axis=-1)  # > 0 outside the wall's plane
    inv = 1.0 / jnp.where(front, -denom, 1.0)
    t_wall = dist_out * inv
    hit_xy = pos_w[:2] + t_wall[:, None] * dir_w[:2]
    s = jnp.sum((hit_xy - geom.wall_p0_xy) * geom.wall_tangent_xy, axis=-1)
    z = pos_w[2] + t_wall * dir_w[2]
    ok_wall = geom.wall_mask & front & (t_wall > 0) & (s >= 0) & (s <= geom.wall_len_m)
    ok_wall = ok_wall & (z >= 0) & (z <= geom.height_m)
    grad_wall = jnp.concatenate([n * inv[:, None], jnp.zeros_like(inv)[:, None]], axis=-1)

    down = dir_w[2] < -1e-9
    inv_z = 1.0 / jnp.where(down, -dir_w[2], 1.0)
    t_roof = (pos_w[2] - geom.height_m) * inv_z
    ok_roof = down & (t_roof > 0) & _inside_footprint(pos_w[:2] + t_roof * dir_w[:2], geom)
    t_ground = pos_w[2] * inv_z
    ok_ground = down & (t_ground > 0) & ~_inside_footprint(pos_w[:2] + t_ground * dir_w[:2], geom)
    grad_z = jnp.stack([jnp.zeros_like(inv_z), jnp.zeros_like(inv_z), inv_z])

    t_all = jnp.concatenate([t_wall, jnp.stack([t_roof, t_ground])])
    ok_all = jnp.concatenate([ok_wall, jnp.stack([ok_roof, ok_ground])]) & (t_all <= max_range_m)
    grad_all = jnp.concatenate([grad_wall, jnp.stack([grad_z, grad_z])], axis=0)
    t_masked = jnp.where(ok_all, t_all, jnp.inf)
    i = jnp.argmin(t_masked)
    hit = ok_all[i]
    range_m = jnp.where(hit, t_masked[i], jnp.asarray(max_range_m, dtype)).astype(dtype)
    grad = jnp.where(hit, grad_all[i], 0.0).astype(dtype)
    return range_m, grad, hit


def beam_dir_w(quat_wxyz: jax.Array) -> jax.Array:
    """World direction ``(3,)`` of the rangefinder beam (body +x)."""
    return quat_to_rotmat(quat_wxyz)[:, 0]


# --------------------------------------------------------------------------- sensor state


@struct.dataclass
class SensorState:
    """Per-world sensor error state (biases and their random walks)."""

    accel_bias_b: jax.Array  # (2, 3) m/s^2, accelerometer bias of IMU 1 and 2, body frame
    gyro_bias_b: jax.Array  # (2, 3) rad/s, gyro bias of IMU 1 and 2, body frame
    mag_hard_iron_b_uT: jax.Array  # (3,) uT, residual hard-iron offset, body frame
    baro_bias_m: jax.Array  # () m, barometer altitude bias
    gps_mp_dir_w: jax.Array  # (3,) unit direction of the multipath bias, world frame


def _imus(cfg: SensorsConfig) -> tuple[ImuConfig, ImuConfig]:
    return cfg.imu1, cfg.imu2


def init_sensor_state(key: jax.Array, cfg: SensorsConfig) -> SensorState:
    """Draw the per-world constant biases (turn-on bias, hard iron, baro offset, multipath direction)."""
    ks = jax.random.split(key, 6)
    s_acc = jnp.stack([jnp.asarray(c.accel_bias_sigma_mps2) for c in _imus(cfg)])[:, None]
    s_gyr = jnp.stack([jnp.asarray(c.gyro_bias_sigma_rps) for c in _imus(cfg)])[:, None]
    mp = jax.random.normal(ks[4], (3,))
    return SensorState(
        accel_bias_b=s_acc * jax.random.normal(ks[0], (2, 3)),
        gyro_bias_b=s_gyr * jax.random.normal(ks[1], (2, 3)),
        mag_hard_iron_b_uT=cfg.mag.hard_iron_sigma_uT * jax.random.normal(ks[2], (3,)),
        baro_bias_m=cfg.baro.bias_sigma_m * jax.random.normal(ks[3], ()),
        gps_mp_dir_w=mp / jnp.linalg.norm(mp),
    )


def propagate_sensor_state(key: jax.Array, cfg: SensorsConfig, state: SensorState, dt) -> SensorState:
    """Advance the bias random walks by ``dt`` seconds (discrete: ``b += density * sqrt(dt) * N(0, 1)``)."""
    return _propagate(jax.random.normal(key, (13,)), cfg, state, dt)


def _propagate(n: jax.Array, cfg: SensorsConfig, state: SensorState, dt) -> SensorState:
    sq = jnp.sqrt(dt)
    rw_acc = jnp.stack([jnp.asarray(c.accel_bias_rw_mps3_rthz) for c in _imus(cfg)])[:, None]
    rw_gyr = jnp.stack([jnp.asarray(c.gyro_bias_rw_rps2_rthz) for c in _imus(cfg)])[:, None]
    return state.replace(
        accel_bias_b=state.accel_bias_b + rw_acc * sq * n[0:6].reshape(2, 3),
        gyro_bias_b=state.gyro_bias_b + rw_gyr * sq * n[6:12].reshape(2, 3),
        baro_bias_m=state.baro_bias_m + cfg.baro.bias_rw_m_rthz * sq * n[12],
    )


# --------------------------------------------------------------------------- measurement models


def specific_force_b(truth: TrueState, lever_arm_b_m: jax.Array) -> jax.Array:
    """Noise-free specific force ``(3,)`` m/s^2 at a body-fixed point, body frame.

    ``f = R^T (acc_w - g_w) + angacc_b x r + angvel_b x (angvel_b x r)``: a level
    IMU at rest reads ``(0, 0, +g)``.
    """
    r = jnp.asarray(lever_arm_b_m)
    rot = quat_to_rotmat(truth.quat_wxyz)
    g_w = jnp.array([0.0, 0.0, -GRAVITY_MPS2])
    w, wd = truth.angvel_b, truth.angacc_b
    return rot.T @ (truth.acc_w - g_w) + jnp.cross(wd, r) + jnp.cross(w, jnp.cross(w, r))


def imu_measure(key: jax.Array, cfg: ImuConfig, accel_bias_b, gyro_bias_b, truth: TrueState, dt):
    """One IMU sample.

    Args:
      cfg: this IMU's config; accel_bias_b, gyro_bias_b (3,): its current biases.
      dt: sample period, s (white noise sigma per sample is ``density / sqrt(dt)``).

    Returns:
      accel_b (3,) m/s^2 specific force at the mount point, gyro_b (3,) rad/s; body frame.
    """
    return _imu(jax.random.normal(key, (6,)), cfg, accel_bias_b, gyro_bias_b, truth, dt)


def _imu(n: jax.Array, cfg: ImuConfig, accel_bias_b, gyro_bias_b, truth: TrueState, dt):
    inv_sq = 1.0 / jnp.sqrt(dt)
    f = specific_force_b(truth, _vec3(cfg.lever_arm_b_m))
    accel = f + accel_bias_b + cfg.accel_noise_mps2_rthz * inv_sq * n[:3]
    gyro = truth.angvel_b + gyro_bias_b + cfg.gyro_noise_rps_rthz * inv_sq * n[3:]
    return accel, gyro


def mag_field_w(cfg: MagConfig) -> jax.Array:
    """Earth field ``(3,)`` uT in the world frame (dips down by the inclination)."""
    ci, si = jnp.cos(cfg.inclination_rad), jnp.sin(cfg.inclination_rad)
    cd, sd = jnp.cos(cfg.declination_rad), jnp.sin(cfg.declination_rad)
    return cfg.field_uT * jnp.stack([ci * cd, ci * sd, -si])


def mag_measure(key: jax.Array, cfg: MagConfig, hard_iron_b_uT, quat_wxyz) -> jax.Array:
    """Magnetometer sample ``(3,)`` uT, body frame: ``R^T B_w + hard_iron + noise``."""
    return _mag(jax.random.normal(key, (3,)), cfg, hard_iron_b_uT, quat_wxyz)


def _mag(n: jax.Array, cfg: MagConfig, hard_iron_b_uT, quat_wxyz) -> jax.Array:
    rot = quat_to_rotmat(quat_wxyz)
    return rot.T @ mag_field_w(cfg) + hard_iron_b_uT + cfg.noise_uT * n


def baro_measure(key: jax.Array, cfg: BaroConfig, bias_m, pos_w) -> jax.Array:
    """Barometric altitude ``()`` m: ``z + bias + noise``."""
    return _baro(jax.random.normal(key, ()), cfg, bias_m, pos_w)


def _baro(n: jax.Array, cfg: BaroConfig, bias_m, pos_w) -> jax.Array:
    return pos_w[2] + bias_m + cfg.noise_m * n


def pad_sigma_m(cfg: PadConfig, range_m) -> jax.Array:
    """Per-axis noise sigma ``()`` m of a pad-marker detection at ``range_m``."""
    return cfg.noise_m + cfg.noise_per_m * range_m


def _pad(n: jax.Array, cfg: PadConfig, pad_w, pos_w, quat_wxyz):
    """Marker position relative to the drone ``(3,)`` m, body frame, with noise, and whether it is seen."""
    rel_b = quat_to_rotmat(quat_wxyz).T @ (pad_w - pos_w)
    r = jnp.linalg.norm(rel_b)
    seen = (r < cfg.max_range_m) & (-rel_b[2] > r * jnp.cos(cfg.half_fov_rad))
    return rel_b + pad_sigma_m(cfg, r) * n, seen


def gps_sigma_m(cfg: GpsConfig, dist_m) -> jax.Array:
    """Per-axis GPS noise sigma ``(3,)`` m at distance ``dist_m`` from the building."""
    mp = cfg.multipath_noise_m * jnp.exp(-jnp.maximum(dist_m, 0.0) / cfg.multipath_scale_m)
    sh = jnp.sqrt(cfg.noise_h_m**2 + mp**2)
    sv = jnp.sqrt(cfg.noise_v_m**2 + mp**2)
    return jnp.stack([sh, sh, sv])


def gps_measure(key: jax.Array, cfg: GpsConfig, mp_dir_w, pos_w, dist_m) -> jax.Array:
    """GPS position fix ``(3,)`` m, world frame, at distance ``dist_m`` (m) from the building."""
    return _gps(jax.random.normal(key, (3,)), cfg, mp_dir_w, pos_w, dist_m)


def _gps(n: jax.Array, cfg: GpsConfig, mp_dir_w, pos_w, dist_m) -> jax.Array:
    bias = cfg.multipath_bias_m * jnp.exp(-jnp.maximum(dist_m, 0.0) / cfg.multipath_scale_m) * mp_dir_w
    return pos_w + bias + gps_sigma_m(cfg, dist_m) * n


def range_measure(key: jax.Array, cfg: RangeConfig, pos_w, quat_wxyz, geom: BuildingGeom):
    """Laser range along body +x to the known building / ground.

    Returns:
      range_m (): measured range (``max_range_m`` where nothing is hit), hit (): bool.
    """
    r, _, hit = beam_range(pos_w, beam_dir_w(quat_wxyz), geom, cfg.max_range_m)
    return _range_noise(jax.random.normal(key, ()), cfg, r, hit)


def _range_noise(n: jax.Array, cfg: RangeConfig | ScanConfig, true_range_m, hit):
    """Noisy range(s) and hit flag(s): max range where the beam found nothing within it (any shape)."""
    hit = hit & (true_range_m <= cfg.max_range_m)
    return jnp.where(hit, true_range_m + cfg.noise_m * n, cfg.max_range_m), hit


def scan_measure(n: jax.Array, cfg: ScanConfig, geom: BuildingGeom, pos_w, quat_wxyz):
    """Scan ``(ranges_m (K,), hit (K,))`` from pose ``pos_w, quat_wxyz`` against ``geom``, with
    standard-normal draws ``n (K,)`` scaled by ``cfg.noise_m``."""
    r, _, hit = jax.vmap(lambda d: beam_range(pos_w, d, geom, cfg.max_range_m))(scan_dirs(quat_wxyz, cfg.n_beams))
    return _range_noise(n, cfg, r, hit)


def is_due(step, rate_hz: float, dt) -> jax.Array:
    """Whether a sensor at ``rate_hz`` samples at tick ``step`` of period ``dt``.

    Period in ticks: ``max(round(1 / (rate_hz * dt)), 1)``; tick 0 is due.
    """
    period = jnp.maximum(jnp.round(1.0 / (rate_hz * jnp.asarray(dt))), 1).astype(jnp.int32)
    return (jnp.asarray(step, jnp.int32) % period) == 0


@struct.dataclass
class Readings:
    """Everything the sensors report at one control tick (computed every tick)."""

    accel_b: jax.Array  # (2, 3) m/s^2, specific force of IMU 1 and 2 at their mounts, body frame
    gyro_b: jax.Array  # (2, 3) rad/s, angular rate of IMU 1 and 2, body frame
    mag_b: jax.Array  # (3,) uT, body frame
    baro_alt_m: jax.Array  # () m, altitude above z = 0
    gps_pos_w: jax.Array  # (3,) m, world frame
    range_m: jax.Array  # () m, laser range along body +x
    range_hit: jax.Array  # () bool, the beam hit a surface within max range
    scan_m: jax.Array  # (K,) m, scan ranges at scan_angles (max range where no return)
    scan_hit: jax.Array  # (K,) bool, the beam returned
    pad_rel_b: jax.Array  # (3,) m, landing-pad marker relative to the drone, body frame
    pad_seen: jax.Array  # () bool, the marker is in the downward camera's view
    mag_due: jax.Array  # () bool
    baro_due: jax.Array  # () bool
    gps_due: jax.Array  # () bool
    range_due: jax.Array  # () bool
    scan_due: jax.Array  # () bool
    pad_due: jax.Array  # () bool


def sensors_step(
    key: jax.Array,
    cfg: SensorsConfig,
    state: SensorState,
    truth: TrueState,
    geom: BuildingGeom,
    step,
    dt,
    true_range=None,
    lazy: bool = False,
) -> tuple[SensorState, Readings]:
    """Sample all sensors at control tick ``step`` (period ``dt`` s), then advance the bias walks.

    Args:
      true_range: optional ``(range_m, hit)`` of the beam from another ray caster
        (e.g. ``mjx.ray`` including obstacles); default: :func:`beam_range` on ``geom``.
      lazy: (static) compute the GPS, range, scan and pad readings only where due (zeros
        otherwise, which nothing reads); with ``step`` the same in every world (not batched) the
        skip is a real branch. The noise draws are the same either way.

    Returns:
      the advanced sensor state and the :class:`Readings` (the IMUs every tick,
      slower sensors flagged by their ``*_due``).
    """
    n = jax.random.normal(key, (33,))  # one draw for all sensors (much less code than one per sensor)
    a1, g1 = _imu(n[0:6], cfg.imu1, state.accel_bias_b[0], state.gyro_bias_b[0], truth, dt)
    a2, g2 = _imu(n[6:12], cfg.imu2, state.accel_bias_b[1], state.gyro_bias_b[1], truth, dt)
    mag = _mag(n[12:15], cfg.mag, state.mag_hard_iron_b_uT, truth.quat_wxyz)
    baro = _baro(n[15], cfg.baro, state.baro_bias_m, truth.pos_w)
    due = {name: is_due(step, getattr(cfg, name).rate_hz, dt) for name in ("gps", "range", "scan", "pad")}

    def when(name, fn):
        return (
            jax.lax.cond(due[name], fn, lambda: jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(fn)))
            if lazy
            else fn()
        )

    gps = when(
        "gps", lambda: _gps(n[16:19], cfg.gps, state.gps_mp_dir_w, truth.pos_w, building_distance(truth.pos_w, geom))
    )

    def beam():
        if true_range is None:
            r0, _, hit = beam_range(truth.pos_w, beam_dir_w(truth.quat_wxyz), geom, cfg.range.max_range_m)
        else:
            r0, hit = true_range
        return _range_noise(n[19], cfg.range, r0, hit)

    rng, hit = when("range", beam)
    n_pad = jax.random.normal(jax.random.fold_in(key, 1), (3,))  # own draws: the others' streams are unchanged
    n_scan = jax.random.normal(jax.random.fold_in(key, 2), (cfg.scan.n_beams,))
    r_scan, hit_scan = when("scan", lambda: scan_measure(n_scan, cfg.scan, geom, truth.pos_w, truth.quat_wxyz))
    pad_rel, pad_seen = when("pad", lambda: _pad(n_pad, cfg.pad, geom.pad_w, truth.pos_w, truth.quat_wxyz))
    readings = Readings(
        accel_b=jnp.stack([a1, a2]),
        gyro_b=jnp.stack([g1, g2]),
        mag_b=mag,
        baro_alt_m=baro,
        gps_pos_w=gps,
        range_m=rng,
        range_hit=hit,
        scan_m=r_scan,
        scan_hit=hit_scan,
        pad_rel_b=pad_rel,
        pad_seen=pad_seen,
        mag_due=is_due(step, cfg.mag.rate_hz, dt),
        baro_due=is_due(step, cfg.baro.rate_hz, dt),
        gps_due=due["gps"],
        range_due=due["range"],
        scan_due=due["scan"],
        pad_due=due["pad"],
    )
    return _propagate(n[20:33], cfg, state, dt), readings


# --------------------------------------------------------------------------- IMU fusion


def imu_weights(cfg: SensorsConfig) -> tuple[jax.Array, jax.Array]:
    """Inverse-variance weights ``(2,)`` of the two accelerometers and of the two gyros (sum 1)."""

    def w(v1, v2):
        v1, v2 = jnp.asarray(v1) ** 2, jnp.asarray(v2) ** 2
        tot = v1 + v2
        w1 = jnp.where(tot > 0, v2 / jnp.where(tot > 0, tot, 1.0), 0.5)
        return jnp.stack([w1, 1.0 - w1])

    a = w(cfg.imu1.accel_noise_mps2_rthz, cfg.imu2.accel_noise_mps2_rthz)
    g = w(cfg.imu1.gyro_noise_rps_rthz, cfg.imu2.gyro_noise_rps_rthz)
    return a, g


def fused_imu_noise(cfg: SensorsConfig) -> dict:
    """Noise figures of :func:`fuse_imus`' output (for matching an estimator to the sensors).

    Returns a dict of scalars: ``accel_noise_mps2_rthz``, ``accel_bias_sigma_mps2``,
    ``accel_bias_rw_mps3_rthz``, ``gyro_noise_rps_rthz``, ``gyro_bias_sigma_rps``,
    ``gyro_bias_rw_rps2_rthz`` (weighted sums of independent errors).
    """
    wa, wg = imu_weights(cfg)
    i1, i2 = cfg.imu1, cfg.imu2
    comb = lambda w, a, b: jnp.sqrt((w[0] * a) ** 2 + (w[1] * b) ** 2)
    return dict(
        accel_noise_mps2_rthz=comb(wa, i1.accel_noise_mps2_rthz, i2.accel_noise_mps2_rthz),
        accel_bias_sigma_mps2=comb(wa, i1.accel_bias_sigma_mps2, i2.accel_bias_sigma_mps2),
        accel_bias_rw_mps3_rthz=comb(wa, i1.accel_bias_rw_mps3_rthz, i2.accel_bias_rw_mps3_rthz),
        gyro_noise_rps_rthz=comb(wg, i1.gyro_noise_rps_rthz, i2.gyro_noise_rps_rthz),
        gyro_bias_sigma_rps=comb(wg, i1.gyro_bias_sigma_rps, i2.gyro_bias_sigma_rps),
        gyro_bias_rw_rps2_rthz=comb(wg, i1.gyro_bias_rw_rps2_rthz, i2.gyro_bias_rw_rps2_rthz),
    )


def fused_accel_bias_b(cfg: SensorsConfig, state: SensorState) -> jax.Array:
    """True bias ``(3,)`` m/s^2 of the fused accelerometer (what the Kalman filter estimates)."""
    wa, _ = imu_weights(cfg)
    return wa @ state.accel_bias_b


def fuse_imus(cfg: SensorsConfig, gyro_b: jax.Array, accel_b: jax.Array, angacc_b=None):
    """Fuse the two IMUs into one at the centre of mass.

    Inverse-variance weighted average of the two samples; the weighted mount
    point ``r = w1 r1 + w2 r2`` is then moved to the CoM by subtracting
    ``w x (w x r)`` (with the fused gyro) and ``angacc_b x r`` (when an angular
    acceleration estimate is given). Lever-arm terms are linear in ``r``, so
    with mounts symmetric about the CoM (the default) they cancel exactly.

    Args:
      gyro_b, accel_b: (2, 3) samples of IMU 1 and 2 (:class:`Readings` layout).
      angacc_b: optional (3,) rad/s^2 estimate.

    Returns:
      gyro_b (3,) rad/s and accel_b (3,) m/s^2 specific force at the CoM, body frame.
    """
    wa, wg = imu_weights(cfg)
    r = wa[0] * _vec3(cfg.imu1.lever_arm_b_m) + wa[1] * _vec3(cfg.imu2.lever_arm_b_m)
    gyro = wg @ gyro_b
    accel = wa @ accel_b - jnp.cross(gyro, jnp.cross(gyro, r))
    if angacc_b is not None:
        accel = accel - jnp.cross(angacc_b, r)
    return gyro, accel
