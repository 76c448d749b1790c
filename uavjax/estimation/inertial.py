"""Inertial navigation Kalman filter (position, velocity, biases) and its aiding updates.

Pure single-world JAX functions (``vmap`` over worlds; a sweep over filter settings or sensor
suites is a ``vmap`` over a batched :class:`EstimationConfig`). They follow the dtype of their
state: float32 in the simulation, float64 in tests.

Kalman filter state ``x (10,)`` (see ``IDX_*``):
``[pos_w (3) m, vel_w (3) m/s, accel_bias_b (3) m/s^2, baro_bias_m (1) m]``;
``accel_bias_b`` is the bias of the fused accelerometer (:func:`uavjax.sensing.sensors.fuse_imus`)
in the body frame. The attitude is not a Kalman state: the prediction rotates the specific force
by the complementary filter's quaternion. Aiding: barometer, downward laser range, GPS (variance
growing near the building), landing-pad marker, and laser-scan matching to the known building, each
NIS-gated.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core import geometry
from uavjax.core.config import ConfigError, param
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.core.rotation import (
    quat_to_rotmat,
)
from uavjax.estimation.complementary import CFConfig
from uavjax.estimation.kalman import _update, kf_predict
from uavjax.sensing.sensors import (
    BuildingGeom,
    Readings,
    SensorsConfig,
    beam_dir_w,
    beam_range,
    building_distance,
    fused_imu_noise,
    scan_dirs,
)

N_STATES = 10
IDX_POS = slice(0, 3)
IDX_VEL = slice(3, 6)
IDX_ACCEL_BIAS = slice(6, 9)
IDX_BARO_BIAS = 9

AIDING_SENSORS = ("baro", "range", "gps", "pad", "scan")
SUITES: dict[str, tuple[str, ...]] = {
    "imu_only": (),
    "baro": ("baro",),
    "range": ("range",),
    "gps": ("gps",),
    "baro_range": ("baro", "range"),
    "all": ("baro", "range", "gps"),
}
"""Named aiding-sensor suites; ``imu_only`` (dead reckoning, the paper's setting) is the baseline."""


@struct.dataclass
class EstimationConfig:
    """Kalman filter noise model, aiding switches and complementary filter gains (per world)."""

    use_baro: float = param(0.0, lo=0.0, hi=1.0, doc="1: fuse barometric altitude, 0: ignore")
    use_range: float = param(0.0, lo=0.0, hi=1.0, doc="1: fuse laser range to the known building, 0: ignore")
    use_gps: float = param(0.0, lo=0.0, hi=1.0, doc="1: fuse GPS fixes, 0: ignore")
    use_pad: float = param(0.0, lo=0.0, hi=1.0, doc="1: fuse the landing-pad marker (camera at home), 0: ignore")
    use_scan: float = param(0.0, lo=0.0, hi=1.0, doc="1: match the laser scan to the known walls, 0: ignore")
    q_accel_mps2_rthz: float = param(
        0.004 / math.sqrt(2), lo=0.0, doc="specific-force noise density of the fused IMU, m/s^2/sqrt(Hz)"
    )
    q_bias_mps3_rthz: float = param(
        1e-4 / math.sqrt(2), lo=0.0, doc="accelerometer bias random walk density, m/s^3/sqrt(Hz)"
    )
    q_baro_bias_m_rthz: float = param(0.005, lo=0.0, doc="barometer bias random walk density, m/sqrt(Hz)")
    att_sigma_rad: float = param(
        0.005, lo=0.0, doc="tilt error of the attitude estimate, rad (horizontal acceleration noise, see ins_model)"
    )
    r_baro_m: float = param(0.1, lo=0.0, lo_open=True, doc="barometer noise sigma, m")
    r_range_m: float = param(0.02, lo=0.0, lo_open=True, doc="laser range noise sigma, m")
    r_pad_m: float = param(0.01, lo=0.0, lo_open=True, doc="pad-marker noise sigma per axis at zero range, m")
    r_pad_per_m: float = param(0.01, lo=0.0, doc="pad-marker noise sigma per metre of range, m/m")
    r_scan_m: float = param(0.02, lo=0.0, lo_open=True, doc="scan return noise sigma, m")
    scan_assoc_m: tuple = param(
        (3.0, 3.0, 2.0, 1.0, 0.75),
        static=True,
        doc="scan matching: association radius of each of the 5 iterations (nearest wall within it), m",
    )
    scan_min_points: float = param(4.0, lo=1.0, doc="scan matching: fewest associated returns for an update")
    # Off by default: 0.5 stopped two estimate run-aways near corners in 64 test worlds but let a
    # third world's estimate jump 16 m at take-off (more scans dropped); RMSE median 0.79 -> 0.89 m.
    scan_inlier_frac: float = param(
        0.0,
        lo=0.0,
        hi=1.0,
        doc="scan matching: fewest of the scan's returns that must associate at the end (a match that explains "
        "fewer is taken for a wrong association, e.g. with the estimate metres off near a corner, and dropped)",
    )
    range_pointing_sigma_rad: float = param(
        0.03,
        lo=0.0,
        doc="beam pointing error of the attitude estimate, rad: adds (sigma * range * tan(incidence))^2 to the"
        " range variance (0 when the filter is fed the true attitude)",
    )
    gps_cov_m2: tuple = param(
        (1.0, 0.0, 0.0, 1.0, 0.0, 4.0), doc="GPS covariance, upper triangle xx, xy, xz, yy, yz, zz, m^2"
    )
    gps_multipath_m: float = param(
        5.0, lo=0.0, doc="extra GPS sigma per axis at the wall (multipath bias and noise), m; 0: open sky only"
    )
    gps_multipath_scale_m: float = param(5.0, lo=0.0, lo_open=True, doc="e-folding distance of gps_multipath_m, m")
    p0_pos_m: float = param(0.1, lo=0.0, doc="initial position sigma per axis, m")
    p0_vel_mps: float = param(0.1, lo=0.0, doc="initial velocity sigma per axis, m/s")
    p0_accel_bias_mps2: float = param(0.02 / math.sqrt(2), lo=0.0, doc="initial accelerometer bias sigma, m/s^2")
    p0_baro_bias_m: float = param(1.0, lo=0.0, doc="initial barometer bias sigma, m")
    gate_nis: float = param(
        25.0, lo=0.0, lo_open=True, doc="reject an aiding update whose NIS (chi-square) exceeds this"
    )
    gps_reset_after: float = param(
        10.0, lo=0.0, doc="reset position to the GPS fix after this many consecutive gated-out fixes (0: never)"
    )
    reset_vel_sigma_mps: float = param(
        2.0, lo=0.0, doc="velocity sigma after a GPS reset (cross-covariances cleared), m/s"
    )
    baro_reset_after: float = param(
        20.0,
        lo=0.0,
        doc="reset the altitude to the barometer after this many consecutive gated-out samples (0: never)",
    )
    align_s: float = param(
        2.0,
        lo=0.0,
        static=True,
        doc="pre-flight alignment at rest on the ground: attitude from the mean accel/mag and gyro bias from the"
        " mean gyro over this time, s (0: one sample, no gyro bias)",
    )
    cf: CFConfig = param(CFConfig())

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        for f in self.__dataclass_fields__.values():
            v = getattr(self, f.name)
            if f.name.startswith(("q_", "r_", "p0_")) and isinstance(v, (int, float)) and not v >= 0:
                raise ConfigError(f"{p}{f.name}: must be >= 0 (a standard deviation), got {v!r}")
        radii = tuple(self.scan_assoc_m)
        if not radii or not all(isinstance(r, (int, float)) and r > 0 for r in radii):
            raise ConfigError(f"{p}scan_assoc_m: a non-empty list of radii > 0 (m), got {list(radii)!r}")
        upper = np.asarray(self.gps_cov_m2, dtype=np.float64)  # (6,) or (6, W) per-world
        xx, xy, xz, yy, yz, zz = upper
        cov = np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)
        check_covariance(f"{p}gps_cov_m2", cov)


