"""Training tiles mined from the mission's own captures, its false alarms as hard negatives.

The CNN's false alarms in the mission fall on rendered walls as the mission's camera frames them
(brick joints, edges, the ground line, at the route's stand-offs and angles), which the training
tiles' random views show rarely. Mining flies the inspections of worlds of their own seed (neither
the detection rule's training worlds nor the evaluation worlds: ``sweeps/mine_training.toml``),
renders every capture again (:class:`uavjax.experiments.imagelog.Renderer`), cuts the classifier's
tile grid, labels each tile from the rendered crack coverage by the training rule
(:func:`uavjax.perception.cnn.dataset.label_from_coverage`) and keeps

- every crack tile,
- every clean tile whose probability reaches ``min_prob`` (the hard negatives),
- as many other clean tiles again, drawn at random (so the set is not hard cases only).

``uavjax cnn mine`` writes them to an npz that ``uavjax cnn train --mined`` mixes into training.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from uavjax.experiments import imagelog
from uavjax.experiments.rule import fly_inspections
from uavjax.experiments.sweepfile import Plan
from uavjax.perception.cnn.dataset import label_from_coverage
from uavjax.perception.cnn.network import CrackCNN, cut_tiles


def frame_tiles(image: np.ndarray, crack_cov: np.ndarray, tile_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Tiles ``(N*T, t, t)`` of frames ``(N, H, W)`` on the classifier's grid and their labels ``(N*T,)``
    (1 crack, 0 clean, -1 ambiguous), in the row-major tile order of the classifier's probabilities."""
    t = tile_px
    tiles = np.asarray(cut_tiles(image, t)).reshape((-1, t, t))
    cov = np.asarray(cut_tiles(crack_cov, t)).reshape((-1, t * t))
    return tiles, np.asarray(label_from_coverage(cov.sum(-1), cov.max(-1)))


def select_tiles(label: np.ndarray, prob: np.ndarray, min_prob: float, rng: np.random.Generator):
    """Which tiles ``(N,)`` a frame set keeps, and which of them are hard negatives ``(N,)`` bool each:
    every crack tile, every clean tile at ``prob >= min_prob``, and as many other clean tiles at random."""
    hard = (label == 0) & (prob >= min_prob)
    easy = np.nonzero((label == 0) & ~hard)[0]
    keep = (label == 1) | hard
    keep[rng.choice(easy, size=min(len(easy), int(hard.sum())), replace=False)] = True
    return keep, hard


def mine_tiles(
    plan: Plan,
    worlds: Sequence[int],
    chunk: int,
    model: CrackCNN,
    min_prob: float = 0.5,
    seed: int = 0,
    progress: bool = True,
    flights: str | Path | None = None,
) -> dict[str, np.ndarray]:
    """The mined tiles of the inspections of ``worlds`` under ``model``.

    Returns ``tiles (N, t, t)`` uint8 (the 8-bit frame the camera quantises to), ``label (N,)``
    int8, ``prob (N,)`` float32 (``model``'s), ``hard (N,)`` bool (a clean tile at >= ``min_prob``),
    ``world (N,)`` int32. ``flights``: a pickle of the flown inspections, as ``uavjax cnn rule --flights``.
    """
    chunks = fly_inspections(plan, worlds, chunk, progress=progress, cache=flights)
    renderer = imagelog.Renderer(plan.cfg, model)
    rng = np.random.default_rng(seed)
    t = renderer.tile_px
    # Each list starts with an empty array of its dtype, so a set without captures concatenates too.
    keep = dict(
        tiles=[np.zeros((0, t, t), np.uint8)],
        label=[np.zeros(0, np.int8)],
        prob=[np.zeros(0, np.float32)],
        hard=[np.zeros(0, bool)],
        world=[np.zeros(0, np.int32)],
    )
    n_worlds = sum(len(c["worlds"]) for c in chunks)
    bar = tqdm(total=n_worlds, desc="mine captures", unit=" worlds", disable=not progress)
    for c in chunks:
        for w, world in enumerate(c["worlds"]):
            fr = renderer.frames(imagelog.world_of(c["params"], w), imagelog.world_of(c["caps"], w))
            bar.update(1)
            if len(fr["slots"]) == 0:
                continue
            tiles, label = frame_tiles(fr["image"], fr["crack_cov"], t)
            prob = np.asarray(fr["probs"], np.float32).reshape(-1)
            sel, hard = select_tiles(label, prob, min_prob, rng)
            keep["tiles"].append(imagelog.to_png_u8(tiles[sel]))
            keep["label"].append(label[sel].astype(np.int8))
            keep["prob"].append(prob[sel])
            keep["hard"].append(hard[sel])
            keep["world"].append(np.full(int(sel.sum()), world, np.int32))
    bar.close()
    return {k: np.concatenate(v) for k, v in keep.items()}


def counts(mined: dict[str, np.ndarray]) -> dict[str, int]:
    """Tile counts of a mined set: crack, hard negatives, other clean, worlds."""
    lab, hard = np.asarray(mined["label"]), np.asarray(mined["hard"], bool)
    return dict(
        crack=int((lab == 1).sum()),
        hard_negative=int(hard.sum()),
        other_clean=int(((lab == 0) & ~hard).sum()),
        worlds=int(len(np.unique(mined["world"]))),
    )
