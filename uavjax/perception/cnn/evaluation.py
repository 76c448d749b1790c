"""Scoring the crack CNN: binary metrics, breakdowns by crack size and material, held-out sets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from uavjax.perception.cnn.dataset import (
    LABEL_CLEAN_COV,
    TileBatch,
    _tile_stats,
    label_from_coverage,
    real_min_crack_px,
    real_photo_tiles,
    sample_frames,
    sample_tiles,
)
from uavjax.perception.cnn.network import TILE_PX, CrackCNN, cut_tiles, predict_tiles
from uavjax.world import facade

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
    for i, name in enumerate(facade.KINDS):
        sel = (lab >= 0) & (mat == i)
        if sel.any():
            m = binary_metrics(lab[sel], probs[sel], threshold)
            out[name] = {k: m[k] for k in ("accuracy", "precision", "recall", "f1", "n_crack", "n_clean")}
    return out


def predict_probs(params, tiles: np.ndarray, batch: int = 512) -> np.ndarray:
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


def evaluate_rendered_tiles(
    params, key, n: int = 2048, tile_px: int = TILE_PX, chunk: int = 256, motion_blur: bool = True
):
    """Fresh held-out rendered tiles -> (metrics dict, breakdown dict, TileBatch, probs)."""
    sampler = jax.jit(lambda k: sample_tiles(k, chunk, tile_px, augment=False, motion_blur=motion_blur))
    parts = [sampler(k) for k in jax.random.split(key, max(1, n // chunk))]
    batch = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)
    probs = predict_probs(params, batch.tiles)
    sel = batch.label >= 0
    m = binary_metrics(batch.label[sel], probs[sel])
    m["n_ambiguous"] = int((~sel).sum())
    return m, breakdown(batch, probs), batch, probs


def evaluate_real(
    model: CrackCNN,
    images_dir,
    masks_dir,
    tile_px: int | None = None,
    threshold: float = 0.5,
    max_images: int | None = None,
    progress: bool = False,
) -> dict:
    """Metrics of the model on real photographs with masks (``progress``: a bar over the photographs)."""
    t = model.tile_px if tile_px is None else int(tile_px)
    tiles, labels, n_amb, n_img = real_photo_tiles(images_dir, masks_dir, t, model.tile_px, max_images, progress)
    probs = predict_probs(nnx.split(model), tiles)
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
    probs = predict_probs(nnx.split(model), batch.tiles)
    sel = batch.label >= 0
    res = binary_metrics(batch.label[sel], probs[sel], threshold)
    res.update(source="rendered frames", n_frames=int(len(tiles) * chunk), n_ambiguous=int((~sel).sum()), tile_px=t)
    res.update(breakdown(batch, probs, threshold))
    return res
