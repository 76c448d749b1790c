"""Per-world metric columns of a mission batch (host side: assignment matching, flight stats)."""

from __future__ import annotations

import warnings

import jax
import numpy as np

from uavjax.core import phases
from uavjax.guidance import avoid
from uavjax.mission.types import EstBundle, MissionOutput
from uavjax.perception import localise


def _np(x):
    return np.asarray(jax.device_get(x))


def metrics_table(cfg, params, out: MissionOutput) -> dict[str, np.ndarray]:
    """Per-world metric columns (W,) of a mission batch's output (host arrays)."""
    s1, final = out.state1, out.final
    m = final.metrics
    b: EstBundle = final.est
    scenes = out.scenes
    gate = _np(params.localise.gate_m)
    cmask = _np(scenes.crack_mask)
    fmask = _np(out.fault_mask)
    cols: dict[str, np.ndarray] = {}
    before = localise.match_metrics(_np(out.dist_fc), fmask, cmask, gate)
    after = (
        localise.match_metrics(_np(out.dist_fc_refined), _np(out.fault_mask_revisit), cmask, gate)
        if out.dist_fc_refined is not None
        else before
    )
    for k in (
        "recall",
        "precision",
        "false_alarms",
        "loc_err_median_m",
        "loc_err_p95_m",
        "loc_err_max_m",
        "n_faults",
        "n_matched",
    ):
        cols[k] = before[k]
        cols[f"{k}_revisit"] = after[k]
    # Per crack slot (W, C): results columns crack_err_m[0..C-1] etc.; results.crack_table pools them.
    cols["crack_matched"] = before["crack_matched"]
    cols["crack_err_m"] = before["crack_err_m"]
    cols["crack_err_revisit_m"] = after["crack_err_m"]
    method, other = cfg.localise.method, localise.other_method(cfg.localise.method)
    gate_o = _np(params.localise.other_gate_m)
    by_other = localise.match_metrics(_np(out.dist_fc_other), _np(out.fault_mask_other), cmask, gate_o)
    for k in ("recall", "precision", "false_alarms", "loc_err_median_m", "loc_err_p95_m"):
        cols[f"{k}_{method}"] = before[k]
        cols[f"{k}_{other}"] = by_other[k]
    cols["coverage"] = _np(out.coverage)
    cols["unreachable_frac"] = _np(out.unreachable_frac)
    cols["coverage_reachable"] = _np(out.coverage_reachable)
    cols["coverage_wall"] = _np(out.coverage_wall)  # (W, V): results columns coverage_wall[0..V-1]
    cols["collisions"] = _np(m.collisions)
    cols["min_clearance_m"] = _np(m.min_clearance_m)
    av = final.avoid
    if av is not None:
        cols["collisions"] = cols["collisions"] + _np(av.mover_contacts)
        cols["mover_collisions"] = _np(av.mover_contacts)
        cols["min_clearance_m"] = np.minimum(cols["min_clearance_m"], _np(av.mover_clearance_m))
        cols["time_avoiding_s"] = _np(av.avoid.time_avoiding_s)
        cols["avoid_engagements"] = _np(av.avoid.engagements)
    tr = out.traj1
    r = out.routes
    dev_max, dev_mean, dev_rms = avoid.deviation_summary_batch(tr.pos_w, tr.valid, r.pos_w, r.mask)
    cols["route_dev_max_m"] = _np(dev_max)
    cols["route_dev_mean_m"] = _np(dev_mean)
    cols["route_dev_rmse_m"] = _np(dev_rms)
    # Control quality over the whole mission (both flights): tilt and thrust of the true body, the
    # hover-waypoint response on the position the controller flew on (sim.types.Metrics).
    flying_s = _np(m.phase_time_s).sum(-1)
    cols["tilt_max_deg"] = np.rad2deg(_np(m.tilt_max_rad))
    cols["thrust_mean_n"] = _np(m.thrust_n_s) / np.maximum(flying_s, 1e-9)
    cols["thrust_peak_n"] = _np(m.thrust_peak_n)
    cols["rotor_thrust_peak_n"] = _np(m.rotor_peak_n)
    n_hover = _np(m.hover_n)
    cols["hover_waypoints"] = n_hover
    with np.errstate(invalid="ignore", divide="ignore"):
        cols["overshoot_mean_m"] = np.where(n_hover > 0, _np(m.overshoot_sum_m) / n_hover, np.nan)
        cols["settle_mean_s"] = np.where(n_hover > 0, _np(m.settle_sum_s) / n_hover, np.nan)
    cols["overshoot_max_m"] = np.where(n_hover > 0, _np(m.overshoot_max_m), np.nan)
    cols["settle_max_s"] = np.where(n_hover > 0, _np(m.settle_max_s), np.nan)
    t1 = _np(s1.metrics.done_time_s)
    # The fault-visit flight's clock goes on from the inspection flight's end (which ran idle up to one
    # slow tick after its done time): its flown time is its done time minus that start.
    t2 = _np(m.done_time_s) - _np(s1.t_s) if out.state2 is not None else np.zeros_like(t1)
    cols["inspection_time_s"] = t1
    cols["mission_time_s"] = t1 + t2
    cols["finished"] = np.isfinite(t1 + t2)
    cols["path_length_m"] = _np(m.path_length_m)
    cols["energy_j"] = _np(m.energy_j)
    n = np.maximum(_np(b.n), 1)
    cols["est_pos_rmse_m"] = np.sqrt(_np(b.err_sq_sum) / n)
    cols["est_pos_max_m"] = _np(b.err_max_m)
    cols["nees_mean"] = _np(b.nees_sum) / n
    cols["est_in_3sigma_frac"] = _np(b.nees_in_3sigma) / n
    cols["att_err_max_deg"] = np.rad2deg(_np(b.att_err_max_rad))
    cols["est_resets"] = _np(b.est.ins.n_resets)
    s1_err = np.linalg.norm(_np(s1.est.est.pos_w) - _np(s1.data.qpos[:, :3]), axis=-1)
    cols["est_pos_err_end_inspection_m"] = s1_err
    cols["diverged"] = _np(final.diverged)
    home = _np(scenes.home_w)
    cols["home_error_m"] = np.linalg.norm(_np(final.data.qpos[:, :2]) - home[:, :2], axis=-1)
    for k, name in enumerate(phases.PHASE_NAMES):
        cols[f"time_{name}_s"] = _np(m.phase_time_s[:, k])
    cols["n_captures"] = _np(out.caps1.n)
    # A revisit capture fills its fault's slot (the last one at that viewpoint stays).
    cols["n_visit_captures"] = (
        _np(out.caps2.mask).sum(axis=-1) if out.caps2 is not None else np.zeros_like(cols["n_captures"])
    )
    # The believed pose each inspection capture was reported with vs the true one (localisation's input).
    c = out.caps1
    used = np.arange(c.mask.shape[-1])[None] < _np(c.n)[:, None]
    cap_err = np.where(used, np.linalg.norm(_np(c.est_pos_w) - _np(c.true_pos_w), axis=-1), np.nan)
    with warnings.catch_warnings():  # a world without captures: NaN, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        cols["capture_pos_err_mean_m"] = np.nanmean(cap_err, axis=-1)
        cols["capture_pos_err_max_m"] = np.nanmax(cap_err, axis=-1)
    # Overflow counters (sizing.OVERFLOW_COLUMNS): non-zero means data was dropped.
    cols["capture_overflow"] = _np(out.caps1.overflow)
    cols["route_overflow"] = _np(out.routes.overflow)
    cols["laps_capped"] = _np(out.routes.laps_capped)
    cols["fault_overflow"] = _np(out.fault_dropped)
    cols["coverage_overflow"] = _np(out.coverage_overflow)
    if out.visits is not None:
        cols["visit_route_overflow"] = _np(out.visits.overflow)
        cols["visit_capture_overflow"] = _np(out.caps2.overflow)
    else:
        cols["visit_route_overflow"] = np.zeros_like(cols["route_overflow"])
        cols["visit_capture_overflow"] = np.zeros_like(cols["capture_overflow"])
    cols["n_laps"] = _np(out.routes.n_laps)
    return cols
