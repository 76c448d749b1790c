"""Sweep results: the per-world table, grouped statistics with bootstrap CIs, the worlds to record."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from uavjax.experiments.schema import BUILDING_COLUMNS, METRICS

#: Metrics where larger is better (for picking the best world).
HIGHER_IS_BETTER = frozenset({"recall", "precision", "coverage", "coverage_reachable", "min_clearance_m"})
ERROR_METRIC = "loc_err_median_m"
INDEX_COLUMNS = ("world", "seed", "setting", "building", "crack_placement", "noise_seed")


# --------------------------------------------------------------------------------------------------
# Table


def build_table(plan, chunks: Sequence[dict[str, np.ndarray]]) -> pd.DataFrame:
    """One row per world from the chunks' columns (see the module docstring for the column order)."""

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
