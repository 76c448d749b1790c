"""Re-make a finished sweep's summary and plots from its results table (``uavjax report``)."""

from __future__ import annotations

from pathlib import Path

from uavjax.experiments.plots import make_plots
from uavjax.experiments.results import read_table, write_statistics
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
    reference = int(manifest.get("sweep", {}).get("reference", 0))
    summary, written = write_statistics(df, out, [a["path"] for a in axes], seed, reference)
    mode = manifest.get("sweep", {}).get("mode", "grid")
    written += make_plots(df, summary, axes, out / "plots", mode=mode, seed=seed)
    return written
