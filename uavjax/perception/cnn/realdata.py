"""Real photographs for training the crack CNN: tiles from ``real_cracks_train`` (never the evaluation sets).

The folder (by convention ``$UAVJAX_REAL_CRACKS_TRAIN``, laid out like
``shared/data/real_cracks_train``) holds three sets, each read by its own rule, every tile grey
(OpenCV ``BGR2GRAY``, as ``cnn eval`` reads photographs) and resized with ``INTER_AREA`` to the
model's tile size:

- ``deepcrack/`` (pixel masks): tiles of ``MASK_TILE_PX`` sizes cut on a grid and labelled as
  ``cnn eval`` labels photographs (crack: at least :func:`dataset.real_min_crack_px` mask pixels
  at that tile size; clean: none; the rest left out). The photographs' mm per pixel is not
  known, so three scales are cut: 1.5, 2 and 3x downsampling to the 32 px model tile (the
  evaluation cuts 64 px tiles: 2x).
- ``brickwork/`` and ``plaster_pavement/`` (one label per patch): a crack patch gives its
  centred square crop (a crack anywhere in it stays inside); a clean patch also gives sub-crops of
  ``PATCH_SUBCROP_PX`` at its corners and centre, which are clean too: clean brick and plaster at
  the scales the evaluation cuts (mortar joints and brick edges are the usual false alarms).
  Pixel-identical images listed in ``labels.csv`` are dropped.

Every photograph is assigned to the training or the validation split by a hash of its set and
name (``val_frac``), so a photograph's tiles never straddle the splits; the validation split is
where the mission's detection threshold is chosen (:func:`choose_threshold`). A random half of
the tiles is re-encoded as JPEG at quality 30-90 once, at load (JPEG noise augmentation; the
rest of the augmentation runs per batch in training).

Licences (each set's README.txt): DeepCrack non-commercial research and education only;
brickwork none stated (research use); plaster_pavement MIT as stated by its host. A model trained
on them inherits the most restrictive: non-commercial research use.
"""

from __future__ import annotations

import csv
import hashlib
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uavjax.perception.cnn.dataset import real_min_crack_px

ENV = "UAVJAX_REAL_CRACKS_TRAIN"
MASK_TILE_PX = (48, 64, 96)
PATCH_SUBCROP_PX = (64, 112)
SETS = ("deepcrack", "brickwork", "plaster_pavement")


@dataclass
class RealTiles:
    """Labelled real tiles: ``tiles (N, m, m)`` float32 in [0, 1], ``label (N,)`` int 0/1, ``source (N,)``
    index into :data:`SETS`, ``photo (N,)`` index of the photograph within the load."""

    tiles: np.ndarray
    label: np.ndarray
    source: np.ndarray
    photo: np.ndarray

    FIELDS = ("tiles", "label", "source", "photo")

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def take(self, sel) -> RealTiles:
        return RealTiles(self.tiles[sel], self.label[sel], self.source[sel], self.photo[sel])

    def counts(self) -> dict[str, dict[str, int]]:
        """Crack / clean tiles per set."""
        out = {}
        for i, name in enumerate(SETS):
            m = self.source == i
            out[name] = {"crack": int(np.sum(self.label[m] == 1)), "clean": int(np.sum(self.label[m] == 0))}
        return out


def _is_val(set_name: str, image: str, val_frac: float) -> bool:
    h = hashlib.sha256(f"{set_name}/{image}".encode()).digest()
    return int.from_bytes(h[:4], "little") / 2**32 < val_frac


def _grey(path: Path) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _resize(tile: np.ndarray, m: int) -> np.ndarray:
    import cv2

    return tile if tile.shape[0] == m else cv2.resize(tile, (m, m), interpolation=cv2.INTER_AREA)


def _mask_tiles(grey: np.ndarray, mask: np.ndarray, m: int):
    """(tile, label) of the grid tiles at every :data:`MASK_TILE_PX` size (ambiguous ones left out)."""
    out = []
    h, w = grey.shape
    for t in MASK_TILE_PX:
        need = real_min_crack_px(t)
        for y in range(0, h - t + 1, t):
            for x in range(0, w - t + 1, t):
                n = int(np.count_nonzero(mask[y : y + t, x : x + t]))
                if n >= need or n == 0:
                    out.append((_resize(grey[y : y + t, x : x + t], m), int(n >= need)))
    return out


