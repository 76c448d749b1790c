"""Sweep results: the per-world table, grouped statistics with bootstrap CIs, plots.

Files in a sweep directory ``DIR``:

- ``results.parquet`` / ``results.csv``: one row per world: ``world``, ``seed``
  (the sweep seed), ``setting``, ``building``, ``crack_placement``,
  ``noise_seed``, the swept values (column named by the dotted path), the
  building draw (``building_shape``, ``building_length_m``, ...), then every
  metric column of ``mission.run_batch``.
- ``summary.csv``: one row per setting and metric: the swept values, ``n``
  (worlds), ``n_valid`` (finite values), ``mean``, ``mean_lo``/``mean_hi``,
  ``median``, ``median_lo``/``median_hi`` (bootstrap percentile CIs,
  seeded), ``p95``, ``std``.
- ``plots/``: ``loc_err_cdf.png`` (CDF of the localisation error per
  setting), ``<metric>_vs_<axis>.png`` (mean and CI against each swept
  axis), ``heatmap_<a>__<b>.png`` (two-axis grids), ``rates.png`` (coverage
  and collision rate per setting).
"""

from __future__ import annotations

from pathlib import Path

from uavjax.experiments.plots import make_plots
from uavjax.experiments.results import read_table, summarize, write_summary
from uavjax.experiments.runner import read_manifest

# --------------------------------------------------------------------------------------------------
# Report


def report(out_dir: str | Path) -> list[Path]:
    """Re-make ``summary.csv`` and the plots of a sweep directory from its saved results."""

    out = Path(out_dir)
    manifest = read_manifest(out)
    df = read_table(out)
    axes = manifest.get("axes", [])
    seed = int(manifest.get("seed", 0))
    summary = summarize(df, [a["path"] for a in axes], seed=seed)
    written = [write_summary(summary, out)]
    mode = manifest.get("sweep", {}).get("mode", "grid")
    written += make_plots(df, summary, axes, out / "plots", mode=mode, seed=seed)
    return written
