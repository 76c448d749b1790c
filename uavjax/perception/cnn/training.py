"""Training the crack CNN (optax AdamW, cosine schedule) on rendered or cached tiles."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from uavjax.perception.cnn.dataset import TEST_SEED_OFFSET, augment_tiles, label_from_coverage, sample_tiles
from uavjax.perception.cnn.evaluation import binary_metrics, evaluate_rendered_tiles, predict_probs
from uavjax.perception.cnn.network import (
    HIDDEN,
    TILE_PX,
    WIDTHS,
    CrackCNN,
    load_model,
    model_meta,
    n_params,
    save_model,
    widen_model,
)
from uavjax.perception.cnn.realdata import RealTiles, choose_threshold, load_real_tiles

# ----------------------------------------------------------------------------- training


def augment_photos(key, tiles: jax.Array) -> jax.Array:
    """:func:`augment_tiles` plus brightness (+-0.1) and contrast (x0.7..1.3 about the tile mean) jitter."""
    k1, k2, k3 = jax.random.split(key, 3)
    x = augment_tiles(k1, tiles)
    n = x.shape[0]
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    c = jax.random.uniform(k2, (n, 1, 1), minval=0.7, maxval=1.3)
    b = jax.random.uniform(k3, (n, 1, 1), minval=-0.1, maxval=0.1)
    return jnp.clip(mean + c * (x - mean) + b, 0.0, 1.0)


def _real_tiles(real_dir, tile_px: int, seed: int, cache, progress: bool):
    """The photographs' (train, val) tiles, from ``cache`` when it holds them."""
    if cache is not None and Path(cache).exists():
        with np.load(cache) as z:
            parts = [
                RealTiles(z[f"{s}_tiles"], z[f"{s}_label"], z[f"{s}_source"], z[f"{s}_photo"]) for s in ("train", "val")
            ]
            if int(z["tile_px"]) != tile_px:
                raise ValueError(f"real_cache {cache} holds {int(z['tile_px'])} px tiles, not {tile_px}")
        return tuple(parts)
    tr, va = load_real_tiles(real_dir, tile_px, seed=seed, progress=progress)
    if cache is not None:
        arrays = {f"{s}_{f}": getattr(t, f) for s, t in (("train", tr), ("val", va)) for f in RealTiles.FIELDS}
        np.savez(cache, tile_px=tile_px, **arrays)
    return tr, va


