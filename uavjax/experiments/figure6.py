"""The paper's Fig. 6 idea: position error of IMU dead reckoning vs Kalman filters with aiding, one mission.

The paper (Thalanki et al., Fig. 6) plots the position error of its Kalman filter (two IMUs, no GPS)
against the raw IMU's. Here the three estimators run on ONE flight with the SAME sensor noise:
the drone flies on the truth (``mission.nav_source = "truth"``), so the trajectory, the IMU samples
and every other reading are identical in the three worlds of the batch; only the filter's aiding
switches differ (per-world leaves of one compiled mission). Curves:

* ``imu_only``: two IMUs fused, complementary filter + Kalman filter with no aiding. With no
  measurement update the Kalman filter is pure prediction, so this IS the double-integrated (raw)
  IMU: in this simulator a filter can beat raw integration only when something aids it.
* ``baro_range``: the same with the barometer and the downward laser range.
* ``all``: every aiding sensor (baro, range, GPS, laser-scan matching, pad marker): the default.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core.config import broadcast
from uavjax.estimation.inertial import AIDING_SENSORS, SUITES
from uavjax.experiments import sweepfile
from uavjax.mission import settings, sizing
from uavjax.mission.pipeline import Mission
from uavjax.world.scene import place_cracks, sample_scene

CURVES = ("imu_only", "baro_range", "all_aiding")
LABELS = {
    "imu_only": "IMU only: two IMUs, KF without updates (= raw double integration)",
    "baro_range": "KF + barometer + laser range",
    "all_aiding": "KF + every aiding sensor (the default)",
}


def _flags(curve: str) -> dict[str, float]:
    on = set(AIDING_SENSORS) if curve == "all_aiding" else set(SUITES[curve])
    return {f"use_{s}": float(s in on) for s in AIDING_SENSORS}


def figure6_config(max_time_s: float | None = None):
    """The built-in default's world and mission, flown on the truth at the paper's PID gains, no fault visits."""
    data = {k: v for k, v in settings.load(sweepfile.BUILTIN).items() if k != "sweep"}
    data.setdefault("mission", {}).update(nav_source="truth", classifier="truth_mask", visit_faults=False)
    data.setdefault("control", {})["pid"] = {"kp": 1.0, "kd": 0.5, "ki": 0.0001}
    if max_time_s is not None:
        data.setdefault("sim", {})["max_time_s"] = float(max_time_s)
    return settings.from_mapping(data)


def run_figure6(out_dir: str | Path, seed: int = 0, max_time_s: float | None = None) -> dict:
    """Fly the three estimators on one flight; write ``figure6.png`` and ``figure6.json`` into ``out_dir``.

    Returns the JSON summary: per curve, RMSE / max / final position error (m) over the flight.
    """
    cfg = figure6_config(max_time_s)
    kb, kc, kn = jax.random.split(jax.random.key(seed), 3)
    scene = place_cracks(kc, cfg.scene, sample_scene(kb, cfg.scene))
    n = len(CURVES)
    scenes = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), scene)
    cfg, _ = sizing.fit(cfg, sizing.world_needs(cfg, broadcast(cfg, n), scenes))
    params = broadcast(cfg, n)
    est = params.estimation.replace(
        **{k: jnp.asarray([_flags(c)[k] for c in CURVES], jnp.float32) for k in _flags(CURVES[0])}
    )
    params = params.replace(estimation=est)
    keys = jnp.stack([kn] * n)  # the same sensor noise in every world
    _, out = Mission(cfg).run_with_traces(params, scenes, keys)
    tr = out.traj1
    t = np.asarray(tr.t_s)
    valid = np.asarray(tr.valid)
    err = np.linalg.norm(np.asarray(tr.est_pos_w) - np.asarray(tr.pos_w), axis=-1)  # (3, T)
    if not np.allclose(np.asarray(tr.pos_w)[0][valid[0]], np.asarray(tr.pos_w)[1][valid[0]], atol=1e-6):
        raise RuntimeError("figure 6: the three worlds did not fly the same trajectory")
    summary: dict = {"seed": seed, "max_time_s": cfg.sim.max_time_s, "curves": {}}
    for i, c in enumerate(CURVES):
        e = err[i][valid[i]]
        summary["curves"][c] = {
            "label": LABELS[c],
            "rmse_m": float(np.sqrt(np.mean(e**2))),
            "max_m": float(e.max()),
            "final_m": float(e[-1]),
            "samples": int(len(e)),
        }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _plot(out_dir / "figure6.png", t, err, valid)
    (out_dir / "figure6.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(path: Path, t, err, valid) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for ax, log in zip(axs, (False, True), strict=True):
        for i, c in enumerate(CURVES):
            ax.plot(t[i][valid[i]], err[i][valid[i]], label=LABELS[c], lw=1.2)
        ax.set_xlabel("time, s")
        ax.set_ylabel("position error |est - true|, m")
        ax.grid(alpha=0.3)
        if log:
            ax.set_yscale("log")
    axs[0].legend(fontsize=7)
    fig.suptitle("One inspection flight, the same IMU samples: dead reckoning vs aided Kalman filters", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
