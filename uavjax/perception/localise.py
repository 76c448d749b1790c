"""Fault localisation: detections -> points -> clustered faults -> matched to the truth.

Two methods (``LocaliseConfig.method``):

* ``drone_position`` (the paper's): a capture with any tile over the threshold
  reports the UAV's ESTIMATED position at that moment as the fault.
* ``wall_projection``: each detected tile's centre is back-projected through the
  camera model from the ESTIMATED pose and intersected with the known building
  (its boxes), giving a point on the wall.

Points are merged into at most ``F`` faults by greedy leader clustering (the
most confident unassigned point seeds a cluster of every unassigned point
within ``cluster_radius_m``; the fault is their confidence-weighted mean).
Matching to the true cracks (optimal assignment within ``gate_m``, on the
distance from the fault to the crack polyline) runs on the host with SciPy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.optimize import linear_sum_assignment

from uavjax.core.config import param
from uavjax.sensing import camera
from uavjax.world import facade
from uavjax.world.scene import Scene

METHODS = ("drone_position", "wall_projection")


@struct.dataclass
class LocaliseConfig:
    method: str = param("wall_projection", choices=METHODS, static=True, doc="how a detection becomes a point")
    # The detection rule belongs to the weights: chosen on rendered training worlds by `uavjax cnn rule`
    # and kept in their metadata (``mission_rule``); weights without one get FALLBACK_RULE.
    threshold: float = param(
        -1.0, lo=-1.0, hi=1.0, doc="tile crack probability that counts as a detection; < 0: the weights' rule"
    )
    cluster_radius_m: float = param(2.0, lo=0.0, lo_open=True, doc="detections closer than this merge, m")
    gate_m: float = param(1.5, lo=0.0, lo_open=True, doc="max fault-to-crack distance of a match, m")
    # The other method is scored too, from the same captures (columns ``<metric>_<method>``, before
    # the revisit); drone_position reports the drone, ~route.buffer_m (4 m) off the wall.
    other_gate_m: float = param(6.0, lo=0.0, lo_open=True, doc="gate_m of the other method's columns, m")
    min_votes: float = param(0.0, lo=0.0, doc="detections a cluster needs to become a fault; 0: the weights' rule")
    min_captures: float = param(
        0.0, lo=0.0, doc="distinct captures a cluster's detections must come from; 0: the weights' rule"
    )
    refine_radius_m: float = param(1.0, lo=0.0, lo_open=True, doc="revisit detections this close refine a fault, m")
    confirm_votes: float = param(
        0.0,
        lo=0.0,
        doc="revisit tiles within confirm_radius_m a revisited fault needs to stay reported (0: all stay)",
    )
    confirm_threshold: float = param(
        -1.0, lo=-1.0, hi=1.0, doc="tile crack probability a confirming revisit tile needs; < 0: the threshold"
    )
    # The close-up's pose estimate can be off by more than refine_radius_m (its detections then land
    # away from the fault), so confirmation may look wider than refinement does.
    confirm_radius_m: float = param(
        -1.0, lo=-1.0, doc="revisit tiles this close to a fault confirm it, m; < 0: refine_radius_m"
    )


# The detection rule's fields, and their values for weights whose metadata has no ``mission_rule``:
# threshold 0.9 because at 0.5 the first shipped CNN reported ~1.8 false tiles per rendered frame;
# one tile of one capture makes a fault.
RULE_FIELDS = ("threshold", "min_votes", "min_captures")
FALLBACK_RULE = (0.9, 1.0, 1.0)


def resolve_rule(cfg: LocaliseConfig, rule: tuple[float, float, float]) -> LocaliseConfig:
    """``cfg`` with its sentinels (threshold < 0, min_votes / min_captures <= 0) replaced by ``rule``'s values.

    Works on per-world arrays ``(W,)`` and scalars alike (host or traced)."""
    thr = jnp.where(jnp.asarray(cfg.threshold) < 0, rule[0], cfg.threshold)
    votes = jnp.where(jnp.asarray(cfg.min_votes) <= 0, rule[1], cfg.min_votes)
    caps = jnp.where(jnp.asarray(cfg.min_captures) <= 0, rule[2], cfg.min_captures)
    return cfg.replace(threshold=thr, min_votes=votes, min_captures=caps)


def other_method(method: str) -> str:
    """The localisation method that is not ``method``."""
    return next(m for m in METHODS if m != method)


def tile_rays(cam_cfg, pos_w, quat_wxyz, centers_px):
    """World ray directions (N, 3) through tile centres ``centers_px (N, 2)`` from a pose."""
    return camera.pixel_ray(cam_cfg, pos_w, quat_wxyz, centers_px[:, 0], centers_px[:, 1])


def project_to_building(scene: Scene, origin_w, dir_w):
    """Hit points (N, 3) of rays on the known building walls and whether they hit one (N,)."""
    bare = scene.replace(
        obs_box_mask=jnp.zeros_like(scene.obs_box_mask), obs_cyl_mask=jnp.zeros_like(scene.obs_cyl_mask)
    )
    hit = camera.raycast(bare, origin_w, dir_w)
    return hit.point_w, hit.code >= 0


def detection_points(cfg: LocaliseConfig, cam_cfg, scene: Scene, probs, est_pos_w, est_quat, cap_mask, centers_px):
    """Candidate fault points of one world's captures.

    Args:
      probs: (M, T) tile crack probabilities of M captures with T tiles each.
      est_pos_w (M, 3), est_quat (M, 4): ESTIMATED poses at the captures.
      cap_mask: (M,) valid captures.
      centers_px: (T, 2) tile centres, px.

    Returns:
      points_w (M*T, 3), weight (M*T,) (the probability, 0 where no detection).
    """
    det = (probs > cfg.threshold) & cap_mask[:, None]
    if cfg.method == "drone_position":
        any_det = jnp.any(det, axis=1)
        pts = jnp.repeat(est_pos_w[:, None, :], probs.shape[1], axis=1)
        w = jnp.where(any_det, jnp.max(jnp.where(det, probs, 0.0), axis=1), 0.0)
        # One point per capture: keep it on the first tile, zero weight on the others.
        first = jnp.arange(probs.shape[1]) == 0
        w = jnp.where(first[None, :], w[:, None], 0.0)
        return pts.reshape(-1, 3), w.reshape(-1)
    dirs = jax.vmap(lambda p, q: tile_rays(cam_cfg, p, q, centers_px))(est_pos_w, est_quat)  # (M,T,3)
    pts, ok = jax.vmap(lambda o, d: project_to_building(scene, o, d))(est_pos_w, dirs)
    w = jnp.where(det & ok, probs, 0.0)
    return pts.reshape(-1, 3), w.reshape(-1)


def cluster(
    points_w,
    weight,
    radius_m,
    n_faults: int,
    min_votes,
    n_candidates: int | None = None,
    min_captures=1.0,
    points_per_capture: int = 1,
):
    """Greedy leader clustering of weighted points into at most ``n_faults`` faults, the best supported kept.

    Leader clustering (seed = the heaviest free point, members = free points within
    ``radius_m``) forms up to ``n_candidates`` clusters (default ``max(4 n_faults, 64)``).
    Those with ``min_votes`` members from at least ``min_captures`` distinct captures
    (the points come capture by capture, ``points_per_capture`` each) compete for the
    ``n_faults`` slots by summed member weight (support: many confident tiles beat one),
    and the winners keep their discovery order, so with no competition the result is
    plain leader clustering's.

    Returns:
      faults_w (F, 3), confidence (F,) (max member weight), votes (F,), mask (F,),
      weight (F,) (summed member weight, what :func:`refine` pools the revisit with),
      dropped () int32 (qualifying clusters left out for want of slots; +1 when weighted
      points were still unclustered after ``n_candidates`` clusters).
    """
    k = max(4 * n_faults, 64) if n_candidates is None else max(n_candidates, n_faults)

    def body(free, _):
        w_free = jnp.where(free, weight, 0.0)
        seed = jnp.argmax(w_free)
        ok = w_free[seed] > 0
        near = free & (weight > 0) & (jnp.linalg.norm(points_w - points_w[seed], axis=-1) <= radius_m)
        wm = jnp.where(near, weight, 0.0)
        center = jnp.sum(wm[:, None] * points_w, 0) / jnp.maximum(jnp.sum(wm), 1e-12)
        votes = jnp.sum(near)
        n_caps = jnp.sum(jnp.any(near.reshape(-1, points_per_capture), axis=1))
        good = ok & (votes >= min_votes) & (n_caps >= min_captures)
        return free & ~near, (center, jnp.max(wm), votes, good, jnp.sum(wm))

    free, (faults, conf, votes, mask, wsum) = jax.lax.scan(body, weight > 0, None, k)
    _, top = jax.lax.top_k(jnp.where(mask, wsum, -1.0), n_faults)
    chosen = jnp.zeros(k, bool).at[top].set(True) & mask
    idx = jnp.arange(k)
    order = jnp.argsort(jnp.where(chosen, idx, k + idx))[:n_faults]
    left = jnp.any(free & (weight > 0))
    dropped = jnp.sum(mask & ~chosen).astype(jnp.int32) + left.astype(jnp.int32)
    return faults[order], conf[order], votes[order], chosen[order], wsum[order], dropped


def refine(cfg: LocaliseConfig, faults_w, fault_mask, fault_weight, points_w, weight, owner):
    """Refine each fault with its revisit detections, pooled with the inspection's.

    ``owner (P,)`` is the fault index each revisit point belongs to (-1: none);
    ``fault_weight (F,)`` the summed weight of the inspection detections behind each
    fault (:func:`cluster`). A fault with revisit points within ``refine_radius_m``
    moves to the weighted mean of all its detections, inspection and revisit alike;
    otherwise it stays. (Moving to the revisit points alone made the error worse:
    their poses come from one hover, so their estimate errors do not average out.)
    """
    r = cfg.refine_radius_m

    def row(args):  # one fault's own near points: (P,) at a time, not a faults x points x 3 array
        i, fault = args
        wm = jnp.where((owner == i) & (jnp.linalg.norm(points_w - fault, axis=-1) <= r), weight, 0.0)
        return jnp.sum(wm), jnp.sum(wm[:, None] * points_w, 0)

    tot, near_sum = jax.lax.map(row, (jnp.arange(faults_w.shape[0]), faults_w), batch_size=8)
    w0 = jnp.where(fault_mask, fault_weight, 0.0)
    pooled = w0[:, None] * faults_w + near_sum
    new = pooled / jnp.maximum(w0 + tot, 1e-12)[:, None]
    return jnp.where(((tot > 0) & fault_mask)[:, None], new, faults_w)


def near_votes(faults_w, points_w, weight, owner, radius_m):
    """Revisit detections ``(F,)`` int32 near each fault: points of its own re-imaging captures
    (``owner``, as :func:`refine`) with weight > 0 within ``radius_m`` of it."""

    def row(args):
        i, fault = args
        return jnp.sum((owner == i) & (weight > 0) & (jnp.linalg.norm(points_w - fault, axis=-1) <= radius_m))

    return jax.lax.map(row, (jnp.arange(faults_w.shape[0]), faults_w), batch_size=8).astype(jnp.int32)


def confirm_radius(cfg: LocaliseConfig):
    """The radius (m) within which revisit tiles confirm a fault: ``confirm_radius_m``, or
    ``refine_radius_m`` where that is < 0 (scalars or per-world arrays)."""
    return jnp.where(jnp.asarray(cfg.confirm_radius_m) < 0, cfg.refine_radius_m, cfg.confirm_radius_m)


def confirmed(confirm_votes, fault_mask, revisited, near_votes):
    """The faults still reported after the revisit ``(F,)``: a fault whose close-up views were taken
    (``revisited``) stays only with ``confirm_votes`` revisit detections near it; a fault the revisit
    flight did not view stays as it was (no new evidence either way). Works on host and traced arrays."""
    return fault_mask & (~revisited | (near_votes >= confirm_votes))


def fault_crack_distances(scene: Scene, faults_w):
    """(F, C) distance (m) from each fault to each true crack polyline (inf for absent cracks)."""
    pts, valid = facade.crack_polyline_w(scene)
    if pts.shape[0] == 0:
        return jnp.zeros((faults_w.shape[0], 0))
    d = jax.vmap(lambda p: jax.vmap(lambda c, v: facade.point_polyline_distance(p, c, v))(pts, valid))(faults_w)
    return jnp.where(scene.crack_mask[None, :], d, jnp.inf)


def match_pairs(dist_fc: np.ndarray, fault_mask: np.ndarray, crack_mask: np.ndarray, gate_m: float):
    """One world's fault-to-crack assignment (host side, SciPy): distances ``(F, C)``, masks ``(F,)``, ``(C,)``.

    Returns ``(fault (K,), crack (K,), dist_m (K,))``: the matched pairs (each within ``gate_m``) of
    the assignment that minimises the summed distance.
    """
    fi = np.nonzero(fault_mask)[0]
    ci = np.nonzero(crack_mask)[0]
    if not (len(fi) and len(ci)):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    cost = dist_fc[np.ix_(fi, ci)]
    big = 1e6
    c = np.where(np.isfinite(cost) & (cost <= gate_m), cost, big)
    r, k = linear_sum_assignment(c)
    good = c[r, k] < big
    return fi[r[good]], ci[k[good]], cost[r[good], k[good]]


def match_metrics(dist_fc: np.ndarray, fault_mask: np.ndarray, crack_mask: np.ndarray, gate_m: np.ndarray) -> dict:
    """Per-world match metrics from batched distances ``(W, F, C)`` (host side, SciPy).

    Returns columns (W,): recall, precision, false_alarms, n_faults, n_matched,
    loc_err_median_m, loc_err_p95_m, loc_err_max_m (NaN where undefined); and per crack slot
    (W, C): crack_err_m (the matched fault's distance; NaN when missed or no crack) and
    crack_matched (1 matched, 0 missed, -1 no crack in the slot).
    """
    w, n_c = dist_fc.shape[0], dist_fc.shape[2]
    out = {k: np.full(w, np.nan) for k in ("recall", "precision", "loc_err_median_m", "loc_err_p95_m", "loc_err_max_m")}
    out["false_alarms"] = np.zeros(w, np.int64)
    out["n_faults"] = np.zeros(w, np.int64)
    out["n_matched"] = np.zeros(w, np.int64)
    out["crack_err_m"] = np.full((w, n_c), np.nan)
    out["crack_matched"] = np.where(np.asarray(crack_mask, bool), 0, -1).astype(np.int64)
    gate = np.broadcast_to(np.asarray(gate_m, float), (w,))
    for i in range(w):
        fi = np.nonzero(fault_mask[i])[0]
        ci = np.nonzero(crack_mask[i])[0]
        nf, nc = len(fi), len(ci)
        _, kc, matched = match_pairs(dist_fc[i], fault_mask[i], crack_mask[i], gate[i])
        out["crack_err_m"][i, kc] = matched
        out["crack_matched"][i, kc] = 1
        out["n_faults"][i] = nf
        out["n_matched"][i] = len(matched)
        out["false_alarms"][i] = nf - len(matched)
        if nc:
            out["recall"][i] = len(matched) / nc
        if nf:
            out["precision"][i] = len(matched) / nf
        if len(matched):
            out["loc_err_median_m"][i] = np.median(matched)
            out["loc_err_p95_m"][i] = np.percentile(matched, 95)
            out["loc_err_max_m"][i] = np.max(matched)
    return out