def _patch_tiles(grey: np.ndarray, label: int, m: int):
    """(tile, label): the centred square crop; for a clean patch also corner and centre sub-crops."""
    h, w = grey.shape
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    out = [(_resize(grey[y0 : y0 + s, x0 : x0 + s], m), label)]
    if label == 0:
        for t in PATCH_SUBCROP_PX:
            if t > s:
                continue
            for y, x in ((0, 0), (0, w - t), (h - t, 0), (h - t, w - t), ((h - t) // 2, (w - t) // 2)):
                out.append((_resize(grey[y : y + t, x : x + t], m), 0))
    return out


def _jpeg_noise(tiles: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    import cv2

    out = tiles.copy()
    for i in np.nonzero(rng.uniform(size=len(tiles)) < 0.5)[0]:
        q = int(rng.integers(30, 91))
        ok, buf = cv2.imencode(".jpg", tiles[i], [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out[i] = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


def load_real_tiles(
    root: str | Path, model_tile_px: int, val_frac: float = 0.15, seed: int = 0, progress: bool = False
) -> tuple[RealTiles, RealTiles]:
    """``(train, val)`` tiles of the training photographs under ``root`` at the model's tile size.

    A set missing from ``root`` is skipped with a warning; an empty ``root`` raises ``FileNotFoundError``.
    """
    from tqdm.auto import tqdm

    root = Path(root)
    rng = np.random.default_rng(seed)
    parts: dict[bool, list] = {False: [], True: []}
    photo = 0
    jobs = []
    for si, name in enumerate(SETS):
        d = root / name
        if not d.is_dir():
            print(f"warning: {d} not found, skipped", file=sys.stderr)
            continue
        if name == "deepcrack":
            with open(d / "index.csv") as fh:
                for r in csv.DictReader(fh):
                    jobs.append((si, name, d / "images" / r["image"], d / "masks" / r["mask"], None))
        else:
            with open(d / "labels.csv") as fh:
                for r in csv.DictReader(fh):
                    if r.get("pixel_identical_to"):
                        continue
                    jobs.append((si, name, d / "images" / r["image"], None, int(r["label_crack"])))
    if not jobs:
        raise FileNotFoundError(f"{root}: none of {', '.join(SETS)} found")
    for si, name, img_path, mask_path, label in tqdm(jobs, desc="real tiles", unit=" photos", disable=not progress):
        grey = _grey(img_path)
        if grey is None:
            continue
        if mask_path is not None:
            mask = _grey(mask_path)
            if mask is None:
                continue
            pairs = _mask_tiles(grey, mask, model_tile_px)
        else:
            pairs = _patch_tiles(grey, label, model_tile_px)
        val = _is_val(name, img_path.name, val_frac)
        parts[val].extend((t, lab, si, photo) for t, lab in pairs)
        photo += 1

    def pack(rows) -> RealTiles:
        if not rows:
            return RealTiles(np.zeros((0, model_tile_px, model_tile_px), np.float32), *(np.zeros(0, int),) * 3)
        t, lab, src, ph = zip(*rows, strict=True)
        u8 = _jpeg_noise(np.stack(t).astype(np.uint8), rng)
        return RealTiles(u8.astype(np.float32) / 255.0, np.asarray(lab), np.asarray(src), np.asarray(ph))

    return pack(parts[False]), pack(parts[True])


def choose_threshold(label: np.ndarray, prob: np.ndarray, weight: np.ndarray | None = None) -> dict:
    """The probability threshold with the best (weighted) balanced accuracy on validation tiles.

    Returns ``threshold`` and its ``balanced_accuracy``, ``tpr``, ``fpr``; candidates are the
    distinct probabilities (the midpoint between neighbours).
    """
    label = np.asarray(label).astype(bool)
    prob = np.asarray(prob, np.float64)
    w = np.ones_like(prob) if weight is None else np.asarray(weight, np.float64)
    order = np.argsort(-prob)
    p, y, ww = prob[order], label[order], w[order]
    tp = np.cumsum(ww * y)
    fp = np.cumsum(ww * ~y)
    pos, neg = max(tp[-1], 1e-12), max(fp[-1], 1e-12)
    bal = 0.5 * (tp / pos + 1.0 - fp / neg)
    last = np.r_[p[1:] != p[:-1], True]  # a threshold just below p[i] takes every tile down to i
    i = int(np.argmax(np.where(last, bal, -np.inf)))
    thr = 0.5 * (p[i] + p[i + 1]) if i + 1 < len(p) else p[i] * 0.5
    return dict(threshold=float(thr), balanced_accuracy=float(bal[i]), tpr=float(tp[i] / pos), fpr=float(fp[i] / neg))


__all__ = ["ENV", "RealTiles", "choose_threshold", "load_real_tiles"]
