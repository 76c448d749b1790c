"""Crack CNN: shipped weights, functional inference under jit/vmap, metrics, real-photo evaluation."""

import json
import math
import os
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.cli import cnn
from uavjax.perception.cnn import dataset, evaluation, network, training
from uavjax.world import facade

# Held-out accuracy the shipped weights must reach on fresh rendered tiles (no motion blur, so the
# test compiles quickly). models/MODEL_CARD.md gives the full-size figure (94.8% on 2637 labelled
# tiles); this bound sits ~3 standard errors below it for the ~300 labelled tiles drawn here.
MIN_HELDOUT_ACCURACY = 0.90


@pytest.fixture(scope="module")
def model():
    return network.load_model()


def _assert_accuracy_is_the_confusion_diagonal(m: dict) -> None:
    """``accuracy``, ``n_crack`` / ``n_clean`` agree with the confusion matrix ``[[tn, fp], [fn, tp]]``."""
    (tn, fp), (fn, tp) = m["confusion"]
    assert (m["n_crack"], m["n_clean"]) == (fn + tp, tn + fp)
    assert m["accuracy"] == pytest.approx((tn + tp) / (tn + fp + fn + tp))


def test_shipped_weights_load_small_and_described(model):
    path = network.DEFAULT_WEIGHTS
    assert path.exists() and path.stat().st_size < 3_000_000
    assert 10_000 < network.n_params(model) < 200_000
    assert model.tile_px == network.TILE_PX
    card = (Path(__file__).resolve().parents[3] / "models" / "MODEL_CARD.md").read_text()
    assert "uavjax cnn train" in card
    meta = network.model_meta(model)
    assert meta["steps"] > 0
    _assert_accuracy_is_the_confusion_diagonal(meta["test"])


def test_heldout_rendered_accuracy(model):
    sampler = jax.jit(lambda k: dataset.sample_tiles(k, 256, motion_blur=False))
    key = jax.random.PRNGKey(424242 + dataset.TEST_SEED_OFFSET)  # never drawn in training
    chunk_keys = jax.random.split(key, 2)
    parts = [sampler(k) for k in chunk_keys]
    # each tile's material is its world's wall look, as the key-only lookup finds it
    for k, p in zip(chunk_keys, parts, strict=True):
        want = jax.vmap(dataset._tile_material)(jax.random.split(k, 256))
        np.testing.assert_array_equal(np.asarray(p.material), np.asarray(want))
    tiles = np.concatenate([np.asarray(p.tiles) for p in parts])
    label = np.concatenate([np.asarray(p.label) for p in parts])
    probs = np.asarray(jax.jit(network.predict_tiles)(network.split_model(model), jnp.asarray(tiles)))
    sel = label >= 0
    m = evaluation.binary_metrics(label[sel], probs[sel])
    assert m["n_crack"] >= 60 and m["n_clean"] >= 60
    assert m["accuracy"] >= MIN_HELDOUT_ACCURACY, m


def test_classify_tiles_jit_vmap_matches_unbatched(model):
    rng = np.random.default_rng(0)
    imgs = rng.uniform(0.2, 0.8, (3, 100, 140)).astype(np.float32)
    imgs[1, 40:42, :] = 0.05  # a dark line through one image
    params = network.split_model(model)
    batched = jax.jit(jax.vmap(network.classify_tiles, in_axes=(None, 0)))(params, jnp.asarray(imgs))
    assert batched.shape == (3, 100 // 32, 140 // 32)
    for i in range(3):
        single = network.classify_tiles(model, jnp.asarray(imgs[i]))
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), atol=1e-5)
    # the tile grid is centred; tile (r, c) is exactly what predict_tiles sees
    nh, nw, y0, x0 = network.tile_grid(100, 140, 32)
    assert (nh, nw, y0, x0) == (3, 4, 2, 6)
    t = imgs[1, y0 + 32 : y0 + 64, x0 + 64 : x0 + 96]
    p = network.predict_tiles(model, jnp.asarray(t[None]))
    np.testing.assert_allclose(float(p[0]), float(batched[1, 1, 2]), atol=1e-5)
    c = network.tile_centers_px(100, 140, 32)
    np.testing.assert_allclose(c[1, 2], [x0 + 2.5 * 32, y0 + 1.5 * 32])
    # a larger cut tile is resampled to the model's size
    assert network.classify_tiles(params, jnp.asarray(imgs[0]), 64).shape == (1, 2)


def test_save_load_roundtrip(model, tmp_path):
    path = network.save_model(model, tmp_path / "w.npz", {"note": "x"})
    m2 = network.load_model(path)
    x = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (4, 32, 32)), jnp.float32)
    np.testing.assert_allclose(np.asarray(m2(x)), np.asarray(model(x)), atol=1e-6)
    assert network.model_meta(m2)["note"] == "x"
    with pytest.raises(FileNotFoundError):
        network.load_model(tmp_path / "missing.npz")


