"""2-D laser scanner (the paper's laserscan, -135..+135 deg) by ray casting into the MJX world.

Beams lie in the horizontal plane through the drone's centre, at body angles
``a`` (0 = front = body +x, +90 deg = left = body +y), rotated by the yaw only
(a gimballed / levelled scanner); the back ``|a| > 135 deg`` is blind.

Ray casting uses ``mjx.ray`` for every geom type it supports (plane, sphere,
capsule, ellipsoid, box, mesh). ``mjx.ray`` (mujoco-mjx 3.x / 4.0) silently
skips cylinders, so cylinder geoms (poles, movers) are intersected here
analytically in their own frames (``d.geom_xpos`` / ``d.geom_xmat``), with the
same ``bodyexclude`` and visibility rules. ``d`` must have current kinematics
(any ``mjx.step`` / ``mjx.kinematics`` output).

Readings: the true range plus Gaussian noise, clamped to
``[min_range_m, max_range_m]``; a beam with no hit within ``max_range_m`` or a
dropout reads ``max_range_m``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from uavjax.core import geometry
from uavjax.core.config import ConfigError, param

_CYLINDER = int(mjx.GeomType.CYLINDER)


@struct.dataclass
class LidarConfig:
    """Scanner geometry (static) and range model (per world)."""

    fov_min_deg: float = param(-135.0, lo=-180.0, hi=180.0, static=True, doc="first beam angle, deg (body)")
    fov_max_deg: float = param(135.0, lo=-180.0, hi=180.0, static=True, doc="last beam angle, deg (body)")
    resolution_deg: float = param(1.0, lo=0.0, lo_open=True, hi=90.0, static=True, doc="beam spacing, deg")
    rate_hz: float = param(10.0, lo=0.0, lo_open=True, static=True, doc="scan rate, Hz")
    min_range_m: float = param(0.05, lo=0.0, doc="shortest reported range (closer returns clamp to it), m")
    max_range_m: float = param(20.0, lo=0.0, lo_open=True, doc="longest range; no hit reads this, m")
    range_sigma_m: float = param(0.01, lo=0.0, doc="range noise sigma per beam, m")
    dropout_prob: float = param(0.0, lo=0.0, hi=1.0, doc="probability a beam returns nothing (reads max), -")

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        if not self.fov_min_deg < self.fov_max_deg:
            raise ConfigError(f"{p}fov_max_deg: must exceed fov_min_deg, got {self.fov_min_deg}..{self.fov_max_deg}")
        if self.fov_max_deg - self.fov_min_deg > 360.0:
            raise ConfigError(f"{p}fov_max_deg: field of view over 360 deg")
        span = (self.fov_max_deg - self.fov_min_deg) / self.resolution_deg
        if abs(span - round(span)) > 1e-6:
            raise ConfigError(f"{p}resolution_deg: must divide the field of view, got {self.resolution_deg}")
        lo, hi = self.min_range_m, self.max_range_m
        if np.any(np.asarray(lo) >= np.asarray(hi)):
            raise ConfigError(f"{p}max_range_m: must exceed min_range_m, got {lo}..{hi}")

    @property
    def n_beams(self) -> int:
        """Static beam count ``B`` (both end angles included)."""
        return int(round((self.fov_max_deg - self.fov_min_deg) / self.resolution_deg)) + 1


def beam_angles(cfg: LidarConfig) -> jax.Array:
    """Body-frame beam angles ``(B,)`` rad, from ``fov_min_deg`` to ``fov_max_deg``."""
    a = np.linspace(cfg.fov_min_deg, cfg.fov_max_deg, cfg.n_beams)
    return jnp.asarray(np.deg2rad(a), jnp.float32)


def beam_dirs_w(angles_rad: jax.Array, yaw_rad: jax.Array) -> jax.Array:
    """Unit world-frame beam directions ``(B, 3)`` (horizontal) for body yaw ``yaw_rad``."""
    th = angles_rad + yaw_rad
    return jnp.stack([jnp.cos(th), jnp.sin(th), jnp.zeros_like(th)], axis=-1)


def ticks_per_scan(cfg: LidarConfig, ctrl_hz: float) -> int:
    """Control ticks between scans; raises if ``ctrl_hz`` is not a multiple of ``rate_hz``."""
    n = ctrl_hz / cfg.rate_hz
    if n < 1.0 - 1e-9 or abs(n - round(n)) > 1e-6:
        raise ConfigError(f"lidar.rate_hz: ctrl_hz / rate_hz must be a positive integer, got {n:g}")
    return int(round(n))


def _visible(mx: mjx.Model, ids: np.ndarray) -> jax.Array:
    """``mjx.ray``'s rule: a geom is hit unless it (or its material) is fully transparent."""
    matid = mx.geom_matid[ids]
    rgba_a = mx.geom_rgba[ids, 3]
    ok = (matid != -1) | (rgba_a != 0)
    if mx.mat_rgba.shape[0]:
        mat_a = mx.mat_rgba[jnp.clip(matid, 0, mx.mat_rgba.shape[0] - 1), 3]
        ok = ok & ((matid == -1) | (mat_a != 0))
    return ok


