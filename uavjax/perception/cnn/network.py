"""The crack / no-crack CNN (flax nnx) on grey image tiles: the model, its weights file, inference.

Model: 4 conv layers (3x3; 16, 32, 64, 96 channels by default, ReLU, 2x2 max-pool
after the first three), global mean + max pooling, a 64-unit hidden layer and one
logit; ~91 k parameters, ~6.8 MFLOP per 32 px tile (the sizes are saved with the
weights; ``cnn train --widths/--hidden`` choose others). Each tile is standardised
inside the model (``(x - mean) / (std + 0.05)``), so the input is raw grey in
[0, 1] and brightness / contrast differences between cameras drop out.

Inference: :func:`classify_tiles` cuts an image into the centred grid of
``tile_px`` tiles (see :func:`tile_grid`) and returns crack probabilities; it
is jittable and ``vmap``-able. Pass either the nnx module or the pair
``(graphdef, state)`` from :func:`split_model` (a pytree whose graphdef part
has no leaves, so ``jax.vmap(classify_tiles, in_axes=(None, 0))`` works).
The shipped weights are ``crack_cnn.npz`` beside this module (package data).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

TILE_PX = 32
DEFAULT_WEIGHTS = Path(os.environ.get("UAVJAX_CNN_WEIGHTS", Path(__file__).with_name("crack_cnn.npz")))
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
    """Load a model saved by :func:`save_model` (default: the shipped ``crack_cnn.npz`` beside this module)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(f"CNN weights not found: {path} (train with `uavjax cnn train`)")
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(bytes(data.pop("__meta__")).decode())
    # Built abstractly: a random init would compile one truncated-normal program per weight shape
    # (~3 s of a warm run on a 2-core CPU) only to be overwritten.
    model = nnx.eval_shape(lambda: CrackCNN(meta["tile_px"], tuple(meta["widths"]), meta["hidden"], rngs=nnx.Rngs(0)))
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    for key, var in flat:
        name = "/".join(str(k) for k in key)
        if name not in data:
            raise ValueError(f"{path}: missing array {name!r}")
        if data[name].shape != _var_value(var).shape:
            raise ValueError(f"{path}: {name!r} has shape {data[name].shape}, expected {_var_value(var).shape}")
        var.set_value(jax.device_put(data[name]))  # not jnp.asarray: a staging program per shape
    if any(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(nnx.state(model))):
        raise ValueError(f"{path}: the model has state that the weights file does not hold")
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


def update_meta(path: str | Path, entries: dict) -> Path:
    """Rewrite the weights file ``path`` with ``entries`` merged into its metadata (arrays unchanged)."""
    path = Path(path)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(bytes(data["__meta__"]).decode())
    meta.update(entries)
    data["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **data)
    tmp.replace(path)
    return path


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