def test_mission_rule_metadata_written_and_read(model, tmp_path):
    from uavjax.mission import hooks
    from uavjax.perception import localise

    path = network.save_model(model, tmp_path / "w.npz", {"note": "x"})
    assert hooks.detection_rule(network.load_model(path)) == localise.FALLBACK_RULE
    assert hooks.detection_rule(None) == localise.FALLBACK_RULE  # the truth_mask classifier
    network.update_meta(path, {"mission_rule": {"threshold": 0.97, "min_votes": 3.0, "min_captures": 2.0}})
    m2 = network.load_model(path)
    assert hooks.detection_rule(m2) == (0.97, 3.0, 2.0)
    assert network.model_meta(m2)["note"] == "x"  # the rest of the metadata kept
    x = jnp.asarray(np.random.default_rng(0).random((4, model.tile_px, model.tile_px), np.float32))
    np.testing.assert_array_equal(model(x), m2(x))  # the weights untouched


def test_widen_model_keeps_the_function_and_trains_the_new_channels(model, tmp_path, capsys):
    """Widening the shipped model gives the same logits on random tiles; the new channels are live
    (non-zero gradients reach their weights); narrower sizes are refused, through the CLI naming them."""
    from flax import nnx

    wide = network.widen_model(model, (20, 40, 72, 100), 72, seed=1)
    x = jax.random.uniform(jax.random.PRNGKey(3), (16, network.TILE_PX, network.TILE_PX))
    np.testing.assert_allclose(np.asarray(wide(x)), np.asarray(model(x)), atol=1e-5)
    assert wide.widths == (20, 40, 72, 100) and wide.fc.out_features == 72
    graphdef, params = nnx.split(wide, nnx.Param)
    grads = jax.grad(lambda p: jnp.sum(nnx.merge(graphdef, p)(x) ** 2))(params)
    g = nnx.to_pure_dict(grads)
    # the new hidden units reach the logit; the new conv channels feed the next layer
    assert float(jnp.max(jnp.abs(g["out"]["kernel"][model.fc.out_features :]))) > 0.0
    assert float(jnp.max(jnp.abs(g["c4"]["kernel"][..., model.widths[2] :, :]))) > 0.0
    with pytest.raises(ValueError, match="widths"):
        network.widen_model(model, (8, 32, 64, 96), 64)
    with pytest.raises(ValueError, match="hidden"):
        network.widen_model(model, model.widths, 32)
    args = ["cnn", "train", "--init", str(network.DEFAULT_WEIGHTS), "--widths", "8,32,64,96", "--steps", "1"]
    assert cnn.main(args + ["--out", str(tmp_path / "w.npz")]) == 2
    assert "widths" in capsys.readouterr().err and not (tmp_path / "w.npz").exists()


