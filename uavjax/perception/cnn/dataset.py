"""Training and evaluation tiles for the crack CNN: rendered on the fly, and real photographs.

Rendered tiles come from :func:`uavjax.sensing.camera.render_window` on random worlds
(:func:`uavjax.world.scene.sample_scene`) with crack widths drawn log-uniformly in 0.3..50 mm,
stand-off 0.35..8 m, oblique views, random camera FOV, optics blur, noise, exposure, gamma and
motion blur, plus flips and rotations. A tile is labelled *crack* when its rendered crack
coverage sums to at least ``LABEL_MIN_COV`` pixels with a peak coverage of at least
``LABEL_MIN_PEAK``, *clean* when the sum is below ``LABEL_CLEAN_COV``, and ambiguous (left out
of the loss and the metrics) otherwise. Real photographs with masks are cut into tiles by
:func:`real_photo_tiles`.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core.geometry import wall_frames
from uavjax.perception.cnn.network import TILE_PX, tile_grid
from uavjax.sensing import camera
from uavjax.sensing.camera import CameraConfig
from uavjax.world import facade
from uavjax.world.scene import SceneConfig, sample_scene

REAL_MIN_PX_AT_64 = 20  # real masks: crack pixels for "crack" at 64 px tiles (scaled linearly)
LABEL_MIN_COV = 5.0  # px of crack coverage in a tile for "crack"
LABEL_MIN_PEAK = 0.3  # peak coverage of one pixel for "crack"
LABEL_CLEAN_COV = 0.5  # below this summed coverage: "clean"

TRAIN_SCENE = SceneConfig(n_cracks=2, crack_len_m=(0.15, 3.0))
WIDTH_RANGE_M = (0.3e-3, 50e-3)
TEST_SEED_OFFSET = 1_000_003  # held-out sets use keys that training never draws


# ----------------------------------------------------------------------------- rendered data


@struct.dataclass
class TileBatch:
    """Rendered tiles with ground truth; leading axis ``N``."""

    tiles: jax.Array  # (N, t, t) grey
    label: jax.Array  # (N,) int32: 1 crack, 0 clean, -1 ambiguous
    cov_sum: jax.Array  # (N,) px, summed crack coverage
    cov_peak: jax.Array  # (N,) max pixel coverage
    width_px: jax.Array  # (N,) largest local crack width in pixels inside the tile (0: none)
    width_m: jax.Array  # (N,) largest local crack width in metres inside the tile (0: none)
    gsd_m: jax.Array  # (N,) m/px, median pixel footprint over the tile's wall pixels
    standoff_m: jax.Array  # (N,) m, camera to target distance
    material: jax.Array  # (N,) int32, the building's wall look, index into walls.KINDS


def label_from_coverage(cov_sum, cov_peak):
    """Tile label from rendered coverage: 1 crack, 0 clean, -1 ambiguous."""
    crack = (cov_sum >= LABEL_MIN_COV) & (cov_peak >= LABEL_MIN_PEAK)
    clean = cov_sum < LABEL_CLEAN_COV
    return jnp.where(crack, 1, jnp.where(clean, 0, -1)).astype(jnp.int32)


def real_min_crack_px(tile_px: int) -> int:
    """Real-photo rule: a tile is 'crack' with at least this many mask pixels (20 at 64 px, linear)."""
    return max(1, int(math.ceil(REAL_MIN_PX_AT_64 * tile_px / 64.0)))


def _loguniform(key, shape, lo, hi):
    return jnp.exp(jax.random.uniform(key, shape, minval=math.log(lo), maxval=math.log(hi)))


def _random_camera(key, base: CameraConfig) -> CameraConfig:
    ks = jax.random.split(key, 10)
    u = lambda k, lo, hi: jax.random.uniform(k, (), minval=lo, maxval=hi)
    return base.replace(
        hfov_deg=u(ks[0], 40.0, 90.0),
        psf_sigma_px=u(ks[1], 0.25, 1.4),
        read_noise=_loguniform(ks[2], (), 0.002, 0.04),
        shot_noise=u(ks[3], 0.0, 0.03),
        target_grey=u(ks[4], 0.25, 0.65),
        gamma=u(ks[5], 1.8, 2.4),
        vignetting=u(ks[6], 0.0, 0.4),
        exposure=u(ks[7], 0.8, 1.25),
        exposure_time_s=_loguniform(ks[8], (), 1 / 4000, 1 / 60),
    )


def _view(key, cfg: CameraConfig, scene, tile_px: int, p_crack: float, standoff=(0.35, 8.0), frame=False):
    """Random camera pose looking at a crack point (prob. ``p_crack``) or a random wall point."""
    ks = jax.random.split(key, 12)
    uv, valid = facade.crack_polyline_uv(scene)
    seg_ok = (valid[0, :-1] & valid[0, 1:]).astype(jnp.float32)
    seg = jax.random.choice(ks[0], seg_ok.shape[0], p=seg_ok / jnp.maximum(seg_ok.sum(), 1.0))
    tt = jax.random.uniform(ks[1])
    uv_c = uv[0, seg] + tt * (uv[0, seg + 1] - uv[0, seg])
    p0, _, length, _, nrm, wmask = wall_frames(scene.fp_xy_w, scene.fp_mask)
    wl = jnp.where(wmask, length, 0.0)
    wall_r = jax.random.choice(ks[2], wl.shape[0], p=wl / wl.sum())
    uv_r = jnp.stack(
        [
            jax.random.uniform(ks[3], minval=0.2, maxval=jnp.maximum(length[wall_r] - 0.2, 0.3)),
            jax.random.uniform(ks[4], minval=0.2, maxval=jnp.maximum(scene.height_m - 0.2, 0.3)),
        ]
    )
    use_crack = (jax.random.uniform(ks[5]) < p_crack) & (seg_ok.sum() > 0)
    e = jnp.where(use_crack, scene.crack_wall[0], wall_r)
    uv_t = jnp.where(use_crack, uv_c, uv_r)
    target = facade.wall_to_world(scene, e, uv_t)
    d = _loguniform(ks[6], (), *standoff)
    yaw = jax.random.uniform(ks[7], minval=-0.8, maxval=0.8) * (0.5 if frame else 1.0)
    el = jax.random.uniform(ks[8], minval=-0.6, maxval=0.6) * (0.5 if frame else 1.0)
    n = nrm[e]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    nr = jnp.array([c * n[0] - s * n[1], s * n[0] + c * n[1]])
    look = jnp.concatenate([-jnp.cos(el) * nr, jnp.sin(el)[None]])  # camera -> target
    pos = target - d * look
    pos = pos.at[2].set(jnp.maximum(pos[2], 0.3))
    dir_t = target - pos
    # aim so the target lands at a random pixel of the frame
    w, h = cfg.width_px, cfg.height_px
    f = camera.focal_px(cfg)
    margin = 0.5 * tile_px
    pxo = jax.random.uniform(ks[9], minval=margin, maxval=w - margin)
    pyo = jax.random.uniform(ks[10], minval=margin, maxval=h - margin)
    a = (pxo - 0.5 * w) / f
    b = (pyo - 0.5 * h) / f
    yaw_t = jnp.arctan2(dir_t[1], dir_t[0]) + jnp.arctan(a)
    el_t = jnp.arctan2(dir_t[2], jnp.hypot(dir_t[0], dir_t[1])) + jnp.arctan2(b, jnp.sqrt(1.0 + a * a))
    axis = jnp.stack([jnp.cos(el_t) * jnp.cos(yaw_t), jnp.cos(el_t) * jnp.sin(yaw_t), jnp.sin(el_t)])
    roll = jax.random.uniform(ks[11], minval=-0.15, maxval=0.15)
    quat = camera.look_at_quat(cfg, axis, roll)
    return pos, quat, target, jnp.linalg.norm(dir_t)


def _tile_stats(mask, width_m, gsd, hit_wall):
    cov_sum = jnp.sum(mask)
    cov_peak = jnp.max(mask)
    near = mask > 0.02
    wpx = jnp.max(jnp.where(near, width_m / jnp.maximum(gsd, 1e-6), 0.0))
    wm = jnp.max(jnp.where(near, width_m, 0.0))
    on = hit_wall >= 0
    g = jnp.where(on, gsd, jnp.nan)
    gmed = jnp.nanmedian(g)
    return cov_sum, cov_peak, wpx, wm, jnp.where(jnp.any(on), gmed, jnp.median(gsd))


def augment_tiles(key, tiles: jax.Array) -> jax.Array:
    """Random rotation by k * 90 deg, flip, gamma, extra blur and noise of tiles ``(N, t, t)``."""
    n, t = tiles.shape[0], tiles.shape[1]
    ks = jax.random.split(key, 7)
    rots = [lambda x: x, jnp.rot90, lambda x: jnp.rot90(x, 2), lambda x: jnp.rot90(x, 3)]
    k = jax.random.randint(ks[0], (n,), 0, 4)
    x = jax.vmap(lambda kk, im: jax.lax.switch(kk, rots, im))(k, tiles)
    flip = jax.random.uniform(ks[1], (n, 1, 1)) < 0.5
    x = jnp.where(flip, x[:, :, ::-1], x)
    x = jnp.clip(x, 0.0, 1.0) ** jax.random.uniform(ks[2], (n, 1, 1), minval=0.75, maxval=1.33)
    # separable Gaussian blur, std 0..0.8 px, on 40% of the tiles
    sig = jax.random.uniform(ks[3], (n,), minval=0.05, maxval=0.8)
    sig = jnp.where(jax.random.uniform(ks[4], (n,)) < 0.4, sig, 0.05)
    taps = jnp.arange(-2, 3, dtype=jnp.float32)
    g = jnp.exp(-0.5 * (taps[None] / sig[:, None]) ** 2)
    g = g / g.sum(-1, keepdims=True)  # (n, 5)
    pad = jnp.pad(x, ((0, 0), (2, 2), (0, 0)), mode="edge")
    x = sum(g[:, i, None, None] * pad[:, i : i + t, :] for i in range(5))
    pad = jnp.pad(x, ((0, 0), (0, 0), (2, 2)), mode="edge")
    x = sum(g[:, i, None, None] * pad[:, :, i : i + t] for i in range(5))
    noise = jax.random.uniform(ks[5], (n, 1, 1), maxval=0.02) * jax.random.normal(ks[6], x.shape)
    return jnp.clip(x + noise, 0.0, 1.0)


def _sample_one(key, tile_px: int, base_cam: CameraConfig, p_crack: float, augment: bool):
    ks = jax.random.split(key, 10)
    scene = sample_scene(ks[0], TRAIN_SCENE)
    scene = scene.replace(crack_width_m=_loguniform(ks[1], scene.crack_width_m.shape, *WIDTH_RANGE_M))
    cfg = _random_camera(ks[2], base_cam)
    pos, quat, target, dist = _view(ks[3], cfg, scene, tile_px, p_crack)
    px, py, depth = camera.project(cfg, pos, quat, target)
    ox = jax.random.uniform(ks[4], minval=3.0, maxval=tile_px - 3.0)
    oy = jax.random.uniform(ks[5], minval=3.0, maxval=tile_px - 3.0)
    x0 = jnp.clip(jnp.round(px - ox), 0, cfg.width_px - tile_px)
    y0 = jnp.clip(jnp.round(py - oy), 0, cfg.height_px - tile_px)
    vdir = jax.random.normal(ks[6], (3,))
    vel = vdir / jnp.linalg.norm(vdir) * jax.random.uniform(ks[7], minval=0.0, maxval=3.0)
    fr = camera.render_window(cfg, scene, pos, quat, vel, ks[8], x0, y0, tile_px, tile_px)
    img = fr.image
    cov_sum, cov_peak, wpx, wm, gsd = _tile_stats(fr.crack_mask, fr.crack_width_m, fr.gsd_m, fr.hit_wall)
    if augment:
        ka, kb, kc = jax.random.split(ks[9], 3)
        k = jax.random.randint(ka, (), 0, 4)
        img = jax.lax.switch(k, [lambda x: x, jnp.rot90, lambda x: jnp.rot90(x, 2), lambda x: jnp.rot90(x, 3)], img)
        img = jnp.where(jax.random.uniform(kb) < 0.5, img[:, ::-1], img)
        img = jnp.clip(img, 0.0, 1.0) ** jax.random.uniform(kc, minval=0.75, maxval=1.33)
    return img, cov_sum, cov_peak, wpx, wm, gsd, dist, facade.wall_look(scene.texture_seed).kind


def _tile_material(key) -> jax.Array:
    """The wall look (index into walls.KINDS) of the world :func:`_sample_one` draws from ``key``."""
    return facade.wall_look(sample_scene(jax.random.split(key, 10)[0], TRAIN_SCENE).texture_seed).kind


def material_mix_keys(key, n: int, brick_frac: float, pool: int = 4) -> jax.Array:
    """``n`` tile keys of which ``brick_frac`` draw brick worlds (as far as ``pool * n`` candidates hold).

    A training-only change of the material mix (the mission's worlds keep ``walls.wall_look``'s
    25% brick): candidates are split from ``key`` and the first bricks / non-bricks are kept.
    """
    cand = jax.random.split(key, pool * n)
    is_b = jax.vmap(_tile_material)(cand) == facade.KINDS.index("brick")
    n_b = jnp.minimum(jnp.round(brick_frac * n).astype(jnp.int32), jnp.sum(is_b))
    take = jnp.where(is_b, jnp.cumsum(is_b) <= n_b, jnp.cumsum(~is_b) <= n - n_b)
    return cand[jnp.nonzero(take, size=n)[0]]


def sample_tiles(
    key,
    n: int,
    tile_px: int = TILE_PX,
    p_crack: float = 0.7,
    augment: bool = False,
    motion_blur: bool = True,
    brick_frac: float | None = None,
) -> TileBatch:
    """Render ``n`` labelled tiles from random worlds and poses (jittable; ``n``, ``tile_px`` static).

    ``brick_frac`` (training only) sets the share of brick worlds (:func:`material_mix_keys`);
    ``None`` keeps the mission's mix.
    """
    base = CameraConfig(motion_blur=motion_blur, blur_samples=3)
    keys = jax.random.split(key, n) if brick_frac is None else material_mix_keys(key, n, brick_frac)
    out = jax.vmap(lambda k: _sample_one(k, tile_px, base, p_crack, augment))(keys)
    img, cov_sum, cov_peak, wpx, wm, gsd, dist, material = out
    return TileBatch(
        tiles=img,
        label=label_from_coverage(cov_sum, cov_peak),
        cov_sum=cov_sum,
        cov_peak=cov_peak,
        width_px=wpx,
        width_m=wm,
        gsd_m=gsd,
        standoff_m=dist,
        material=material,
    )


def sample_frames(key, n: int, cam: CameraConfig | None = None, standoff=(2.0, 6.0)):
    """Render ``n`` full capture-like frames (default camera) aimed near cracks.

    Returns ``(images, masks, width_m, gsd_m, hit_wall)``, each ``(n, H, W)``, and ``material (n,)``
    (index into ``walls.KINDS``).
    """
    cam = CameraConfig() if cam is None else cam

    def one(k):
        ks = jax.random.split(k, 4)
        scene = sample_scene(ks[0], TRAIN_SCENE)
        scene = scene.replace(crack_width_m=_loguniform(ks[1], scene.crack_width_m.shape, *WIDTH_RANGE_M))
        pos, quat, _, _ = _view(ks[2], cam, scene, TILE_PX, 0.8, standoff, frame=True)
        fr = camera.render_window(cam, scene, pos, quat, jnp.zeros(3), ks[3], 0.0, 0.0, cam.width_px, cam.height_px)
        material = facade.wall_look(scene.texture_seed).kind
        return fr.image, fr.crack_mask, fr.crack_width_m, fr.gsd_m, fr.hit_wall, material

    return jax.vmap(one)(jax.random.split(key, n))


# ----------------------------------------------------------------------------- real photographs


IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def real_photo_tiles(
    images_dir, masks_dir, tile_px: int, model_tile_px: int, max_images: int | None = None, progress: bool = False
):
    """Cut real photographs into labelled tiles (rule: see :func:`real_min_crack_px`).

    Returns ``(tiles (N, m, m) float32 in [0, 1] at the model's tile size, labels (N,) int (1/0),
    n_ambiguous, n_images)``; ``progress``: a tqdm bar over the photographs.
    """
    import cv2
    from tqdm.auto import tqdm

    images_dir, masks_dir = Path(images_dir), Path(masks_dir)
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if max_images:
        files = files[:max_images]
    min_px = real_min_crack_px(tile_px)
    tiles, labels, n_amb, n_img = [], [], 0, 0
    for f in tqdm(files, desc=f"tiles of {images_dir.name}", unit=" photos", disable=not progress, file=sys.stderr):
        mpath = masks_dir / (f.stem + ".png")
        if not mpath.exists():
            print(f"warning: no mask for {f.name}, skipped", file=sys.stderr)
            continue
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        msk = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
        if img is None or msk is None:
            print(f"warning: cannot read {f.name} or its mask, skipped", file=sys.stderr)
            continue
        if msk.shape != img.shape[:2]:
            msk = cv2.resize(msk, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
        n_img += 1
        h, w = grey.shape
        nh, nw, y0, x0 = tile_grid(h, w, tile_px)
        for r in range(nh):
            for c in range(nw):
                ys, xs = y0 + r * tile_px, x0 + c * tile_px
                npx = int(np.count_nonzero(msk[ys : ys + tile_px, xs : xs + tile_px]))
                if npx >= min_px:
                    lab = 1
                elif npx == 0:
                    lab = 0
                else:
                    n_amb += 1
                    continue
                t = grey[ys : ys + tile_px, xs : xs + tile_px]
                if tile_px != model_tile_px:
                    t = cv2.resize(t, (model_tile_px, model_tile_px), interpolation=cv2.INTER_AREA)
                tiles.append(t)
                labels.append(lab)
    tiles = np.stack(tiles) if tiles else np.zeros((0, model_tile_px, model_tile_px), np.float32)
    return tiles.astype(np.float32), np.asarray(labels, int), n_amb, n_img
