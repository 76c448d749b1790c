"""The paper's Fig. 6 idea: position error of IMU dead reckoning vs Kalman filters with aiding, one mission.

The paper (Thalanki et al., Fig. 6) plots the position error of its Kalman filter (two IMUs, no GPS)
against the raw IMU's. Here the three estimators run on ONE flight with the SAME sensor noise:
the drone flies on the truth (``mission.nav_source = "truth"``), so the trajectory, the IMU samples
and every other reading are identical in the three worlds of the batch; only the filter's aiding
switches differ (per-world leaves of one compiled mission). Curves:

* ``one_imu``: IMU 1 alone, double-integrated (the raw IMU of the paper's figure): IMU 2's noise
  is raised a thousandfold in that world, so the inverse-variance fusion weighs it out (IMU 1's
  samples are the same draws as in the other worlds).
* ``imu_only``: the paper's filter: the two IMUs fused, complementary filter + Kalman filter with
  no aiding. With no measurement update the Kalman filter is pure prediction, so this is the
  double integration of the FUSED IMUs: the gain over one IMU is the fusion's; in this simulator
  a filter can beat integration only when something aids it.
* ``baro_range``: the same with the barometer and the downward laser range.
* ``all_aiding``: every aiding sensor (baro, range, GPS, laser-scan matching, pad marker): the default.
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

CURVES = ("one_imu", "imu_only", "baro_range", "all_aiding")
LABELS = {
    "one_imu": "raw IMU: IMU 1 alone, double-integrated",
    "imu_only": "the paper's filter: two IMUs fused, KF without aiding",
    "baro_range": "KF + barometer + laser range",
    "all_aiding": "KF + every aiding sensor (the default)",
}


def _flags(curve: str) -> dict[str, float]:
    on = set(AIDING_SENSORS) if curve == "all_aiding" else set(SUITES.get(curve, ()))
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
    # One IMU: IMU 2 weighed out of the fusion (its noise x 1000: inverse-variance weight ~1e-6).
    one = jnp.asarray([1000.0 if c == "one_imu" else 1.0 for c in CURVES], jnp.float32)
    imu2 = params.sensors.imu2
    imu2 = imu2.replace(
        accel_noise_mps2_rthz=imu2.accel_noise_mps2_rthz * one, gyro_noise_rps_rthz=imu2.gyro_noise_rps_rthz * one
    )
    params = params.replace(estimation=est, sensors=params.sensors.replace(imu2=imu2))
    keys = jnp.stack([kn] * n)  # the same sensor noise in every world
    _, out = Mission(cfg).run_with_traces(params, scenes, keys)
    tr = out.traj1
    t = np.asarray(tr.t_s)
    valid = np.asarray(tr.valid)
    diff = np.asarray(tr.est_pos_w) - np.asarray(tr.pos_w)  # (n, T, 3)
    err = np.linalg.norm(diff, axis=-1)  # (n, T)
    err_h, err_v = np.linalg.norm(diff[..., :2], axis=-1), np.abs(diff[..., 2])
    pos = np.asarray(tr.pos_w)
    if not all(np.allclose(pos[0][valid[0]], pos[i][valid[0]], atol=1e-6) for i in range(1, n)):
        raise RuntimeError("figure 6: the worlds did not fly the same trajectory")
    summary: dict = {"seed": seed, "max_time_s": cfg.sim.max_time_s, "curves": {}}
    for i, c in enumerate(CURVES):
        e, v = err[i][valid[i]], valid[i]
        summary["curves"][c] = {
            "label": LABELS[c],
            "rmse_m": float(np.sqrt(np.mean(e**2))),
            "rmse_horizontal_m": float(np.sqrt(np.mean(err_h[i][v] ** 2))),
            "rmse_vertical_m": float(np.sqrt(np.mean(err_v[i][v] ** 2))),
            "max_m": float(e.max()),
            "final_m": float(e[-1]),
            "samples": int(len(e)),
        }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _plot(out_dir / "figure6.png", t, (err, err_h, err_v), valid)
    (out_dir / "figure6.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(path: Path, t, errs, valid) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    names = ("|est - true| (log)", "horizontal error", "vertical error")
    for ax, e, name in zip(axs, errs, names, strict=True):
        for i, c in enumerate(CURVES):
            ax.plot(t[i][valid[i]], e[i][valid[i]], label=LABELS[c], lw=1.2)
        ax.set_xlabel("time, s")
        ax.set_ylabel(f"position {name}, m")
        ax.grid(alpha=0.3)
    axs[0].set_yscale("log")
    axs[1].legend(fontsize=7)
    fig.suptitle(
        "One flight (flown on the truth), the same IMU samples: raw IMU vs the paper's filter vs aided filters",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