def test_train_cli_sizes_a_new_model_and_rejects_bad_widths(tmp_path, capsys):
    """A few CPU-mode steps through the CLI: the weights file holds the requested layer sizes
    and loads back; a malformed --widths or --brick-frac is refused naming the option."""
    out = tmp_path / "small.npz"
    args = ["cnn", "train", "--steps", "2", "--chunk", "1", "--batch", "8", "--data-tiles", "32"]
    args += ["--test-tiles", "32", "--widths", "4,4,8,8", "--hidden", "8", "--out", str(out), "--json"]
    cache = tmp_path / "data.npz"
    assert cnn.main(args + ["--brick-frac", "1", "--data-cache", str(cache)]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["steps"] == 2
    _assert_accuracy_is_the_confusion_diagonal(res["test"])
    assert res["brick_frac"] == 1.0 and network.model_meta(network.load_model(out))["brick_frac"] == 1.0
    assert res["test"]["n_crack"] + res["test"]["n_clean"] > 0
    with pytest.raises(ValueError, match="brick_frac"):  # a cache rendered with another mix is refused
        training.train(steps=1, chunk=1, batch=8, data_tiles=32, data_cache=cache, test_tiles=32, progress=False)
    m = network.load_model(out)
    assert m.widths == (4, 4, 8, 8) and m.fc.out_features == 8
    assert network.n_params(m) < network.n_params(network.load_model())
    for bad in ("8,16,32", "8,16,x,48", "8,0,32,48"):
        with pytest.raises(SystemExit):
            cnn.main(["cnn", "train", "--widths", bad])
        assert "--widths" in capsys.readouterr().err
    for bad in ("1.5", "-0.1", "nan", "x"):
        with pytest.raises(SystemExit):
            cnn.main(["cnn", "train", "--brick-frac", bad])
        assert "--brick-frac" in capsys.readouterr().err


def test_material_mix_keys_set_the_brick_share():
    """The training-only mix draws the asked share of brick worlds from distinct keys; without it
    about a quarter of the worlds are brick (walls.wall_look's mix, kept for the mission)."""
    brick = facade.KINDS.index("brick")
    key = jax.random.PRNGKey(5)
    for frac in (0.0, 0.5, 1.0):
        keys = dataset.material_mix_keys(key, 64, frac)
        mat = np.asarray(jax.vmap(dataset._tile_material)(keys))
        assert (mat == brick).sum() == round(64 * frac)
        assert len({tuple(k) for k in np.asarray(keys).tolist()}) == 64
    natural = np.asarray(jax.vmap(dataset._tile_material)(jax.random.split(key, 2000)))
    assert 0.2 < (natural == brick).mean() < 0.3


def test_by_material_hand_computed():
    n = 6
    z = np.zeros(n)
    tb = dataset.TileBatch(
        tiles=np.zeros((n, 2, 2)),
        label=np.array([1, 0, 1, 0, -1, 1]),
        cov_sum=z,
        cov_peak=z,
        width_px=z,
        width_m=z,
        gsd_m=z,
        standoff_m=z,
        material=np.array([3, 3, 3, 0, 0, 0]),
    )
    m = evaluation.by_material(tb, np.array([0.9, 0.8, 0.1, 0.2, 0.9, 0.7]))
    assert set(m) == {"board_concrete", "brick"}
    assert m["brick"]["accuracy"] == 1 / 3 and m["brick"]["n_crack"] == 2 and m["brick"]["n_clean"] == 1
    assert m["board_concrete"]["accuracy"] == 1.0 and m["board_concrete"]["n_crack"] == 1


def test_eval_help_states_the_tile_rules(capsys):
    """`cnn eval --help` prints both labelling rules as written (argparse does not %-format a
    description, so a doubled '%%' would be printed as it is)."""
    with pytest.raises(SystemExit):
        cnn.main(["cnn", "eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "a pixel >= 30% covered" in text and "%%" not in text
    assert "ceil(20 * tile / 64)" in text and "ambiguous and left out" in text


def test_binary_metrics_hand_computed():
    y = np.array([1, 1, 1, 0, 0, 0, 0, 1])
    p = np.array([0.9, 0.6, 0.2, 0.1, 0.7, 0.3, 0.0, 0.5])
    m = evaluation.binary_metrics(y, p)
    # tp=3 (0.9, 0.6, 0.5), fn=1, fp=1 (0.7), tn=3
    assert m["confusion"] == [[3, 1], [1, 3]]
    assert m["accuracy"] == 6 / 8 and m["precision"] == 0.75 and m["recall"] == 0.75
    assert math.isclose(m["f1"], 0.75)
    assert dataset.real_min_crack_px(64) == 20 and dataset.real_min_crack_px(32) == 10


def _real_root():
    root = os.environ.get("UAVJAX_REAL_CRACKS")
    if not root or not Path(root).is_dir():
        pytest.skip("UAVJAX_REAL_CRACKS not set or not a folder")
    return Path(root)


@pytest.mark.parametrize("subset", ["masonry", "crackforest"])
def test_real_photo_eval_cli(subset, capsys):
    root = _real_root() / subset
    if not (root / "images").is_dir():
        pytest.skip(f"{root} has no images/")
    n_img, tile = 6, 32
    rc = cnn.main(
        [
            "cnn",
            "eval",
            "--images",
            str(root / "images"),
            "--masks",
            str(root / "masks"),
            "--tile",
            str(tile),
            "--max-images",
            str(n_img),
            "--json",
        ]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("accuracy", "precision", "recall", "f1", "n_crack", "n_clean", "confusion"):
        assert k in res
    # the tile labels follow the stated rule, recomputed here from the masks
    files = sorted(p for p in (root / "images").iterdir() if p.suffix.lower() in dataset.IMAGE_EXTS)[:n_img]
    n_crack = n_clean = 0
    for f in files:
        img = cv2.imread(str(f))
        m = cv2.imread(str(root / "masks" / (f.stem + ".png")), cv2.IMREAD_GRAYSCALE)
        if m.shape != img.shape[:2]:
            m = cv2.resize(m, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
        h, w = m.shape
        y0, x0 = (h - h // tile * tile) // 2, (w - w // tile * tile) // 2
        for r in range(h // tile):
            for c in range(w // tile):
                k = np.count_nonzero(m[y0 + r * tile : y0 + (r + 1) * tile, x0 + c * tile : x0 + (c + 1) * tile])
                n_crack += k >= 10
                n_clean += k == 0
    assert (res["n_crack"], res["n_clean"]) == (n_crack, n_clean)
    assert sum(map(sum, res["confusion"])) == n_crack + n_clean
    _assert_accuracy_is_the_confusion_diagonal(res)
    assert res["n_images"] == n_img


def test_bench_vision_reports_throughput():
    """`uavjax bench --stages vision` prints frames/s and tiles/s rows for the default camera."""
    from uavjax.experiments import bench

    rows = bench.bench_vision(2)
    cam, net = rows
    assert cam["stage"] == "camera" and net["stage"] == "cnn"
    assert (cam["width_px"], cam["height_px"]) == (384, 288)
    assert net["tiles_per_frame"] == 12 * 9
    assert cam["frames_per_bucket"] == (1 if jax.default_backend() == "cpu" else 2)  # as a mission renders
    # The rates are the counts over the timed run (not the compile), frames and tiles alike.
    assert cam["images_per_s"] == pytest.approx(2 / cam["run_s"]) and cam["run_s"] < cam["compile_s"] + cam["run_s"]
    assert net["patches_per_s"] == pytest.approx(2 * 12 * 9 / net["run_s"])