def check_covariance(name: str, cov) -> None:
    """Raise :class:`ConfigError` naming ``name`` unless ``cov (..., n, n)`` is finite, symmetric and PSD.

    Host-side check at load (a batch of per-world matrices is checked matrix by matrix).
    """
    m = np.asarray(cov, dtype=np.float64)
    if m.ndim < 2 or m.shape[-1] != m.shape[-2]:
        raise ConfigError(f"{name}: expected a square matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ConfigError(f"{name}: must be finite")
    scale = max(1.0, float(np.abs(m).max()))
    if not np.allclose(m, np.swapaxes(m, -1, -2), atol=1e-12 * scale):
        raise ConfigError(f"{name}: not symmetric")
    eig = np.linalg.eigvalsh(m)
    if eig.min() < -1e-9 * max(1.0, float(eig.max())):
        raise ConfigError(f"{name}: not positive semi-definite (smallest eigenvalue {eig.min():.3g})")


def gps_cov_matrix(upper) -> jax.Array:
    """``(3, 3)`` GPS covariance from its 6 upper-triangle entries (xx, xy, xz, yy, yz, zz)."""
    if len(upper) != 6:
        raise ConfigError(f"gps_cov_m2: expected 6 numbers (xx, xy, xz, yy, yz, zz), got {len(upper)}")
    xx, xy, xz, yy, yz, zz = (jnp.asarray(v) for v in upper)
    return jnp.stack([jnp.stack([xx, xy, xz]), jnp.stack([xy, yy, yz]), jnp.stack([xz, yz, zz])])


def suite_flags(name: str) -> dict[str, float]:
    """``{'use_<sensor>'}`` 0/1 floats (every AIDING_SENSORS entry) of a named suite in :data:`SUITES`."""
    if name not in SUITES:
        raise ConfigError(f"estimation.suite: unknown suite {name!r} (known: {', '.join(SUITES)})")
    return sensor_flags(SUITES[name])


def sensor_flags(sensors) -> dict[str, float]:
    """0/1 switches turning on exactly the aiding sensors named in ``sensors``."""
    for s in sensors:
        if s not in AIDING_SENSORS:
            raise ConfigError(f"estimation.sensors: unknown aiding sensor {s!r} (known: {', '.join(AIDING_SENSORS)})")
    return {f"use_{s}": float(s in sensors) for s in AIDING_SENSORS}


def with_suite(cfg: EstimationConfig, name: str) -> EstimationConfig:
    """``cfg`` with the aiding switches of suite ``name``."""
    return cfg.replace(**suite_flags(name))


def matched_estimation_config(sens: SensorsConfig, base: EstimationConfig | None = None) -> EstimationConfig:
    """``base`` with process/measurement noise and initial bias sigmas matched to ``sens``.

    GPS covariance: the open-sky sigmas, plus the multipath bias and noise at the
    wall as one extra sigma (``gps_multipath_m``, same e-folding distance; the
    bias, constant per world, is treated as noise). Position/velocity initial
    sigmas and CF gains are kept from ``base``.
    """
    base = EstimationConfig() if base is None else base
    fz = fused_imu_noise(sens)
    sh2, sv2 = sens.gps.noise_h_m**2, sens.gps.noise_v_m**2
    return base.replace(
        q_accel_mps2_rthz=fz["accel_noise_mps2_rthz"],
        q_bias_mps3_rthz=fz["accel_bias_rw_mps3_rthz"],
        q_baro_bias_m_rthz=sens.baro.bias_rw_m_rthz,
        r_baro_m=sens.baro.noise_m,
        r_range_m=sens.range.noise_m,
        r_scan_m=sens.scan.noise_m,
        r_pad_m=sens.pad.noise_m,
        r_pad_per_m=sens.pad.noise_per_m,
        gps_cov_m2=(sh2, 0.0 * sh2, 0.0 * sh2, sh2, 0.0 * sh2, sv2),
        gps_multipath_m=(sens.gps.multipath_bias_m**2 + sens.gps.multipath_noise_m**2) ** 0.5,
        gps_multipath_scale_m=sens.gps.multipath_scale_m,
        p0_accel_bias_mps2=fz["accel_bias_sigma_mps2"],
        p0_baro_bias_m=sens.baro.bias_sigma_m,
    )


# --------------------------------------------------------------------------- INS Kalman filter


@struct.dataclass
class INSState:
    """Kalman filter state (see the module docstring for the layout of ``x``)."""

    x: jax.Array  # (10,) pos_w m, vel_w m/s, accel_bias_b m/s^2, baro_bias m
    P: jax.Array  # (10, 10) covariance
    nis: jax.Array  # (5,) NIS of the last attempted update per AIDING_SENSORS (baro, range, GPS, pad, scan)
    n_accepted: jax.Array  # (5,) int32, updates applied per aiding sensor
    n_rejected: jax.Array  # (5,) int32, updates rejected by the NIS gate
    reject_run: jax.Array  # (5,) int32, consecutive rejections per aiding sensor (0 after an accepted update)
    n_resets: jax.Array  # () int32, resets to a GPS fix or the barometer (EstimationConfig.*_reset_after)

    @property
    def pos_w(self):
        return self.x[..., IDX_POS]

    @property
    def vel_w(self):
        return self.x[..., IDX_VEL]


def ins_init(cfg: EstimationConfig, pos_w, vel_w=None, dtype=None) -> INSState:
    """Filter at a known start: ``x = [pos_w, vel_w, 0, 0]``, ``P = diag(p0_*^2)``."""
    pos_w = jnp.asarray(pos_w, dtype)
    dtype = pos_w.dtype
    vel_w = jnp.zeros(3, dtype) if vel_w is None else jnp.asarray(vel_w, dtype)
    sig = jnp.concatenate(
        [
            jnp.full(3, cfg.p0_pos_m, dtype),
            jnp.full(3, cfg.p0_vel_mps, dtype),
            jnp.full(3, cfg.p0_accel_bias_mps2, dtype),
            jnp.full(1, cfg.p0_baro_bias_m, dtype),
        ]
    )
    return INSState(
        x=jnp.concatenate([pos_w, vel_w, jnp.zeros(4, dtype)]),
        P=jnp.diag(sig**2),
        nis=jnp.zeros(len(AIDING_SENSORS), dtype),
        n_accepted=jnp.zeros(len(AIDING_SENSORS), jnp.int32),
        n_rejected=jnp.zeros(len(AIDING_SENSORS), jnp.int32),
        reject_run=jnp.zeros(len(AIDING_SENSORS), jnp.int32),
        n_resets=jnp.zeros((), jnp.int32),
    )


def ins_model(cfg: EstimationConfig, accel_b, quat_wxyz, dt, dtype=jnp.float32):
    """Discrete INS model over ``dt``: ``(F (10,10), B (10,3), u (3,), Q (10,10))``.

    ``u = R f + g_w`` is the world acceleration from the fused specific force
    ``accel_b``; the bias column of ``F`` removes ``R b``. ``Q`` is the exact
    discretisation of specific-force noise held constant over the step
    (variance ``q^2 / dt``), bias random walks ``q_b^2 dt``.

    The attitude comes from the complementary filter, whose tilt error
    ``att_sigma_rad`` tilts gravity into a horizontal acceleration error of std
    ``g * att_sigma_rad`` correlated over ``cf.tau_tilt_s``; it is added to the
    horizontal specific-force noise as white noise of the same low-frequency
    power, density ``g * att_sigma_rad * sqrt(2 * tau_tilt)``. Set it to 0 when
    the filter is fed the true attitude.
    """
    rot = quat_to_rotmat(quat_wxyz).astype(dtype)
    dt = jnp.asarray(dt, dtype)
    eye = jnp.eye(3, dtype=dtype)
    F = jnp.eye(N_STATES, dtype=dtype)
    F = F.at[IDX_POS, IDX_VEL].set(dt * eye)
    F = F.at[IDX_POS, IDX_ACCEL_BIAS].set(-0.5 * dt**2 * rot)
    F = F.at[IDX_VEL, IDX_ACCEL_BIAS].set(-dt * rot)
    B = jnp.zeros((N_STATES, 3), dtype).at[IDX_POS].set(0.5 * dt**2 * eye).at[IDX_VEL].set(dt * eye)
    u = rot @ jnp.asarray(accel_b, dtype) + jnp.array([0.0, 0.0, -GRAVITY_MPS2], dtype)
    tau = jnp.maximum(jnp.asarray(cfg.cf.tau_tilt_s, dtype), dt)
    q_att = 2.0 * tau * (GRAVITY_MPS2 * jnp.asarray(cfg.att_sigma_rad, dtype)) ** 2
    qa = jnp.asarray(cfg.q_accel_mps2_rthz, dtype) ** 2 + q_att * jnp.array([1.0, 1.0, 0.0], dtype)
    qd = jnp.diag(qa)
    Q = jnp.zeros((N_STATES, N_STATES), dtype)
    Q = Q.at[IDX_POS, IDX_POS].set(0.25 * dt**3 * qd)
    Q = Q.at[IDX_POS, IDX_VEL].set(0.5 * dt**2 * qd)
    Q = Q.at[IDX_VEL, IDX_POS].set(0.5 * dt**2 * qd)
    Q = Q.at[IDX_VEL, IDX_VEL].set(dt * qd)
    Q = Q.at[IDX_ACCEL_BIAS, IDX_ACCEL_BIAS].set(dt * jnp.asarray(cfg.q_bias_mps3_rthz, dtype) ** 2 * eye)
    Q = Q.at[IDX_BARO_BIAS, IDX_BARO_BIAS].set(dt * jnp.asarray(cfg.q_baro_bias_m_rthz, dtype) ** 2)
    return F, B, u, Q


def ins_predict(cfg: EstimationConfig, state: INSState, accel_b, quat_wxyz, dt) -> INSState:
    """Propagate over ``dt`` s with the fused specific force ``accel_b (3,)`` (body, at the CoM)
    sampled at the start of the step and the attitude estimate ``quat_wxyz`` at that time."""
    F, B, u, Q = ins_model(cfg, accel_b, quat_wxyz, dt, state.x.dtype)
    x, P = kf_predict(state.x, state.P, F, B, u, Q)
    return state.replace(x=x, P=P)


def _gated(cfg, state: INSState, i: int, z, H, R, active) -> INSState:
    """Update for aiding sensor ``i`` (index in AIDING_SENSORS: 0 baro, 1 range, 2 GPS, 3 pad, 4 scan), NIS-gated."""
    active = jnp.asarray(active).astype(bool)
    # An inactive sensor's measurement may be inf or NaN (no return, marker out of view); its update is
    # thrown away below, but the derivative of that branch would still be 0 * NaN: feed it a no-op.
    z = jnp.where(active, z, 0.0)
    H = jnp.where(active, H, 0.0)
    R = jnp.where(active, R, jnp.eye(R.shape[0], dtype=R.dtype))
    x_new, P_new, value = _update(state.x, state.P, z, H, R, True)
    ok = active & (value <= cfg.gate_nis)
    x = jnp.where(ok, x_new, state.x)
    P = jnp.where(ok, P_new, state.P)
    return state.replace(
        x=x,
        P=P,
        nis=state.nis.at[i].set(jnp.where(active, value, state.nis[i])),
        n_accepted=state.n_accepted.at[i].add(ok.astype(jnp.int32)),
        n_rejected=state.n_rejected.at[i].add((active & ~ok).astype(jnp.int32)),
        reject_run=state.reject_run.at[i].set(jnp.where(ok, 0, state.reject_run[i] + (active & ~ok))),
    )


def _pos_rows(dtype) -> jax.Array:
    """Measurement matrix ``(3, N_STATES)`` of a direct position fix."""
    return jnp.zeros((3, N_STATES), dtype).at[:, IDX_POS].set(jnp.eye(3, dtype=dtype))


def _on(flag) -> jax.Array:
    return jnp.asarray(flag) > 0.5


def ins_update_baro(cfg: EstimationConfig, state: INSState, alt_m, active=True) -> INSState:
    """Barometric altitude update ``z = pos_z + baro_bias`` (where ``active`` and ``use_baro``)."""
    dtype = state.x.dtype
    H = jnp.zeros((1, N_STATES), dtype).at[0, 2].set(1.0).at[0, IDX_BARO_BIAS].set(1.0)
    R = jnp.reshape(jnp.asarray(cfg.r_baro_m, dtype) ** 2, (1, 1))
    z = jnp.reshape(jnp.asarray(alt_m, dtype), (1,))
    on = jnp.asarray(active).astype(bool) & _on(cfg.use_baro)
    state = _gated(cfg, state, 0, z, H, R, on)
    reset = on & (cfg.baro_reset_after > 0) & (state.reject_run[0] >= cfg.baro_reset_after)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(reset, a, b), _baro_reset(state, z[0], R[0, 0]), state)


