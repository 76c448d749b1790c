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

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

#: Metrics where larger is better (for picking the best world).
HIGHER_IS_BETTER = frozenset({"recall", "precision", "coverage", "coverage_reachable", "min_clearance_m"})
ERROR_METRIC = "loc_err_median_m"
INDEX_COLUMNS = ("world", "seed", "setting", "building", "crack_placement", "noise_seed")


# --------------------------------------------------------------------------------------------------
# Table


def build_table(plan, chunks: Sequence[dict[str, np.ndarray]]) -> pd.DataFrame:
    """One row per world from the chunks' columns (see the module docstring for the column order)."""
    from uavjax.sweep import BUILDING_COLUMNS, METRICS

    keys = list(chunks[0])
    data = {k: np.concatenate([np.asarray(c[k]) for c in chunks]) for k in keys}
    worlds = data.pop("world")
    order = np.argsort(worlds, kind="stable")
    worlds = worlds[order]
    data = {k: v[order] for k, v in data.items()}
    ix = plan.world_index(worlds)
    cols: dict[str, Any] = {
        "world": ix["world"],
        "seed": np.full(len(worlds), plan.seed, np.int64),
        "setting": ix["setting"],
        "building": ix["building"],
        "crack_placement": ix["crack_placement"],
        "noise_seed": ix["noise_seed"],
    }
    for a in plan.axes:
        cols[a.path] = np.asarray([plan.settings[s][a.path] for s in ix["setting"]])
    for k in BUILDING_COLUMNS:
        cols[k] = data.pop(k)
    for k in METRICS:
        cols[k] = data.pop(k)
    cols.update(data)
    df = pd.DataFrame(cols)
    df["building_shape"] = df["building_shape"].astype(str)
    return df


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


def write_table(df: pd.DataFrame, out_dir: str | Path) -> None:
    """``DIR/results.parquet`` and ``DIR/results.csv`` (each written atomically)."""
    out = Path(out_dir)
    _atomic(out / "results.parquet", lambda p: df.to_parquet(p, index=False))
    _atomic(out / "results.csv", lambda p: df.to_csv(p, index=False))


def read_table(out_dir: str | Path) -> pd.DataFrame:
    """The results table of a sweep directory (parquet, else csv)."""
    out = Path(out_dir)
    if (out / "results.parquet").exists():
        return pd.read_parquet(out / "results.parquet")
    if (out / "results.csv").exists():
        return pd.read_csv(out / "results.csv")
    raise FileNotFoundError(f"{out}: no results.parquet or results.csv")


def metric_columns(df: pd.DataFrame, axes: Sequence[str] = ()) -> list[str]:
    """Numeric columns that are neither indices, swept values nor building draws."""
    skip = set(INDEX_COLUMNS) | set(axes)
    return [
        c
        for c in df.columns
        if c not in skip
        and not c.startswith("building_")
        and (pd.api.types.is_numeric_dtype(df[c]) or pd.api.types.is_bool_dtype(df[c]))
    ]


# --------------------------------------------------------------------------------------------------
# Statistics


