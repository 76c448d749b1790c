"""Sweep results: the per-world and per-crack tables, grouped statistics with bootstrap and paired CIs,
effective sample sizes, sweeps on the same worlds compared, the worlds to record."""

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
#: Per-crack-slot columns of the results table (``crack_err_m[0]`` ...): pooled by :func:`crack_table`.
CRACK_SLOT_PREFIXES = ("crack_matched[", "crack_err_m[", "crack_err_revisit_m[")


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
        and not c.startswith(("building_", *CRACK_SLOT_PREFIXES))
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


#: Error metrics: each gets the setting's pooled recall beside it in the summary (a setting that
#: finds fewer cracks must not look more accurate by dropping the misses).
ERROR_METRICS = frozenset({"loc_err_median_m", "loc_err_p95_m", "loc_err_max_m", "crack_err_m"})
PAIR_KEYS = ("building", "crack_placement", "noise_seed")


def crack_table(df: pd.DataFrame, axes: Sequence[str] = ()) -> pd.DataFrame:
    """Every true crack of every world, one row each (long format), from the per-slot columns.

    Columns: the index columns, the swept values, ``crack`` (slot), ``matched`` (bool),
    ``err_m`` (the matched fault's distance, NaN when missed) and ``err_revisit_m``. Empty slots
    (no crack) are left out. Empty frame when the table has no per-crack columns.
    """
    slots = sorted(int(c[len("crack_matched[") : -1]) for c in df.columns if c.startswith("crack_matched["))
    if not slots:
        return pd.DataFrame(columns=[*INDEX_COLUMNS, *axes, "crack", "matched", "err_m", "err_revisit_m"])
    keep = [c for c in (*INDEX_COLUMNS, *axes) if c in df.columns]
    parts = []
    for j in slots:
        m = df[f"crack_matched[{j}]"].to_numpy()
        part = df.loc[m >= 0, keep].copy()
        part["crack"] = j
        part["matched"] = m[m >= 0] == 1
        part["err_m"] = df[f"crack_err_m[{j}]"].to_numpy(np.float64)[m >= 0]
        rev = f"crack_err_revisit_m[{j}]"
        part["err_revisit_m"] = df[rev].to_numpy(np.float64)[m >= 0] if rev in df.columns else np.nan
        parts.append(part)
    return pd.concat(parts, ignore_index=True).sort_values(["world", "crack"], kind="stable").reset_index(drop=True)


def write_cracks(cracks: pd.DataFrame, out_dir: str | Path) -> None:
    """``DIR/cracks.parquet`` and ``DIR/cracks.csv`` (each written atomically)."""
    out = Path(out_dir)
    _atomic(out / "cracks.parquet", lambda p: cracks.to_parquet(p, index=False))
    _atomic(out / "cracks.csv", lambda p: cracks.to_csv(p, index=False))


def effective_sample_size(x: np.ndarray, cluster: np.ndarray) -> float:
    """Kish's effective sample size of the mean of ``x`` (n,) when ``cluster`` (n,) labels correlated rows.

    ``n / (1 + (m - 1) * icc)`` with ``m`` the mean cluster size and ``icc`` the one-way ANOVA
    intra-class correlation (clipped to [0, 1]) over the finite values. One cluster: 1 (its rows
    say nothing about other clusters); NaN when no value is finite.
    """
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x)
    x, cluster = x[ok], np.asarray(cluster)[ok]
    n = len(x)
    if n == 0:
        return math.nan
    labels, inv, sizes = np.unique(cluster, return_inverse=True, return_counts=True)
    k = len(labels)
    if k == 1:
        return 1.0
    if k == n:
        return float(n)
    means = np.bincount(inv, x) / sizes
    ss_between = float(np.sum(sizes * (means - x.mean()) ** 2))
    ss_within = float(np.sum((x - means[inv]) ** 2))
    ms_b, ms_w = ss_between / (k - 1), ss_within / (n - k)
    m0 = (n - np.sum(sizes**2) / n) / (k - 1)  # ANOVA cluster size (unbalanced)
    denom = ms_b + (m0 - 1) * ms_w
    icc = 0.0 if denom <= 0 else float(np.clip((ms_b - ms_w) / denom, 0.0, 1.0))
    return float(n / (1.0 + (n / k - 1.0) * icc))