def _baro_reset(state: INSState, alt_m, r_m2) -> INSState:
    """Altitude reset to the barometer, ``z := alt_m - baro_bias`` (the filter lost the altitude).

    Variance ``r_m2 + P_bb``, covariance ``-P_bb`` with the bias; the altitude's other
    cross-covariances and the vertical velocity's are cleared (its variance kept).
    """
    P, b = state.P, IDX_BARO_BIAS
    pbb = P[b, b]
    keep = jnp.ones(N_STATES, bool).at[2].set(False).at[5].set(False)
    P = jnp.where(keep[:, None] & keep[None, :], P, 0.0)
    P = P.at[2, 2].set(r_m2 + pbb).at[2, b].set(-pbb).at[b, 2].set(-pbb).at[5, 5].set(state.P[5, 5])
    return state.replace(
        x=state.x.at[2].set(alt_m - state.x[b]),
        P=P,
        reject_run=state.reject_run.at[0].set(0),
        n_resets=state.n_resets + 1,
    )


def ins_update_range(
    cfg: EstimationConfig, state: INSState, range_m, hit, quat_wxyz, geom: BuildingGeom, active=True
) -> INSState:
    """Laser range update (EKF) against the known building along body +x of ``quat_wxyz``.

    Linearised at the estimated position: ``H = d range / d pos``; variance
    ``r_range_m^2`` plus the attitude's pointing error ``range_pointing_sigma_rad``
    seen at the beam's incidence on the surface; applied where
    ``active``, ``use_range``, the sensor reported a hit and the predicted beam
    hits a surface too.
    """
    dtype = state.x.dtype
    pred, grad, hit_pred = beam_range(state.x[IDX_POS], beam_dir_w(quat_wxyz).astype(dtype), geom)
    H = jnp.zeros((1, N_STATES), dtype).at[0, IDX_POS].set(grad)
    # A pointing error d_alpha moves the hit by range * tan(incidence) * d_alpha; |grad| = 1 / cos(incidence).
    tan_inc = geometry.safe_sqrt(jnp.maximum(grad @ grad - 1.0, 0.0))
    point = jnp.asarray(cfg.range_pointing_sigma_rad, dtype) * jnp.where(hit_pred, pred, 0.0) * tan_inc
    R = jnp.reshape(jnp.asarray(cfg.r_range_m, dtype) ** 2 + point**2, (1, 1))
    z = jnp.reshape(jnp.asarray(range_m, dtype) - pred + grad @ state.x[IDX_POS], (1,))
    on = jnp.asarray(active).astype(bool) & _on(cfg.use_range) & jnp.asarray(hit) & hit_pred
    return _gated(cfg, state, 1, z, H, R, on)


