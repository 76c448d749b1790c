"""Laserscan obstacle avoidance: the paper's sector law and a slide-and-dodge law.

Avoidance runs at every control tick on the latest scan and has priority over
path following: while it is active its command takes the place of the path
velocity in the horizontal plane (the vertical path velocity is kept, so the
altitude is held). It hands control back when no return is under
``threshold_m + release_m`` (hysteresis; 0 in the paper).

``law = "paper"`` (Thalanki et al.)
  The scan (body angles, 0 = front = body +x, +90 deg = left) is split into a
  front sector ``|a| <= front_width/2`` and left / right sectors of
  ``side_width`` beside it. A sector holds an obstacle when its nearest return
  is under ``threshold_m`` (3 m). The escape direction (sector frame):

    =====================  ==============================
    obstacle in            velocity
    =====================  ==============================
    right (+ front)        +y (left)
    left (+ front)         -y (right)
    front only             -y (right by default; ``front_escape``)
    left and right         away from the nearer side (y)
    front, left and right  -x (back out)
    none                   path velocity (mission resumes)
    =====================  ==============================

  Its speed is a PID on the error ``e = 1 / d`` (``d``: nearest return of the
  obstacle sectors), ``u = kp e + ki int(e) + kd de/dt`` (the derivative taken
  between scans), clipped to ``[0, max_speed_mps]``. ``compose = "override"``
  (default) sets the velocity along the escape axis and keeps the path's motion
  across it (so the drone passes a side obstacle and the obstacle ends up
  behind), never forward into a front obstacle; ``"replace"`` drops the path
  velocity altogether. ``frame = "body"`` is the paper's literal reading;
  ``"goal"`` (default) measures the sectors from the direction to the goal
  instead of body +x. The inspection
  drone flies sideways (camera on the wall), so in the body frame an obstacle
  ahead on the lap is "right" and the paper's escape (+y) is straight back: it
  backs off to 3 m and re-approaches for ever (see tests/test_avoid.py).

``law = "field"``
  Static obstacles: the returns under the threshold give a repulsive normal
  ``n`` (weighted by ``1/r - 1/threshold``). The component of the path
  velocity into the obstacle is turned along it (tangent on the path's own
  side, else the goal's, else the side with more room; kept while head-on),
  blended in from nothing at the threshold to fully at ``safe_m``, plus a PID
  push along ``n`` on ``1/d - 1/threshold``. The drone slides around a pole
  and keeps going instead of backing off.
  Movers: the nearest compact return cluster (chord under 1.5 m: a pole or a
  mover, not a wall) within ``track_m`` is tracked by an alpha-beta filter on
  its centre, predicted through gaps such as the blind spot for ``memory_s``.
  A track that has moved faster than ``moving_mps`` is a mover: its returns are
  not slid around; if its track line (through it along its velocity) comes
  within ``dodge_m`` of the drone in the next 5 s, the drone steps across that
  line, away from it, fast enough to clear ``dodge_m`` by the time it arrives.

``law = "off"``: the path velocity, untouched.

:func:`make_hooks` plugs scanner and law into :mod:`uavjax.sim` (``Hooks.mid``
scans at the record rate, ``Hooks.avoid`` runs the law at the control rate).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core import geometry, rotation
from uavjax.core.config import ConfigError, param
from uavjax.core.rotation import yaw_of
from uavjax.sensing.lidar import LidarConfig, beam_angles, beam_dirs_w, scan
from uavjax.vehicle import airframe
from uavjax.world.obstacles import Movers, mover_distance_m, mover_ray_m

LAWS = ("off", "paper", "field")
FRAMES = ("body", "goal")
COMPOSE = ("override", "replace")

# Sector cases of the paper's law (AvoidState.case).
CLEAR, RIGHT, LEFT, FRONT, FRONT_RIGHT, FRONT_LEFT, SIDES, ENCLOSED = range(8)
MAX_CLOSING_MPS = 8.0  # closing rates above this between two scans are jumps between surfaces, m/s
CASE_NAMES = ("clear", "right", "left", "front", "front_right", "front_left", "sides", "enclosed")


@struct.dataclass
class AvoidConfig:
    """Avoidance law (static) and its per-world parameters."""

    law: str = param("paper", choices=LAWS, static=True, doc="off | paper | field")
    # Default: sectors from the goal direction, front obstacles escaped to the right (outwards on the
    # CCW laps). Read literally (frame "body", escape "left") the law backs away from a pole ahead of a
    # drone flying sideways with its camera on the wall: 98 % of such missions never finish (test_avoid).
    frame: str = param("goal", choices=FRAMES, static=True, doc="paper law sectors from body +x or the goal")
    front_escape: str = param(
        "right", choices=("left", "right"), static=True, doc="paper law: escape side for a front obstacle"
    )
    compose: str = param(
        "override", choices=COMPOSE, static=True, doc="paper law: replace the path velocity or override its escape axis"
    )
    threshold_m: float = param(3.0, lo=0.0, lo_open=True, doc="range under which avoidance acts, m")
    release_m: float = param(0.0, lo=0.0, doc="hysteresis: released when all ranges exceed threshold + this, m")
    kp: float = param(1.0, lo=0.0, doc="P gain on the 1/d error, (m/s) m")
    ki: float = param(0.0, lo=0.0, doc="I gain on the 1/d error, (m/s) m / s")
    kd: float = param(0.0, lo=0.0, doc="D gain on the 1/d error, (m/s) m s")
    i_limit_mps: float = param(1.0, lo=0.0, doc="clamp of the integral term, m/s")
    front_width_deg: float = param(60.0, lo=0.0, lo_open=True, hi=360.0, doc="front sector width, deg")
    side_width_deg: float = param(105.0, lo=0.0, lo_open=True, hi=180.0, doc="left / right sector width, deg")
    max_speed_mps: float = param(2.0, lo=0.0, lo_open=True, doc="avoidance speed limit, m/s")
    safe_m: float = param(1.5, lo=0.0, lo_open=True, doc="field law: range at which the slide is complete, m")
    field_kp: float = param(2.0, lo=0.0, doc="field law: P gain of the repulsion on 1/d - 1/threshold, (m/s) m")
    field_kd: float = param(1.0, lo=0.0, doc="field law: D gain of the repulsion (closing rate), (m/s) m s")
    moving_mps: float = param(0.6, lo=0.0, doc="field law: obstacle speed above which it is dodged as a mover, m/s")
    dodge_m: float = param(2.0, lo=0.0, doc="field law: miss distance the dodge keeps from a mover's track, m")
    track_m: float = param(12.0, lo=0.0, doc="field law: range within which the nearest obstacle is tracked, m")
    track_alpha: float = param(0.5, lo=0.0, hi=1.0, doc="field law: tracker position gain (alpha-beta), -")
    track_beta: float = param(0.2, lo=0.0, hi=2.0, doc="field law: tracker velocity gain (alpha-beta), -")
    track_min_scans: float = param(5.0, lo=1.0, doc="field law: consecutive scans before a track may be a mover")
    memory_s: float = param(4.0, lo=0.0, doc="field law: how long a lost track (blind spot) is predicted, s")
    stop_m: float = param(
        1.5,
        lo=0.0,
        doc="safety stop (paper and field laws): within this range of the nearest return, no velocity towards"
        " it (0: off), m",
    )
    stop_push: float = param(1.0, lo=0.0, doc="safety stop: push-away speed per metre inside stop_m, 1/s")
    stop_brake_mps2: float = param(
        2.0,
        lo=0.0,
        lo_open=True,
        doc="safety stop: deceleration the approach to the nearest return must allow before stop_m, measured"
        " from the scan's closing rate (not the estimate), m/s^2",
    )

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        if self.law not in LAWS:
            raise ConfigError(f"{p}law: {self.law!r} is not one of {list(LAWS)}")
        if self.compose not in COMPOSE:
            raise ConfigError(f"{p}compose: {self.compose!r} is not one of {list(COMPOSE)}")
        if self.frame not in FRAMES:
            raise ConfigError(f"{p}frame: {self.frame!r} is not one of {list(FRAMES)}")
        thr, safe = self.threshold_m, self.safe_m
        if self.law == "field" and np.any(np.asarray(safe) >= np.asarray(thr)):
            raise ConfigError(f"{p}safe_m: must be below threshold_m, got {safe} >= {thr}")


@struct.dataclass
class AvoidState:
    """Avoidance memory of one world."""

    i_term_mps: jax.Array  # () integral term of the PID (already times ki), m/s
    prev_err: jax.Array  # () error at the previous scan, 1/m
    d_err: jax.Array  # () error rate between the last two scans, 1/(m s)
    t_since_scan_s: jax.Array  # () time since the scan of prev_err, s
    active: jax.Array  # () bool, avoidance has control
    time_avoiding_s: jax.Array  # () total time with avoidance active, s
    engagements: jax.Array  # () int32, number of times avoidance took control
    side: jax.Array  # () +1 left / -1 right of the approach (field law), 0 when inactive
    case: jax.Array  # () int32, last sector case (paper law; CASE_NAMES)
    min_range_m: jax.Array  # () nearest return seen so far, m
    obs_rel_w: jax.Array  # (2,) m, tracked compact obstacle (return centroid) relative to the drone (field law)
    obs_vel_w: jax.Array  # (2,) m/s, its estimated world velocity
    obs_age_s: jax.Array  # () s since the track was last seen
    obs_hits: jax.Array  # () int32, scans that updated the track
    obs_valid: jax.Array  # () bool, a track exists
    obs_moving: jax.Array  # () bool, the track is a mover (has moved faster than moving_mps)
    dodge_side: jax.Array  # () +1 / -1: side of the mover's track the drone dodges to, 0 when none

    @classmethod
    def init(cls) -> AvoidState:
        return cls(
            i_term_mps=jnp.array(0.0),
            prev_err=jnp.array(0.0),
            d_err=jnp.array(0.0),
            t_since_scan_s=jnp.array(0.0),
            active=jnp.array(False),
            time_avoiding_s=jnp.array(0.0),
            engagements=jnp.array(0, jnp.int32),
            side=jnp.array(0.0),
            case=jnp.array(CLEAR, jnp.int32),
            min_range_m=jnp.array(jnp.inf),
            obs_rel_w=jnp.zeros(2),
            obs_vel_w=jnp.zeros(2),
            obs_age_s=jnp.array(0.0),
            obs_hits=jnp.array(0, jnp.int32),
            obs_valid=jnp.array(False),
            obs_moving=jnp.array(False),
            dodge_side=jnp.array(0.0),
        )


def _rot(v2, ang):
    c, s = jnp.cos(ang), jnp.sin(ang)
    return jnp.stack([c * v2[0] - s * v2[1], s * v2[0] + c * v2[1]])


def _unit(v, eps=1e-6):
    n = geometry.safe_norm(v)
    return jnp.where(n > eps, v / jnp.maximum(n, eps), jnp.zeros_like(v)), n > eps


def pid_1_over_d(kp, ki, kd, cfg: AvoidConfig, state: AvoidState, err, engaged, dt_s, new_scan):
    """PID speed ``u`` () m/s on an error ``err`` () 1/m, clipped to ``[0, max_speed_mps]``.

    The derivative is taken between scans (``new_scan``; held in between, so a law
    run at the control rate on a slower scan sees no spikes) and starts at zero on
    engagement (no kick). Everything resets while not ``engaged``.

    Returns:
      u () m/s, and the updated PID fields of :class:`AvoidState` (a dict).
    """
    fresh = engaged & ~state.active
    t_since = state.t_since_scan_s + dt_s
    d_new = (err - state.prev_err) / jnp.maximum(t_since, 1e-6)
    d_err = jnp.where(fresh | ~engaged, 0.0, jnp.where(new_scan, d_new, state.d_err))
    prev = jnp.where(new_scan | fresh, err, state.prev_err)
    i_term = jnp.clip(state.i_term_mps + ki * err * dt_s, -cfg.i_limit_mps, cfg.i_limit_mps)
    i_term = jnp.where(engaged, i_term, 0.0)
    u = jnp.clip(kp * err + i_term + kd * d_err, 0.0, cfg.max_speed_mps)
    fields = dict(
        i_term_mps=i_term,
        prev_err=prev,
        d_err=d_err,
        t_since_scan_s=jnp.where(new_scan, 0.0, t_since),
    )
    return jnp.where(engaged, u, 0.0), fields


def sectors(cfg: AvoidConfig, angles_rad):
    """Masks ``(B,)`` of the front, left and right sectors for sector-frame beam angles."""
    half = jnp.deg2rad(cfg.front_width_deg) / 2
    side = jnp.deg2rad(cfg.side_width_deg)
    front = jnp.abs(angles_rad) <= half
    left = (angles_rad > half) & (angles_rad <= half + side)
    right = (angles_rad < -half) & (angles_rad >= -(half + side))
    return front, left, right


def _finish(state, engaged, dt_s, ranges_m, **kw):
    return state.replace(
        active=engaged,
        time_avoiding_s=state.time_avoiding_s + jnp.where(engaged, dt_s, 0.0),
        engagements=state.engagements + (engaged & ~state.active).astype(jnp.int32),
        min_range_m=jnp.minimum(state.min_range_m, jnp.min(ranges_m)),
        **kw,
    )


def _paper(cfg, state, ranges_m, angles_rad, vel_path_w, yaw_rad, goal_dir_w, dt_s, new_scan, vel_w):
    thr = cfg.threshold_m + jnp.where(state.active, cfg.release_m, 0.0)
    heading_b = jnp.zeros(())
    if cfg.frame == "goal":
        g_b = _rot(goal_dir_w[:2], -yaw_rad)
        _, ok = _unit(g_b)
        # arctan2(0, 0) has no gradient: the unused branch gets a harmless argument.
        heading_b = jnp.where(ok, jnp.arctan2(jnp.where(ok, g_b[1], 0.0), jnp.where(ok, g_b[0], 1.0)), 0.0)
    a = rotation.wrap_angle(angles_rad - heading_b)
    front, left, right = sectors(cfg, a)
    d_f = jnp.min(jnp.where(front, ranges_m, jnp.inf))
    d_l = jnp.min(jnp.where(left, ranges_m, jnp.inf))
    d_r = jnp.min(jnp.where(right, ranges_m, jnp.inf))
    f, lft, rgt = d_f < thr, d_l < thr, d_r < thr
    engaged = f | lft | rgt
    case = jnp.select(
        [f & lft & rgt, lft & rgt, f & rgt, f & lft, f, rgt, lft],
        [ENCLOSED, SIDES, FRONT_RIGHT, FRONT_LEFT, FRONT, RIGHT, LEFT],
        CLEAR,
    ).astype(jnp.int32)
    front_left = cfg.front_escape == "left"
    to_left = (case == FRONT_RIGHT) | (case == RIGHT) | ((case == SIDES) & (d_r < d_l))
    to_left = to_left | ((case == FRONT) & front_left)
    dir_s = jnp.where(
        case == ENCLOSED,
        jnp.array([-1.0, 0.0]),
        jnp.where(to_left, jnp.array([0.0, 1.0]), jnp.array([0.0, -1.0])),
    )
    d = jnp.min(jnp.stack([d_f, d_l, d_r]))
    err = 1.0 / jnp.maximum(jnp.where(engaged, d, cfg.threshold_m), 1e-3)
    u, pid = pid_1_over_d(cfg.kp, cfg.ki, cfg.kd, cfg, state, err, engaged, dt_s, new_scan)
    v_s = u * dir_s  # sector frame
    if cfg.compose == "override":
        # Keep the path's motion across the escape axis: forward while the front is clear
        # (the drone passes a side obstacle), never forward into a front obstacle; straight
        # back when enclosed.
        vp_s = _rot(_rot(vel_path_w[:2], -yaw_rad), -heading_b)
        fwd = jnp.where(f, jnp.minimum(vp_s[0], 0.0), vp_s[0])
        v_s = jnp.where(case == ENCLOSED, jnp.stack([v_s[0], 0.0]), jnp.stack([fwd, v_s[1]]))
        v_s = v_s * jnp.minimum(1.0, cfg.max_speed_mps / jnp.maximum(geometry.safe_norm(v_s), 1e-9))
    v_xy = _rot(_rot(v_s, heading_b), yaw_rad)
    vel = jnp.where(engaged, jnp.concatenate([v_xy, vel_path_w[2:]]), vel_path_w)
    st = _finish(state, engaged, dt_s, ranges_m, case=case, **pid)
    return vel, st, engaged


def _compact_segments(ranges_m, th, seen):
    """Compact obstacles in a scan: per-segment centre estimates.

    The scan is cut into segments at range jumps over 0.5 m (and where ``seen``
    changes); a segment is compact when its end points are under 1.5 m apart (a
    pole, a mover; not a wall) and it is not cut by the edge of the field of view.
    Its centre estimate is the centroid of its returns pushed back by half its
    chord (so it does not slide around a round obstacle as the view changes).

    Returns:
      centre (B, 2) m (drone-relative, world axes; row ``j`` for segment ``j``),
      ok (B,) bool (segment ``j`` exists and is compact), near_m (B,) its nearest range.
    """
    b = ranges_m.shape[0]
    idx = jnp.arange(b)
    jump = jnp.concatenate([jnp.array([True]), (jnp.abs(jnp.diff(ranges_m)) > 0.5) | (seen[1:] != seen[:-1])])
    seg = jnp.cumsum(jump) - 1
    pts = ranges_m[:, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    first = jax.ops.segment_min(idx, seg, num_segments=b)
    last = jax.ops.segment_max(idx, seg, num_segments=b)
    exists = first <= last
    f, la = jnp.clip(first, 0, b - 1), jnp.clip(last, 0, b - 1)
    chord = jnp.linalg.norm(pts[la] - pts[f], axis=-1)
    any_seen = jax.ops.segment_max(seen.astype(jnp.int32), seg, num_segments=b) > 0
    ok = exists & any_seen & (chord < 1.5) & (first > 0) & (last < b - 1)
    cnt = jax.ops.segment_sum(jnp.ones(b), seg, num_segments=b)
    cen = jax.ops.segment_sum(pts, seg, num_segments=b) / jnp.maximum(cnt, 1.0)[:, None]
    u_c = cen / jnp.maximum(geometry.safe_norm(cen, -1, True), 1e-6)
    near = jax.ops.segment_min(ranges_m, seg, num_segments=b)
    return cen + 0.5 * chord[:, None] * u_c, ok, near


def _track(cfg, state, ranges_m, th, seen, new_scan, v_own, dt_s):
    """Alpha-beta track of the nearest compact obstacle, predicted through gaps (the blind spot).

    Returns the updated ``obs_*`` fields of :class:`AvoidState` (a dict).
    """
    c_pred = state.obs_rel_w + (state.obs_vel_w - v_own) * dt_s
    age = state.obs_age_s + dt_s
    t_scan = state.t_since_scan_s + dt_s
    cen, ok, near = _compact_segments(ranges_m, th, seen)
    # Associate: the compact segment nearest the predicted track if within 1 m, else the nearest one.
    gap = jnp.where(ok, geometry.safe_norm(cen - c_pred), jnp.inf)
    j_trk = jnp.argmin(gap)
    j_near = jnp.argmin(jnp.where(ok, near, jnp.inf))
    same = state.obs_valid & (gap[j_trk] < 1.0)
    c_meas = cen[jnp.where(same, j_trk, j_near)]
    found = jnp.any(ok)
    resid = c_meas - c_pred
    alpha, beta = cfg.track_alpha, cfg.track_beta
    c_upd = jnp.where(same, c_pred + alpha * resid, c_meas)
    v_upd = jnp.where(same, state.obs_vel_w + beta * resid / jnp.maximum(t_scan, 1e-3), 0.0)
    # Consecutive updates: a track re-found after a gap (blind spot) must settle again.
    hits = jnp.where(same & (age < 0.5), state.obs_hits + 1, jnp.where(same, 1, 0))
    alive = state.obs_valid & (age < cfg.memory_s)
    upd = new_scan & found
    speed = geometry.safe_norm(v_upd)
    settled = hits >= cfg.track_min_scans
    # A track that has moved stays a mover (it may stop to turn round).
    moving = (state.obs_moving & same) | (settled & (speed > cfg.moving_mps))
    return dict(
        obs_moving=jnp.where(upd, moving, state.obs_moving & alive),
        obs_rel_w=jnp.where(upd, c_upd, c_pred),
        obs_vel_w=jnp.where(upd, v_upd, state.obs_vel_w),
        obs_age_s=jnp.where(upd, 0.0, age),
        obs_hits=jnp.where(upd, hits, state.obs_hits).astype(jnp.int32),
        obs_valid=jnp.where(upd, True, alive),
    )


def _field(cfg, state, ranges_m, angles_rad, vel_path_w, yaw_rad, goal_dir_w, dt_s, new_scan, vel_w):
    thr = cfg.threshold_m + jnp.where(state.active, cfg.release_m, 0.0)
    th = angles_rad + yaw_rad
    dirs = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    vp = vel_path_w[:2]
    seen = ranges_m < jnp.maximum(cfg.track_m, thr)
    v_own = vp if vel_w is None else vel_w[:2]
    trk = _track(cfg, state, ranges_m, th, seen, new_scan, v_own, dt_s)
    c, v_o = trk["obs_rel_w"], trk["obs_vel_w"]
    moving = trk["obs_valid"] & trk["obs_moving"]
    # Returns of a tracked mover are left to the dodge below, not slid around as if static.
    of_mover = moving & (jnp.linalg.norm(ranges_m[:, None] * dirs - c, axis=-1) < 1.2)
    near_all = ranges_m < thr
    near = near_all & ~of_mover
    engaged = jnp.any(near_all)
    d = jnp.min(jnp.where(near, ranges_m, jnp.inf))
    d_all = jnp.min(ranges_m)
    w = 1.0 / jnp.maximum(ranges_m, 1e-3) - 1.0 / thr + 1e-3
    n, _ = _unit(-jnp.sum(jnp.where(near, w, 0.0)[:, None] * dirs, axis=0))
    n_all, _ = _unit(-jnp.sum(jnp.where(near_all, w, 0.0)[:, None] * dirs, axis=0))
    g, g_ok = _unit(goal_dir_w[:2])
    g = jnp.where(g_ok, g, _unit(vp)[0])
    t_left = jnp.stack([n[1], -n[0]])  # left of the approach direction -n
    # Side: with the path's own tangential motion when it has some; else towards the goal;
    # else (head-on) the side with more room; kept while head-on during an engagement.
    vt = jnp.dot(vp, t_left)
    tg = jnp.dot(t_left, g)
    rel = rotation.wrap_angle(th - jnp.arctan2(-n[1], -n[0]))
    room_l = jnp.min(jnp.where((rel > 0.35) & (rel < 1.9), ranges_m, jnp.inf))
    room_r = jnp.min(jnp.where((rel < -0.35) & (rel > -1.9), ranges_m, jnp.inf))
    by_room = jnp.where(room_l >= room_r, 1.0, -1.0)
    by_goal = jnp.where(jnp.abs(tg) > 0.3, jnp.sign(tg), by_room)
    head_on = jnp.abs(vt) <= 0.3 * jnp.linalg.norm(vp)
    keep = state.active & (state.side != 0) & head_on
    side = jnp.where(keep, state.side, jnp.where(head_on, by_goal, jnp.sign(vt)))
    tang = side * t_left
    into = jnp.minimum(jnp.dot(vp, n), 0.0)
    v_slide = vp - into * n - into * tang
    beta = jnp.clip((thr - d) / jnp.maximum(thr - cfg.safe_m, 1e-3), 0.0, 1.0)
    err = jnp.maximum(1.0 / jnp.maximum(d_all, 1e-3) - 1.0 / thr, 0.0)
    u, pid = pid_1_over_d(cfg.field_kp, cfg.ki, cfg.field_kd, cfg, state, err, engaged, dt_s, new_scan)
    v = vp + beta * (v_slide - vp) + u * n_all

    # Movers: a tracked compact obstacle moving faster than moving_mps whose track (the
    # line through it along its velocity) passes within dodge_m of the drone in the next
    # 5 s is a threat: the drone steps off that line to dodge_m by the time it arrives.
    # Dodge across the mover's own track (line through it along v_o), to the side the
    # drone is on (kept for the whole threat, so the dodge never dithers across it).
    u_o, _ = _unit(v_o)
    x = -c  # drone relative to the obstacle
    along = jnp.dot(x, u_o)
    tau = along / jnp.maximum(geometry.safe_norm(v_o), 1e-6)  # time until the mover reaches the drone's abeam
    left_o = jnp.stack([-u_o[1], u_o[0]])
    off = jnp.dot(x, left_o)
    side_new = jnp.where(jnp.abs(off) > 0.1, jnp.sign(off), jnp.where(jnp.dot(vp, left_o) >= 0, 1.0, -1.0))
    threat = moving & (tau > -0.5) & (tau < 5.0) & (jnp.abs(off) < cfg.dodge_m)
    dside = jnp.where(threat & (state.dodge_side != 0), state.dodge_side, side_new)
    away = dside * left_o
    need = jnp.maximum(cfg.dodge_m - dside * off, 0.0) / jnp.maximum(tau, 0.5)
    need = jnp.minimum(need, cfg.max_speed_mps)
    v = v + jnp.where(threat, jnp.maximum(need - jnp.dot(v, away), 0.0), 0.0) * away
    engaged = engaged | threat

    v_n = geometry.safe_norm(v)
    v = v * jnp.minimum(1.0, cfg.max_speed_mps / jnp.maximum(v_n, 1e-9))
    vel = jnp.where(engaged, jnp.concatenate([v, vel_path_w[2:]]), vel_path_w)
    st = _finish(
        state,
        engaged,
        dt_s,
        ranges_m,
        side=jnp.where(engaged, side, 0.0),
        dodge_side=jnp.where(threat, dside, 0.0),
        **trk,
        **pid,
    )
    return vel, st, engaged


def command(
    cfg: AvoidConfig,
    state: AvoidState,
    ranges_m: jax.Array,
    angles_rad: jax.Array,
    vel_path_w: jax.Array,
    yaw_rad: jax.Array,
    goal_dir_w: jax.Array,
    dt_s,
    new_scan=True,
    vel_w=None,
):
    """One avoidance update (at the scan rate).

    Args:
      cfg: avoidance parameters.
      state: avoidance memory.
      ranges_m: (B,) scan (no return = max range).
      angles_rad: (B,) body-frame beam angles (:func:`uavjax.lidar.beam_angles`).
      vel_path_w: (3,) m/s, the path follower's velocity setpoint.
      yaw_rad: () body heading.
      goal_dir_w: (3,) direction to the goal (next waypoint); used by ``frame="goal"`` and the field law.
      dt_s: () s since the previous update.
      new_scan: () bool, ``ranges_m`` is a scan the law has not seen yet (the PID's
        derivative is taken between scans); True when called once per scan.
      vel_w: (3,) m/s, the drone's velocity (field law: movers' velocities); None: ``vel_path_w``.

    Returns:
      vel_cmd_w (3,) m/s, the new state, active () bool.
    """
    if cfg.law == "off":
        return vel_path_w, state.replace(active=jnp.array(False)), jnp.array(False)
    fn = {"paper": _paper, "field": _field}.get(cfg.law)
    if fn is None:
        raise ConfigError(f"avoid.law: {cfg.law!r} is not one of {list(LAWS)}")
    return fn(cfg, state, ranges_m, angles_rad, vel_path_w, yaw_rad, goal_dir_w, dt_s, jnp.asarray(new_scan), vel_w)


def safety_stop(
    vel_w, ranges_m, angles_rad, yaw_rad, stop_m, push, vel_est_w=None, closing_mps=0.0, brake_mps2=1e9
) -> tuple[jax.Array, jax.Array]:
    """Last-resort guard on the velocity setpoint ``vel_w (3,)`` from the raw scan, whatever the
    estimate says: inside ``stop_m`` of the nearest return ``(ranges_m (B,), angles_rad (B,)
    body)``, the horizontal velocity towards it is removed and a push of ``push * (stop_m - d)``
    away from it added.

    The inner loop regulates the ESTIMATED velocity ``vel_est_w (3,)``; when the scan's measured
    ``closing_mps`` (rate of approach of the nearest return) exceeds the estimate's approach speed,
    the real drone moves that much faster than its setpoint, so the excess is taken off the
    setpoint. Outside ``stop_m`` the approach (setpoint plus excess) is capped at
    ``sqrt(2 brake_mps2 (d - stop_m))``, the speed that can still be braked before ``stop_m``.
    A push never closes in faster than that brakeable speed on the nearest return behind. ``stop_m`` 0
    switches the guard off.
    Returns ``(vel_w (3,), active ())``.
    """
    j = jnp.argmin(ranges_m)
    d = ranges_m[j]
    a = angles_rad[j] + yaw_rad
    u = jnp.stack([jnp.cos(a), jnp.sin(a)])
    toward = vel_w[:2] @ u
    excess = 0.0 if vel_est_w is None else jnp.clip(closing_mps - vel_est_w[:2] @ u, 0.0, MAX_CLOSING_MPS)
    inside = d < stop_m
    allowed = geometry.safe_sqrt(2.0 * brake_mps2 * jnp.maximum(d - stop_m, 0.0)) - excess
    new = jnp.where(inside, jnp.minimum(toward, 0.0) - push * (stop_m - d) - excess, jnp.minimum(toward, allowed))
    on = (stop_m > 0) & (inside | (toward > allowed))  # stop_m 0: the whole guard off
    v_xy = vel_w[:2] + (new - toward) * u
    # Never push into what lies behind (a mover closing in from the open side would otherwise push
    # the drone into the wall): the approach to the nearest return on the far side stays brakeable.
    ang_w = angles_rad + yaw_rad
    behind = jnp.cos(ang_w) * u[0] + jnp.sin(ang_w) * u[1] < -0.2
    r2 = jnp.where(behind, ranges_m, jnp.inf)
    k = jnp.argmin(r2)
    u2 = jnp.stack([jnp.cos(ang_w[k]), jnp.sin(ang_w[k])])
    allowed2 = geometry.safe_sqrt(2.0 * brake_mps2 * jnp.maximum(r2[k] - stop_m, 0.0))
    v_xy = v_xy - jnp.maximum(v_xy @ u2 - jnp.where(jnp.isfinite(r2[k]), allowed2, jnp.inf), 0.0) * u2
    return jnp.where(on, jnp.concatenate([v_xy, vel_w[2:]]), vel_w), on


def target_blocked(ranges_m, angles_rad, pos_w, yaw_rad, target_w, clearance_m, max_range_m) -> jax.Array:
    """Whether a waypoint ``target_w`` (3,) lies within ``clearance_m`` of a scan return (xy); () bool.

    A pass-through waypoint on or next to an obstacle cannot be reached without
    touching it; the follower should skip it while avoidance is active.
    """
    th = angles_rad + yaw_rad
    pts = pos_w[:2] + ranges_m[:, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    hit = ranges_m < max_range_m
    dist = jnp.linalg.norm(pts - target_w[:2], axis=-1)
    return jnp.any(hit & (dist < clearance_m))


# ----------------------------------------------------------------------------- metrics


def route_deviation_m(pos_w, valid, route_pos_w, route_mask) -> jax.Array:
    """Distance ``(T,)`` m of each flown point ``pos_w (T,3)`` to the planned route polyline.

    The polyline joins consecutive valid waypoints ``route_pos_w (N,3)`` (``route_mask (N,)``);
    invalid samples (``valid (T,)`` False) read 0.
    """
    a = route_pos_w[:-1]
    b = route_pos_w[1:]
    seg_ok = route_mask[:-1] & route_mask[1:]
    ab = b - a
    t = jnp.sum((pos_w[:, None] - a[None]) * ab[None], -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12)[None]
    c = a[None] + jnp.clip(t, 0.0, 1.0)[..., None] * ab[None]
    dist = jnp.linalg.norm(pos_w[:, None] - c, axis=-1)
    # A route of a single valid waypoint: distance to that point.
    d_pt = jnp.linalg.norm(pos_w - route_pos_w[0], axis=-1)
    d = jnp.where(jnp.any(seg_ok), jnp.min(jnp.where(seg_ok[None], dist, jnp.inf), axis=-1), d_pt)
    return jnp.where(valid, d, 0.0)


def deviation_summary(pos_w, valid, route_pos_w, route_mask, chunk: int = 512):
    """``(max, mean, rms)`` m of :func:`route_deviation_m` over the valid samples.

    The samples go ``chunk`` at a time (memory ~ chunk x N per world, not T x N: ~1 GB for a
    1,500-s record against a 2,048-waypoint route); each sample's distance is the same either way.
    """
    t = pos_w.shape[0]
    pad = (-t) % chunk
    pieces = (jnp.pad(pos_w, ((0, pad), (0, 0))).reshape(-1, chunk, 3), jnp.pad(valid, (0, pad)).reshape(-1, chunk))
    d = jax.lax.map(lambda a: route_deviation_m(a[0], a[1], route_pos_w, route_mask), pieces).reshape(-1)[:t]
    n = jnp.maximum(jnp.sum(valid), 1)
    return jnp.max(d), jnp.sum(d) / n, jnp.sqrt(jnp.sum(d * d) / n)


@jax.jit
def deviation_summary_batch(pos_w, valid, route_pos_w, route_mask):
    """:func:`deviation_summary` of every world ``(W, ...)``: ``(max (W,), mean (W,), rms (W,))`` m.

    A few worlds at a time (``lax.map``): the samples-by-segments distance matrix of all worlds at
    once is W x T x N floats (28 GiB for 512 worlds of the default mission).
    """
    return jax.lax.map(lambda a: deviation_summary(*a), (pos_w, valid, route_pos_w, route_mask), batch_size=8)


# ----------------------------------------------------------------------------- loop hooks


@struct.dataclass
class ScanAvoidState:
    """Lidar + avoidance state carried in ``sim.SimState.avoid`` by :func:`make_hooks`."""

    key: jax.Array  # PRNG key of the lidar noise (folded with the tick)
    ranges_m: jax.Array  # (B,) latest scan
    fresh: jax.Array  # () bool, the scan has not been used by the avoidance law yet
    avoid: AvoidState
    t_s: jax.Array  # () s, time (advanced at every control tick; movers are evaluated at it)
    movers: Movers  # analytic moving obstacles (M may be 0)
    mover_contacts: jax.Array  # () int32, onsets of hull contact with a mover
    mover_in_contact: jax.Array  # () bool
    mover_clearance_m: jax.Array  # () m, min hull-surface distance to a mover
    near_m: jax.Array  # () m, nearest return of the latest scan (inf before the first)
    scan_t_s: jax.Array  # () s, time of the latest scan
    closing_mps: jax.Array  # () m/s, smoothed rate of approach of the nearest return (> 0 closing in)
    override_w: jax.Array  # (3,) m/s, the last control tick's change to the follower's velocity setpoint

    @classmethod
    def init(cls, key, n_beams: int, max_range_m, movers: Movers | None = None) -> ScanAvoidState:
        return cls(
            key=key,
            ranges_m=jnp.full((n_beams,), max_range_m, jnp.float32),
            near_m=jnp.array(jnp.inf),
            scan_t_s=jnp.array(0.0),
            closing_mps=jnp.array(0.0),
            override_w=jnp.zeros(3),
            fresh=jnp.array(True),
            avoid=AvoidState.init(),
            t_s=jnp.array(0.0),
            movers=Movers.empty(0) if movers is None else movers,
            mover_contacts=jnp.array(0, jnp.int32),
            mover_in_contact=jnp.array(False),
            mover_clearance_m=jnp.array(jnp.inf),
        )


def closing_rate(st: ScanAvoidState, ranges_m) -> dict:
    """Nearest-return fields of ``st`` after a new scan ``ranges_m (B,)``: the rate at which the
    nearest return closes in, from this scan and the last (the envelope of a surface's range moves
    at the drone's velocity along it), smoothed over two scans; 0 after a jump (another surface
    became the nearest) and before the second scan."""
    near = jnp.min(ranges_m)
    dt = st.t_s - st.scan_t_s
    rate = (st.near_m - near) / jnp.maximum(dt, 1e-3)
    ok = jnp.isfinite(st.near_m) & (dt > 0) & (jnp.abs(rate) < MAX_CLOSING_MPS)
    closing = jnp.where(ok, 0.5 * (st.closing_mps + rate), 0.0)
    return dict(near_m=near, scan_t_s=st.t_s, closing_mps=closing)


def make_hooks(lidar_cfg: LidarConfig, body_exclude: int, hull_radius_m: float = airframe.COLLISION_RADIUS_M):
    """``(mid, avoid)`` hooks for :class:`uavjax.sim.Hooks` running the scanner and the avoidance law.

    ``params`` (the loop's per-world tree) must carry ``lidar`` (:class:`LidarConfig`) and
    ``avoid`` (:class:`AvoidConfig`) sections; ``lidar_cfg`` gives the static beam layout. The
    scan happens at every record tick (``sim.record_hz`` is the scan rate), from the TRUE pose
    (the scanner is where the drone is), including the analytic movers of the state; the
    avoidance law runs at every control tick on the latest scan, steering on ``nav`` (what the
    drone believes). Contacts with movers are counted at control ticks from the TRUE position,
    as building contacts are.
    """
    angles = beam_angles(lidar_cfg)
    body_exclude = int(body_exclude)

    def mid(params, mx, d, st: ScanAvoidState, tick):
        pos = d.qpos[0:3]
        yaw = yaw_of(d.qpos[3:7])
        extra = None
        if st.movers.mask.shape[0]:
            extra = mover_ray_m(st.movers, st.t_s, pos, beam_dirs_w(angles, yaw))
        key = jax.random.fold_in(st.key, tick)
        ranges = scan(params.lidar, mx, d, pos, yaw, key, body_exclude, extra)
        return st.replace(ranges_m=ranges, fresh=jnp.array(True), **closing_rate(st, ranges))

    def avoid(params, st: ScanAvoidState, nav, true_pos_w, vel_sp_w, target_w, dt_s, scale=1.0):
        """``scale`` multiplies the threshold: a route's narrow court pass flies under a lower one."""
        yaw = yaw_of(nav.quat_wxyz)
        goal = target_w - nav.pos_w
        a_law = params.avoid.replace(threshold_m=params.avoid.threshold_m * scale)
        vel, a_st, active = command(
            a_law, st.avoid, st.ranges_m, angles, vel_sp_w, yaw, goal, dt_s, st.fresh, nav.vel_w
        )
        if params.avoid.law != "off":  # "off" stays the no-avoidance baseline
            a_cfg = params.avoid
            vel, _ = safety_stop(
                vel,
                st.ranges_m,
                angles,
                yaw,
                a_cfg.stop_m,
                a_cfg.stop_push,
                nav.vel_w,
                st.closing_mps,
                a_cfg.stop_brake_mps2,
            )
        # A pass-through waypoint within the threshold of a return can't be reached while the law
        # keeps the drone that far away: the follower skips it (sim.Hooks.avoid's ``skip``).
        clear_m = a_law.threshold_m
        skip = active & target_blocked(st.ranges_m, angles, nav.pos_w, yaw, target_w, clear_m, params.lidar.max_range_m)
        t = st.t_s + dt_s
        if st.movers.mask.shape[0]:
            clear = mover_distance_m(st.movers, t, true_pos_w) - hull_radius_m
            touching = clear < 0.0
            st = st.replace(
                mover_contacts=st.mover_contacts + (touching & ~st.mover_in_contact).astype(jnp.int32),
                mover_in_contact=touching,
                mover_clearance_m=jnp.minimum(st.mover_clearance_m, clear),
            )
        return vel, st.replace(avoid=a_st, t_s=t, fresh=jnp.array(False), override_w=vel - vel_sp_w), skip

    return mid, avoid
