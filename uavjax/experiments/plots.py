"""Plots of a sweep's results table (matplotlib, Agg): CDFs, metric vs axis, heatmaps, rates."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from uavjax.experiments.results import ERROR_METRIC, _atomic, describe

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
    paired = _plot_paired(plt, summary, axes, out)
    if paired:
        paths.append(paired)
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


PAIRED_METRICS = (
    "crack_err_m",
    "loc_err_median_m",
    "recall",
    "false_alarms",
    "coverage",
    "mission_time_s",
    "route_dev_rmse_m",
    "est_pos_rmse_m",
)


def _plot_paired(plt, summary: pd.DataFrame, axes, out: Path, max_settings: int = 24) -> Path | None:
    """Each setting's difference to the reference setting: paired CI (dark) vs unpaired CI (light)."""
    if "diff_mean" not in summary.columns:
        return None
    paths = [a["path"] for a in axes]
    ref = int(summary["ref_setting"].dropna().iloc[0])
    mets = [m for m in PAIRED_METRICS if m in set(summary["metric"])]
    rows = summary[(summary["setting"] != ref) & summary["metric"].isin(mets)]
    sets = sorted(rows["setting"].unique())[:max_settings]
    if not sets or not mets:
        return None
    ncol = min(4, len(mets))
    nrow = -(-len(mets) // ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 0.35 * len(sets) * nrow + 1.6 * nrow), squeeze=False)
    label = {}
    for _, r in summary[summary["metric"] == mets[0]].iterrows():
        # Three or more swept values do not fit beside a panel: the setting index (summary.csv has them).
        label[r["setting"]] = _label(r, paths) if 0 < len(paths) <= 2 else f"setting {r['setting']}"
    for ax, m in zip(axs.flat, mets, strict=False):
        g = rows[rows["metric"] == m].set_index("setting")
        y = np.arange(len(sets))
        for k, st in enumerate(sets):
            if st not in g.index:
                continue
            r = g.loc[st]
            ax.plot([r["diff_unpaired_lo"], r["diff_unpaired_hi"]], [k, k], color="tab:gray", lw=6, alpha=0.35)
            ax.plot([r["diff_lo"], r["diff_hi"]], [k, k], color="tab:blue", lw=2.5)
            ax.plot([r["diff_mean"]], [k], "o", color="tab:blue", ms=4)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_yticks(y, [label.get(st, str(st)) for st in sets], fontsize=7)
        ax.set_title(m, fontsize=9)
        ax.grid(alpha=0.3, axis="x")
    for ax in list(axs.flat)[len(mets) :]:
        ax.axis("off")
    fig.suptitle(
        f"Difference to {label.get(ref, ref)} (same buildings, cracks, seeds): paired 95% CI (blue) vs unpaired (grey)",
        fontsize=9,
    )
    return _save(plt, fig, out / "paired.png")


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