def gps_cov_near(cfg: EstimationConfig, dist_m, dtype=jnp.float32) -> jax.Array:
    """GPS covariance ``(3, 3)`` the filter assumes at distance ``dist_m`` from the building:
    ``gps_cov_m2 + (gps_multipath_m * exp(-d / gps_multipath_scale_m))^2 I``."""
    mp = jnp.asarray(cfg.gps_multipath_m, dtype) * jnp.exp(
        -jnp.maximum(jnp.asarray(dist_m, dtype), 0.0) / jnp.asarray(cfg.gps_multipath_scale_m, dtype)
    )
    return gps_cov_matrix(cfg.gps_cov_m2).astype(dtype) + mp**2 * jnp.eye(3, dtype=dtype)


def ins_update_gps(
    cfg: EstimationConfig, state: INSState, pos_w, active=True, geom: BuildingGeom | None = None
) -> INSState:
    """GPS position update ``z = pos_w`` (where ``active`` and ``use_gps``).

    Covariance :func:`gps_cov_near` at the estimated distance to the known building
    ``geom`` (open sky, ``gps_cov_m2`` alone, without ``geom``).
    """
    dtype = state.x.dtype
    H = _pos_rows(dtype)
    dist = jnp.inf if geom is None else building_distance(state.x[IDX_POS], geom)
    R = gps_cov_near(cfg, dist, dtype)
    z = jnp.asarray(pos_w, dtype)
    on = jnp.asarray(active).astype(bool) & _on(cfg.use_gps)
    state = _gated(cfg, state, 2, z, H, R, on)
    reset = on & (cfg.gps_reset_after > 0) & (state.reject_run[2] >= cfg.gps_reset_after)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(reset, a, b), _gps_reset(cfg, state, z, R), state)


