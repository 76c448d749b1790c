"""Sweeps: a TOML file expanded into worlds, run in chunks sharded over devices.

A sweep file holds a mission config (any section of :class:`uavjax.settings.Config`
by its own name, e.g. ``[control.pid] kp = 1.0``) and a ``[sweep]`` table::

    [sweep]
    seed = 0                 # every key below derives from it
    buildings = 4            # building draws (footprint, size)
    crack_placements = 2     # crack draws on each building
    noise_seeds = 2          # sensor / process noise draws
    mode = "grid"            # "grid" | "random"
    samples = 16             # settings drawn in random mode
    rank_by = "loc_err_median_m"   # picks the best / median / worst worlds to record
    record = [0, 5]          # more worlds to record (indices)

    [sweep.axes]             # dotted paths of per-world fields
    "control.pid.kp" = [0.5, 1.0, 2.0]            # grid (or random choice) values
    "control.pid.kd" = {uniform = [0.1, 1.0]}     # random mode only
    "control.pid.ki" = {log_uniform = [1e-5, 1e-2]}

Worlds are settings x buildings x crack placements x noise seeds, in that
order (world ``i`` = ``((s * B + b) * C + c) * N + n``). Each world has its own
validated :class:`Config`, a building key ``fold_in(k_b, b)``, a crack key
``fold_in(fold_in(k_c, b), c)`` and a noise key ``fold_in(fold_in(fold_in(k_n, b), c), n)``
where ``k_b, k_c, k_n`` derive from ``seed``. So noise draws are shared across
settings (paired comparisons), and no world's randomness depends on its
chunk or device: every world gets the same inputs for any chunk size and
device count. The results are then bit-identical for the same chunk size and
device count (so ``--resume`` reproduces an uninterrupted run exactly) and
equal up to float32 rounding otherwise (XLA compiles a different program per
batch shape and partitioning; measured on CPU: <= 1e-5 relative over a 6 s
flight, chaotic flights may amplify it).

Everything is validated before anything runs; errors are
:class:`uavjax.config.ConfigError` naming the dotted path.

Running (:func:`run_sweep`) writes into ``DIR``::

    manifest.json          config, expanded axes, versions, devices, chunk size, timings
    chunks/chunk_00000.npz one per finished chunk (written atomically; --resume skips them)
    results.parquet/.csv   one row per world
    summary.csv            per setting and metric: mean, median, p95, bootstrap 95% CIs
    plots/*.png            see :mod:`uavjax.results`
    recording.rrd          rerun recording of the best, median and worst worlds

Each chunk is padded to the chunk size (a multiple of the local device
count, so one compiled program serves every chunk), its world axis sharded
over a 1-D mesh of the local devices with ``NamedSharding``, and the padding
dropped after.

Multi-host: ``uavjax sweep FILE --out DIR --distributed [HOST:PORT,N,I]`` in
every process (:func:`init_distributed`: ``jax.distributed.initialize()``
with the coordinator address, process count and this process's id given, or
without them from the cluster environment, e.g. SLURM), with ``DIR`` on a
shared file system; from Python, call :func:`init_distributed` before
:func:`run_sweep`. Each
process then runs chunks ``k`` with ``k % process_count == process_index`` on
its own local devices (the chunks are independent; no collective crosses
hosts), a barrier waits for all, and process 0 assembles the results,
summary, plots and recording. ``--resume`` works the same way.
"""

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
