"""Real training photographs: tiles cut by each set's rule, split by photograph, threshold choice."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from uavjax.perception.cnn import realdata
from uavjax.perception.cnn.dataset import real_min_crack_px


def _write_sets(root, rng):
    """A miniature real_cracks_train: 6 masked photographs and 8 + 8 labelled patches."""
    dc = root / "deepcrack"
    (dc / "images").mkdir(parents=True)
    (dc / "masks").mkdir()
    rows = []
    for i in range(6):
        img = rng.integers(60, 200, (192, 288, 3), dtype=np.uint8)
        mask = np.zeros((192, 288), np.uint8)
        mask[100:103, 10:200] = 255  # a horizontal crack 3 px wide
        cv2.imwrite(str(dc / "images" / f"train_{i}.jpg"), img)
        cv2.imwrite(str(dc / "masks" / f"train_{i}.png"), mask)
        rows.append({"image": f"train_{i}.jpg", "mask": f"train_{i}.png", "split": "train"})
    with open(dc / "index.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=["image", "mask", "split"])
        wr.writeheader()
        wr.writerows(rows)
    for name, (h, w) in (("brickwork", (227, 227)), ("plaster_pavement", (170, 227))):
        d = root / name
        (d / "images").mkdir(parents=True)
        rows = []
        for i in range(16):
            lab = i % 2
            f = f"{'crack' if lab else 'nocrack'}_{i:05d}.jpg"
            cv2.imwrite(str(d / "images" / f), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
            rows.append({"image": f, "label_crack": lab, "pixel_identical_to": "x.jpg" if i == 15 else ""})
        with open(d / "labels.csv", "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=["image", "label_crack", "pixel_identical_to"])
            wr.writeheader()
            wr.writerows(rows)


def test_tiles_follow_each_sets_rule_and_photographs_never_straddle_the_split(tmp_path):
    _write_sets(tmp_path, np.random.default_rng(0))
    tr, va = realdata.load_real_tiles(tmp_path, 32, val_frac=0.3, seed=0)
    both = [tr, va]
    assert tr.tiles.shape[1:] == (32, 32) and tr.tiles.dtype == np.float32
    assert 0.0 <= min(t.tiles.min() for t in both) and max(t.tiles.max() for t in both) <= 1.0
    assert not set(tr.photo) & set(va.photo) and len(va) > 0
    # DeepCrack, per photograph (192 x 288, a crack 3 px tall along x = 10..199 at y = 100..102):
    # 48 px: 4 x 6 tiles, 5 crossed (the last holds 8 x 3 = 24 >= 15 crack pixels); 64 px: 3 x 4
    # tiles, 4 crossed (24 >= 20); 96 px: 2 x 3 tiles, 2 crossed and one ambiguous (24 < 30), left out.
    assert realdata.MASK_TILE_PX == (48, 64, 96)
    assert [real_min_crack_px(s) for s in realdata.MASK_TILE_PX] == [15, 20, 30]
    dc = [t.take(t.source == 0) for t in both]
    assert sum(len(np.unique(t.photo)) for t in dc) == 6
    assert sum(len(t) for t in dc) == 6 * (24 + 12 + 5)
    assert sum(int((t.label == 1).sum()) for t in dc) == 6 * (5 + 4 + 2)
    # Patches: a crack patch gives one tile, a clean one its crop and 2 sizes x 5 clean sub-crops;
    # the pixel-identical image (a crack patch) is dropped: 7 crack and 8 clean patches a set.
    for src in (1, 2):
        sets = [t.take(t.source == src) for t in both]
        assert sum(int((t.label == 1).sum()) for t in sets) == 7
        assert sum(int((t.label == 0).sum()) for t in sets) == 8 * (1 + 2 * 5)
    counts = tr.counts()
    assert set(counts) == set(realdata.SETS)


def test_a_missing_folder_is_refused():
    with pytest.raises(FileNotFoundError):
        realdata.load_real_tiles("/nonexistent-folder", 32)


def test_threshold_maximises_balanced_accuracy():
    label = np.array([0, 0, 0, 0, 1, 1, 1, 0, 1, 1])
    prob = np.array([0.1, 0.2, 0.3, 0.35, 0.4, 0.6, 0.7, 0.75, 0.8, 0.9])
    got = realdata.choose_threshold(label, prob)
    grid = np.linspace(0, 1, 1001)
    best = max(0.5 * (((prob > t) & (label == 1)).sum() / 5 + ((prob <= t) & (label == 0)).sum() / 5) for t in grid)
    assert got["balanced_accuracy"] == pytest.approx(best)
    pred = prob > got["threshold"]
    assert 0.5 * (pred[label == 1].mean() + (~pred[label == 0]).mean()) == pytest.approx(best)


def test_train_cli_mixes_real_photographs_and_writes_the_validation_threshold(tmp_path, capsys):
    """A few CPU-mode steps with --real: half of each batch from the photographs' training split,
    the threshold of best balanced accuracy on their validation split in the weights' metadata, the
    cut tiles kept in --real-cache and read back from it."""
    import json

    from uavjax.cli import main
    from uavjax.perception.cnn import network

    real = tmp_path / "real"
    _write_sets(real, np.random.default_rng(1))
    out, cache = tmp_path / "w.npz", tmp_path / "real.npz"
    args = ["cnn", "train", "--steps", "2", "--chunk", "1", "--batch", "8", "--data-tiles", "32", "--test-tiles", "32"]
    args += ["--widths", "4,4,8,8", "--hidden", "8", "--real", str(real), "--real-frac", "0.5"]
    args += ["--real-cache", str(cache), "--out", str(out), "--json"]
    assert main.main(args) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["real_frac"] == 0.5 and res["real_train"]["deepcrack"]["crack"] > 0
    v = network.model_meta(network.load_model(out))["val_real"]
    assert 0.0 <= v["threshold"] <= 1.0 and v["at_threshold"]["threshold"] == v["threshold"]
    assert v["n_tiles"] == v["at_0_5"]["n_crack"] + v["at_0_5"]["n_clean"] > 0
    assert cache.exists()
    # Again from the cache, with tiles mined from mission captures (`cnn mine`'s file) as a third share.
    mined = tmp_path / "mined.npz"
    rng = np.random.default_rng(2)
    lab = np.array([1, 0, 0, 1, 0, 0], np.int8)
    tiles = rng.integers(0, 256, (6, 32, 32), dtype=np.uint8)
    np.savez(mined, tiles=tiles, label=lab, hard=lab == 0, prob=np.ones(6, np.float32), world=np.zeros(6, np.int32))
    more = ["--mined", str(mined), "--mined-frac", "0.25"]
    assert main.main(args[:-5] + ["--real-cache", str(cache), "--out", str(tmp_path / "w2.npz"), *more, "--json"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["real_train"] == res["real_train"]
    assert res["batch_mix"] == dict(rendered=4, real=4, mined=0)
    assert again["batch_mix"] == dict(rendered=3, real=3, mined=2)  # 8 tiles: 2 mined, half the rest real
    assert again["mined"]["tiles"] == 6 and again["mined"]["crack"] == 2 and again["mined"]["hard"] == 4