def _gps_reset(cfg: EstimationConfig, state: INSState, z, R) -> INSState:
    """Position reset to GPS fix ``z (3,)`` (covariance ``R``): the filter lost the drone.

    After ``gps_reset_after`` consecutive fixes gated out, the innovations say the
    estimate, not the fixes, is wrong: position := fix, position covariance := ``R``,
    velocity covariance := ``reset_vel_sigma_mps^2 I``, their cross-covariances cleared.
    """
    dtype = state.x.dtype
    P = state.P
    keep = jnp.ones(N_STATES, bool).at[IDX_POS].set(False).at[IDX_VEL].set(False)
    P = jnp.where(keep[:, None] & keep[None, :], P, 0.0)
    P = P.at[IDX_POS, IDX_POS].set(R)
    P = P.at[IDX_VEL, IDX_VEL].set(jnp.asarray(cfg.reset_vel_sigma_mps, dtype) ** 2 * jnp.eye(3, dtype=dtype))
    return state.replace(
        x=state.x.at[IDX_POS].set(z),
        P=P,
        reject_run=state.reject_run.at[2].set(0),
        n_resets=state.n_resets + 1,
    )


def ins_update_pad(cfg: EstimationConfig, state: INSState, rel_b, quat_wxyz, pad_w, active=True) -> INSState:
    """Landing-pad marker update: position fix ``z = pad_w - R(quat_wxyz) rel_b`` (3,).

    Per-axis variance ``(r_pad_m + r_pad_per_m * r)^2 + (att_sigma_rad * r)^2`` at marker range
    ``r``: the detector's noise plus the attitude estimate's tilt error rotating the vector.
    """
    dtype = state.x.dtype
    rel_b = jnp.asarray(rel_b, dtype)
    r = jnp.linalg.norm(rel_b)
    var = (cfg.r_pad_m + cfg.r_pad_per_m * r) ** 2 + (cfg.att_sigma_rad * r) ** 2
    H = _pos_rows(dtype)
    R = jnp.asarray(var, dtype) * jnp.eye(3, dtype=dtype)
    z = jnp.asarray(pad_w, dtype) - quat_to_rotmat(quat_wxyz).astype(dtype) @ rel_b
    on = jnp.asarray(active).astype(bool) & _on(cfg.use_pad)
    return _gated(cfg, state, 3, z, H, R, on)


