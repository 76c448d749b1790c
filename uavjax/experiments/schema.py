"""The results table's columns: per-world metrics, building descriptors, world indices."""

from __future__ import annotations

import numpy as np

from uavjax.world.scene import SHAPES, Scene

#: Columns every ``mission.run_batch`` result has (first in the results table, in this order).
METRICS = (
    "recall",
    "precision",
    "false_alarms",
    "loc_err_median_m",
    "loc_err_p95_m",
    "coverage",
    "coverage_reachable",
    "unreachable_frac",
    "collisions",
    "min_clearance_m",
    "mission_time_s",
    "path_length_m",
    "energy_j",
    "est_pos_rmse_m",
    "nees_mean",
    "diverged",
)
#: Per-world building columns of the results table.
BUILDING_COLUMNS = (
    "building_shape",
    "building_length_m",
    "building_width_m",
    "building_height_m",
    "building_area_m2",
    "building_perimeter_m",
)
#: World index columns of the results table.
INDEX_COLUMNS = ("world", "seed", "setting", "building", "crack_placement", "noise_seed")


def building_columns(scenes: Scene) -> dict[str, np.ndarray]:
    """Per-world building draw: shape name, bounding length/width, height, footprint area and perimeter."""
    xy = np.asarray(scenes.fp_xy_w, np.float64)  # (W, V, 2)
    mask = np.asarray(scenes.fp_mask)
    big = np.where(mask[..., None], xy, np.nan)
    n = mask.sum(-1)
    nxt = np.where(np.arange(xy.shape[1])[None] + 1 < n[:, None], np.arange(xy.shape[1])[None] + 1, 0)
    x1 = np.take_along_axis(xy, nxt[..., None], axis=1)
    cross = xy[..., 0] * x1[..., 1] - x1[..., 0] * xy[..., 1]
    seg = np.linalg.norm(x1 - xy, axis=-1)
    return {
        "building_shape": np.asarray(SHAPES, dtype=object)[np.asarray(scenes.shape)],
        "building_length_m": np.nanmax(big[..., 0], 1) - np.nanmin(big[..., 0], 1),
        "building_width_m": np.nanmax(big[..., 1], 1) - np.nanmin(big[..., 1], 1),
        "building_height_m": np.asarray(scenes.height_m, np.float64),
        "building_area_m2": 0.5 * np.abs(np.where(mask, cross, 0.0).sum(-1)),
        "building_perimeter_m": np.where(mask, seg, 0.0).sum(-1),
    }
