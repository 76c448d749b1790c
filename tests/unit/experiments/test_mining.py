"""Mining the mission's captures for training tiles: the tile grid, the labels, the selection."""

import numpy as np

from uavjax.experiments import mining
from uavjax.perception.cnn import network


def test_frame_tiles_follow_the_classifiers_grid_and_the_training_labels():
    h, w, t = 288, 384, 32
    nh, nw, y0, x0 = network.tile_grid(h, w, t)
    image = np.random.default_rng(0).random((2, h, w)).astype(np.float32)
    cov = np.zeros((2, h, w), np.float32)
    cov[0, y0 + 2 * t + 5 : y0 + 2 * t + 15, x0 + 5 * t + 7 : x0 + 5 * t + 9] = 1.0  # 20 px: a crack in (2, 5)
    cov[1, y0 + 3, x0 + t + 3 : x0 + t + 5] = 1.0  # 2 px in (0, 1): neither crack nor clean
    tiles, label = mining.frame_tiles(image, cov, t)
    assert tiles.shape == (2 * nh * nw, t, t) and label.shape == (2 * nh * nw,)
    crack = 2 * nw + 5
    np.testing.assert_array_equal(tiles[crack], image[0, y0 + 2 * t : y0 + 3 * t, x0 + 5 * t : x0 + 6 * t])
    assert label[crack] == 1 and label[nh * nw + 1] == -1
    assert (np.delete(label, [crack, nh * nw + 1]) == 0).all()
    # The classifier's probabilities come in the same order.
    model = network.load_model(None)
    probs = np.asarray(network.classify_tiles(model, image[0])).reshape(-1)
    ref = np.asarray(network.predict_tiles(model, tiles[: nh * nw]))
    np.testing.assert_allclose(probs, ref, atol=1e-5)


def test_selection_keeps_cracks_hard_negatives_and_as_many_other_clean_tiles():
    label = np.array([1, 0, 0, 0, 0, 0, -1, 1, 0, 0])
    prob = np.array([0.9, 0.6, 0.1, 0.2, 0.95, 0.3, 0.99, 0.2, 0.0, 0.4])
    keep, hard = mining.select_tiles(label, prob, 0.5, np.random.default_rng(0))
    np.testing.assert_array_equal(np.nonzero(hard)[0], [1, 4])
    assert keep[[0, 7, 1, 4]].all() and not keep[6]  # cracks and hard ones; never an ambiguous tile
    assert keep.sum() == 6 and (label[keep & ~hard] == 0).sum() == 2  # two other clean ones
    keep_all, _ = mining.select_tiles(label, np.ones(10), 0.5, np.random.default_rng(0))
    np.testing.assert_array_equal(keep_all, label >= 0)  # every clean tile hard: nothing else to draw
