"""Pinhole camera: analytic ray casting of the world's boxes, wall texture, cracks, sensor model.

Conventions: the camera sits at the body origin of the drone's TRUE pose and
looks along body +x pitched down by ``mount_pitch_deg``; image x (columns) runs
to the right (body -y), image y (rows) down. Pixel ``(i, j)`` (column, row) has
its centre at continuous coordinates ``(px, py) = (i + 0.5, j + 0.5)``;
``project`` returns continuous coordinates, so ``floor(px)`` is the column.
Focal length ``fx = fy = (width_px / 2) / tan(hfov / 2)``, principal point at
the image centre.

Defaults: 384 x 288 px, 60 deg horizontal FOV, so ``fx = 332.6 px`` and the
ground sampling distance at a 4 m frontal stand-off is 4 / 332.6 = 12.0 mm/px
(a 32 px tile covers 0.38 m of wall). At 256 x 192 (the CNN's evaluation
camera) the oblique ends of each image were too coarse for the 25 mm/px
coverage threshold (coverage of L/T buildings 0.69-0.82 instead of 0.86-0.92).

``hit_wall`` codes: ``>= 0`` footprint wall index, ``-1`` sky (no hit),
``-2`` ground, ``-3`` roof, ``-4`` obstacle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core import geometry, rotation
from uavjax.core.config import ConfigError, param
from uavjax.core.geometry import wall_frames
from uavjax.world import facade
from uavjax.world.scene import Scene

SKY, GROUND, ROOF, OBSTACLE = -1, -2, -3, -4


@struct.dataclass
class CameraConfig:
    """Camera intrinsics, mount and sensor model."""

    width_px: int = param(384, lo=8, hi=4096, static=True, doc="image width, px")
    height_px: int = param(288, lo=8, hi=4096, static=True, doc="image height, px")
    hfov_deg: float = param(60.0, lo=5.0, hi=150.0, doc="horizontal field of view, deg")
    mount_pitch_deg: float = param(0.0, lo=-90.0, hi=90.0, doc="camera pitch below body +x, deg (positive = down)")
    psf_sigma_px: float = param(0.5, lo=0.0, hi=5.0, doc="optical blur (Gaussian PSF std), px")
    read_noise: float = param(0.008, lo=0.0, hi=0.5, doc="additive sensor noise std, grey levels in [0, 1]")
    shot_noise: float = param(0.012, lo=0.0, hi=0.5, doc="signal-dependent noise std at grey 1 (scales with sqrt)")
    exposure: float = param(1.0, lo=0.0, lo_open=True, doc="gain multiplier on top of auto exposure")
    auto_exposure: bool = param(True, static=True, doc="scale the frame's mean grey to target_grey")
    target_grey: float = param(0.45, lo=0.05, hi=0.95, doc="auto-exposure target mean grey level")
    gamma: float = param(2.2, lo=1.0, hi=3.0, doc="display gamma of the output encoding")
    vignetting: float = param(0.15, lo=0.0, hi=0.9, doc="relative fall-off of brightness at the image corners")
    motion_blur: bool = param(False, static=True, doc="integrate the exposure over the drone's velocity")
    blur_samples: int = param(4, lo=2, hi=32, static=True, doc="sub-frames averaged when motion_blur is on")
    exposure_time_s: float = param(1.0 / 250.0, lo=0.0, hi=1.0, doc="shutter time, s (motion blur length)")
    quantize: bool = param(True, static=True, doc="round the output to 8-bit grey levels")
    max_range_m: float = param(500.0, lo=1.0, lo_open=True, doc="rays beyond this see the sky, m")

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        if not isinstance(self.width_px, int) or self.width_px < 8:
            raise ConfigError(f"{p}width_px: must be an integer >= 8, got {self.width_px!r}")
        if not isinstance(self.height_px, int) or self.height_px < 8:
            raise ConfigError(f"{p}height_px: must be an integer >= 8, got {self.height_px!r}")


@struct.dataclass
class Frame:
    """One rendered window of a frame (``h x w`` pixels)."""

    image: jax.Array  # (h, w) float32 grey in [0, 1]
    crack_mask: jax.Array  # (h, w) float32, crack coverage of each pixel's footprint
    hit_w: jax.Array  # (h, w, 3) m, surface point seen at the pixel centre (ray end at max range for sky)
    hit_wall: jax.Array  # (h, w) int32, wall index or SKY / GROUND / ROOF / OBSTACLE
    gsd_m: jax.Array  # (h, w) m/px, pixel footprint on the surface (geometric mean of its two axes)
    crack_width_m: jax.Array  # (h, w) m, local width of a crack near the pixel (0 where none)


# ----------------------------------------------------------------------------- geometry


def focal_px(cfg: CameraConfig) -> jax.Array:
    """Focal length in pixels (fx = fy)."""
    return 0.5 * cfg.width_px / jnp.tan(0.5 * jnp.deg2rad(jnp.asarray(cfg.hfov_deg, jnp.float32)))


def gsd_m(cfg: CameraConfig, standoff_m) -> jax.Array:
    """Ground sampling distance (m/px) at the image centre for a frontal wall at ``standoff_m``."""
    return standoff_m / focal_px(cfg)


def camera_axes_b(cfg: CameraConfig):
    """Optical axis, image-right and image-down unit vectors in the body frame, each (3,)."""
    p = jnp.deg2rad(jnp.asarray(cfg.mount_pitch_deg, jnp.float32))
    c, s = jnp.cos(p), jnp.sin(p)
    z = jnp.zeros(())
    fwd = jnp.stack([c, z, -s])
    right = jnp.array([0.0, -1.0, 0.0])
    down = jnp.stack([-s, z, -c])
    return fwd, right, down


def _ray_un(cfg, quat_wxyz, px, py):
    """Unnormalised world ray directions (..., 3): optical axis + image-plane offset at unit depth."""
    f = focal_px(cfg)
    fwd, right, down = camera_axes_b(cfg)
    a = (px - 0.5 * cfg.width_px) / f
    b = (py - 0.5 * cfg.height_px) / f
    d_b = fwd + a[..., None] * right + b[..., None] * down
    return d_b @ rotation.quat_to_rotmat(quat_wxyz).T


def pixel_ray(cfg: CameraConfig, pos_w, quat_wxyz, px, py) -> jax.Array:
    """Unit world direction of the ray through continuous pixel coordinates ``(px, py)``, (..., 3).

    ``pos_w`` is accepted for symmetry with :func:`project` (the ray starts there).
    """
    del pos_w
    d = _ray_un(cfg, quat_wxyz, jnp.asarray(px, jnp.float32), jnp.asarray(py, jnp.float32))
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def project(cfg: CameraConfig, pos_w, quat_wxyz, point_w):
    """Project world points ``(..., 3)`` to continuous pixel coordinates.

    Returns:
      px (...), py (...), depth (...) m along the optical axis (negative: behind the camera).
    """
    fwd, right, down = camera_axes_b(cfg)
    p_b = (jnp.asarray(point_w) - pos_w) @ rotation.quat_to_rotmat(quat_wxyz)  # R^T (p - pos)
    z = p_b @ fwd
    f = focal_px(cfg)
    zs = jnp.where(jnp.abs(z) < 1e-9, 1e-9, z)
    px = 0.5 * cfg.width_px + f * (p_b @ right) / zs
    py = 0.5 * cfg.height_px + f * (p_b @ down) / zs
    return px, py, z


def look_at_quat(cfg: CameraConfig, dir_w, roll_rad=0.0) -> jax.Array:
    """Body quaternion (w, x, y, z) whose camera axis points along ``dir_w`` (3,), upright, then rolled."""
    d = dir_w / jnp.linalg.norm(dir_w)
    yaw = jnp.arctan2(d[1], d[0])
    el = jnp.arctan2(d[2], jnp.hypot(d[0], d[1]))
    beta = -el - jnp.deg2rad(jnp.asarray(cfg.mount_pitch_deg, jnp.float32))
    qz = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
    qy = jnp.stack([jnp.cos(beta / 2), 0.0 * beta, jnp.sin(beta / 2), 0.0 * beta])
    r = jnp.asarray(roll_rad, jnp.float32)
    qx = jnp.stack([jnp.cos(r / 2), jnp.sin(r / 2), 0.0 * r, 0.0 * r])
    return rotation.quat_mul(rotation.quat_mul(qz, qy), qx)


def _slab(o, d, center, half):
    """Ray (o (3,), d (N,3)) vs boxes (K,3): entry t (N,K) (inf if missed) and entry axis (N,K)."""
    dd = jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)[:, None, :]  # (N,1,3)
    inv = 1.0 / dd
    t1 = (center - half - o)[None] * inv
    t2 = (center + half - o)[None] * inv
    tlo = jnp.minimum(t1, t2)
    thi = jnp.maximum(t1, t2)
    tin = jnp.max(tlo, axis=-1)
    tout = jnp.min(thi, axis=-1)
    axis = jnp.argmax(tlo, axis=-1)
    hit = (tout >= tin) & (tin > 1e-6)
    return jnp.where(hit, tin, jnp.inf), axis


def _cyl(o, d, center, radius, half_h):
    """Ray vs vertical cylinders (K,): first hit t (N,K) and whether it is on an end cap."""
    hit = lambda v, cc, r, h: geometry.ray_capped_cylinder_m(r, h, o - cc, v, with_cap=True)  # noqa: E731
    per_ray = lambda v: jax.vmap(lambda cc, r, h: hit(v, cc, r, h))(center, radius, half_h)  # noqa: E731
    return jax.vmap(per_ray)(d)


def _any_box_hit(o, d, center, half, mask):
    """Whether rays from points o (N,3) along d (3,) hit any masked box, (N,)."""
    dd = jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)
    inv = 1.0 / dd
    t1 = (center[None] - half[None] - o[:, None]) * inv
    t2 = (center[None] + half[None] - o[:, None]) * inv
    tlo, thi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    # over the 3 axes, written out: XLA:CPU runs a reduce over so few elements slowly (dot_short)
    tin = jnp.maximum(jnp.maximum(tlo[..., 0], tlo[..., 1]), tlo[..., 2])
    tout = jnp.minimum(jnp.minimum(thi[..., 0], thi[..., 1]), thi[..., 2])
    return jnp.any(mask[None] & (tout >= jnp.maximum(tin, 0.0)) & (tout > 1e-4), axis=-1)


@struct.dataclass
class Hit:
    t: jax.Array  # (N,) m along the unit ray
    point_w: jax.Array  # (N, 3)
    normal_w: jax.Array  # (N, 3)
    code: jax.Array  # (N,) int32: wall index or SKY / GROUND / ROOF / OBSTACLE
    u_m: jax.Array  # (N,) wall u (or world x off walls)
    v_m: jax.Array  # (N,) wall v (or world y off walls)
    wall_len_m: jax.Array  # (N,) length of the hit wall (0 off walls)


def raycast(scene: Scene, origin_w, dir_w, max_range_m=500.0) -> Hit:
    """First hit of rays from ``origin_w (3,)`` along unit ``dir_w (N, 3)`` with the world."""
    n = dir_w.shape[0]
    bmask = scene.box_mask
    tb, axb = _slab(origin_w, dir_w, scene.box_center_w, scene.box_half_m)
    tb = jnp.where(bmask[None], tb, jnp.inf)
    kb = jnp.argmin(tb, axis=-1)
    t_bld = jnp.take_along_axis(tb, kb[:, None], -1)[:, 0]
    ax_bld = jnp.take_along_axis(axb, kb[:, None], -1)[:, 0]

    t_obs = jnp.full((n,), jnp.inf)
    n_obs = jnp.zeros((n, 3))
    if scene.obs_box_center_w.shape[0] > 0:
        to, axo = _slab(origin_w, dir_w, scene.obs_box_center_w, scene.obs_box_half_m)
        to = jnp.where(scene.obs_box_mask[None], to, jnp.inf)
        ko = jnp.argmin(to, axis=-1)
        t_obs = jnp.take_along_axis(to, ko[:, None], -1)[:, 0]
        axo1 = jnp.take_along_axis(axo, ko[:, None], -1)[:, 0]
        n_obs = -jax.nn.one_hot(axo1, 3) * jnp.sign(dir_w)
    if scene.obs_cyl_center_w.shape[0] > 0:
        tcy, capc = _cyl(origin_w, dir_w, scene.obs_cyl_center_w, scene.obs_cyl_radius_m, scene.obs_cyl_half_h_m)
        tcy = jnp.where(scene.obs_cyl_mask[None], tcy, jnp.inf)
        kc = jnp.argmin(tcy, axis=-1)
        t_c = jnp.take_along_axis(tcy, kc[:, None], -1)[:, 0]
        cap1 = jnp.take_along_axis(capc, kc[:, None], -1)[:, 0]
        pc = origin_w + t_c[:, None] * dir_w - scene.obs_cyl_center_w[kc]
        n_side = jnp.concatenate([pc[:, :2], jnp.zeros((n, 1))], -1)
        n_side = n_side / jnp.maximum(jnp.linalg.norm(n_side, axis=-1, keepdims=True), 1e-9)
        n_cap = jnp.stack([jnp.zeros(n), jnp.zeros(n), jnp.sign(pc[:, 2])], -1)
        n_c = jnp.where(cap1[:, None], n_cap, n_side)
        closer = t_c < t_obs
        t_obs = jnp.where(closer, t_c, t_obs)
        n_obs = jnp.where(closer[:, None], n_c, n_obs)

    dz = dir_w[:, 2]
    t_gnd = jnp.where((dz < -1e-9) & (origin_w[2] > 0), -origin_w[2] / jnp.where(dz < -1e-9, dz, -1.0), jnp.inf)

    t = jnp.minimum(jnp.minimum(t_bld, t_obs), t_gnd)
    sky = ~(t < max_range_m)
    t = jnp.where(sky, max_range_m, t)
    point = origin_w + t[:, None] * dir_w
    n_bld = -jax.nn.one_hot(ax_bld, 3) * jnp.sign(dir_w)
    is_bld = (t_bld <= t_obs) & (t_bld <= t_gnd) & ~sky
    is_obs = (t_obs < t_bld) & (t_obs <= t_gnd) & ~sky
    is_gnd = ~is_bld & ~is_obs & ~sky
    normal = jnp.where(is_bld[:, None], n_bld, jnp.where(is_obs[:, None], n_obs, jnp.array([0.0, 0.0, 1.0])))
    roof = is_bld & (ax_bld == 2)

    # wall of a building side hit: nearest footprint edge with a matching normal
    p0, _, length, tangent, wnormal, wmask = wall_frames(scene.fp_xy_w, scene.fp_mask)
    rel = point[:, None, :2] - p0[None]  # (N,V,2)
    s = jnp.clip(geometry.dot_short(rel, tangent[None]), 0.0, length[None])
    dist = geometry.norm_short(rel - s[..., None] * tangent[None])
    mis = 1.0 - geometry.dot_short(normal[:, None, :2], wnormal[None])
    score = jnp.where(wmask[None], dist + 10.0 * mis, jnp.inf)
    e = jnp.argmin(score, axis=-1).astype(jnp.int32)
    u = geometry.dot_short(rel[jnp.arange(n), e], tangent[e])
    code = jnp.where(sky, SKY, jnp.where(is_gnd, GROUND, jnp.where(is_obs, OBSTACLE, jnp.where(roof, ROOF, e)))).astype(
        jnp.int32
    )
    on_wall = code >= 0
    return Hit(
        t=t,
        point_w=point,
        normal_w=normal,
        code=code,
        u_m=jnp.where(on_wall, u, point[:, 0]),
        v_m=jnp.where(on_wall, point[:, 2], point[:, 1]),
        wall_len_m=jnp.where(on_wall, length[e], 0.0),
    )


# ----------------------------------------------------------------------------- shading


def _shade(cfg, scene, look, geom, origin_w, d_un):
    """Radiance and crack coverage of rays ``d_un (N, 3)`` (unnormalised, unit depth) from ``origin_w``."""
    norm = jnp.linalg.norm(d_un, axis=-1)
    d = d_un / norm[:, None]
    hit = raycast(scene, origin_w, d, cfg.max_range_m)
    f = focal_px(cfg)
    cos_inc = jnp.maximum(jnp.abs(jnp.sum(d * hit.normal_w, -1)), 0.05)
    pix_m = hit.t / (f * norm) / jnp.sqrt(cos_inc)
    sigma = pix_m * jnp.sqrt(1.0 / 12.0 + jnp.asarray(cfg.psf_sigma_px, jnp.float32) ** 2)
    code = hit.code
    on_wall = code >= 0

    a_wall, sun_f, relief_w = facade.wall_albedo(
        look, jnp.maximum(code, 0), hit.u_m, hit.v_m, sigma, hit.wall_len_m, scene.height_m
    )
    cov, dark, width = facade.crack_coverage(geom, scene.crack_wall, code, hit.u_m, hit.v_m, sigma)
    a_wall = a_wall * (1.0 - dark)
    px, py = hit.point_w[:, 0], hit.point_w[:, 1]
    a_other = facade.ground_albedo(look, px, py, sigma, code == GROUND)
    albedo = jnp.where(on_wall, a_wall, a_other)
    sun_f = jnp.where(on_wall, sun_f, 1.0)

    sun = facade.sun_dir_w(look)
    # wall relief (brick joints, plaster lumps): shading normal from its slopes, and the joints' cast shadows
    n_w = hit.normal_w
    t_u = jnp.stack([-n_w[:, 1], n_w[:, 0], jnp.zeros_like(n_w[:, 0])], -1)  # wall u direction (scene.wall_frames)
    sun_uvn = jnp.stack([t_u @ sun, jnp.broadcast_to(sun[2], n_w[:, 0].shape), n_w @ sun], -1)
    gu, gv, sun_relief = facade.wall_relief(look, jnp.maximum(code, 0), hit.u_m, hit.v_m, sigma, sun_uvn)
    relief_w = jnp.where(on_wall, relief_w, 0.0)  # zero slopes, no cast shadow: n_s == n_w exactly
    gu, gv, sun_relief = gu * relief_w, gv * relief_w, 1.0 - (1.0 - sun_relief) * relief_w
    n_s = n_w - gu[:, None] * t_u - gv[:, None] * jnp.array([0.0, 0.0, 1.0])
    n_s = n_s / jnp.linalg.norm(n_s, axis=-1, keepdims=True)
    sun_f = sun_f * sun_relief
    nz = n_s[:, 2]
    e_amb = 0.5 * (1.0 + nz) + 0.5 * (1.0 - nz) * look.ground_base * (1.0 + look.sun_ratio * jnp.sin(look.sun_el_rad))
    lam = jnp.maximum(geometry.dot_short(n_s, sun), 0.0)
    start = hit.point_w + 2e-3 * hit.normal_w
    shadow = _any_box_hit(start, sun, scene.box_center_w, scene.box_half_m, scene.box_mask)
    if scene.obs_box_center_w.shape[0] > 0:
        shadow = shadow | _any_box_hit(start, sun, scene.obs_box_center_w, scene.obs_box_half_m, scene.obs_box_mask)
    e_sun = look.sun_ratio * lam * sun_f * (~shadow)
    radiance = albedo * (e_amb + e_sun)
    sky_l = (1.3 + 0.4 * look.sun_ratio) * (1.0 + 0.3 * jnp.clip(d[:, 2], 0.0, 1.0))
    sky = code == SKY
    radiance = jnp.where(sky, sky_l, radiance)
    cov = jnp.where(on_wall, cov, 0.0)
    return radiance, cov, hit, pix_m, width


def _pixel_grid(x0, y0, w: int, h: int):
    px = x0 + jnp.arange(w, dtype=jnp.float32) + 0.5
    py = y0 + jnp.arange(h, dtype=jnp.float32) + 0.5
    gx, gy = jnp.meshgrid(px, py)
    return gx.reshape(-1), gy.reshape(-1)


_PREVIEW = (16, 12)  # auto-exposure metering grid over the whole frame


def _preview_rays(cfg, quat_wxyz):
    gx, gy = _pixel_grid(0.0, 0.0, *_PREVIEW)
    return _ray_un(cfg, quat_wxyz, gx * (cfg.width_px / _PREVIEW[0]), gy * (cfg.height_px / _PREVIEW[1]))


def _gain_from_preview(cfg, rad):
    # log-mean metering keeps a bright sky from dominating
    lmean = jnp.exp(jnp.mean(jnp.log(jnp.clip(rad, 1e-3, 10.0))))
    return (jnp.asarray(cfg.target_grey, jnp.float32) ** cfg.gamma) / lmean


def render_window(cfg: CameraConfig, scene: Scene, pos_w, quat_wxyz, vel_w, key, x0, y0, win_w: int, win_h: int):
    """Render the ``win_h x win_w`` pixel window with top-left pixel ``(x0, y0)`` of a frame.

    Exposure (auto gain) is computed on the whole frame, so a window equals the
    same pixels of :func:`render` up to sensor noise. ``win_w``/``win_h`` are static.

    Returns:
      :class:`Frame` of the window.
    """
    look = facade.wall_look(scene.texture_seed)
    geom = facade.crack_geometry(scene, look)
    gx, gy = _pixel_grid(jnp.asarray(x0, jnp.float32), jnp.asarray(y0, jnp.float32), win_w, win_h)
    d_un = _ray_un(cfg, quat_wxyz, gx, gy)
    n = d_un.shape[0]
    d_all = jnp.concatenate([d_un, _preview_rays(cfg, quat_wxyz)]) if cfg.auto_exposure else d_un
    rad_all, cov, hit, pix_m, width = _shade(cfg, scene, look, geom, pos_w, d_all)
    rad = rad_all[:n]
    cov, pix_m, width = cov[:n], pix_m[:n], width[:n]
    hit = jax.tree_util.tree_map(lambda x: x[:n], hit)
    if cfg.motion_blur:
        k = cfg.blur_samples
        taus = (jnp.arange(k, dtype=jnp.float32) + 0.5) / k - 0.5

        def sub(tau):
            r, c, _, _, _ = _shade(cfg, scene, look, geom, pos_w + vel_w * (tau * cfg.exposure_time_s), d_un)
            return r, c

        rs, cs = jax.lax.map(sub, taus)
        rad, cov = jnp.mean(rs, 0), jnp.mean(cs, 0)
    if cfg.auto_exposure:
        gain = _gain_from_preview(cfg, rad_all[n:])
    else:
        gain = jnp.ones(())
    gain = gain * cfg.exposure
    rx = (gx / cfg.width_px - 0.5) * 2.0
    ry = (gy / cfg.height_px - 0.5) * 2.0
    vig = 1.0 - cfg.vignetting * (rx * rx + ry * ry) / 2.0
    lin = jnp.clip(rad * vig * gain, 0.0, 1.0)
    img = lin ** (1.0 / cfg.gamma)
    sd = jnp.sqrt(cfg.read_noise**2 + cfg.shot_noise**2 * img)
    img = jnp.clip(img + sd * jax.random.normal(key, img.shape), 0.0, 1.0)
    if cfg.quantize:
        img = jnp.round(img * 255.0) / 255.0
    shp = (win_h, win_w)
    return Frame(
        image=img.reshape(shp).astype(jnp.float32),
        crack_mask=cov.reshape(shp).astype(jnp.float32),
        hit_w=hit.point_w.reshape(shp + (3,)),
        hit_wall=hit.code.reshape(shp),
        gsd_m=pix_m.reshape(shp),
        crack_width_m=width.reshape(shp),
    )


def to_u8(image, xp=jnp):
    """A [0, 1] grey frame ``(H, W)`` as 8-bit pixels, with ``xp`` = ``jax.numpy`` (in a flight) or
    ``numpy`` (on the host): one rounding for a frame a flight keeps and the PNG of a re-rendered one."""
    return xp.clip(xp.rint(image * 255.0), 0, 255).astype(xp.uint8)


def render(cfg: CameraConfig, scene: Scene, pos_w, quat_wxyz, vel_w, key):
    """Render one frame from the drone's true pose.

    Args:
      cfg: camera config (unbatched, or per-world leaves under ``vmap``).
      scene: one world's scene.
      pos_w: (3,) m camera (body) position; quat_wxyz: (4,) body -> world; vel_w: (3,) m/s.
      key: PRNG key for sensor noise.

    Returns:
      image (H, W) float32 grey in [0, 1], crack_mask (H, W) float32 coverage,
      hit_w (H, W, 3) m, hit_wall (H, W) int32.
    """
    fr = render_window(cfg, scene, pos_w, quat_wxyz, vel_w, key, 0.0, 0.0, cfg.width_px, cfg.height_px)
    return fr.image, fr.crack_mask, fr.hit_w, fr.hit_wall