def _cluster_mean_ci(x, cluster, rng, n_boot: int, ci: float) -> tuple[float, float]:
    """Bootstrap CI of the mean of ``x`` (n,) resampling whole clusters (n,) labels."""
    x = np.asarray(x, np.float64)
    labels, inv = np.unique(np.asarray(cluster), return_inverse=True)
    k = len(labels)
    if k == 0:
        return math.nan, math.nan
    sums, cnts = np.bincount(inv, x, k), np.bincount(inv, None, k)
    idx = rng.integers(0, k, size=(n_boot, k))
    s, c = sums[idx].sum(1), cnts[idx].sum(1)
    stat = s[c > 0] / c[c > 0]
    lo, hi = np.quantile(stat, [(1 - ci) / 2, 1 - (1 - ci) / 2])
    return float(lo), float(hi)


#: The paired-difference columns of the reference setting itself (not a comparison).
_NO_DIFF = dict(
    diff_n=0,
    diff_mean=math.nan,
    diff_lo=math.nan,
    diff_hi=math.nan,
    diff_unpaired_lo=math.nan,
    diff_unpaired_hi=math.nan,
)


def _paired(a: pd.Series, b: pd.Series, rng, n_boot: int, ci: float) -> dict[str, float]:
    """Mean difference ``a - b`` over the keys both have finite, with paired and unpaired bootstrap CIs.

    ``a``, ``b``: values indexed by the pairing key. The unpaired CI resamples the two sides
    independently (what the per-setting CIs imply); the paired one resamples the pairs.
    """
    j = a.index.intersection(b.index)
    x, y = a.loc[j].to_numpy(np.float64), b.loc[j].to_numpy(np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    nan = math.nan
    if len(x) == 0:
        return dict(diff_n=0, diff_mean=nan, diff_lo=nan, diff_hi=nan, diff_unpaired_lo=nan, diff_unpaired_hi=nan)
    d = x - y
    lo, hi = bootstrap_ci(d, np.mean, n_boot, ci, rng)
    ia, ib = rng.integers(0, len(x), (2, n_boot, len(x)))
    u = x[ia].mean(1) - y[ib].mean(1)
    ulo, uhi = np.quantile(u, [(1 - ci) / 2, 1 - (1 - ci) / 2])
    return dict(
        diff_n=len(d),
        diff_mean=float(d.mean()),
        diff_lo=lo,
        diff_hi=hi,
        diff_unpaired_lo=float(ulo),
        diff_unpaired_hi=float(uhi),
    )


def summarize(
    df: pd.DataFrame,
    axes: Sequence[str],
    metrics: Sequence[str] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    ci: float = 0.95,
    reference: int | None = None,
    cracks: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """Statistics per setting (the swept values) and metric, long format.

    Per row: ``n`` worlds, ``n_valid`` finite values and ``n_missing`` the rest (for the error
    metrics: worlds where no crack matched, never dropped silently: ``recall_pooled`` beside
    them), mean / median / p95 / std with bootstrap CIs, the seeds behind the setting
    (``n_buildings``, ``n_placements``, ``n_noise_seeds``) and ``ess``, the effective sample size
    of the mean with buildings as clusters (:func:`effective_sample_size`). With ``cracks``
    (:func:`crack_table`) a metric row ``crack_err_m`` pools every matched crack of the setting
    (CIs resample whole worlds). With several settings, every row also gives the paired
    difference to the ``reference`` setting (default the first): ``diff_mean`` over the worlds of
    the same building, crack placement and noise seed, its paired bootstrap CI ``diff_lo`` /
    ``diff_hi`` and, to compare, the unpaired CI ``diff_unpaired_lo`` / ``diff_unpaired_hi``.

    Each (setting, metric) gets its own generator seeded by
    ``(seed, setting, metric index)``, so the CIs do not depend on which
    other metrics or settings are summarised.
    """
    axes = list(axes)
    metrics = metric_columns(df, axes) if metrics is None else list(metrics)
    keys = ["setting"] if "setting" in df.columns else []
    keys += axes
    groups = list(df.groupby(keys, sort=True, dropna=False)) if keys else [((), df)]
    has_pairs = "setting" in df.columns and all(k in df.columns for k in PAIR_KEYS)
    settings = sorted(df["setting"].unique()) if "setting" in df.columns else [0]
    ref = settings[0] if reference is None else reference
    if len(settings) > 1 and ref not in settings:
        raise ValueError(f"reference setting {ref} is not in the table (settings {settings})")
    paired = has_pairs and len(settings) > 1
    by_key = df.set_index(list(PAIR_KEYS)) if paired else None
    ref_rows = by_key[by_key["setting"] == ref] if paired else None
    by_crack = cracks.set_index([*PAIR_KEYS, "crack"]) if paired and cracks is not None else None
    rows = []
    for gkey, g in groups:
        gkey = gkey if isinstance(gkey, tuple) else (gkey,)
        gid = int(g["setting"].iloc[0]) if "setting" in g.columns else 0
        base = dict(zip(keys, gkey, strict=True))
        seeds = {
            "n_buildings": g["building"].nunique() if "building" in g else math.nan,
            "n_placements": g["crack_placement"].nunique() if "crack_placement" in g else math.nan,
            "n_noise_seeds": g["noise_seed"].nunique() if "noise_seed" in g else math.nan,
        }
        recall = math.nan
        gc = None
        if cracks is not None and len(cracks) and "setting" in cracks:
            gc = cracks[cracks["setting"] == gid]
            recall = float(gc["matched"].mean()) if len(gc) else math.nan
        elif "recall" in g:  # a table without per-crack columns: the mean of the worlds' recalls
            recall = float(np.nanmean(g["recall"].to_numpy(np.float64))) if g["recall"].notna().any() else math.nan
        mine = by_key[by_key["setting"] == gid] if paired else None
        for j, m in enumerate(metrics):
            rng = np.random.default_rng(np.random.SeedSequence([seed, gid, j]))
            x = g[m].to_numpy(np.float64)
            row = base | {"metric": m}
            row.update(describe(x, rng, n_boot, ci))
            row["n_missing"] = row["n"] - row["n_valid"]
            row.update(seeds)
            row["ess"] = effective_sample_size(x, g["building"].to_numpy()) if "building" in g else math.nan
            row["recall_pooled"] = recall if m in ERROR_METRICS else math.nan
            if paired:
                row["ref_setting"] = ref
                row.update(_paired(mine[m], ref_rows[m], rng, n_boot, ci) if gid != ref else _NO_DIFF)
            rows.append(row)
        if gc is not None:
            rng = np.random.default_rng(np.random.SeedSequence([seed, gid, len(metrics)]))
            hit = gc[gc["matched"]]
            row = base | {"metric": "crack_err_m"}
            row.update(describe(gc["err_m"].to_numpy(np.float64), rng, n_boot, ci))
            if len(hit):
                row["mean_lo"], row["mean_hi"] = _cluster_mean_ci(hit["err_m"], hit["world"], rng, n_boot, ci)
            row["n_missing"] = row["n"] - row["n_valid"]
            row.update(seeds)
            row["ess"] = effective_sample_size(gc["err_m"].to_numpy(np.float64), gc["building"].to_numpy())
            row["recall_pooled"] = recall
            if paired:
                row["ref_setting"] = ref
                a = by_crack.loc[by_crack["setting"] == gid, "err_m"]
                b = by_crack.loc[by_crack["setting"] == ref, "err_m"]
                row.update(_paired(a, b, rng, n_boot, ci) if gid != ref else _NO_DIFF)
            rows.append(row)
    return pd.DataFrame(rows)


def write_summary(summary: pd.DataFrame, out_dir: str | Path) -> Path:
    p = Path(out_dir) / "summary.csv"
    _atomic(p, lambda t: summary.to_csv(t, index=False))
    return p


def write_statistics(
    table: pd.DataFrame, out_dir: str | Path, axes: Sequence[str], seed: int, reference: int = 0
) -> tuple[pd.DataFrame, list[Path]]:
    """``cracks.parquet`` / ``.csv`` and ``summary.csv`` of a results table; ``(summary, written paths)``."""
    out = Path(out_dir)
    cracks = crack_table(table, axes)
    write_cracks(cracks, out)
    summary = summarize(table, axes, seed=seed, reference=reference, cracks=cracks)
    return summary, [out / "cracks.parquet", out / "cracks.csv", write_summary(summary, out)]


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
# Sweeps side by side

COMPARE_METRICS = (
    "finished",
    "collisions",
    "recall",
    "false_alarms",
    "crack_err_m",
    "loc_err_median_m",
    "coverage",
    "mission_time_s",
    "est_pos_rmse_m",
    "route_dev_rmse_m",
)
WORLD_KEYS = ("seed", *PAIR_KEYS)


def compare_sweeps(
    dirs: Sequence[str | Path], metrics: Sequence[str] | None = None, n_boot: int = 2000, ci: float = 0.95
) -> pd.DataFrame:
    """Sweeps of one setting each, flown on the same worlds, side by side (long format).

    Worlds pair by (seed, building, crack placement, noise seed) and must have the same building
    draws (else ``ValueError``: not the same worlds). Per sweep and metric: the mean with its
    bootstrap CI, the worlds with a value, the pooled recall beside error metrics, and the paired
    difference to the first sweep (paired and unpaired CIs, as in :func:`summarize`).
    ``crack_err_m`` pools every matched crack (``cracks.parquet``), paired crack by crack.
    """
    metrics = list(COMPARE_METRICS if metrics is None else metrics)
    tables, crack_tabs, names = [], [], []
    for d in dirs:
        d = Path(d)
        t = read_table(d)
        if t["setting"].nunique() != 1:
            raise ValueError(f"{d}: has {t['setting'].nunique()} settings; compare sweeps of one setting each")
        tables.append(t.set_index(list(WORLD_KEYS)))
        ct = crack_table(t)
        crack_tabs.append(ct.set_index([*WORLD_KEYS, "crack"]))
        names.append(d.name)
    ref, ref_c = tables[0], crack_tabs[0]
    for name, t in zip(names[1:], tables[1:], strict=True):
        common = ref.index.intersection(t.index)
        if len(common) == 0:
            raise ValueError(f"{name}: no world in common with {names[0]} (seed, building, crack placement, noise)")
        for c in ("building_length_m", "building_width_m", "building_height_m"):
            if not np.allclose(ref.loc[common, c], t.loc[common, c]):
                raise ValueError(f"{name}: {c} differs from {names[0]} on shared world indices: not the same worlds")
    rows = []
    for i, (name, t, ct) in enumerate(zip(names, tables, crack_tabs, strict=True)):
        recall = float(ct["matched"].mean()) if len(ct) else math.nan
        for j, m in enumerate(metrics):
            rng = np.random.default_rng(np.random.SeedSequence([i, j, 0xC0]))
            if m == "crack_err_m":
                x, r = ct["err_m"], ref_c["err_m"]
            elif m in t.columns:
                x = t[m].astype(np.float64)
                r = ref[m].astype(np.float64) if m in ref.columns else None
            else:
                continue
            row = {"sweep": name, "metric": m}
            row.update(describe(x.to_numpy(np.float64), rng, n_boot, ci))
            if m == "crack_err_m" and ct["matched"].any():
                hit = ct[ct["matched"]].reset_index()
                world = hit.groupby(list(WORLD_KEYS)).ngroup()
                row["mean_lo"], row["mean_hi"] = _cluster_mean_ci(hit["err_m"], world, rng, n_boot, ci)
            row["recall_pooled"] = recall if m in ERROR_METRICS else math.nan
            row.update(_paired(x, r, rng, n_boot, ci) if i > 0 and r is not None else _NO_DIFF)
            rows.append(row)
    return pd.DataFrame(rows)


def write_compare(table: pd.DataFrame, path: str | Path) -> None:
    """A :func:`compare_sweeps` table as CSV (written atomically)."""
    _atomic(Path(path), lambda t: table.to_csv(t, index=False))


def compare_markdown(table: pd.DataFrame) -> str:
    """A markdown table of :func:`compare_sweeps`: one row per metric, one column per sweep."""
    sweeps = list(dict.fromkeys(table["sweep"]))
    lines = ["| metric | " + " | ".join(sweeps) + " |", "|---" * (len(sweeps) + 1) + "|"]
    for m in dict.fromkeys(table["metric"]):
        cells = []
        for k, s in enumerate(sweeps):
            r = table[(table["sweep"] == s) & (table["metric"] == m)]
            if r.empty:
                cells.append("")
                continue
            r = r.iloc[0]
            cell = f"{r['mean']:.3g} [{r['mean_lo']:.3g}, {r['mean_hi']:.3g}] (n {r['n_valid']}/{r['n']})"
            if np.isfinite(r.get("recall_pooled", math.nan)):
                cell += f", recall {r['recall_pooled']:.2f}"
            if k > 0 and r["diff_n"] > 0:
                cell += f"; diff {r['diff_mean']:+.3g} [{r['diff_lo']:+.3g}, {r['diff_hi']:+.3g}]"
            cells.append(cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
