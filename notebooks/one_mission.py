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
# # Fly and inspect one world
#
# Takes one world of a sweep file (`UAVJAX_SWEEP`, default: the built-in default sweep;
# `UAVJAX_WORLD`, default 0), flies it with `Mission.run_with_traces` and looks at the
# flight: the route around the building, the true and the estimated paths, the position
# error over time, and the true cracks against the reported faults. `UAVJAX_RRD` (optional)
# names a rerun recording to write; `UAVJAX_PAD_TO` (optional) pads the batch to that many
# worlds, so a program compiled for a sweep's chunk size is reused.

# %%
import os

import jax
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display

from uavjax.experiments import recording, runner, sweepfile

SWEEP = os.environ.get("UAVJAX_SWEEP") or None
WORLD = int(os.environ.get("UAVJAX_WORLD", "0"))
RRD = os.environ.get("UAVJAX_RRD")
PAD_TO = int(os.environ["UAVJAX_PAD_TO"]) if os.environ.get("UAVJAX_PAD_TO") else None
plan = sweepfile.load_sweep(SWEEP)
print(f"{plan.source}: world {WORLD} of {plan.n_worlds}")
print(plan.world_index(np.array([WORLD])), plan.settings[int(plan.world_index(np.array([WORLD]))["setting"][0])])

# %% [markdown]
# ## Fly it
# `runner.fly_worlds` builds the world's inputs (its config, its building and crack draw and
# its noise key) exactly as the sweep does and calls `Mission.run_with_traces`, so the
# metrics equal the world's row of the sweep's results table.

# %%
metrics, traces, scenes = runner.fly_worlds(plan, [WORLD], size=PAD_TO, traces=True)
display({k: float(np.asarray(v)[0]) for k, v in metrics.items() if np.ndim(v) == 1})

# %%
arr = recording.trace_arrays(traces, 0)
valid = arr["valid"].astype(bool)
t = arr["t_s"][valid]
pos = arr["pos_w"][valid]
est = arr.get("est_pos_w", arr["pos_w"])[valid]
print(f"{valid.sum()} recorded ticks over {t[-1] if len(t) else 0:.1f} s; traces hold {sorted(arr)}")

# %% [markdown]
# ## Top view: building, route, true and estimated paths, cracks and faults

# %%
sc = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], scenes)
fig, ax = plt.subplots(figsize=(6, 6))
fp = sc.fp_xy_w[sc.fp_mask]
ax.fill(fp[:, 0], fp[:, 1], color="0.8", label="building")
if "route_pos_w" in arr:
    r = arr["route_pos_w"][arr["route_mask"].astype(bool)] if "route_mask" in arr else arr["route_pos_w"]
    ax.plot(r[:, 0], r[:, 1], "--", color="tab:blue", lw=0.8, label="route")
ax.plot(pos[:, 0], pos[:, 1], color="tab:green", label="true path")
ax.plot(est[:, 0], est[:, 1], color="tab:red", alpha=0.7, label="estimated path")
cr = sc.crack_center_w[sc.crack_mask]
ax.scatter(cr[:, 0], cr[:, 1], marker="x", color="k", s=60, label="true cracks")
if "fault_pos_w" in arr:
    f = arr["fault_pos_w"][arr["fault_mask"].astype(bool)] if "fault_mask" in arr else arr["fault_pos_w"]
    ax.scatter(f[:, 0], f[:, 1], marker="o", facecolors="none", edgecolors="m", s=60, label="reported faults")
ax.set_aspect("equal")
ax.set_xlabel("x (m)")
ax.set_ylabel("y (m)")
ax.legend(fontsize=7)

# %% [markdown]
# ## Position error and altitude over time

# %%
fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
axs[0].plot(t, np.linalg.norm(est - pos, axis=-1))
axs[0].set_ylabel("|est - true| (m)")
axs[1].plot(t, pos[:, 2], label="true")
axs[1].plot(t, est[:, 2], label="estimated")
axs[1].set_ylabel("z (m)")
axs[1].set_xlabel("t (s)")
axs[1].legend()
for a in axs:
    a.grid(alpha=0.3)
fig.tight_layout()

# %% [markdown]
# ## Facade map: which parts of the walls the captures saw, how sharply
# The walls unrolled side by side (metres along the walls vs height), each wall cell coloured by
# the sharpest ground sample distance any inspection capture achieved on it (grey: never seen),
# the true cracks drawn and the reported faults marked (`uavjax.experiments.facademap`; `uavjax
# mission` and the sweep's recorded worlds write the same picture).

# %%
from IPython.display import Image  # noqa: E402

from uavjax.experiments import facademap, imagelog  # noqa: E402

params = jax.device_get(runner.world_inputs(plan, np.array([WORLD]))[0])
png = facademap.facade_map_for_world("facade_map.png", plan.cfg, params, traces, 0, title=f"world {WORLD}")
display(Image(filename=str(png)))

# %% [markdown]
# ## What the camera saw
# The first capture's frame, rendered again from its stored true pose and noise key (the frame the
# CNN classified: the re-classified tile probabilities equal the flight's), with its tiles over the
# detection threshold outlined.

# %%
renderer = imagelog.Renderer(plan.cfg)
caps = imagelog.capture_rows(plan.cfg, imagelog.world_of(params, 0), traces, 0, renderer)
print(f"{len(caps)} captures; largest re-classification difference {max(float(c['prob_repro_err']) for c in caps):.2g}")
ctx = recording.world_context(plan.cfg, renderer.resolve(imagelog.world_of(params, 0)), renderer.tile_px)
if caps:
    c = caps[0]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.imshow(c["_image"], cmap="gray", vmin=0, vmax=1)
    for (cx, cy), p in zip(ctx["tile_centers_px"], c["_probs"], strict=True):
        if p > ctx["threshold"]:
            half = ctx["tile_px"] / 2
            ax.add_patch(plt.Rectangle((cx - half, cy - half), 2 * half, 2 * half, fill=False, color="r"))
    ax.set_title(f"{c['image']} at t = {float(c['t_s']):.1f} s, max tile p {float(c['crack_prob']):.2f}")
    ax.axis("off")

# %% [markdown]
# ## rerun recording (optional)

# %%
if RRD:
    sent = recording.record_mission(RRD, traces, 0, metrics, frames=caps, ctx=ctx)
    print(f"wrote {RRD}: {len(sent)} entities")
