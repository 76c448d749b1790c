"""Laserscan obstacle avoidance: the paper's sector law and a repulsive slide-along law.

Avoidance runs at every scan and has priority over path following: while it
is active its command replaces the path velocity in the horizontal plane (the
vertical component of the path velocity is kept, so altitude is held).

``law = "paper"`` (Thalanki et al.)
  The scan (body angles, 0 = front = body +x, +90 deg = left) is split into a
  front sector ``|a| <= front_width/2`` and left / right sectors of
  ``side_width`` beside it. A sector holds an obstacle when its nearest return
  is under ``threshold_m`` (3 m). The escape direction (body frame):

    =====================  ==============================
    obstacle in            velocity
    =====================  ==============================
    right (+ front)        +y (left)
    left (+ front)         -y (right)
    front only             +y (left, the default side)
    left and right         away from the nearer side (y)
    front, left and right  -x (back out)
    none                   path velocity (mission resumes)
    =====================  ==============================

  Its speed is a PID on the error ``e = 1 / d`` (``d``: nearest return of the
  obstacle sectors), ``u = kp e + ki int(e) + kd de/dt``, clipped to
  ``[0, max_speed_m_s]``. ``frame = "goal"`` measures the sectors from the
  direction to the goal instead of body +x (a reading of the law for a drone
  that flies sideways, camera on the wall; ``"body"`` is the paper's).

``law = "field"``
  Returns under the threshold give a repulsive normal ``n`` (away from them,
  weighted by ``1/r - 1/threshold``). The component of the path velocity
  into the obstacle is turned along the obstacle (tangent ``t``, on the side
  of the goal, kept for the whole engagement), blended in from nothing at the
  threshold to fully at ``safe_m``; under ``safe_m`` a PID on
  ``1/d - 1/safe_m`` pushes along ``n``. So the drone slides around a pole
  and keeps moving towards its goal instead of backing off.

``law = "off"``: the path velocity, untouched.

Both laws hand control back when no return is under ``threshold_m +
release_m`` (hysteresis; 0 in the paper).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.config import ConfigError, param

LAWS = ("off", "paper", "field")
FRAMES = ("body", "goal")

# Sector cases of the paper's law (AvoidState.case).
CLEAR, RIGHT, LEFT, FRONT, FRONT_RIGHT, FRONT_LEFT, SIDES, ENCLOSED = range(8)
CASE_NAMES = ("clear", "right", "left", "front", "front_right", "front_left", "sides", "enclosed")


@struct.dataclass
class AvoidConfig:
    """Avoidance law (static) and its per-world parameters."""

    law: str = param("paper", choices=LAWS, static=True, doc="off | paper | field")
    frame: str = param("body", choices=FRAMES, static=True, doc="paper law sectors from body +x or the goal")
    threshold_m: float = param(3.0, lo=0.0, lo_open=True, doc="range under which avoidance acts, m")
    release_m: float = param(0.0, lo=0.0, doc="hysteresis: released when all ranges exceed threshold + this, m")
    kp: float = param(1.0, lo=0.0, doc="P gain on the 1/d error, (m/s) m")
    ki: float = param(0.0, lo=0.0, doc="I gain on the 1/d error, (m/s) m / s")
    kd: float = param(0.0, lo=0.0, doc="D gain on the 1/d error, (m/s) m s")
    i_limit_m_s: float = param(1.0, lo=0.0, doc="clamp of the integral term, m/s")
    front_width_deg: float = param(60.0, lo=0.0, lo_open=True, hi=360.0, doc="front sector width, deg")
    side_width_deg: float = param(105.0, lo=0.0, lo_open=True, hi=180.0, doc="left / right sector width, deg")
    max_speed_m_s: float = param(2.0, lo=0.0, lo_open=True, doc="avoidance speed limit, m/s")
    safe_m: float = param(1.5, lo=0.0, lo_open=True, doc="field law: range of full slide and repulsion, m")

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        if self.law not in LAWS:
            raise ConfigError(f"{p}law: {self.law!r} is not one of {list(LAWS)}")
        if self.frame not in FRAMES:
            raise ConfigError(f"{p}frame: {self.frame!r} is not one of {list(FRAMES)}")
        thr, safe = self.threshold_m, self.safe_m
        if not isinstance(thr, jax.core.Tracer) and not isinstance(safe, jax.core.Tracer):
            if self.law == "field" and np.any(np.asarray(safe) >= np.asarray(thr)):
                raise ConfigError(f"{p}safe_m: must be below threshold_m, got {safe} >= {thr}")


@struct.dataclass
class AvoidState:
    """Avoidance memory of one world."""

    i_term_m_s: jax.Array  # () integral term of the PID (already times ki), m/s
    prev_err: jax.Array  # () previous error, 1/m
    active: jax.Array  # () bool, avoidance has control
    time_avoiding_s: jax.Array  # () total time with avoidance active, s
    engagements: jax.Array  # () int32, number of times avoidance took control
    side: jax.Array  # () +1 left / -1 right of the approach (field law), 0 when inactive
    case: jax.Array  # () int32, last sector case (paper law; CASE_NAMES)
    min_range_m: jax.Array  # () nearest return seen so far, m

    @classmethod
    def init(cls) -> AvoidState:
        return cls(
            i_term_m_s=jnp.array(0.0),
            prev_err=jnp.array(0.0),
            active=jnp.array(False),
            time_avoiding_s=jnp.array(0.0),
            engagements=jnp.array(0, jnp.int32),
            side=jnp.array(0.0),
            case=jnp.array(CLEAR, jnp.int32),
            min_range_m=jnp.array(jnp.inf),
        )


def _wrap(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def _rot(v2, ang):
    c, s = jnp.cos(ang), jnp.sin(ang)
    return jnp.stack([c * v2[0] - s * v2[1], s * v2[0] + c * v2[1]])


def _unit(v, eps=1e-6):
    n = jnp.linalg.norm(v)
    return jnp.where(n > eps, v / jnp.maximum(n, eps), jnp.zeros_like(v)), n > eps


def pid_1_over_d(cfg: AvoidConfig, state: AvoidState, err, engaged, dt_s):
    """PID speed ``u`` () m/s >= 0 on an error ``err`` () 1/m; resets while not ``engaged``.

    The derivative starts at zero on engagement (no kick); ``u`` is clipped to ``[0, max_speed_m_s]``.
    """
    fresh = engaged & ~state.active
    prev = jnp.where(fresh, err, state.prev_err)
    d_err = (err - prev) / dt_s
    i_term = jnp.clip(state.i_term_m_s + cfg.ki * err * dt_s, -cfg.i_limit_m_s, cfg.i_limit_m_s)
    u = cfg.kp * err + i_term + cfg.kd * d_err
    u = jnp.clip(u, 0.0, cfg.max_speed_m_s)
    i_term = jnp.where(engaged, i_term, 0.0)
    return jnp.where(engaged, u, 0.0), i_term, jnp.where(engaged, err, 0.0)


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


def _paper(cfg, state, ranges_m, angles_rad, vel_path_w, yaw_rad, goal_dir_w, dt_s):
    thr = cfg.threshold_m + jnp.where(state.active, cfg.release_m, 0.0)
    heading_b = jnp.zeros(())
    if cfg.frame == "goal":
        g_b = _rot(goal_dir_w[:2], -yaw_rad)
        _, ok = _unit(g_b)
        heading_b = jnp.where(ok, jnp.arctan2(g_b[1], g_b[0]), 0.0)
    a = _wrap(angles_rad - heading_b)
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
    to_left = (case == FRONT_RIGHT) | (case == FRONT) | (case == RIGHT) | ((case == SIDES) & (d_r < d_l))
    dir_s = jnp.where(
        case == ENCLOSED,
        jnp.array([-1.0, 0.0]),
        jnp.where(to_left, jnp.array([0.0, 1.0]), jnp.array([0.0, -1.0])),
    )
    d = jnp.min(jnp.stack([d_f, d_l, d_r]))
    err = 1.0 / jnp.maximum(jnp.where(engaged, d, cfg.threshold_m), 1e-3)
    u, i_term, prev = pid_1_over_d(cfg, state, err, engaged, dt_s)
    v_xy = _rot(_rot(u * dir_s, heading_b), yaw_rad)
    vel = jnp.where(engaged, jnp.concatenate([v_xy, vel_path_w[2:]]), vel_path_w)
    st = _finish(state, engaged, dt_s, ranges_m, i_term_m_s=i_term, prev_err=prev, case=case)
    return vel, st, engaged


def _field(cfg, state, ranges_m, angles_rad, vel_path_w, yaw_rad, goal_dir_w, dt_s):
    thr = cfg.threshold_m + jnp.where(state.active, cfg.release_m, 0.0)
    near = ranges_m < thr
    engaged = jnp.any(near)
    d = jnp.min(ranges_m)
    th = angles_rad + yaw_rad
    dirs = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    w = jnp.where(near, 1.0 / jnp.maximum(ranges_m, 1e-3) - 1.0 / thr + 1e-3, 0.0)
    n, _ = _unit(-jnp.sum(w[:, None] * dirs, axis=0))
    vp = vel_path_w[:2]
    g, g_ok = _unit(goal_dir_w[:2])
    g = jnp.where(g_ok, g, _unit(vp)[0])
    t_left = jnp.stack([n[1], -n[0]])  # left of the approach direction -n
    tg = jnp.dot(t_left, g)
    side_new = jnp.where(tg < -1e-3, -1.0, 1.0)
    side = jnp.where(state.active & (state.side != 0), state.side, side_new)
    tang = side * t_left
    into = jnp.minimum(jnp.dot(vp, n), 0.0)
    v_slide = vp - into * n - into * tang
    beta = jnp.clip((thr - d) / jnp.maximum(thr - cfg.safe_m, 1e-3), 0.0, 1.0)
    err = jnp.maximum(1.0 / jnp.maximum(d, 1e-3) - 1.0 / cfg.safe_m, 0.0)
    u, i_term, prev = pid_1_over_d(cfg, state, err, engaged, dt_s)
    v = vp + beta * (v_slide - vp) + u * n
    v_n = jnp.linalg.norm(v)
    v = v * jnp.minimum(1.0, cfg.max_speed_m_s / jnp.maximum(v_n, 1e-9))
    vel = jnp.where(engaged, jnp.concatenate([v, vel_path_w[2:]]), vel_path_w)
    st = _finish(state, engaged, dt_s, ranges_m, i_term_m_s=i_term, prev_err=prev, side=jnp.where(engaged, side, 0.0))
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

    Returns:
      vel_cmd_w (3,) m/s, the new state, active () bool.
    """
    if cfg.law == "off":
        return vel_path_w, state.replace(active=jnp.array(False)), jnp.array(False)
    fn = {"paper": _paper, "field": _field}.get(cfg.law)
    if fn is None:
        raise ConfigError(f"avoid.law: {cfg.law!r} is not one of {list(LAWS)}")
    return fn(cfg, state, ranges_m, angles_rad, vel_path_w, yaw_rad, goal_dir_w, dt_s)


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


def deviation_summary(pos_w, valid, route_pos_w, route_mask):
    """``(max, mean)`` m of :func:`route_deviation_m` over the valid samples."""
    d = route_deviation_m(pos_w, valid, route_pos_w, route_mask)
    n = jnp.maximum(jnp.sum(valid), 1)
    return jnp.max(d), jnp.sum(d) / n
