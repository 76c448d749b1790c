"""Route planning: the buffered footprint and the inspection laps around it.

Everything here is a pure single-world JAX function (``jax.vmap`` it over
worlds) with static shapes: variable-length results are padded and masked.

Buffered footprint
  The outward offset of the footprint polygon by ``buffer_m``. Convex corners
  get a join: ``"manhattan"`` (the paper's L1 offset; a chamfer, shapely's
  ``join_style="bevel"``), ``"square"`` (L-inf; a mitre) or ``"round"``
  (``corner_points`` points on the arc, shapely's ``quad_segs =
  corner_points - 1``). It is computed as GEOS does: the raw offset curve
  (offset edges, joins, and a detour through the vertex at concave corners)
  is cut at its self-intersections, and a piece is dropped when a point just
  outside it (on its exterior, right-hand side) lies in the union of the
  footprint, the edge bands and the corner pieces; collinear overlaps (two
  mitres over a narrow court) are kept once. So narrow courts (a U court
  narrower than two buffers) fill in. The L1 chamfer passes a convex corner
  at d / sqrt(2) (2.83 m for d = 4 m) in Euclidean distance; "square" and
  "round" keep d (round: less the chord sagitta, d (1 - cos(45 deg / (n - 1)))).

Inspection route (:func:`plan_inspection`)
  Take off at home to ``takeoff_alt_m``; fly to the lap start (the point of
  the buffered polygon nearest home); fly laps counter-clockwise around the
  buffered polygon at altitudes ``min_alt_m ... H - d tan(vfov/2 - pitch)``
  (the last lap's image reaches the roof line), spaced by at most
  ``(1 - overlap)`` times the image's vertical footprint on the wall at the
  stand-off ``d``; climb at the lap start; fly back above home; land. Every
  leg is densified to at most ``spacing_m`` between waypoints. Yaw (body +x =
  camera) faces the nearest wall point, so it turns smoothly along chamfers
  and arcs; at a concave corner vertex it takes the bisector.

Court pass (:func:`court`)
  A court narrower than two stand-offs (a U's) is bridged by the buffered
  footprint, so its walls would be out of reach; every lap then leaves the
  polygon at the mouth, flies down the court's centreline at a reduced
  stand-off with camera stops facing each side wall and the base, and rejoins
  the lap (``route.court_pass``). The avoidance threshold scales with that
  stand-off there (``Route.avoid_scale``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core import rotation
from uavjax.core.config import ConfigError, param
from uavjax.core.geometry import closest_on_polygon, cross2, dot2, point_in_polygon, wall_frames
from uavjax.core.phases import DONE, INSPECT, LAND, RETURN, TAKEOFF
from uavjax.world.scene import Scene

CORNER_STYLES = ("manhattan", "square", "round")
CAPTURE_MODES = ("time", "distance")
SHAPELY_JOIN = {"manhattan": "bevel", "square": "mitre", "round": "round"}

_PROBE_M = 1e-3  # a raw offset piece is kept iff the point this far to its right is outside the buffer
_SPLIT_EPS_M = 1e-4  # self-intersections this close to a segment end are ignored
_MAX_SPLITS = 8  # split points kept per raw offset segment (<= 4 seen for rect/L/T/U, buffers 0.5-20 m)
_TIE_M = 1e-3  # nearest-wall ties (concave corners) within this distance are averaged


@struct.dataclass
class RouteConfig:
    """Inspection and fault-visit route parameters (per-world floats unless static)."""

    buffer_m: float = param(4.0, lo=0.0, lo_open=True, doc="stand-off of the inspection laps from the wall, m")
    # Default "round": the paper's Manhattan chamfer passes convex corners at buffer/sqrt(2)
    # (2.83 m for 4 m), inside the 3 m avoidance threshold; arcs keep the full buffer.
    corner_style: str = param(
        "round", choices=CORNER_STYLES, static=True, doc="convex-corner join: L1 chamfer (paper), L-inf mitre, arc"
    )
    corner_points: int = param(5, lo=2, hi=64, static=True, doc="points per rounded corner (round style)")
    spacing_m: float = param(2.0, lo=0.0, lo_open=True, doc="max distance between consecutive waypoints, m")
    min_alt_m: float = param(1.5, lo=0.0, lo_open=True, doc="altitude of the first lap, m")
    overlap: float = param(0.3, lo=0.0, hi=0.9, doc="vertical image overlap between laps, fraction")
    max_waypoints: int = param(2048, lo=4, hi=1 << 20, static=True, doc="padded waypoint count")
    max_laps: int = param(16, lo=1, hi=256, static=True, doc="max inspection laps")
    takeoff_alt_m: float = param(2.0, lo=0.0, lo_open=True, doc="take-off / return altitude above home, m")
    land_alt_m: float = param(
        0.45, lo=0.0, doc="height of the final landing waypoint above home, m (hull rests at 0.35)"
    )
    fault_standoff_m: float = param(0.0, lo=0.0, doc="fault viewpoint distance from the wall, m (0: buffer_m)")
    hover_s: float = param(2.0, lo=0.0, doc="hover time at each fault viewpoint, s")
    max_faults: int = param(16, lo=1, hi=256, static=True, doc="fault slots of a fault-visit route")
    capture_mode: str = param("time", choices=CAPTURE_MODES, static=True, doc="capture by time or by distance")
    capture_interval_s: float = param(2.0, lo=0.0, lo_open=True, doc="time between captures, s (paper: 10)")
    capture_spacing_m: float = param(4.0, lo=0.0, lo_open=True, doc="distance between captures, m")
    court_pass: bool = param(True, static=True, doc="fly into a court the buffered footprint bridges, every lap")
    court_min_standoff_m: float = param(
        2.0, lo=0.0, lo_open=True, doc="smallest wall stand-off of a court pass (above avoid.stop_m), m"
    )

    def check(self, path: str = "") -> None:
        """Validate the values (called once, at load); raises ConfigError naming the field."""
        p = f"{path}." if path else ""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            meta = f.metadata
            where = f"{p}{f.name}"
            if meta.get("choices") is not None:
                if v not in meta["choices"]:
                    raise ConfigError(f"{where}: {v!r} is not one of {list(meta['choices'])}")
                continue
            if isinstance(f.default, bool):
                if not isinstance(v, (bool, np.bool_)):
                    raise ConfigError(f"{where}: expected true or false, got {v!r}")
                continue
            if meta.get("static") and isinstance(f.default, int):
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                    raise ConfigError(f"{where}: expected an integer, got {v!r}")
            try:
                arr = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{where}: expected a number, got {v!r}") from e
            if not np.all(np.isfinite(arr)):
                raise ConfigError(f"{where}: must be finite, got {v!r}")
            lo, hi = meta.get("lo"), meta.get("hi")
            if lo is not None and np.any(arr <= lo if meta.get("lo_open") else arr < lo):
                raise ConfigError(f"{where}: must be {'>' if meta.get('lo_open') else '>='} {lo}, got {v!r}")
            if hi is not None and np.any(arr > hi):
                raise ConfigError(f"{where}: must be <= {hi}, got {v!r}")


@struct.dataclass
class Route:
    """A padded waypoint route of one world (batched: leading ``(W,)`` axis)."""

    pos_w: jax.Array  # (N, 3) m, waypoints (padding repeats the last one)
    yaw_rad: jax.Array  # (N,) rad, body (= camera) yaw at the waypoint
    phase: jax.Array  # (N,) int32, TAKEOFF / INSPECT / RETURN / VISIT / LAND (DONE on padding)
    capture: jax.Array  # (N,) bool, inspection-lap waypoints (and fault viewpoints)
    hover_s: jax.Array  # (N,) s, hover time at the waypoint (fault viewpoints)
    fault_index: jax.Array  # (N,) int32, fault seen from this viewpoint, -1 elsewhere
    mask: jax.Array  # (N,) bool, valid waypoints
    n: jax.Array  # () int32, number of valid waypoints
    n_needed: jax.Array  # () int32, waypoints the whole route needs (more than N: overflow)
    overflow: jax.Array  # () bool, the route needed more than N waypoints (it is truncated)
    n_laps: jax.Array  # () int32, inspection laps (0 for a fault-visit route)
    laps_capped: jax.Array  # () bool, more than max_laps laps were needed (the roof line is not reached)
    fault_skipped: jax.Array  # (max_faults,) bool, faults with no collision-free path (visits only)
    avoid_scale: jax.Array  # (N,) avoidance threshold scale: a court pass's stand-off / buffer_m, else 1


# ----------------------------------------------------------------------------- helpers


def _check_style(corner_style: str, corner_points: int) -> None:
    if corner_style not in CORNER_STYLES:
        raise ConfigError(f"corner_style: {corner_style!r} is not one of {list(CORNER_STYLES)}")
    if not isinstance(corner_points, int) or corner_points < 2:
        raise ConfigError(f"corner_points: must be an integer >= 2, got {corner_points!r}")


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_camera(vfov_rad, mount_pitch_rad) -> None:
    if _concrete(vfov_rad):
        v = np.asarray(vfov_rad, np.float64)
        if not np.all((v > 0) & (v < math.pi)):
            raise ConfigError(f"vfov_rad: must be in (0, pi), got {vfov_rad!r}")
        if _concrete(mount_pitch_rad):
            t = np.asarray(mount_pitch_rad, np.float64)
            if not np.all(np.abs(t) + v / 2 < math.pi / 2):
                raise ConfigError(
                    f"mount_pitch_rad: |pitch| + vfov/2 must be < 90 deg (the image must cut the wall), "
                    f"got pitch {mount_pitch_rad!r}, vfov {vfov_rad!r}"
                )


def facing_yaw(xy: jax.Array, fp_xy_w: jax.Array, fp_mask: jax.Array) -> jax.Array:
    """Yaw (rad) at points ``xy (..., 2)`` facing the nearest footprint wall point.

    Exact ties (a concave corner's two walls) within 1 mm are averaged (the bisector).
    """
    a, _, length, tangent, _, m = wall_frames(fp_xy_w, fp_mask)
    rel = xy[..., None, :] - a
    u = jnp.clip(dot2(rel, tangent), 0.0, length)
    c = a + u[..., None] * tangent
    vec = c - xy[..., None, :]
    dist = jnp.where(m, jnp.linalg.norm(vec, axis=-1), jnp.inf)
    w = (dist <= jnp.min(dist, axis=-1, keepdims=True) + _TIE_M) & m
    unit = vec / jnp.maximum(dist, 1e-9)[..., None]
    s = jnp.sum(jnp.where(w[..., None], unit, 0.0), axis=-2)
    return jnp.arctan2(s[..., 1], s[..., 0])


# ----------------------------------------------------------------------------- buffered footprint


def _join_segments(corner_style: str, corner_points: int) -> int:
    return max(corner_points - 1, 2) if corner_style == "round" else 2


def buffer_size(corner_style: str, corner_points: int = 5, n_verts: int = 8) -> int:
    """Static vertex count ``P`` of :func:`buffer_footprint`'s padded output."""
    _check_style(corner_style, corner_points)
    return n_verts * (_join_segments(corner_style, corner_points) + 2)


def buffer_footprint(fp_xy_w, fp_mask, buffer_m, corner_style: str = "manhattan", corner_points: int = 5):
    """Outward offset of a CCW footprint polygon.

    Args:
      fp_xy_w: (V, 2) m, CCW polygon padded by repeating the last valid vertex.
      fp_mask: (V,) bool.
      buffer_m: () m, offset distance (> 0).
      corner_style: "manhattan" (chamfer = shapely bevel), "square" (mitre), "round".
      corner_points: points per rounded corner (arc end points included).

    Returns:
      poly_xy (P, 2) m, CCW, padded by repeating the last valid vertex; poly_mask (P,) bool.
      ``P = buffer_size(corner_style, corner_points, V)``. The vertices include the
      (collinear) ends of mitre and chamfer segments, so yaw can turn along them.

    At most ``_MAX_SPLITS`` self-intersections are kept per raw offset segment
    (rect / L / T / U footprints need <= 4 for buffers of 0.5-20 m).
    """
    _check_style(corner_style, corner_points)
    fp = jnp.asarray(fp_xy_w, jnp.float32)
    fmask = jnp.asarray(fp_mask, bool)
    d = jnp.asarray(buffer_m, jnp.float32)
    nv = fp.shape[0]
    nj = _join_segments(corner_style, corner_points)
    p0, p1, length, tang, nrm, emask = wall_frames(fp, fmask)
    n = jnp.sum(fmask)
    idx = jnp.arange(nv)
    prev = jnp.where(idx == 0, n - 1, idx - 1)
    na, nb, ta, tb = nrm[prev], nrm, tang[prev], tang
    turn_s = cross2(ta, tb)
    turn_c = dot2(ta, tb)
    convex = turn_s > 1e-6
    concave = turn_s < -1e-6
    vmask = fmask & emask & emask[prev]
    a0 = fp + d * na
    a1 = fp + d * nb
    k = jnp.arange(nj + 1)[None, :, None]  # (1, J+1, 1)
    if corner_style == "manhattan":
        conv = jnp.where(k == 0, a0[:, None], a1[:, None])
    elif corner_style == "square":
        mitre = fp + d * (na + nb) / jnp.maximum(1.0 + dot2(na, nb), 1e-6)[:, None]
        conv = jnp.where(k == 0, a0[:, None], jnp.where(k == 1, mitre[:, None], a1[:, None]))
    else:
        steps = corner_points - 1
        kk = jnp.minimum(jnp.arange(nj + 1), steps)
        ang = jnp.arctan2(na[:, 1], na[:, 0])[:, None] + jnp.arctan2(turn_s, turn_c)[:, None] * kk / steps
        conv = fp[:, None] + d * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
        conv = jnp.where(k == 0, a0[:, None], jnp.where((kk == steps)[None, :, None], a1[:, None], conv))
    conc = jnp.where(k == 0, a0[:, None], jnp.where(k == 1, fp[:, None], a1[:, None]))
    flat = jnp.where(k == 0, a0[:, None], a1[:, None])
    join = jnp.where(convex[:, None, None], conv, jnp.where(concave[:, None, None], conc, flat))
    pts = jnp.concatenate([join, (p1 + d * nb)[:, None]], axis=1)  # (V, J+2, 2)
    sa = pts[:, :-1].reshape(-1, 2)
    sb = pts[:, 1:].reshape(-1, 2)
    r = sb - sa
    rlen = jnp.linalg.norm(r, axis=-1)
    smask = jnp.repeat(vmask, nj + 1) & (rlen > 1e-7)
    ns = sa.shape[0]

    # Self-intersections: split parameters along every raw segment. Collinear
    # same-direction overlaps (e.g. two mitres over a narrow court) split at the
    # other segment's end points, and the copy with the higher index is dropped.
    w = sa[None, :, :] - sa[:, None, :]  # (a, b, 2): start_b - start_a
    den = cross2(r[:, None, :], r[None, :, :])
    den_s = jnp.where(jnp.abs(den) < 1e-12, 1e-12, den)
    t = cross2(w, r[None, :, :]) / den_s
    u = cross2(w, r[:, None, :]) / den_s
    la, lb = rlen[:, None], rlen[None, :]
    pair = smask[:, None] & smask[None, :] & ~jnp.eye(ns, dtype=bool)
    parallel = jnp.abs(den) <= 1e-9 * la * lb

    def interior(tt, ll):
        return (tt * ll > _SPLIT_EPS_M) & ((1 - tt) * ll > _SPLIT_EPS_M)

    crossing = pair & ~parallel & interior(t, la) & (u * lb > -_SPLIT_EPS_M) & ((1 - u) * lb > -_SPLIT_EPS_M)
    w_end = w + r[None, :, :]  # end_b - start_a
    off = jnp.maximum(jnp.abs(cross2(r[:, None, :], w)), jnp.abs(cross2(r[:, None, :], w_end))) / la
    same = pair & parallel & (off < _SPLIT_EPS_M) & (dot2(r[:, None, :], r[None, :, :]) > 0)
    rr = jnp.maximum(la**2, 1e-18)
    tb0 = dot2(w, r[:, None, :]) / rr
    tb1 = dot2(w_end, r[:, None, :]) / rr
    cand = jnp.concatenate(
        [
            jnp.where(crossing, t, jnp.where(same & interior(tb0, la), tb0, 1.0)),
            jnp.where(same & interior(tb1, la), tb1, 1.0),
        ],
        axis=1,
    )
    ts = jnp.sort(cand, axis=1)[:, : min(cand.shape[1], _MAX_SPLITS)]
    bounds = jnp.concatenate([jnp.zeros((ns, 1)), ts, jnp.ones((ns, 1))], axis=1)  # (S, splits + 2)
    t0, t1 = bounds[:, :-1], bounds[:, 1:]
    start = sa[:, None] + t0[..., None] * r[:, None]
    mid = sa[:, None] + (0.5 * (t0 + t1))[..., None] * r[:, None]
    sub_len = (t1 - t0) * rlen[:, None]
    # A piece of a lies on an earlier same-direction collinear b iff its mid parameter is inside b's span.
    tm = (0.5 * (t0 + t1))[:, :, None]  # (a, piece, 1)
    margin = (_SPLIT_EPS_M / la)[:, :, None].swapaxes(1, 2)  # (a, 1, 1)
    earlier = jnp.arange(ns)[None, :] < jnp.arange(ns)[:, None]  # (a, b): b < a
    over = (same & earlier)[:, None, :] & (tm > tb0[:, None, :] + margin) & (tm < tb1[:, None, :] - margin)
    dup = jnp.any(over, axis=-1)
    keep = smask[:, None] & (sub_len > _SPLIT_EPS_M) & ~dup

    # Keep a piece iff a point just outside it (to its right, the exterior side of a CCW
    # boundary) is outside footprint U edge bands U convex-corner pieces: a piece inside
    # the union, even on a seam between two of its parts, fails that test.
    piece = jnp.concatenate([fp[:, None], join], axis=1)  # (V, J+2, 2), convex, CCW
    right = jnp.stack([r[:, 1], -r[:, 0]], axis=-1) / jnp.maximum(rlen, 1e-9)[:, None]
    probe = (mid + _PROBE_M * right[:, None]).reshape(-1, 2)
    grow = 0.5 * _PROBE_M
    inside = point_in_polygon(probe, fp, fmask)
    rel = probe[:, None, :] - p0[None]
    along = dot2(rel, tang[None])
    perp = dot2(rel, nrm[None])
    in_band = emask & (along > -grow) & (along < length + grow) & (jnp.abs(perp) < d + grow)
    c0, c1 = piece, jnp.roll(piece, -1, axis=1)
    ce = c1 - c0
    celen = jnp.linalg.norm(ce, axis=-1)
    sd = cross2(ce[None], probe[:, None, None, :] - c0[None]) / jnp.maximum(celen, 1e-9)[None]
    sd = jnp.where(celen[None] > 1e-7, sd, jnp.inf)
    in_piece = (vmask & convex)[None] & (jnp.min(sd, axis=-1) > -grow)
    inside = inside | jnp.any(in_band, axis=-1) | jnp.any(in_piece, axis=-1)
    keep = keep.reshape(-1) & ~inside

    npts = buffer_size(corner_style, corner_points, nv)
    count = jnp.sum(keep)
    slot = jnp.where(keep, jnp.cumsum(keep) - 1, npts)
    out = jnp.zeros((npts, 2), jnp.float32).at[slot].set(start.reshape(-1, 2), mode="drop")
    valid = jnp.arange(npts) < count
    out = jnp.where(valid[:, None], out, out[jnp.clip(count - 1, 0, npts - 1)])
    return out, valid


# ----------------------------------------------------------------------------- route assembly


def _bucket_of(first, n_out: int):
    """Bucket of each output slot ``k < n_out``: the last bucket ``j`` with ``first[j] <= k``.

    ``first (K,)`` int32 must be non-decreasing (buckets of zero size share their
    successor's start). A scatter-max and a running max: O(K + n_out) memory,
    unlike a search that compares every slot with every bucket.
    """
    marks = jnp.full(n_out, -1, jnp.int32).at[first].max(jnp.arange(first.shape[0], dtype=jnp.int32), mode="drop")
    return jnp.maximum(jax.lax.cummax(marks, axis=0), 0)


def leg_pieces(kp_pos, kp_valid, kp_phase, kp_hover, kp_fault, spacing_m):
    """Valid key points first (stable) and the waypoints each leg from them becomes.

    Each valid leg gets ``ceil(length / spacing)`` pieces; a zero-length leg is
    dropped unless its start point carries a hover, a fault or a phase change; the
    last valid key point is one waypoint. Returns ``(order (K,), nsub (K,) int32)``:
    ``sum(nsub)`` is the route's waypoint count.
    """
    order = jnp.argsort(~kp_valid, stable=True)
    pos, phase = kp_pos[order], kp_phase[order]
    hover, fault = kp_hover[order], kp_fault[order]
    nk = jnp.sum(kp_valid)
    i = jnp.arange(pos.shape[0])
    nxt = jnp.minimum(i + 1, nk - 1)
    ln = jnp.linalg.norm(pos[nxt] - pos, axis=-1)
    sticky = (hover > 0) | (fault >= 0) | (phase[nxt] != phase)
    pieces = jnp.ceil(ln / spacing_m - 1e-5).astype(jnp.int32)
    nsub = jnp.where(ln > 1e-3, jnp.maximum(pieces, 1), sticky.astype(jnp.int32))
    nsub = jnp.where(i < nk - 1, nsub, (i == nk - 1).astype(jnp.int32))
    return order, nsub


def _assemble(kp_pos, kp_valid, kp_phase, kp_capture, kp_hover, kp_fault, spacing_m, n_max: int, kp_more=None):
    """Densify a padded polyline of key points into ``n_max`` waypoints.

    Legs are split as :func:`leg_pieces` says. Interior points take the phase of the
    leg's end and capture only where both ends capture. Returns the route fields
    (without yaw), the overflow flag and ``n_needed`` (waypoints the route needs);
    ``kp_more`` ``{name: (values (K,), fill)}`` adds fields carried like the phase
    (interior points take the leg end's value; ``fill`` on padding).
    """
    order, nsub = leg_pieces(kp_pos, kp_valid, kp_phase, kp_hover, kp_fault, spacing_m)
    pos, phase, cap = kp_pos[order], kp_phase[order], kp_capture[order]
    hover, fault = kp_hover[order], kp_fault[order]
    nk = jnp.sum(kp_valid)
    i = jnp.arange(pos.shape[0])
    nxt = jnp.minimum(i + 1, nk - 1)
    seg = pos[nxt] - pos
    cum = jnp.cumsum(nsub)
    total = cum[-1]
    n_valid = jnp.minimum(total, n_max)
    k = jnp.minimum(jnp.arange(n_max), n_valid - 1)
    j = _bucket_of(cum - nsub, n_max)[k]
    first = cum[j] - nsub[j]
    frac = (k - first) / jnp.maximum(nsub[j], 1)
    wp = pos[j] + frac[:, None] * seg[j]
    at_key = k == first
    jn = nxt[j]
    mask = jnp.arange(n_max) < n_valid
    phase_w = jnp.where(at_key, phase[j], phase[jn])
    cap_w = jnp.where(at_key, cap[j], cap[j] & cap[jn])
    extra = {}
    for name, (values, fill) in (kp_more or {}).items():
        v = values[order]
        extra[name] = jnp.where(mask, jnp.where(at_key, v[j], v[jn]), fill)
    return dict(
        **extra,
        pos_w=wp,
        phase=jnp.where(mask, phase_w, DONE).astype(jnp.int32),
        capture=mask & cap_w,
        hover_s=jnp.where(mask & at_key, hover[j], 0.0),
        fault_index=jnp.where(mask & at_key, fault[j], -1).astype(jnp.int32),
        mask=mask,
        n=n_valid.astype(jnp.int32),
        n_needed=total.astype(jnp.int32),
        overflow=total > n_max,
    )


def _frame_extent(vfov_rad, mount_pitch_rad):
    """How far a frame reaches below and above the camera's height on a wall 1 m away (m, m)."""
    half = 0.5 * vfov_rad
    lim = 0.5 * jnp.pi - 1e-3
    return jnp.tan(jnp.clip(mount_pitch_rad + half, -lim, lim)), jnp.tan(jnp.clip(half - mount_pitch_rad, -lim, lim))


def _lap_span(height_m, cfg: RouteConfig, vfov_rad, mount_pitch_rad):
    """First and last lap altitude (m), the lap spacing limit (m) and the laps needed (int32)."""
    d = cfg.buffer_m
    below, above = (d * e for e in _frame_extent(vfov_rad, mount_pitch_rad))
    step = jnp.maximum((1.0 - cfg.overlap) * (below + above), 1e-3)
    z0 = jnp.asarray(cfg.min_alt_m, jnp.float32)
    z_top = jnp.maximum(height_m - above, z0)
    need = 1 + jnp.ceil((z_top - z0) / step - 1e-4).astype(jnp.int32)
    return z0, z_top, need


def laps_needed(height_m, cfg: RouteConfig, vfov_rad, mount_pitch_rad):
    """Inspection laps () int32 a building of ``height_m`` needs (whatever ``max_laps`` is)."""
    return _lap_span(height_m, cfg, vfov_rad, mount_pitch_rad)[2]


def lap_altitudes(height_m, cfg: RouteConfig, vfov_rad, mount_pitch_rad):
    """Inspection lap altitudes.

    The image of a camera at stand-off ``d = buffer_m`` spans the wall from
    ``z - d tan(pitch + vfov/2)`` to ``z + d tan(vfov/2 - pitch)``; laps are
    spaced evenly from ``min_alt_m`` to the altitude whose image top is the
    roof line, at most ``(1 - overlap)`` times that span apart.

    Returns:
      alt_m (max_laps,) m (padding repeats the last lap); n_laps () int32; capped () bool
      (more than ``max_laps`` laps needed: they are spread over the same span, further apart).
    """
    z0, z_top, need = _lap_span(height_m, cfg, vfov_rad, mount_pitch_rad)
    n_laps = jnp.clip(need, 1, cfg.max_laps)
    lap = jnp.minimum(jnp.arange(cfg.max_laps), n_laps - 1)
    alt = z0 + (z_top - z0) * lap / jnp.maximum(n_laps - 1, 1)
    return alt, n_laps, need > cfg.max_laps


def court(fp_xy_w, fp_mask, buffer_m, min_standoff_m) -> dict:
    """The court of a footprint that its buffer bridges, and the pass that inspects it.

    A court is an edge whose two end vertices are both concave (its base; a U's inner
    wall) between two side walls (the neighbouring edges). The buffered footprint
    bridges it when it is narrower than ``2 buffer_m``; a pass then flies from the
    mouth down the centreline to ``standoff`` from the base, ``standoff = min(buffer_m,
    width / 2, depth)``, and back, facing one side wall going in, the base at the end
    and the other side wall coming out, stopping to image (:func:`_court_detour`). It is
    flown iff ``standoff >= min_standoff_m`` (keep that above the safety stop's range).
    In the court the avoidance threshold is scaled by ``standoff / buffer_m`` (the route's
    ``avoid_scale``), as far under the walls there as it is under them on the laps. One
    court per footprint (the first; a U has one).

    Returns a dict: ``ok`` () bool, ``mouth_xy (2,)`` (centre of the mouth), ``end_xy (2,)``,
    ``yaw_in``, ``yaw_base``, ``yaw_out`` () rad, ``standoff_m`` (), ``walls (3,)`` int32 (side,
    base, side edge indices), ``width_m`` ().
    """
    p0, _, length, tang, nrm, em = wall_frames(fp_xy_w, fp_mask)
    n = jnp.sum(fp_mask)
    idx = jnp.arange(fp_xy_w.shape[0])
    prev = jnp.where(idx == 0, n - 1, idx - 1)
    nxt = jnp.where(idx + 1 < n, idx + 1, 0)
    concave = (cross2(tang[prev], tang) < -1e-6) & em & em[prev]  # at vertex i, between edges i-1 and i
    base_ok = em & concave & concave[nxt]
    b = jnp.argmax(base_ok)
    s1, s2 = prev[b], nxt[b]
    width = length[b]
    depth = jnp.minimum(length[s1], length[s2])
    standoff = jnp.minimum(jnp.minimum(buffer_m, 0.5 * width), depth)
    mid = p0[b] + 0.5 * width * tang[b]
    face = lambda v: jnp.arctan2(-v[1], -v[0])  # noqa: E731 - yaw looking against an outward normal
    return dict(
        ok=base_ok[b] & (width < 2.0 * buffer_m) & (standoff >= min_standoff_m),
        mouth_xy=mid + depth * nrm[b],
        end_xy=mid + standoff * nrm[b],
        yaw_in=face(nrm[s1]),
        yaw_base=face(nrm[b]),
        yaw_out=face(nrm[s2]),
        standoff_m=standoff,
        walls=jnp.stack([s1, b, s2]).astype(jnp.int32),
        width_m=width,
    )


_COURT_STOPS = 8  # camera stops along each side wall of a court pass (a deeper court's are spread)


def _court_detour(c: dict, poly, pmask, cfg: RouteConfig, vfov_rad, mount_pitch_rad) -> dict:
    """Key points of one lap's court pass (``2 S + 3``, ``S = _COURT_STOPS``), masked.

    From the lap polygon's point nearest the mouth: stops down the centreline facing the
    first side wall, the end facing the base, stops back up facing the other side wall,
    and back to the lap. Stops are at most the image's footprint at the court stand-off
    times ``(1 - overlap)`` apart (the laps' rule, applied along the wall); in capture
    mode "time" each holds one capture interval (two where the camera turns), so each
    is imaged.
    """
    leave, edge, _ = closest_on_polygon(c["mouth_xy"], poly, pmask)
    below, above = _frame_extent(vfov_rad, mount_pitch_rad)
    step = jnp.maximum((1.0 - cfg.overlap) * c["standoff_m"] * (below + above), 1e-3)
    length = jnp.linalg.norm(c["end_xy"] - c["mouth_xy"])
    n_st = jnp.clip(jnp.ceil(length / step - 1e-4).astype(jnp.int32) + 1, 2, _COURT_STOPS)
    k = jnp.arange(_COURT_STOPS)
    t = jnp.minimum(k / jnp.maximum(n_st - 1, 1), 1.0)[:, None]
    stops = c["mouth_xy"] + t * (c["end_xy"] - c["mouth_xy"])
    back = k[::-1]
    hold = jnp.where(cfg.capture_mode == "time", cfg.capture_interval_s, 0.0)
    # Where the camera turns (the first stop, the three at the end) it holds two intervals: the
    # camera ticks once per interval, and the turn must be done before one comes.
    turn_in = jnp.where((k == 0) | (k == n_st - 1), 2.0 * hold, hold)
    turn_out = jnp.where(back == n_st - 1, 2.0 * hold, hold)
    s_c = jnp.minimum(c["standoff_m"] / cfg.buffer_m, 1.0)
    full = lambda v: jnp.full(_COURT_STOPS, v)  # noqa: E731
    cat = lambda *xs: jnp.concatenate([jnp.atleast_1d(jnp.asarray(x, jnp.float32)) for x in xs])  # noqa: E731
    return dict(
        xy=jnp.concatenate([leave[None], stops, c["end_xy"][None], stops[back], leave[None]]),
        valid=jnp.concatenate([jnp.ones(1, bool), k < n_st, jnp.ones(1, bool), back < n_st, jnp.ones(1, bool)]),
        yaw_rad=cat(jnp.nan, full(c["yaw_in"]), c["yaw_base"], full(c["yaw_out"]), c["yaw_out"]),
        hover_s=cat(0.0, turn_in, jnp.maximum(2.0 * hold, 1.0), turn_out, 0.0),
        avoid_scale=cat(1.0, full(s_c), s_c, full(s_c), 1.0),
        leave_xy=leave,
        leave_edge=edge,
    )


def inspection_keypoints(scene: Scene, cfg: RouteConfig, vfov_rad, mount_pitch_rad) -> dict:
    """Key points of one world's inspection route before densifying (see :func:`plan_inspection`).

    Returns a dict: ``pos_w (K, 3)``, ``valid (K,)``, ``phase (K,)`` int32, ``capture (K,)``
    bool, ``yaw_rad (K,)`` (NaN: face the nearest wall; set on a court pass), ``hover_s (K,)``,
    ``avoid_scale (K,)`` (the avoidance threshold's scale: a court pass's stand-off / buffer),
    with ``K = 3 + max_laps * (P + 2) * (1 + 5 if court_pass)``; ``n_laps`` () int32,
    ``laps_capped`` () bool.
    """
    _check_camera(vfov_rad, mount_pitch_rad)
    poly, pmask = buffer_footprint(scene.fp_xy_w, scene.fp_mask, cfg.buffer_m, cfg.corner_style, cfg.corner_points)
    npoly = poly.shape[0]
    n = jnp.sum(pmask)
    home = jnp.asarray(scene.home_w, jnp.float32)
    q, e, _ = closest_on_polygon(home[:2], poly, pmask)
    k = jnp.arange(npoly + 2)
    ring = poly[(e + k) % n]
    lap_xy = jnp.where(((k == 0) | (k == n + 1))[:, None], q, ring)
    lap_ok = k <= n + 1
    alt, n_laps, capped = lap_altitudes(scene.height_m, cfg, vfov_rad, mount_pitch_rad)
    nl = cfg.max_laps
    nan = jnp.full(npoly + 2, jnp.nan)
    yaw, hover, scale = nan, jnp.zeros(npoly + 2), jnp.ones(npoly + 2)
    if cfg.court_pass:
        c = court(scene.fp_xy_w, scene.fp_mask, cfg.buffer_m, cfg.court_min_standoff_m)
        d = _court_detour(c, poly, pmask, cfg, vfov_rad, mount_pitch_rad)
        # The pass leaves the lap where the lap passes nearest the mouth: after ring slot k_m.
        t_e = poly[(e + 1) % n] - poly[e]
        after_q = dot2(d["leave_xy"] - poly[e], t_e) >= dot2(q - poly[e], t_e)
        k_m = jnp.where(d["leave_edge"] == e, jnp.where(after_q, 0, n), (d["leave_edge"] - e) % n)
        nd = d["xy"].shape[0]
        i = jnp.arange(npoly + 2 + nd)
        det = (i > k_m) & (i <= k_m + nd)
        j_d = jnp.clip(i - k_m - 1, 0, nd - 1)
        j_r = jnp.clip(jnp.where(i <= k_m, i, i - nd), 0, npoly + 1)
        pick = lambda a, b: jnp.where(det.reshape((-1,) + (1,) * (a.ndim - 1)), a[j_d], b[j_r])  # noqa: E731
        lap_xy = pick(d["xy"], lap_xy)
        lap_ok = jnp.where(det, d["valid"][j_d] & c["ok"], lap_ok[j_r])
        yaw, hover, scale = pick(d["yaw_rad"], yaw), pick(d["hover_s"], hover), pick(d["avoid_scale"], scale)
    m = lap_xy.shape[0]
    laps = jnp.concatenate(
        [jnp.broadcast_to(lap_xy, (nl, m, 2)), jnp.broadcast_to(alt[:, None, None], (nl, m, 1))], axis=-1
    ).reshape(-1, 3)
    laps_ok = ((jnp.arange(nl) < n_laps)[:, None] & lap_ok[None]).reshape(-1)
    up = jnp.array([home[0], home[1], cfg.takeoff_alt_m])
    down = jnp.array([home[0], home[1], cfg.land_alt_m])
    nkl = laps.shape[0]
    one_nan = jnp.full(1, jnp.nan)
    return dict(
        pos_w=jnp.concatenate([up[None], laps, up[None], down[None]]),
        valid=jnp.concatenate([jnp.ones(1, bool), laps_ok, jnp.ones(2, bool)]),
        phase=jnp.concatenate([jnp.full(1, TAKEOFF), jnp.full(nkl, INSPECT), jnp.array([RETURN, LAND])]).astype(
            jnp.int32
        ),
        capture=jnp.concatenate([jnp.zeros(1, bool), jnp.ones(nkl, bool), jnp.zeros(2, bool)]),
        yaw_rad=jnp.concatenate([one_nan, jnp.tile(yaw, nl), one_nan, one_nan]),
        hover_s=jnp.concatenate([jnp.zeros(1), jnp.tile(hover, nl), jnp.zeros(2)]),
        avoid_scale=jnp.concatenate([jnp.ones(1), jnp.tile(scale, nl), jnp.ones(2)]),
        n_laps=n_laps.astype(jnp.int32),
        laps_capped=capped,
    )


def plan_inspection(scene: Scene, cfg: RouteConfig, vfov_rad, mount_pitch_rad) -> Route:
    """Inspection route of one world: take-off, laps around the buffered footprint, return, land.

    Args:
      scene: one world's :class:`uavjax.scene.Scene`.
      cfg: route parameters.
      vfov_rad: () camera vertical field of view, rad.
      mount_pitch_rad: () camera pitch below body +x, rad (positive = down).

    Returns:
      :class:`Route` with ``cfg.max_waypoints`` slots.
    """
    kp = inspection_keypoints(scene, cfg, vfov_rad, mount_pitch_rad)
    nk = kp["pos_w"].shape[0]
    f = _assemble(
        kp["pos_w"],
        kp["valid"],
        kp["phase"],
        kp["capture"],
        kp["hover_s"],
        jnp.full(nk, -1),
        cfg.spacing_m,
        cfg.max_waypoints,
        kp_more={"yaw_rad": (kp["yaw_rad"], jnp.nan), "avoid_scale": (kp["avoid_scale"], 1.0)},
    )
    set_yaw = f.pop("yaw_rad")
    yaw = facing_yaw(f["pos_w"][:, :2], scene.fp_xy_w, scene.fp_mask)
    yaw = jnp.where(jnp.isnan(set_yaw), yaw, set_yaw)
    return Route(
        yaw_rad=yaw,
        n_laps=kp["n_laps"],
        laps_capped=kp["laps_capped"],
        fault_skipped=jnp.zeros(cfg.max_faults, bool),
        **f,
    )


def assert_fits(route: Route, path: str = "max_waypoints") -> None:
    """Host-side check: raise ConfigError if any (batched) route overflowed its waypoint slots."""
    over = np.asarray(route.overflow)
    if np.any(over):
        need = int(np.max(np.asarray(route.n_needed)))
        raise ConfigError(
            f"{path}: {int(over.sum())} route(s) need more than {route.mask.shape[-1]} waypoints "
            f"(up to {need}); set {path} >= {need} or raise spacing_m"
        )


# ----------------------------------------------------------------------------- captures and coverage


def nominal_captures(route: Route, cfg: RouteConfig, speed_mps, max_captures: int):
    """Ideal capture poses: flying the capture legs at constant ``speed_mps``.

    Captures every ``speed * capture_interval_s`` (mode "time") or
    ``capture_spacing_m`` (mode "distance") of path length along consecutive
    capture waypoints (laps and climbs), starting at the first one.

    Returns:
      pos_w (T, 3), yaw_rad (T,), mask (T,) bool, overflow () bool.
    """
    if cfg.capture_mode == "time":
        gap = speed_mps * cfg.capture_interval_s
    else:
        gap = jnp.asarray(cfg.capture_spacing_m, jnp.float32)
    p = route.pos_w
    seg = p[1:] - p[:-1]
    leg = route.capture[:-1] & route.capture[1:] & route.mask[1:]
    ln = jnp.where(leg, jnp.linalg.norm(seg, axis=-1), 0.0)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(ln)])
    total = cum[-1]
    s = jnp.arange(max_captures) * gap
    mask = s < total
    first = jnp.ceil(cum[:-1] / gap).astype(jnp.int32)  # first capture at or after each leg's start
    j = jnp.minimum(_bucket_of(first, max_captures), p.shape[0] - 2)
    t = jnp.clip((s - cum[j]) / jnp.maximum(ln[j], 1e-9), 0.0, 1.0)
    pos = p[j] + t[:, None] * seg[j]
    yaw = rotation.wrap_angle(route.yaw_rad[j] + t * rotation.wrap_angle(route.yaw_rad[j + 1] - route.yaw_rad[j]))
    return pos, yaw, mask, total >= max_captures * gap
