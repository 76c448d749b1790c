"""Re-make a finished sweep's summary and plots from its results table (``uavjax report``)."""

from __future__ import annotations

from pathlib import Path

from uavjax.experiments.plots import make_plots
from uavjax.experiments.results import crack_table, read_table, summarize, write_cracks, write_summary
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
    paths = [a["path"] for a in axes]
    cracks = crack_table(df, paths)
    write_cracks(cracks, out)
    reference = int(manifest.get("sweep", {}).get("reference", 0))
    summary = summarize(df, paths, seed=seed, reference=reference, cracks=cracks)
    written = [out / "cracks.parquet", out / "cracks.csv", write_summary(summary, out)]
    mode = manifest.get("sweep", {}).get("mode", "grid")
    written += make_plots(df, summary, axes, out / "plots", mode=mode, seed=seed)
    return written