def bootstrap_ci(
    x: np.ndarray, stat=np.mean, n_boot: int = 2000, ci: float = 0.95, rng: np.random.Generator | None = None
) -> tuple[float, float]:
    """Percentile bootstrap CI of ``stat`` over the finite values of ``x`` (n,).

    ``stat`` takes ``(B, n)`` and an ``axis`` keyword. ``nan`` when no value is finite.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) == 1:
        return float(x[0]), float(x[0])
    block = max(1, 2_000_000 // len(x))
    stats = []
    for start in range(0, n_boot, block):
        b = min(block, n_boot - start)
        idx = rng.integers(0, len(x), size=(b, len(x)))
        stats.append(stat(x[idx], axis=1))
    s = np.concatenate(stats)
    lo, hi = np.quantile(s, [(1 - ci) / 2, 1 - (1 - ci) / 2])
    return float(lo), float(hi)


def describe(x: np.ndarray, rng: np.random.Generator, n_boot: int = 2000, ci: float = 0.95) -> dict[str, float]:
    """Mean, median, p95, std and bootstrap CIs of the finite values of ``x``."""
    x = np.asarray(x, np.float64)
    f = x[np.isfinite(x)]
    out = {"n": int(len(x)), "n_valid": int(len(f))}
    if len(f) == 0:
        nan = math.nan
        return out | dict(
            mean=nan, mean_lo=nan, mean_hi=nan, median=nan, median_lo=nan, median_hi=nan, p95=nan, std=nan
        )
    mlo, mhi = bootstrap_ci(f, np.mean, n_boot, ci, rng)
    dlo, dhi = bootstrap_ci(f, np.median, n_boot, ci, rng)
    return out | {
        "mean": float(f.mean()),
        "mean_lo": mlo,
        "mean_hi": mhi,
        "median": float(np.median(f)),
        "median_lo": dlo,
        "median_hi": dhi,
        "p95": float(np.quantile(f, 0.95)),
        "std": float(f.std(ddof=1)) if len(f) > 1 else 0.0,
    }


def summarize(
    df: pd.DataFrame,
    axes: Sequence[str],
    metrics: Sequence[str] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    ci: float = 0.95,
) -> pd.DataFrame:
    """Statistics per setting (the swept values) and metric, long format.

    Each (setting, metric) gets its own generator seeded by
    ``(seed, setting, metric index)``, so the CIs do not depend on which
    other metrics or settings are summarised.
    """
    axes = list(axes)
    metrics = metric_columns(df, axes) if metrics is None else list(metrics)
    keys = ["setting"] if "setting" in df.columns else []
    keys += axes
    groups = df.groupby(keys, sort=True, dropna=False) if keys else [((), df)]
    rows = []
    for gkey, g in groups:
        gkey = gkey if isinstance(gkey, tuple) else (gkey,)
        gid = int(g["setting"].iloc[0]) if "setting" in g.columns else 0
        for j, m in enumerate(metrics):
            rng = np.random.default_rng(np.random.SeedSequence([seed, gid, j]))
            row = dict(zip(keys, gkey, strict=True))
            row["metric"] = m
            row.update(describe(g[m].to_numpy(np.float64), rng, n_boot, ci))
            rows.append(row)
    return pd.DataFrame(rows)


def write_summary(summary: pd.DataFrame, out_dir: str | Path) -> Path:
    p = Path(out_dir) / "summary.csv"
    _atomic(p, lambda t: summary.to_csv(t, index=False))
    return p


def pick_worlds(df: pd.DataFrame, metric: str = ERROR_METRIC) -> dict[str, int]:
    """The best, median and worst worlds by ``metric`` (non-finite values rank worst)."""
    if df.empty:
        return {}
    v = df[metric].to_numpy(np.float64)
    key = -v if metric in HIGHER_IS_BETTER else v.copy()
    key[~np.isfinite(key)] = np.inf
    order = np.lexsort((df["world"].to_numpy(), key))
    w = df["world"].to_numpy()[order]
    return {"best": int(w[0]), "median": int(w[(len(w) - 1) // 2]), "worst": int(w[-1])}


# --------------------------------------------------------------------------------------------------
# Plots


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _short(path: str) -> str:
    return path.rsplit(".", 1)[-1] if path.count(".") else path


def _label(row: pd.Series | dict, axes: Sequence[str]) -> str:
    if not axes:
        return "all worlds"
    return ", ".join(f"{_short(a)}={row[a]:.3g}" for a in axes)


def _is_log(axis: dict, values: np.ndarray) -> bool:
    if axis.get("kind") == "log_uniform":
        return True
    v = values[np.isfinite(values)]
    return bool(len(v) and v.min() > 0 and v.max() / v.min() > 50)


def _axis_groups(df: pd.DataFrame, axis: dict, max_levels: int = 12) -> tuple[np.ndarray, list[np.ndarray]]:
    """x positions and the row masks of each level of an axis (quantile bins when continuous)."""
    x = df[axis["path"]].to_numpy(np.float64)
    levels = np.unique(x)
    if len(levels) <= max_levels:
        return levels, [x == lv for lv in levels]
    log = _is_log(axis, x)
    t = np.log(x) if log else x
    edges = np.unique(np.quantile(t, np.linspace(0, 1, 9)))
    bins = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    centres, masks = [], []
    for i in range(len(edges) - 1):
        m = bins == i
        if m.any():
            c = np.median(t[m])
            centres.append(np.exp(c) if log else c)
            masks.append(m)
    return np.asarray(centres), masks


def make_plots(
    df: pd.DataFrame,
    summary: pd.DataFrame,
    axes: Sequence[dict],
    out_dir: str | Path,
    metric: str = ERROR_METRIC,
    mode: str = "grid",
    seed: int = 0,
) -> list[Path]:
    """Write the plots (matplotlib Agg) into ``out_dir``; returns their paths.

    Args:
      df: the results table.
      summary: :func:`summarize` of it.
      axes: ``[{"path", "kind", "values"}, ...]`` as in the manifest.
      metric: the error metric of the CDF, axis and heat-map plots.
    """
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [p for p in (_plot_cdf(plt, df, axes, out, metric), _plot_rates(plt, df, axes, out, seed)) if p]
    for a in axes:
        paths.append(_plot_vs_axis(plt, df, a, out, metric, seed))
    grid_axes = [a for a in axes if a.get("kind") == "grid"] if mode == "grid" else []
    for i in range(min(len(grid_axes), 4)):
        for j in range(i + 1, min(len(grid_axes), 4)):
            paths.append(_plot_heatmap(plt, df, grid_axes[i], grid_axes[j], out, metric))
    return paths


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    _atomic(path, lambda t: fig.savefig(t, dpi=110, format="png"))
    plt.close(fig)
    return path


def _settings(df: pd.DataFrame, axes: Sequence[dict]) -> pd.DataFrame:
    cols = ["setting"] + [a["path"] for a in axes]
    return df[cols].drop_duplicates("setting").sort_values("setting")


def _plot_cdf(plt, df, axes, out: Path, metric: str, max_lines: int = 12) -> Path:
    paths = [a["path"] for a in axes]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    sets = _settings(df, axes)
    groups = [(_label(r, paths), df["setting"] == r["setting"]) for _, r in sets.iterrows()]
    if len(groups) > max_lines:
        groups = [(f"all {len(sets)} settings", np.ones(len(df), bool))]
    for label, m in groups:
        v = np.sort(df.loc[m, metric].to_numpy(np.float64))
        v = v[np.isfinite(v)]
        if len(v):
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=f"{label} (n={len(v)})")
    ax.set_xlabel(f"{metric} per world")
    ax.set_ylabel("fraction of worlds")
    ax.set_ylim(0, 1.02)
    ax.set_title("Crack localisation error, CDF over worlds")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no finite values", transform=ax.transAxes, ha="center")
    return _save(plt, fig, out / "loc_err_cdf.png")


def _plot_vs_axis(plt, df, axis: dict, out: Path, metric: str, seed: int) -> Path:
    xs, masks = _axis_groups(df, axis)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    stats = [describe(df.loc[m, metric].to_numpy(np.float64), rng, n_boot=1000) for m in masks]
    mean = np.array([s["mean"] for s in stats])
    lo = np.array([s["mean_lo"] for s in stats])
    hi = np.array([s["mean_hi"] for s in stats])
    med = np.array([s["median"] for s in stats])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(xs, mean, yerr=[mean - lo, hi - mean], fmt="o-", capsize=4, label="mean, 95% bootstrap CI")
    ax.plot(xs, med, "s--", alpha=0.6, label="median")
    if len(np.unique(df[axis["path"]])) > len(xs):
        ax.scatter(df[axis["path"]], df[metric], s=6, alpha=0.25, color="gray", label="worlds")
    for x, st, y in zip(xs, stats, mean, strict=True):
        ax.annotate(
            f"{st['n_valid']}/{st['n']}",
            (x, y if np.isfinite(y) else 0.0),
            fontsize=6,
            alpha=0.7,
            textcoords="offset points",
            xytext=(4, 4),
        )
    if not np.isfinite(mean).any():
        ax.text(
            0.5,
            0.5,
            f"no finite {metric} (no world localised a crack)",
            transform=ax.transAxes,
            ha="center",
            va="center",
        )
        ax.set_xticks(xs, [f"{v:.3g}" for v in xs])
    if _is_log(axis, xs):
        ax.set_xscale("log")
    ax.set_xlabel(f"{axis['path']}  (labels: worlds with a value / worlds)")
    ax.set_ylabel(metric)
    ax.set_title(f"{metric} vs {axis['path']}\n(other axes, buildings, cracks and seeds pooled)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(plt, fig, out / f"{metric}_vs_{axis['path']}.png")


def _plot_heatmap(plt, df, a: dict, b: dict, out: Path, metric: str) -> Path:
    pa, pb = a["path"], b["path"]
    piv = df.pivot_table(index=pb, columns=pa, values=metric, aggfunc="mean")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    im = ax.imshow(piv.to_numpy(np.float64), origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(piv.shape[1]), [f"{v:.3g}" for v in piv.columns])
    ax.set_yticks(range(piv.shape[0]), [f"{v:.3g}" for v in piv.index])
    for i in range(piv.shape[0]):
        for j in range(piv.shape[1]):
            v = piv.iat[i, j]
            ax.text(
                j,
                i,
                "nan" if not np.isfinite(v) else f"{v:.2f}",
                ha="center",
                va="center",
                color="w",
                fontsize=8,
            )
    ax.set_xlabel(pa)
    ax.set_ylabel(pb)
    fig.colorbar(im, ax=ax, label=f"mean {metric}")
    ax.set_title(f"mean {metric}", fontsize=9)
    return _save(plt, fig, out / f"heatmap_{pa}__{pb}.png")


def _plot_rates(plt, df, axes, out: Path, seed: int) -> Path:
    paths = [a["path"] for a in axes]
    sets = _settings(df, axes)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    cov, col = [], []
    for _, r in sets.iterrows():
        g = df[df["setting"] == r["setting"]]
        cov.append(describe(g["coverage"].to_numpy(np.float64), rng, n_boot=1000))
        col.append(describe((g["collisions"].to_numpy(np.float64) > 0).astype(np.float64), rng, n_boot=1000))
    x = np.arange(len(sets))
    fig, axs = plt.subplots(1, 2, figsize=(max(7, 0.5 * len(sets) + 4), 4))
    for ax, st, name in ((axs[0], cov, "coverage (mean)"), (axs[1], col, "worlds with a collision")):
        m = np.array([s["mean"] for s in st])
        err = [m - np.array([s["mean_lo"] for s in st]), np.array([s["mean_hi"] for s in st]) - m]
        ax.bar(x, m, yerr=err, capsize=3, color="tab:blue" if ax is axs[0] else "tab:red", alpha=0.8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3, axis="y")
        if len(sets) <= 16:
            ax.set_xticks(x, [_label(r, paths) for _, r in sets.iterrows()], rotation=45, ha="right", fontsize=7)
        else:
            ax.set_xlabel("setting")
    fig.suptitle("Coverage and collision rate per setting (95% bootstrap CIs)", fontsize=10)
    return _save(plt, fig, out / "rates.png")


# --------------------------------------------------------------------------------------------------
# Report


def report(out_dir: str | Path) -> list[Path]:
    """Re-make ``summary.csv`` and the plots of a sweep directory from its saved results."""
    from uavjax.sweep import read_manifest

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
