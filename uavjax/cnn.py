"""Crack / no-crack CNN on grey image tiles (flax nnx), trained on rendered tiles only.

Model: 4 conv layers (3x3; 16, 32, 64, 96 channels by default, ReLU, 2x2 max-pool
after the first three), global mean + max pooling, a 64-unit hidden layer and one
logit; ~91 k parameters, ~6.8 MFLOP per 32 px tile (the sizes are saved with the
weights; ``cnn train --widths/--hidden`` choose others). Each tile is standardised
inside the model (``(x - mean) / (std + 0.05)``), so the input is raw grey in
[0, 1] and brightness / contrast differences between cameras drop out.

Training data: tiles rendered on the fly by :func:`uavjax.camera.render_window`
on random worlds (:func:`uavjax.scene.sample_scene`) with crack widths drawn
log-uniformly in 0.3..50 mm, stand-off 0.35..8 m, oblique views, random camera
FOV, optics blur, noise, exposure, gamma and motion blur, plus flips and
rotations. A tile is labelled *crack* when its rendered crack coverage sums to
at least ``LABEL_MIN_COV`` pixels with a peak coverage of at least
``LABEL_MIN_PEAK``, *clean* when the sum is below ``LABEL_CLEAN_COV``, and
ambiguous (left out of the loss and the metrics) otherwise.

Inference: :func:`classify_tiles` cuts an image into the centred grid of
``tile_px`` tiles (see :func:`tile_grid`) and returns crack probabilities; it
is jittable and ``vmap``-able. Pass either the nnx module or the pair
``(graphdef, state)`` from :func:`split_model` (a pytree whose graphdef part
has no leaves, so ``jax.vmap(classify_tiles, in_axes=(None, 0))`` works).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from uavjax import camera, walls
from uavjax.camera import CameraConfig
from uavjax.scene import SceneConfig, sample_scene, wall_frames

TILE_PX = 32
DEFAULT_WEIGHTS = Path(
    os.environ.get("UAVJAX_CNN_WEIGHTS", Path(__file__).resolve().parent.parent / "models" / "crack_cnn.npz")
)
LABEL_MIN_COV = 5.0  # px of crack coverage in a tile for "crack"
LABEL_MIN_PEAK = 0.3  # peak coverage of one pixel for "crack"
LABEL_CLEAN_COV = 0.5  # below this summed coverage: "clean"
REAL_MIN_PX_AT_64 = 20  # real masks: crack pixels for "crack" at 64 px tiles (scaled linearly)

TRAIN_SCENE = SceneConfig(n_cracks=2, crack_len_m=(0.15, 3.0))
WIDTH_RANGE_M = (0.3e-3, 50e-3)
TEST_SEED_OFFSET = 1_000_003  # held-out sets use keys that training never draws
WIDTHS = (16, 32, 64, 96)  # conv channels of a new model (the shipped weights' sizes)
HIDDEN = 64  # dense units of a new model


# ----------------------------------------------------------------------------- model


class CrackCNN(nnx.Module):
    """Small conv net: grey tiles ``(N, t, t)`` in [0, 1] -> crack logits ``(N,)``."""

    def __init__(self, tile_px: int = TILE_PX, widths=WIDTHS, hidden: int = HIDDEN, *, rngs: nnx.Rngs):
        self.tile_px = tile_px
        self.widths = tuple(widths)
        w1, w2, w3, w4 = self.widths
        self.c1 = nnx.Conv(1, w1, (3, 3), rngs=rngs)
        self.c2 = nnx.Conv(w1, w2, (3, 3), rngs=rngs)
        self.c3 = nnx.Conv(w2, w3, (3, 3), rngs=rngs)
        self.c4 = nnx.Conv(w3, w4, (3, 3), rngs=rngs)
        self.fc = nnx.Linear(2 * w4, hidden, rngs=rngs)
        self.out = nnx.Linear(hidden, 1, rngs=rngs)

    def __call__(self, tiles: jax.Array) -> jax.Array:
        x = tiles.astype(jnp.float32)
        mu = jnp.mean(x, axis=(1, 2), keepdims=True)
        sd = jnp.std(x, axis=(1, 2), keepdims=True)
        x = ((x - mu) / (sd + 0.05))[..., None]
        pool = lambda z: nnx.max_pool(z, (2, 2), strides=(2, 2))
        x = pool(nnx.relu(self.c1(x)))
        x = pool(nnx.relu(self.c2(x)))
        x = pool(nnx.relu(self.c3(x)))
        x = nnx.relu(self.c4(x))
        x = jnp.concatenate([jnp.mean(x, axis=(1, 2)), jnp.max(x, axis=(1, 2))], axis=-1)
        x = nnx.relu(self.fc(x))
        return self.out(x)[:, 0]


def n_params(model: nnx.Module) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(nnx.state(model, nnx.Param))))


def split_model(model: CrackCNN):
    """``(graphdef, state)`` of a model: the functional form for ``jit`` / ``vmap``."""
    return nnx.split(model)


def _as_module(model_or_params) -> CrackCNN:
    if isinstance(model_or_params, nnx.Module):
        return model_or_params
    graphdef, state = model_or_params
    return nnx.merge(graphdef, state)


def _var_value(v):
    return v.get_value() if hasattr(v, "get_value") else v.value


def save_model(model: CrackCNN, path: str | Path, meta: dict | None = None) -> Path:
    """Write the weights as one ``.npz`` (arrays keyed by their path + a JSON ``__meta__``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    arrays = {"/".join(str(k) for k in key): np.asarray(_var_value(v)) for key, v in flat}
    info = dict(meta or {}, tile_px=model.tile_px, widths=list(model.widths), hidden=model.fc.out_features)
    arrays["__meta__"] = np.frombuffer(json.dumps(info).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def load_model(path: str | Path | None = None) -> CrackCNN:
    """Load a model saved by :func:`save_model` (default: ``models/crack_cnn.npz``)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(f"CNN weights not found: {path} (train with `uavjax cnn train`)")
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(bytes(data.pop("__meta__")).decode())
    model = CrackCNN(meta["tile_px"], tuple(meta["widths"]), meta["hidden"], rngs=nnx.Rngs(0))
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    for key, var in flat:
        name = "/".join(str(k) for k in key)
        if name not in data:
            raise ValueError(f"{path}: missing array {name!r}")
        if data[name].shape != _var_value(var).shape:
            raise ValueError(f"{path}: {name!r} has shape {data[name].shape}, expected {_var_value(var).shape}")
        var.set_value(jnp.asarray(data[name]))
    model.meta_json = json.dumps(meta)
    return model


def widen_model(model: CrackCNN, widths, hidden: int, seed: int = 0) -> CrackCNN:
    """A wider copy of ``model`` that computes the same logits (function-preserving, Net2Net-like).

    ``widths`` / ``hidden`` must each be >= the model's. The old weights fill the leading block of
    each layer; the new channels get a fresh random init, and the weights from a new channel into an
    old one are zero, so the new channels start as a parallel sub-network whose only way into the
    logit is the output layer's new rows (zero too) until training moves them.
    """
    widths = tuple(int(w) for w in widths)
    old_w, old_h = model.widths, model.fc.out_features
    if len(widths) != 4 or any(n < o for n, o in zip(widths, old_w, strict=True)):
        raise ValueError(f"widths {widths} must be >= the model's {old_w} layer by layer")
    if hidden < old_h:
        raise ValueError(f"hidden {hidden} must be >= the model's {old_h}")
    wide = CrackCNN(model.tile_px, widths, hidden, rngs=nnx.Rngs(seed))

    def embed(dst, src, blocks=None):
        """Copy ``src`` into ``dst``'s leading block, input rows ``src[a:b]`` -> ``dst[c:]`` for each
        ``(a, b, c)`` of ``blocks`` (default: all rows at 0); every other input row into an old output is zero."""
        d, s = np.array(_var_value(dst)), np.asarray(_var_value(src))
        if s.ndim == 1:  # bias
            d[: s.shape[0]] = s
        else:
            d[..., : s.shape[-1]] = 0.0
            for a, b, c in blocks or [(0, s.shape[-2], 0)]:
                d[..., c : c + b - a, : s.shape[-1]] = s[..., a:b, :]
        dst.set_value(jnp.asarray(d))

    w4, n4 = old_w[3], widths[3]
    for name in ("c1", "c2", "c3", "c4", "fc", "out"):
        dst, src = getattr(wide, name), getattr(model, name)
        blocks = [(0, w4, 0), (w4, 2 * w4, n4)] if name == "fc" else None  # fc's input is [mean, max] of c4
        embed(dst.kernel, src.kernel, blocks)
        embed(dst.bias, src.bias)
    wide.meta_json = getattr(model, "meta_json", "{}")
    return wide


def model_meta(model: CrackCNN) -> dict:
    """The metadata saved with the weights (training settings and test metrics); {} if none."""
    return json.loads(getattr(model, "meta_json", "{}"))


# ----------------------------------------------------------------------------- inference


def tile_grid(height_px: int, width_px: int, tile_px: int):
    """Centred tile grid of an image: ``(n_rows, n_cols, y0, x0)`` (top-left pixel of tile (0, 0))."""
    nh, nw = height_px // tile_px, width_px // tile_px
    return nh, nw, (height_px - nh * tile_px) // 2, (width_px - nw * tile_px) // 2


def tile_centers_px(height_px: int, width_px: int, tile_px: int = TILE_PX) -> np.ndarray:
    """Continuous pixel coordinates ``(px, py)`` of tile centres, ``(n_rows, n_cols, 2)``."""
    nh, nw, y0, x0 = tile_grid(height_px, width_px, tile_px)
    px = x0 + tile_px * (np.arange(nw) + 0.5)
    py = y0 + tile_px * (np.arange(nh) + 0.5)
    gx, gy = np.meshgrid(px, py)
    return np.stack([gx, gy], axis=-1).astype(np.float32)


def cut_tiles(image: jax.Array, tile_px: int) -> jax.Array:
    """``(H, W)`` -> ``(n_rows, n_cols, t, t)`` tiles of the centred grid."""
    h, w = image.shape[-2:]
    nh, nw, y0, x0 = tile_grid(h, w, tile_px)
    x = image[..., y0 : y0 + nh * tile_px, x0 : x0 + nw * tile_px]
    x = x.reshape(x.shape[:-2] + (nh, tile_px, nw, tile_px))
    return jnp.swapaxes(x, -3, -2)


def predict_tiles(model_or_params, tiles: jax.Array) -> jax.Array:
    """Crack probabilities of tiles ``(N, t, t)`` at the model's tile size, ``(N,)``."""
    return jax.nn.sigmoid(_as_module(model_or_params)(tiles))


def classify_tiles(model_or_params, image: jax.Array, tile_px: int | None = None) -> jax.Array:
    """Crack probability per tile of a grey image.

    Args:
      model_or_params: a :class:`CrackCNN` or its ``(graphdef, state)`` from :func:`split_model`.
      image: (H, W) grey in [0, 1].
      tile_px: tile size cut from the image (static); default the model's. Tiles of
        another size are resampled (area-averaged when shrinking) to the model's size.

    Returns:
      probs (H // t, W // t) float32 for the centred grid of :func:`tile_grid`.
    """
    model = _as_module(model_or_params)
    t = model.tile_px if tile_px is None else int(tile_px)
    tiles = cut_tiles(jnp.asarray(image, jnp.float32), t)
    nh, nw = tiles.shape[:2]
    flat = tiles.reshape(nh * nw, t, t)
    if t != model.tile_px:
        m = model.tile_px
        flat = jax.image.resize(flat, (nh * nw, m, m), "linear", antialias=True)
    return jax.nn.sigmoid(model(flat)).reshape(nh, nw)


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
    uv, valid = walls.crack_polyline_uv(scene)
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
    target = walls.wall_to_world(scene, e, uv_t)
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
    return img, cov_sum, cov_peak, wpx, wm, gsd, dist, walls.wall_look(scene.texture_seed).kind


def _tile_material(key) -> jax.Array:
    """The wall look (index into walls.KINDS) of the world :func:`_sample_one` draws from ``key``."""
    return walls.wall_look(sample_scene(jax.random.split(key, 10)[0], TRAIN_SCENE).texture_seed).kind


def material_mix_keys(key, n: int, brick_frac: float, pool: int = 4) -> jax.Array:
    """``n`` tile keys of which ``brick_frac`` draw brick worlds (as far as ``pool * n`` candidates hold).

    A training-only change of the material mix (the mission's worlds keep ``walls.wall_look``'s
    25% brick): candidates are split from ``key`` and the first bricks / non-bricks are kept.
    """
    cand = jax.random.split(key, pool * n)
    is_b = jax.vmap(_tile_material)(cand) == walls.KINDS.index("brick")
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
        material = walls.wall_look(scene.texture_seed).kind
        return fr.image, fr.crack_mask, fr.crack_width_m, fr.gsd_m, fr.hit_wall, material

    return jax.vmap(one)(jax.random.split(key, n))


# ----------------------------------------------------------------------------- metrics


def binary_metrics(y_true: np.ndarray, y_prob: np.ndarray, threshold: float = 0.5) -> dict:
    """Accuracy, precision, recall, F1 and confusion ``[[tn, fp], [fn, tp]]`` of labelled tiles."""
    y_true = np.asarray(y_true).astype(int)
    y_pred = (np.asarray(y_prob) >= threshold).astype(int)
    tp = int(np.sum((y_true == 1) & (y_pred == 1)))
    tn = int(np.sum((y_true == 0) & (y_pred == 0)))
    fp = int(np.sum((y_true == 0) & (y_pred == 1)))
    fn = int(np.sum((y_true == 1) & (y_pred == 0)))
    n = tp + tn + fp + fn
    prec = tp / (tp + fp) if tp + fp else float("nan")
    rec = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * prec * rec / (prec + rec) if tp and (prec + rec) > 0 else 0.0
    return dict(
        accuracy=(tp + tn) / n if n else float("nan"),
        precision=prec,
        recall=rec,
        f1=f1,
        n_crack=tp + fn,
        n_clean=tn + fp,
        confusion=[[tn, fp], [fn, tp]],
        threshold=threshold,
    )


def _binned_rate(values, hits, edges):
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (values >= lo) & (values < hi)
        k = int(sel.sum())
        rows.append(dict(lo=float(lo), hi=float(hi), n=k, rate=float(hits[sel].mean()) if k else None))
    return rows


def breakdown(batch: TileBatch, probs: np.ndarray, threshold: float = 0.5) -> dict:
    """Detection rate of tiles a crack passes through (coverage > 0.5 px, labels ignored) vs width / GSD."""
    b = jax.tree_util.tree_map(np.asarray, batch)
    has = b.cov_sum >= LABEL_CLEAN_COV
    hit = (np.asarray(probs) >= threshold)[has].astype(float)
    return dict(
        by_width_px=_binned_rate(b.width_px[has], hit, [0, 0.1, 0.2, 0.3, 0.5, 0.75, 1, 1.5, 2, 4, 8, 1e9]),
        by_width_mm=_binned_rate(b.width_m[has] * 1e3, hit, [0, 0.5, 1, 2, 3, 5, 8, 12, 20, 1e9]),
        by_gsd_mm=_binned_rate(b.gsd_m[has] * 1e3, hit, [0, 2, 4, 8, 12, 16, 20, 30, 1e9]),
        false_alarm_rate_clean=float(np.mean(np.asarray(probs)[b.label == 0] >= threshold)),
        by_material=by_material(b, probs, threshold),
    )


def by_material(batch: TileBatch, probs: np.ndarray, threshold: float = 0.5) -> dict:
    """Accuracy / precision / recall / F1 of the labelled tiles of each wall look (``walls.KINDS``)."""
    lab, mat, probs = np.asarray(batch.label), np.asarray(batch.material), np.asarray(probs)
    out = {}
    for i, name in enumerate(walls.KINDS):
        sel = (lab >= 0) & (mat == i)
        if sel.any():
            m = binary_metrics(lab[sel], probs[sel], threshold)
            out[name] = {k: m[k] for k in ("accuracy", "precision", "recall", "f1", "n_crack", "n_clean")}
    return out


def _predict_np(params, tiles: np.ndarray, batch: int = 512) -> np.ndarray:
    """Probabilities for many tiles in fixed-size jitted batches (no recompiles)."""
    fn = _predict_jit()
    out = []
    for i in range(0, len(tiles), batch):
        chunk = tiles[i : i + batch]
        pad = batch - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
        out.append(np.asarray(fn(params, jnp.asarray(chunk)))[: batch - pad])
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


_PREDICT = None


def _predict_jit():
    global _PREDICT
    if _PREDICT is None:
        _PREDICT = jax.jit(predict_tiles)
    return _PREDICT


# ----------------------------------------------------------------------------- training


def _loss(params, graphdef, tiles, label):
    logits = nnx.merge(graphdef, params)(tiles)
    w = (label >= 0).astype(jnp.float32)
    y = (label == 1).astype(jnp.float32)
    loss = optax.sigmoid_binary_cross_entropy(logits, y)
    return jnp.sum(loss * w) / jnp.maximum(jnp.sum(w), 1.0), (logits, w, y)


def evaluate_rendered_tiles(
    params, key, n: int = 2048, tile_px: int = TILE_PX, chunk: int = 256, motion_blur: bool = True
):
    """Fresh held-out rendered tiles -> (metrics dict, breakdown dict, TileBatch, probs)."""
    sampler = jax.jit(lambda k: sample_tiles(k, chunk, tile_px, augment=False, motion_blur=motion_blur))
    parts = [sampler(k) for k in jax.random.split(key, max(1, n // chunk))]
    batch = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)
    probs = _predict_np(params, batch.tiles)
    sel = batch.label >= 0
    m = binary_metrics(batch.label[sel], probs[sel])
    m["n_ambiguous"] = int((~sel).sum())
    return m, breakdown(batch, probs), batch, probs


def _lr_at(frac: float, lr: float, warmup: float = 0.05) -> float:
    """Linear warm-up then cosine decay to 2% of ``lr``, as a function of training progress."""
    if frac < warmup:
        return lr * frac / warmup
    c = 0.5 * (1.0 + math.cos(math.pi * min(1.0, (frac - warmup) / (1.0 - warmup))))
    return lr * (0.02 + 0.98 * c)


def train(
    steps: int = 6000,
    batch: int = 256,
    seed: int = 0,
    lr: float = 2e-3,
    out: str | Path | None = None,
    test_tiles: int = 4096,
    chunk: int = 50,
    tile_px: int = TILE_PX,
    time_budget_s: float | None = None,
    data_tiles: int = 0,
    data_cache: str | Path | None = None,
    dump_test: str | Path | None = None,
    init: str | Path | None = None,
    widths: tuple[int, int, int, int] | None = None,
    hidden: int | None = None,
    brick_frac: float | None = None,
    progress: bool = True,
) -> dict:
    """Train the CNN on tiles rendered on the fly; save the weights; return the test metrics.

    Each chunk runs ``chunk`` optimiser steps (render + augment + update): one jitted
    ``lax.scan`` on an accelerator, one jitted call per step on the CPU (where XLA runs the
    step several times slower inside a scan); a tqdm bar shows the running loss. With
    ``time_budget_s`` the number of steps is cut (after timing the first chunks) so training
    ends within the budget; the learning-rate schedule follows the revised length. The
    held-out test set is rendered from keys that training never draws.

    With ``data_tiles > 0`` (for CPUs, where rendering dominates) a fixed set of that
    many tiles is rendered first (no motion blur; ambiguous tiles dropped) and the steps
    draw augmented minibatches from it (:func:`augment_tiles`) instead of rendering
    every batch afresh (the GPU mode, with motion blur). ``widths`` (conv channels) and
    ``hidden`` size a new model (default :data:`WIDTHS`, :data:`HIDDEN`); with ``init`` the loaded
    model keeps its sizes unless they are given larger, when it is widened (:func:`widen_model`).
    ``brick_frac`` sets the share of brick worlds in the training tiles (:func:`material_mix_keys`;
    ``None``: the mission's mix); the held-out test keeps the mission's mix.
    """
    from tqdm import tqdm

    if brick_frac is not None and not 0.0 <= brick_frac <= 1.0:
        raise ValueError(f"brick_frac must be in [0, 1], got {brick_frac}")
    widened_from = None  # the model first: a bad size fails before any rendering
    if init is None:
        model = CrackCNN(tile_px, widths or WIDTHS, hidden or HIDDEN, rngs=nnx.Rngs(seed))
    else:
        model = load_model(init)
        old = (model.widths, model.fc.out_features)
        new = (tuple(widths or old[0]), hidden or old[1])
        if new != old:
            widened_from = dict(widths=list(old[0]), hidden=old[1])
            model = widen_model(model, *new, seed)
    key = jax.random.PRNGKey(seed)
    data = None
    mix = np.nan if brick_frac is None else float(brick_frac)
    if data_tiles > 0:
        if data_cache is not None and Path(data_cache).exists():
            with np.load(data_cache) as z:
                tiles, cov_sum, cov_peak = z["tiles"], z["cov_sum"], z["cov_peak"]
                cached = float(z["brick_frac"]) if "brick_frac" in z else np.nan
            if not np.array_equal(cached, mix, equal_nan=True):
                raise ValueError(f"data_cache {data_cache} was rendered with brick_frac {cached}, not {mix}")
        else:
            rchunk = 256
            sampler = jax.jit(
                lambda k: sample_tiles(k, rchunk, tile_px, augment=False, motion_blur=False, brick_frac=brick_frac)
            )
            parts = []
            dkey = jax.random.fold_in(key, 999_999)
            n_r = -(-data_tiles // rchunk)
            for i in tqdm(range(n_r), desc="render tiles", disable=not progress, file=sys.stderr):
                tb = sampler(jax.random.fold_in(dkey, i))
                parts.append((np.asarray(tb.tiles), np.asarray(tb.cov_sum), np.asarray(tb.cov_peak)))
            tiles, cov_sum, cov_peak = (np.concatenate(x) for x in zip(*parts, strict=True))
            if data_cache is not None:
                np.savez(data_cache, tiles=tiles, cov_sum=cov_sum, cov_peak=cov_peak, brick_frac=mix)
        lab = np.asarray(label_from_coverage(cov_sum, cov_peak))  # labels follow the current rule
        data = (jnp.asarray(tiles[lab >= 0]), jnp.asarray(lab[lab >= 0]))

    graphdef, params = nnx.split(model, nnx.Param)
    opt = optax.inject_hyperparams(optax.adamw)(learning_rate=lr, weight_decay=1e-4)
    opt_state = opt.init(params)

    def one_step(carry, k, data):
        params, opt_state = carry
        if data is None:
            tb = sample_tiles(k, batch, tile_px, augment=True, brick_frac=brick_frac)
            x, lab = tb.tiles, tb.label
        else:
            k1, k2 = jax.random.split(k)
            idx = jax.random.randint(k1, (batch,), 0, data[1].shape[0])
            x, lab = augment_tiles(k2, data[0][idx]), data[1][idx]
        (loss, (logits, w, y)), grads = jax.value_and_grad(_loss, has_aux=True)(params, graphdef, x, lab)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        acc = jnp.sum(((logits > 0) == (y > 0.5)) * w) / jnp.maximum(jnp.sum(w), 1.0)
        return (params, opt_state), (loss, acc, jnp.sum(y * w) / jnp.maximum(jnp.sum(w), 1.0))

    @jax.jit
    def scan_chunk(params, opt_state, key, lr_now, data):
        opt_state.hyperparams["learning_rate"] = lr_now
        (params, opt_state), (loss, acc, pos) = jax.lax.scan(
            lambda c, k: one_step(c, k, data), (params, opt_state), jax.random.split(key, chunk)
        )
        return params, opt_state, jnp.mean(loss), jnp.mean(acc), jnp.mean(pos)

    @jax.jit
    def jit_step(params, opt_state, k, lr_now, data):
        opt_state.hyperparams["learning_rate"] = lr_now
        return one_step((params, opt_state), k, data)

    def loop_chunk(params, opt_state, key, lr_now, data):
        stats = []
        for k in jax.random.split(key, chunk):
            (params, opt_state), s = jit_step(params, opt_state, k, lr_now, data)
            stats.append(s)
        loss, acc, pos = (jnp.mean(jnp.stack(x)) for x in zip(*stats, strict=True))
        return params, opt_state, loss, acc, pos

    # XLA:CPU runs this training step 6-8x slower inside a scan's loop body than as one jitted
    # call (2-core box, session 12), so the CPU steps one call at a time; the same keys either way.
    run_chunk = loop_chunk if jax.default_backend() == "cpu" else scan_chunk

    n_chunks = max(1, steps // chunk)
    t0 = time.time()
    history = []
    bar = tqdm(total=n_chunks, desc="cnn train", disable=not progress, file=sys.stderr)
    i = 0
    t_first = None
    while i < n_chunks:
        lr_now = jnp.float32(_lr_at(i / n_chunks, lr))
        params, opt_state, loss, acc, pos = run_chunk(params, opt_state, jax.random.fold_in(key, i), lr_now, data)
        history.append((float(loss), float(acc)))
        i += 1
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss):.4f}", acc=f"{float(acc):.4f}", pos=f"{float(pos):.2f}")
        if i == 1:
            t_first = time.time()
        if time_budget_s is not None and i == 3:
            per = (time.time() - t_first) / 2.0
            fit = i + int((time_budget_s - (time.time() - t0)) / per)
            if fit < n_chunks:
                n_chunks = max(i, fit)
                bar.total = n_chunks
                bar.refresh()
    bar.close()
    train_s = time.time() - t0
    nnx.update(model, params)
    m, bd, tb, probs = evaluate_rendered_tiles(
        (graphdef, params),
        jax.random.PRNGKey(seed + TEST_SEED_OFFSET),
        test_tiles,
        tile_px,
        motion_blur=data is None,
    )
    if dump_test is not None:
        stats = ("label", "cov_sum", "cov_peak", "width_px", "width_m", "gsd_m", "standoff_m")
        np.savez_compressed(dump_test, probs=probs, **{k: np.asarray(getattr(tb, k)) for k in stats})
    meta = dict(
        steps=n_chunks * chunk,
        batch=batch,
        seed=seed,
        lr=lr,
        train_s=round(train_s, 1),
        device=str(jax.devices()[0].platform),
        test=m,
        final_train_loss=history[-1][0],
        final_train_acc=history[-1][1],
        data_tiles=int(data[1].shape[0]) if data is not None else 0,
        init=str(init) if init is not None else None,
        init_steps=model_meta(model).get("steps") if init is not None else 0,
        widened_from=widened_from,
        data_crack_frac=float(jnp.mean(data[1] == 1)) if data is not None else None,
        test_motion_blur=data is None,
        n_params=n_params(model),
        brick_frac=brick_frac,
    )
    if out is not None:
        save_model(model, out, meta)
    return dict(meta, breakdown=bd)


# ----------------------------------------------------------------------------- real photographs


IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def real_photo_tiles(images_dir, masks_dir, tile_px: int, model_tile_px: int, max_images: int | None = None):
    """Cut real photographs into labelled tiles (rule: see :func:`real_min_crack_px`).

    Returns ``(tiles (N, m, m) float32 in [0, 1] at the model's tile size, labels (N,) int (1/0),
    n_ambiguous, n_images)``.
    """
    import cv2

    images_dir, masks_dir = Path(images_dir), Path(masks_dir)
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if max_images:
        files = files[:max_images]
    min_px = real_min_crack_px(tile_px)
    tiles, labels, n_amb, n_img = [], [], 0, 0
    for f in files:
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


def evaluate_real(
    model: CrackCNN,
    images_dir,
    masks_dir,
    tile_px: int | None = None,
    threshold: float = 0.5,
    max_images: int | None = None,
) -> dict:
    """Metrics of the model on real photographs with masks."""
    t = model.tile_px if tile_px is None else int(tile_px)
    tiles, labels, n_amb, n_img = real_photo_tiles(images_dir, masks_dir, t, model.tile_px, max_images)
    probs = _predict_np(nnx.split(model), tiles)
    m = binary_metrics(labels, probs, threshold)
    m.update(source=str(images_dir), n_images=n_img, n_ambiguous=n_amb, tile_px=t, min_crack_px=real_min_crack_px(t))
    return m


def evaluate_frames(model: CrackCNN, key, n_frames: int = 32, threshold: float = 0.5, chunk: int = 8) -> dict:
    """Metrics on the tile grid of freshly rendered full frames (default camera, 2-6 m stand-off)."""
    t = model.tile_px
    gen = jax.jit(lambda k: sample_frames(k, chunk))
    tiles, cs, cp, wpx, wm, gs, mat = [], [], [], [], [], [], []
    for k in jax.random.split(key, max(1, n_frames // chunk)):
        img, msk, wid, gsd, hw, material = gen(k)
        ct = lambda x: np.asarray(cut_tiles(x, t)).reshape((-1, t, t))
        tiles.append(ct(img))
        mat.append(np.repeat(np.asarray(material), tiles[-1].shape[0] // chunk))
        m, wd, g, h = ct(msk), ct(wid), ct(gsd), ct(hw)
        stats = jax.vmap(_tile_stats)(m, wd, g, h)
        for lst, s in zip((cs, cp, wpx, wm, gs), stats, strict=True):
            lst.append(np.asarray(s))
    cat = np.concatenate
    batch = TileBatch(
        tiles=cat(tiles),
        label=np.asarray(label_from_coverage(cat(cs), cat(cp))),
        cov_sum=cat(cs),
        cov_peak=cat(cp),
        width_px=cat(wpx),
        width_m=cat(wm),
        gsd_m=cat(gs),
        standoff_m=np.zeros(len(cat(cs))),
        material=cat(mat),
    )
    probs = _predict_np(nnx.split(model), batch.tiles)
    sel = batch.label >= 0
    res = binary_metrics(batch.label[sel], probs[sel], threshold)
    res.update(source="rendered frames", n_frames=int(len(tiles) * chunk), n_ambiguous=int((~sel).sum()), tile_px=t)
    res.update(breakdown(batch, probs, threshold))
    return res


# ----------------------------------------------------------------------------- CLI


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return v


def _widths(text: str) -> tuple[int, ...]:
    parts = [t.strip() for t in text.split(",")]
    if len(parts) != 4 or not all(t.isdigit() and int(t) > 0 for t in parts):
        raise argparse.ArgumentTypeError(f"4 positive comma-separated ints, got {text!r}")
    return tuple(map(int, parts))


def _cmd_train(args) -> int:
    try:
        res = _train_from_args(args)
    except ValueError as e:  # e.g. --widths narrower than the --init model's, a mismatched --data-cache
        print(f"uavjax cnn train: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=None if args.json else 2, default=float))
    return 0


def _train_from_args(args) -> dict:
    return train(
        steps=args.steps,
        batch=args.batch,
        seed=args.seed,
        lr=args.lr,
        out=args.out,
        test_tiles=args.test_tiles,
        chunk=args.chunk,
        time_budget_s=args.time_budget_s,
        data_tiles=args.data_tiles,
        data_cache=args.data_cache,
        dump_test=args.dump_test,
        init=args.init,
        widths=args.widths,
        hidden=args.hidden,
        brick_frac=args.brick_frac,
    )


def _fmt(m: dict) -> str:
    keys = ("accuracy", "precision", "recall", "f1", "n_crack", "n_clean", "n_ambiguous", "confusion")
    return "\n".join(f"{k:>12}: {m[k]}" for k in keys if k in m)


def _cmd_eval(args) -> int:
    model = load_model(args.weights)
    if args.images:
        if not args.masks:
            raise SystemExit("cnn eval: --images needs --masks")
        res = evaluate_real(model, args.images, args.masks, args.tile, args.threshold, args.max_images)
    else:
        if args.tile and args.tile != model.tile_px:
            raise SystemExit(f"cnn eval: rendered evaluation uses the model's tile size ({model.tile_px})")
        res = evaluate_frames(model, jax.random.PRNGKey(args.seed + TEST_SEED_OFFSET), args.frames, args.threshold)
    res["weights"] = str(args.weights or DEFAULT_WEIGHTS)
    print(json.dumps(res, default=float) if args.json else _fmt(res))
    return 0


def register_cli(subparsers) -> argparse.ArgumentParser:
    """Add the ``cnn`` command (``train``, ``eval``) to an argparse subparsers object."""
    p = subparsers.add_parser("cnn", help="train / evaluate the crack classifier")
    sp = p.add_subparsers(dest="cnn_command", required=True)
    t = sp.add_parser("train", help="train on tiles rendered on the fly; writes one .npz of weights")
    t.add_argument("--steps", type=int, default=6000, help="optimiser steps (default 6000)")
    t.add_argument("--batch", type=int, default=256, help="tiles per step (default 256)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (AdamW, cosine decay)")
    t.add_argument("--out", default=str(DEFAULT_WEIGHTS), help="weights file to write (.npz)")
    t.add_argument("--test-tiles", type=int, default=4096, help="held-out rendered tiles for the final test")
    t.add_argument("--chunk", type=int, default=50, help="steps per jitted call")
    t.add_argument(
        "--data-tiles",
        type=int,
        default=0,
        help="render a fixed set of N tiles first and train on augmented draws from it (CPU mode); "
        "0 renders every batch afresh (GPU mode)",
    )
    t.add_argument("--data-cache", default=None, help="npz file to keep / reuse the rendered --data-tiles set")
    t.add_argument("--init", default=None, help="start from these weights (fine-tuning) instead of random")
    t.add_argument("--dump-test", default=None, help="npz file for the held-out tiles' stats and probabilities")
    t.add_argument("--time-budget-s", type=float, default=None, help="cut the steps to end training within this")
    t.add_argument(
        "--widths",
        type=_widths,
        default=None,
        help=f"conv channels, 4 comma-separated ints (default {','.join(map(str, WIDTHS))}); with --init, "
        "larger ones widen the loaded model keeping its function, default its own",
    )
    t.add_argument(
        "--hidden",
        type=_positive_int,
        default=None,
        help=f"dense layer size (default {HIDDEN}); with --init, a larger one widens the loaded model",
    )
    t.add_argument(
        "--brick-frac",
        type=_fraction,
        default=None,
        help="share of brick worlds in the training tiles, 0..1 (default: the mission's mix, 25%%); "
        "the held-out test keeps the mission's mix",
    )
    t.add_argument("--json", action="store_true", help="print the result as one line of JSON")
    t.set_defaults(func=_cmd_train)
    e = sp.add_parser(
        "eval",
        help="accuracy on rendered frames or on real photographs",
        description=(
            f"Without --images: render fresh frames (default camera, 2-6 m stand-off), cut the centred "
            f"{TILE_PX} px tile grid and label tiles from the rendered crack coverage (crack: >= "
            f"{LABEL_MIN_COV:g} px covered and a pixel >= {LABEL_MIN_PEAK:.0%} covered; clean: < "
            f"{LABEL_CLEAN_COV:g} px; else ambiguous, left out). With --images DIR --masks DIR: real "
            "photographs (any format opencv reads, converted to grey with BGR2GRAY), masks are same-stem "
            "PNGs (non-zero = crack); tiles of --tile px are cut on the centred grid and resized to the "
            f"model's tile size; a tile is 'crack' when its mask has >= ceil({REAL_MIN_PX_AT_64} * tile / 64) "
            f"crack pixels ({real_min_crack_px(64)} at 64 px, {real_min_crack_px(32)} at 32 px), 'clean' "
            "when it has none; tiles in between are ambiguous and left out."
        ),
    )
    e.add_argument("--images", help="folder of real photographs")
    e.add_argument("--masks", help="folder of same-stem PNG masks (non-zero = crack)")
    e.add_argument("--tile", type=int, default=None, help="tile size cut from the photographs, px (default: model's)")
    e.add_argument("--weights", default=None, help=f"weights file (default {DEFAULT_WEIGHTS})")
    e.add_argument("--threshold", type=float, default=0.5, help="probability threshold for 'crack'")
    e.add_argument("--frames", type=int, default=32, help="rendered frames when evaluating without --images")
    e.add_argument("--max-images", type=int, default=None, help="use only the first N photographs")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=_cmd_eval)
    return p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="uavjax")
    register_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