def _associate(pts_w, dirs_w, ok, geom: BuildingGeom, assoc_m):
    """Nearest wall of each scan point ``pts_w (K, 3)`` (beam ``dirs_w (K, 3)``) within ``assoc_m``.

    A wall qualifies when the beam hits its front face at an incidence under 78 deg, the point
    projects onto it (0.3 m margin) and lies between 0.2 m and the roof line. Returns the signed
    distance ``e (K,)`` m (> 0 outside), the wall normal ``n (K, 2)``, the incidence cosine
    ``c (K,)`` and ``ok (K,)``.
    """
    rel = pts_w[:, None, :2] - geom.wall_p0_xy[None]  # (K, V, 2)
    e = jnp.sum(rel * geom.wall_normal_xy[None], -1)
    s = jnp.sum(rel * geom.wall_tangent_xy[None], -1)
    c = -(dirs_w[:, :2] @ geom.wall_normal_xy.T)  # (K, V) > 0: front face
    z = pts_w[:, 2:3]
    cand = geom.wall_mask[None] & (c > 0.2) & (s > -0.3) & (s < geom.wall_len_m[None] + 0.3)
    cand = cand & (z > 0.2) & (z < geom.height_m) & (jnp.abs(e) < assoc_m) & ok[:, None]
    j = jnp.argmin(jnp.where(cand, jnp.abs(e), jnp.inf), axis=1)
    pick = lambda a: jnp.take_along_axis(a, j[:, None], axis=1)[:, 0]  # noqa: E731
    return pick(e), geom.wall_normal_xy[j], pick(c), jnp.any(cand, axis=1)