def _loss(params, graphdef, tiles, label):
    logits = nnx.merge(graphdef, params)(tiles)
    w = (label >= 0).astype(jnp.float32)
    y = (label == 1).astype(jnp.float32)
    loss = optax.sigmoid_binary_cross_entropy(logits, y)
    return jnp.sum(loss * w) / jnp.maximum(jnp.sum(w), 1.0), (logits, w, y)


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
    real_dir: str | Path | None = None,
    real_frac: float = 0.5,
    real_cache: str | Path | None = None,
    mined: str | Path | None = None,
    mined_frac: float = 0.25,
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

    ``real_dir`` (a folder laid out like ``real_cracks_train``, :mod:`realdata`) mixes real
    photographs into every batch: ``real_frac`` of its tiles are drawn from the photographs'
    training split (with brightness / contrast jitter on top of the rendered tiles'
    augmentation), the rest rendered. After training the photographs' validation split gives the
    threshold of best balanced accuracy, written into the weights' metadata (``val_real``) with the
    validation metrics at 0.5 and at that threshold. ``real_cache``: an npz keeping the cut tiles.

    ``mined`` (an npz of ``uavjax cnn mine``: tiles of the mission's own captures, with its false
    alarms as hard negatives, :mod:`uavjax.experiments.mining`) gives ``mined_frac`` of every batch,
    with the rendered tiles' augmentation; the rest is split between rendered tiles and photographs
    as ``real_frac`` says.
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

    mine = None
    n_mined = 0
    if mined is not None:
        if not 0.0 < mined_frac < 1.0:
            raise ValueError(f"mined_frac must be in (0, 1), got {mined_frac}")
        with np.load(mined) as z:
            if z["tiles"].shape[-1] != tile_px:
                raise ValueError(f"mined tiles {mined} are {z['tiles'].shape[-1]} px, not {tile_px}")
            m_lab = z["label"]
            mine_counts = dict(tiles=int(len(m_lab)), crack=int((m_lab == 1).sum()), hard=int(z["hard"].sum()))
            mine = (jnp.asarray(z["tiles"], jnp.float32) / 255.0, jnp.asarray(z["label"], jnp.int32))
        if not len(mine[1]):
            raise ValueError(f"mined tiles {mined} hold no tile")
        n_mined = max(1, round(batch * mined_frac))

    real_train = real_val = None
    n_real = 0
    if real_dir is not None:
        if not 0.0 < real_frac <= 1.0:
            raise ValueError(f"real_frac must be in (0, 1], got {real_frac}")
        real_train, real_val = _real_tiles(real_dir, tile_px, seed, real_cache, progress)
        n_real = max(1, round((batch - n_mined) * real_frac))  # real_frac of what --mined leaves
    real = None if real_train is None else (jnp.asarray(real_train.tiles), jnp.asarray(real_train.label))

    graphdef, params = nnx.split(model, nnx.Param)
    opt = optax.inject_hyperparams(optax.adamw)(learning_rate=lr, weight_decay=1e-4)
    opt_state = opt.init(params)

    n_rendered = batch - n_real - n_mined

    def one_step(carry, k, data):
        params, opt_state = carry
        k, k_real = jax.random.split(k) if real is not None else (k, None)
        k, k_mine = jax.random.split(k) if mine is not None else (k, None)
        if n_rendered == 0:
            x, lab = jnp.zeros((0, tile_px, tile_px)), jnp.zeros((0,), jnp.int32)
        elif data is None:
            tb = sample_tiles(k, n_rendered, tile_px, augment=True, brick_frac=brick_frac)
            x, lab = tb.tiles, tb.label
        else:
            k1, k2 = jax.random.split(k)
            idx = jax.random.randint(k1, (n_rendered,), 0, data[1].shape[0])
            x, lab = augment_tiles(k2, data[0][idx]), data[1][idx]
        if real is not None:
            k1, k2 = jax.random.split(k_real)
            idx = jax.random.randint(k1, (n_real,), 0, real[1].shape[0])
            xr = augment_photos(k2, real[0][idx])
            x = jnp.concatenate([x, xr])
            lab = jnp.concatenate([lab.astype(jnp.int32), real[1][idx].astype(jnp.int32)])
        if mine is not None:
            k1, k2 = jax.random.split(k_mine)
            idx = jax.random.randint(k1, (n_mined,), 0, mine[1].shape[0])
            x = jnp.concatenate([x, augment_tiles(k2, mine[0][idx])])
            lab = jnp.concatenate([lab.astype(jnp.int32), mine[1][idx]])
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
    # call (measured on a 2-core CPU), so the CPU steps one call at a time; the same keys either way.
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
    val_real = None
    if real_val is not None and len(real_val):
        p_val = predict_probs((graphdef, params), real_val.tiles)
        chosen = choose_threshold(real_val.label, p_val)
        val_real = dict(
            n_tiles=len(real_val),
            counts=real_val.counts(),
            at_0_5=binary_metrics(real_val.label, p_val, 0.5),
            threshold=chosen["threshold"],
            at_threshold=binary_metrics(real_val.label, p_val, chosen["threshold"]),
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
        real_frac=real_frac if real is not None else 0.0,
        real_train=real_train.counts() if real_train is not None else None,
        val_real=val_real,
        mined=dict(mine_counts, frac=mined_frac, file=str(mined)) if mine is not None else None,
        batch_mix=dict(rendered=n_rendered, real=n_real, mined=n_mined),
    )
    if out is not None:
        save_model(model, out, meta)
    return dict(meta, breakdown=bd)
