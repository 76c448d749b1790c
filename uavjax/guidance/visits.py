"""Fault-visit routes: viewpoints at each fault, shortest paths around the building, a tour.

Viewpoints at ``fault_standoff_m`` along the nearest wall's outward normal
(pushed out to the stand-off polygon if a second wall is closer), joined
by shortest paths on the visibility graph of the buffered polygon's
vertices, start and viewpoints (edges must not enter the footprint
buffered by ``min(buffer, standoff) - 1 cm``); all-pairs shortest paths by
Floyd-Warshall; order nearest-neighbour then 2-opt; altitude linear in the
path length along each leg; hover ``hover_s`` at each viewpoint. Pure
single-world JAX functions with padded, masked outputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from uavjax.core.config import ConfigError
from uavjax.core.geometry import closest_on_polygon, cross2, point_in_polygon, wall_frames
from uavjax.core.phases import LAND, RETURN, TAKEOFF, VISIT
from uavjax.guidance.planning import Route, RouteConfig, _assemble, buffer_footprint, facing_yaw
from uavjax.world.scene import Scene

_VIS_EPS_M = 0.01  # visibility obstacle = footprint buffered by clearance minus this


# ----------------------------------------------------------------------------- fault visits


def segment_blocked(a, b, poly_xy, poly_mask, n_samples: int = 4):
    """Whether segments ``a -> b`` (..., 2) enter the interior of a padded polygon; (...,) bool.

    A proper crossing of any polygon edge, or one of ``n_samples`` points along
    the segment inside the polygon (catches passing exactly through a vertex).
    """
    q0, q1, _, _, _, qm = wall_frames(poly_xy, poly_mask)
    a_, b_ = a[..., None, :], b[..., None, :]
    ab = b_ - a_
    o1 = cross2(ab, q0 - a_)
    o2 = cross2(ab, q1 - a_)
    o3 = cross2(q1 - q0, a_ - q0)
    o4 = cross2(q1 - q0, b_ - q0)
    crosses = jnp.any((o1 * o2 < 0) & (o3 * o4 < 0) & qm, axis=-1)
    ts = (jnp.arange(n_samples) + 0.5) / n_samples
    samples = a[..., None, :] + ts[:, None] * (b - a)[..., None, :]
    inside = jnp.any(point_in_polygon(samples, poly_xy, poly_mask), axis=-1)
    return crosses | inside


def shortest_paths(weights: jax.Array):
    """Floyd-Warshall on a dense ``(M, M)`` weight matrix (``inf`` = no edge).

    Returns:
      dist (M, M); next_hop (M, M) int32 (first node after ``i`` on the way to ``j``, -1 if none).
    """
    m = weights.shape[0]
    nxt = jnp.where(jnp.isfinite(weights), jnp.arange(m, dtype=jnp.int32)[None, :], -1)

    def body(kk, carry):
        dist, hop = carry
        via = dist[:, kk][:, None] + dist[kk, :][None, :]
        better = via < dist
        return jnp.where(better, via, dist), jnp.where(better, hop[:, kk][:, None], hop)

    return jax.lax.fori_loop(0, m, body, (weights, nxt))


def _path_nodes(hop, u, v, m: int):
    """Nodes (m,) of the path u -> v from a next-hop matrix, and their validity (m,)."""

    def step(cur, _):
        nx = jnp.where(cur == v, v, hop[jnp.maximum(cur, 0), v])
        nx = jnp.where(nx < 0, v, nx)
        return nx, nx

    _, rest = jax.lax.scan(step, u, None, length=m - 1)
    path = jnp.concatenate([jnp.atleast_1d(u), rest])
    hits = jnp.cumsum(path == v)
    valid = (hits == 0) | ((path == v) & (hits == 1))
    return path, valid


def tour_order(cost, active, n_iter: int):
    """Closed tour from node 0 over the active nodes ``1..F``: nearest neighbour, then 2-opt.

    Args:
      cost: (F+1, F+1) symmetric leg costs (node 0 = start and end).
      active: (F,) bool, nodes ``1..F`` to visit.
      n_iter: max 2-opt moves (best improvement first).

    Returns:
      seq (F+2,) int32 node indices ``[0, v1, .., vk, 0, 0, ..]``; k () int32.
    """
    nf = active.shape[0]

    def nn_step(i, carry):
        cur, seen, seq = carry
        c = jnp.where(active & ~seen, cost[cur, 1:], jnp.inf)
        best = jnp.argmin(c)
        ok = jnp.isfinite(c[best])
        seq = seq.at[i + 1].set(jnp.where(ok, best + 1, 0))
        seen = seen.at[best].set(seen[best] | ok)
        return jnp.where(ok, best + 1, cur), seen, seq

    _, _, seq = jax.lax.fori_loop(0, nf, nn_step, (0, jnp.zeros(nf, bool), jnp.zeros(nf + 2, jnp.int32)))
    k = jnp.sum(active)
    pos = jnp.arange(nf + 2)

    def two_opt(carry):
        seq, _, it = carry
        s = seq
        sp, sn = jnp.roll(s, 1), jnp.roll(s, -1)
        i, j = pos[:, None], pos[None, :]
        delta = (
            cost[sp[:, None], s[None, :]] + cost[s[:, None], sn[None, :]] - cost[sp, s][:, None] - cost[s, sn][None, :]
        )
        ok = (i >= 1) & (i < j) & (j <= k)
        delta = jnp.where(ok, delta, jnp.inf)
        flat = jnp.argmin(delta)
        bi, bj = flat // (nf + 2), flat % (nf + 2)
        improve = delta[bi, bj] < -1e-6
        rev = jnp.where((pos >= bi) & (pos <= bj), bi + bj - pos, pos)
        seq = jnp.where(improve, s[rev], s)
        return seq, improve, it + 1

    seq, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < n_iter), two_opt, (seq, jnp.array(True), 0))
    return seq, k


def _viewpoints(fp_xy_w, fp_mask, faults_w, standoff_m, stand_xy, stand_mask, mount_pitch_rad, min_alt_m):
    faults_w = jnp.asarray(faults_w, jnp.float32)
    fxy = faults_w[:, :2]
    proj, wall, _ = closest_on_polygon(fxy, fp_xy_w, fp_mask)
    _, _, _, _, nrm, _ = wall_frames(fp_xy_w, fp_mask)
    vp = proj + standoff_m * nrm[wall]
    on_b, _, dist_b = closest_on_polygon(vp, stand_xy, stand_mask)
    inside = point_in_polygon(vp, stand_xy, stand_mask) & (dist_b > 1e-3)
    vp = jnp.where(inside[:, None], on_b, vp)
    vec = fxy - vp
    yaw = jnp.arctan2(vec[:, 1], vec[:, 0])
    z = jnp.maximum(faults_w[:, 2] + jnp.linalg.norm(vec, axis=-1) * jnp.tan(mount_pitch_rad), min_alt_m)
    return jnp.concatenate([vp, z[:, None]], axis=-1), yaw


def _clearances(cfg: RouteConfig):
    """Stand-off of the fault viewpoints and clearance of the visibility obstacle, m."""
    standoff = jnp.where(cfg.fault_standoff_m > 0, cfg.fault_standoff_m, cfg.buffer_m)
    clear = jnp.maximum(jnp.minimum(cfg.buffer_m, standoff) - _VIS_EPS_M, 1e-3)
    return standoff, clear


def _visibility(nodes_xy, nodes_mask, obst_xy, obst_mask):
    a = jnp.broadcast_to(nodes_xy[:, None], (nodes_xy.shape[0],) * 2 + (2,))
    b = jnp.swapaxes(a, 0, 1)
    blocked = segment_blocked(a, b, obst_xy, obst_mask)
    ok = nodes_mask[:, None] & nodes_mask[None, :] & ~blocked
    w = jnp.where(ok, jnp.linalg.norm(a - b, axis=-1), jnp.inf)
    return jnp.where(jnp.eye(w.shape[0], dtype=bool), 0.0, w)


def plan_fault_visits(scene: Scene, cfg: RouteConfig, faults_w, fault_mask, start_w, mount_pitch_rad=0.0) -> Route:
    """Second flight: from ``start_w`` to a viewpoint facing each fault, then home and land.

    Args:
      scene: one world's scene.
      cfg: route parameters (``max_faults`` must equal ``F``).
      faults_w: (F, 3) m, fault positions (e.g. estimated crack centres).
      fault_mask: (F,) bool.
      start_w: (3,) m, start (home on the ground); the route returns above it.
      mount_pitch_rad: camera pitch (positive down), to put the fault on the optical axis.

    Returns:
      :class:`Route`; ``phase`` VISIT on the legs to the viewpoints, ``hover_s`` and
      ``fault_index`` at the viewpoints (which are also ``capture``), RETURN, LAND.
    """
    nf = faults_w.shape[0]
    if nf != cfg.max_faults:
        raise ConfigError(f"max_faults: faults_w has {nf} slots but max_faults is {cfg.max_faults}")
    standoff, clear = _clearances(cfg)
    start_w = jnp.asarray(start_w, jnp.float32)
    fault_mask = jnp.asarray(fault_mask, bool)
    # Route polygon (graph nodes), stand-off polygon (viewpoints), obstacle: one vmapped buffer.
    dists = jnp.stack([jnp.asarray(cfg.buffer_m, jnp.float32), standoff, clear])
    polys, pmasks = jax.vmap(buffer_footprint, in_axes=(None, None, 0, None, None))(
        scene.fp_xy_w, scene.fp_mask, dists, cfg.corner_style, cfg.corner_points
    )
    vp, vp_yaw = _viewpoints(
        scene.fp_xy_w, scene.fp_mask, faults_w, standoff, polys[1], pmasks[1], mount_pitch_rad, cfg.min_alt_m
    )
    xy = jnp.concatenate([start_w[None, :2], vp[:, :2], polys[0]])
    ok = jnp.concatenate([jnp.ones(1, bool), fault_mask, pmasks[0]])
    m = xy.shape[0]
    dist, hop = shortest_paths(_visibility(xy, ok, polys[2], pmasks[2]))

    z0 = jnp.maximum(start_w[2], cfg.takeoff_alt_m)
    z_home = jnp.asarray(cfg.takeoff_alt_m, jnp.float32)
    z_stop = jnp.concatenate([z0[None], vp[:, 2]])
    dxy = dist[: nf + 1, : nf + 1]
    cost = jnp.sqrt(dxy**2 + (z_stop[:, None] - z_stop[None, :]) ** 2)
    reachable = fault_mask & jnp.isfinite(dist[0, 1 : nf + 1])
    seq, k = tour_order(cost, reachable, n_iter=nf * nf + 1)

    legs = jnp.arange(nf + 1)
    u_node, v_node = seq[legs], seq[legs + 1]
    leg_ok = legs <= k
    paths, pvalid = jax.vmap(lambda u, v: _path_nodes(hop, u, v, m))(u_node, v_node)  # (L, M)
    pxy = xy[paths]
    step = jnp.linalg.norm(jnp.diff(pxy, axis=1), axis=-1) * pvalid[:, 1:]
    along = jnp.concatenate([jnp.zeros((nf + 1, 1)), jnp.cumsum(step, axis=1)], axis=1)
    # Altitude linear in the path length (a vertical leg, e.g. two faults seen from one point, at its end).
    frac = jnp.where(along[:, -1:] > 1e-6, along / jnp.maximum(along[:, -1:], 1e-9), jnp.arange(m)[None] >= 1)
    za = z_stop[u_node]
    zb = jnp.where(legs == k, z_home, z_stop[v_node])
    pz = za[:, None] + (zb - za)[:, None] * frac
    last = jnp.arange(m)[None, :] == jnp.sum(pvalid, axis=1, keepdims=True) - 1
    is_vp = last & (legs < k)[:, None]
    kp_leg = jnp.concatenate([pxy, pz[..., None]], axis=-1)[:, 1:]
    kp_ok = (pvalid & leg_ok[:, None])[:, 1:]
    kp_phase = jnp.where((legs < k)[:, None], VISIT, RETURN) * jnp.ones((1, m - 1), jnp.int32)
    kp_fault = jnp.where(is_vp, v_node[:, None] - 1, -1)[:, 1:]
    kp_hover = jnp.where(is_vp, cfg.hover_s, 0.0)[:, 1:]

    take = jnp.array([start_w[0], start_w[1], z0])
    land = jnp.array([start_w[0], start_w[1], cfg.land_alt_m])
    kp = jnp.concatenate([take[None], kp_leg.reshape(-1, 3), land[None]])
    valid = jnp.concatenate([jnp.ones(1, bool), kp_ok.reshape(-1), jnp.ones(1, bool)])
    phase = jnp.concatenate([jnp.full(1, TAKEOFF), kp_phase.reshape(-1), jnp.full(1, LAND)]).astype(jnp.int32)
    fault = jnp.concatenate([jnp.full(1, -1), kp_fault.reshape(-1), jnp.full(1, -1)]).astype(jnp.int32)
    hover = jnp.concatenate([jnp.zeros(1), kp_hover.reshape(-1), jnp.zeros(1)])
    f = _assemble(kp, valid, phase, fault >= 0, hover, fault, cfg.spacing_m, cfg.max_waypoints)
    f["capture"] = f["fault_index"] >= 0
    yaw = facing_yaw(f["pos_w"][:, :2], scene.fp_xy_w, scene.fp_mask)
    yaw = jnp.where(f["fault_index"] >= 0, vp_yaw[jnp.maximum(f["fault_index"], 0)], yaw)
    return Route(
        yaw_rad=yaw,
        n_laps=jnp.zeros((), jnp.int32),
        laps_capped=jnp.zeros((), bool),
        fault_skipped=fault_mask & ~reachable,
        avoid_scale=jnp.ones(cfg.max_waypoints),
        **f,
    )
