# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Crack localisation error across PID gains and filter noise
#
# Loads the results table of a sweep (`uavjax sweep FILE --out DIR`) and compares the
# localisation error statistics between settings: the position-PID gains (`control.pid.*`)
# and the filter / sensor noise (`estimation.*`, `sensors.*`). Set `UAVJAX_RESULTS` to the
# sweep directory (default `runs/pid_gains`).
#
# Each world reports `loc_err_median_m` (median distance of its reported faults from the
# matched true cracks) and `loc_err_p95_m`; worlds that found no crack have `nan` and are
# counted apart.

# %%
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import display

from uavjax.experiments import results, runner

RESULTS = Path(os.environ.get("UAVJAX_RESULTS", "runs/pid_gains"))
METRIC = os.environ.get("UAVJAX_METRIC", "loc_err_median_m")
df = results.read_table(RESULTS)
manifest = runner.read_manifest(RESULTS)
axes = [a["path"] for a in manifest["axes"]]
print(f"{len(df)} worlds, {df['setting'].nunique()} settings, swept: {axes or 'nothing'}")
display(df.head())

# %% [markdown]
# ## Which axes are PID gains and which are noise / filter settings

# %%
pid_axes = [a for a in axes if a.startswith("control.pid.")]
noise_axes = [a for a in axes if a.startswith(("estimation.", "sensors."))]
other_axes = [a for a in axes if a not in pid_axes + noise_axes]
print("PID gains:", pid_axes, "| filter / sensor noise:", noise_axes, "| other:", other_axes)

# %% [markdown]
# ## Error statistics per setting (bootstrap 95% CIs)

# %%
summary = results.summarize(df, axes, metrics=[METRIC, "loc_err_p95_m", "recall", "est_pos_rmse_m"], seed=0)
table = summary[summary["metric"] == METRIC].drop(columns=["metric"]).sort_values("mean")
display(table)

# %% [markdown]
# ## Per-axis comparison: the error pooled over everything else


# %%
def by_axis(axis: str) -> pd.DataFrame:
    rows = []
    rng = np.random.default_rng(0)
    for value, g in df.groupby(axis):
        rows.append({axis: value} | results.describe(g[METRIC].to_numpy(np.float64), rng, n_boot=1000))
    return pd.DataFrame(rows)


for axis in pid_axes + noise_axes + other_axes:
    display(by_axis(axis))

# %% [markdown]
# ## CDFs of the localisation error

# %%
groups = pid_axes + noise_axes or axes
fig, axs = plt.subplots(1, max(1, len(groups)), figsize=(5 * max(1, len(groups)), 3.8), squeeze=False)
for ax, axis in zip(axs[0], groups or [None], strict=False):
    levels = [(None, df)] if axis is None else list(df.groupby(axis))
    for value, g in levels:
        v = np.sort(g[METRIC].to_numpy(np.float64))
        v = v[np.isfinite(v)]
        if len(v):
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label="all" if axis is None else f"{value:.3g}")
    ax.set_title(axis or "all worlds")
    ax.set_xlabel(METRIC)
    ax.set_ylabel("fraction of worlds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
fig.tight_layout()

# %% [markdown]
# ## Two-way view: mean error over the first two axes

# %%
if len(axes) >= 2:
    piv = df.pivot_table(index=axes[1], columns=axes[0], values=METRIC, aggfunc="mean")
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(piv.to_numpy(np.float64), origin="lower", aspect="auto")
    ax.set_xticks(range(piv.shape[1]), [f"{v:.3g}" for v in piv.columns])
    ax.set_yticks(range(piv.shape[0]), [f"{v:.3g}" for v in piv.index])
    ax.set_xlabel(axes[0])
    ax.set_ylabel(axes[1])
    fig.colorbar(im, label=f"mean {METRIC}")
else:
    print("one swept axis or none: no two-way view")

# %% [markdown]
# ## Does the estimator drift explain the error?
# The camera sees the wall from the true pose but the fault is reported at the estimated
# pose, so the localisation error should grow with the position estimate's RMSE.

# %%
fig, ax = plt.subplots(figsize=(5, 4))
ok = np.isfinite(df[METRIC]) & np.isfinite(df["est_pos_rmse_m"])
ax.scatter(df.loc[ok, "est_pos_rmse_m"], df.loc[ok, METRIC], s=10, alpha=0.6)
ax.set_xlabel("est_pos_rmse_m")
ax.set_ylabel(METRIC)
ax.grid(alpha=0.3)
if ok.sum() > 2:
    r = np.corrcoef(df.loc[ok, "est_pos_rmse_m"], df.loc[ok, METRIC])[0, 1]
    ax.set_title(f"Pearson r = {r:.2f} over {int(ok.sum())} worlds")
print(f"worlds with no localised crack: {int((~np.isfinite(df[METRIC])).sum())} of {len(df)}")

# %% [markdown]
# ## The two localisation methods, and the revisit
# Every world is scored with both methods from the same inspection captures
# (`loc_err_median_m_wall_projection`, `loc_err_median_m_drone_position`); `loc_err_median_m_revisit`
# is the configured method after the fault visits. Older tables without these columns skip this.

# %%
per_method = {
    "wall_projection": "loc_err_median_m_wall_projection",
    "drone_position": "loc_err_median_m_drone_position",
    "configured, after the revisit": "loc_err_median_m_revisit",
}
present = {k: c for k, c in per_method.items() if c in df}
if present:
    rng = np.random.default_rng(0)
    rows = [{"method": k} | results.describe(df[c].to_numpy(np.float64), rng, n_boot=1000) for k, c in present.items()]
    display(pd.DataFrame(rows))
else:
    print("no per-method columns in this results table")