def _scan_normal_eq(cfg: EstimationConfig, e, n, c, r, ok, dtype):
    """Weighted point-to-wall normal equations ``J (2, 2)``, ``g (2,)`` and the point count."""
    tan_inc = geometry.safe_sqrt(jnp.maximum(1.0 - c**2, 0.0)) / jnp.maximum(c, 1e-3)
    var = jnp.asarray(cfg.r_scan_m, dtype) ** 2 + (jnp.asarray(cfg.range_pointing_sigma_rad, dtype) * r * tan_inc) ** 2
    w = jnp.where(ok, 1.0 / var, 0.0)
    J = jnp.einsum("k,ki,kj->ij", w, n, n)
    g = jnp.einsum("k,ki,k->i", w, n, e)
    return J, g, jnp.sum(ok)


def ins_update_scan(
    cfg: EstimationConfig, state: INSState, scan_m, scan_hit, quat_wxyz, geom: BuildingGeom, active=True
) -> INSState:
    """Scan matching against the known walls: a 2D position fix from the scan's returns.

    The returns are placed in the world at the estimated pose (beams rotated by
    ``quat_wxyz``), associated to the nearest wall front face, and the horizontal
    translation aligning them is found by Gauss-Newton with re-association
    (``scan_assoc_m`` per iteration, shrinking). At the final association the
    point-to-wall information ``J = sum n n^T / var`` becomes a fix along its
    eigenvectors (variance ``1 / eigenvalue``): a straight wall fixes only its
    normal; two walls (corners, courts) fix both axes. Per-return variance:
    ``r_scan_m^2`` plus the pointing error ``range_pointing_sigma_rad`` at the
    incidence. Applied (NIS-gated) where ``active``, ``use_scan``, at least
    ``scan_min_points`` returns associate and they are at least ``scan_inlier_frac``
    of the scan's returns.
    """
    dtype = state.x.dtype
    k = scan_m.shape[0]
    dirs = scan_dirs(quat_wxyz, k).astype(dtype)
    r = jnp.asarray(scan_m, dtype)
    pts = state.x[IDX_POS][None] + r[:, None] * dirs
    ok0 = jnp.asarray(scan_hit)
    delta = jnp.zeros(2, dtype)
    eye = jnp.eye(2, dtype=dtype)
    for assoc in cfg.scan_assoc_m:
        e, n, c, ok = _associate(pts.at[:, :2].add(delta), dirs, ok0, geom, assoc)
        J, g, _ = _scan_normal_eq(cfg, e, n, c, r, ok, dtype)
        delta = delta - jnp.linalg.solve(J + 1e-6 * jnp.trace(J) * eye + 1e-9 * eye, g)
    e, n, c, ok = _associate(pts.at[:, :2].add(delta), dirs, ok0, geom, cfg.scan_assoc_m[-1])
    e = e - n @ delta  # residuals at the estimate itself, with the converged association
    J, g, count = _scan_normal_eq(cfg, e, n, c, r, ok, dtype)
    lam, vec = jnp.linalg.eigh(J)  # (2,), columns
    good = lam > 1.0  # information of at least 1 / m^2 along the axis
    lam_s = jnp.where(good, lam, 1.0)
    H = jnp.zeros((2, N_STATES), dtype).at[:, 0:2].set(vec.T)
    z = vec.T @ state.x[0:2] - (vec.T @ g) / lam_s
    R = jnp.diag(jnp.where(good, 1.0 / lam_s, 1e8))
    inliers = count >= cfg.scan_inlier_frac * jnp.sum(ok0)
    on = jnp.asarray(active).astype(bool) & _on(cfg.use_scan) & (count >= cfg.scan_min_points) & inliers
    on = on & jnp.any(good)
    return _gated(cfg, state, 4, z, H, R, on)