def _ray_cylinders(mx: mjx.Model, d: mjx.Data, pnt, vec, body_exclude: int):
    """Nearest cylinder hit of one ray: ``(dist () inf if none, geom id () -1 if none)``."""
    sel = (np.asarray(mx.geom_type) == _CYLINDER) & (np.asarray(mx.geom_bodyid) != body_exclude)
    (ids,) = np.nonzero(sel)
    if ids.size == 0:
        return jnp.array(jnp.inf), jnp.array(-1, jnp.int32)
    xmat, xpos = d.geom_xmat[ids], d.geom_xpos[ids]
    p_loc = jnp.einsum("gji,gj->gi", xmat, pnt - xpos)
    v_loc = jnp.einsum("gji,j->gi", xmat, vec)
    size = mx.geom_size[ids]
    dist = jax.vmap(geometry.ray_capped_cylinder_m)(size[:, 0], size[:, 1], p_loc, v_loc)
    dist = jnp.where(_visible(mx, ids), dist, jnp.inf)
    k = jnp.argmin(dist)
    return dist[k], jnp.where(jnp.isinf(dist[k]), -1, jnp.asarray(ids, jnp.int32)[k])


def cast_rays(mx: mjx.Model, d: mjx.Data, pnt_w: jax.Array, dirs_w: jax.Array, body_exclude: int):
    """Cast rays from one point against every geom except those of body ``body_exclude``.

    Args:
      mx: (single-world) MJX model; d: its data with current kinematics.
      pnt_w: (3,) m ray origin; dirs_w: (B, 3) unit directions.
      body_exclude: Python int body id whose geoms are ignored (the drone's own).

    Returns:
      dist_m (B,) (``inf`` where nothing is hit), geom (B,) int32 (-1 where nothing is hit).
    """
    if not isinstance(body_exclude, (int, np.integer)) or isinstance(body_exclude, bool):
        raise ConfigError(f"body_exclude: must be a Python int (mjx.ray needs it static), got {body_exclude!r}")
    body_exclude = int(body_exclude)

    def one(vec):
        dm, gm = mjx.ray(mx, d, pnt_w, vec, bodyexclude=body_exclude)
        dm = jnp.where(gm < 0, jnp.inf, dm)
        dc, gc = _ray_cylinders(mx, d, pnt_w, vec, body_exclude)
        cyl = dc < dm
        return jnp.where(cyl, dc, dm), jnp.where(cyl, gc, gm).astype(jnp.int32)

    return jax.vmap(one)(dirs_w)


def true_ranges(cfg: LidarConfig, mx: mjx.Model, d: mjx.Data, pos_w, yaw_rad, body_exclude: int, extra_dist_m=None):
    """Noise-free scan: ``(ranges_m (B,), geom (B,))``; ranges beyond ``max_range_m`` read ``max_range_m``.

    ``extra_dist_m`` (B,) optional: hit distances of things outside the model (e.g. analytic
    movers, ``inf`` = none); where nearer they win and their geom reads ``-2``.
    """
    dirs = beam_dirs_w(beam_angles(cfg), yaw_rad)
    dist, geom = cast_rays(mx, d, pos_w, dirs, body_exclude)
    if extra_dist_m is not None:
        nearer = extra_dist_m < dist
        dist = jnp.where(nearer, extra_dist_m, dist)
        geom = jnp.where(nearer, -2, geom)
    hit = dist <= cfg.max_range_m
    return jnp.where(hit, dist, cfg.max_range_m), jnp.where(hit, geom, -1)


def scan(
    cfg: LidarConfig, mx: mjx.Model, d: mjx.Data, pos_w, yaw_rad, key, body_exclude: int, extra_dist_m=None
) -> jax.Array:
    """One noisy scan from ``pos_w`` (3,) at heading ``yaw_rad`` (); ``ranges_m (B,)``.

    A hit reads ``clip(true + N(0, range_sigma_m^2), min_range_m, max_range_m)``; no hit
    within range, or a dropout (probability ``dropout_prob``), reads ``max_range_m``.
    ``extra_dist_m``: see :func:`true_ranges`.
    """
    clean, geom = true_ranges(cfg, mx, d, pos_w, yaw_rad, body_exclude, extra_dist_m)
    k_n, k_d = jax.random.split(key)
    b = clean.shape[0]
    noisy = clean + cfg.range_sigma_m * jax.random.normal(k_n, (b,))
    noisy = jnp.clip(noisy, cfg.min_range_m, cfg.max_range_m)
    drop = jax.random.uniform(k_d, (b,)) < cfg.dropout_prob
    return jnp.where((geom == -1) | drop, cfg.max_range_m, noisy)