def _when(due, update, state: INSState) -> INSState:
    """``update(state)`` where ``due``, else ``state``: an update with ``active`` false changes nothing, so
    skipping it is exact, and with ``due`` the same in every world (not batched) it is a real branch."""
    return jax.lax.cond(jnp.asarray(due).astype(bool), update, lambda st: st, state)


def ins_update(cfg: EstimationConfig, state: INSState, readings: Readings, quat_wxyz, geom: BuildingGeom) -> INSState:
    """All aiding updates of one tick: baro, range, GPS, pad marker, each where due and switched on."""
    r = readings
    state = _when(r.baro_due, lambda st: ins_update_baro(cfg, st, r.baro_alt_m, True), state)
    state = _when(
        r.range_due, lambda st: ins_update_range(cfg, st, r.range_m, r.range_hit, quat_wxyz, geom, True), state
    )
    state = _when(r.gps_due, lambda st: ins_update_gps(cfg, st, r.gps_pos_w, True, geom), state)
    state = _when(r.scan_due, lambda st: ins_update_scan(cfg, st, r.scan_m, r.scan_hit, quat_wxyz, geom, True), state)
    return _when(r.pad_due, lambda st: ins_update_pad(cfg, st, r.pad_rel_b, quat_wxyz, geom.pad_w, r.pad_seen), state)
