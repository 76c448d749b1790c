"""The batched closed loop: ``lax`` loops over steps, ``vmap`` over worlds.

Three nested rates, by construction rather than by branching:

    slow tick  (``slow_hz``, e.g. 2 Hz): record the trajectory; camera captures
      control tick (``ctrl_hz``, e.g. 50 Hz): navigation state, waypoint follower,
                    position PID, velocity loop
        physics step (``1/dt_s``, e.g. 500 Hz): attitude + rate loops, mixer,
                    drag, ``mjx.step`` (or ``vehicle.rigid.step``: ``sim.physics``)

The slow-tick loop is a ``lax.while_loop`` over the whole batch that stops when
every world is done (or at ``max_time_s``), with each world's faster ticks
vmapped inside it; a world that is done keeps its state, parked out of contact. A
world whose state goes non-finite (or leaves the flight envelope) is frozen at
its last good state and flagged ``diverged``; no operation mixes worlds, so it
cannot poison the others.
"""

from __future__ import annotations

import logging
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from uavjax.core import geometry, programs, rotation
from uavjax.core.phases import LAND
from uavjax.sim.types import Hooks, Metrics, Nav, SimConfig, SimState, Trajectory, Waypoints, Worlds
from uavjax.vehicle import airframe, control, rigid

FLOOR = airframe.FLOOR_GEOM

log = logging.getLogger(__name__)


def truth_nav(d: mjx.Data | rigid.RigidState) -> Nav:
    return Nav(pos_w=d.qpos[0:3], vel_w=d.qvel[0:3], quat_wxyz=d.qpos[3:7], angvel_b=d.qvel[3:6])


def init_state(mx: mjx.Model, home_w: jax.Array, physics: str = "mjx") -> SimState:
    """A world at rest on the ground at ``home_w`` (3,); ``physics`` (``sim.physics``) picks the body state."""
    start_w = home_w + jnp.array([0.0, 0.0, airframe.COLLISION_RADIUS_M])
    if physics == "analytic":
        d = rigid.rest_state(start_w)
    else:
        d = mjx.make_data(mx)
        d = d.replace(qpos=d.qpos.at[0:3].set(start_w))
    return SimState(
        data=d,
        ctrl=control.ControlState.zeros(),
        wp_idx=jnp.array(0, jnp.int32),
        hold_s=jnp.array(0.0),
        t_s=jnp.array(0.0),
        done=jnp.array(False),
        diverged=jnp.array(False),
        metrics=Metrics.zeros(),
        tick=jnp.array(0, jnp.int32),
        acc_mean=jnp.zeros(6),
    )


def clearance_m(mx: mjx.Model, pos_w: jax.Array, n_boxes: int, n_cyls: int) -> jax.Array:
    """Hull-surface distance (m) from the drone at ``pos_w`` to the nearest static geom (not the floor)."""
    first = airframe.FIRST_BOX_GEOM
    nb = n_boxes
    pos, size = mx.geom_pos, mx.geom_size
    d_box = geometry.box_sdf_m(pos_w, pos[first : first + nb], size[first : first + nb])
    dist = jnp.min(d_box) if nb else jnp.inf
    if n_cyls:
        c0 = first + nb
        cp, cs = pos[c0 : c0 + n_cyls], size[c0 : c0 + n_cyls]
        d_cyl = geometry.cylinder_sdf_m(pos_w, cp, cs[:, 0], cs[:, 1])
        dist = jnp.minimum(dist, jnp.min(d_cyl))
    return dist - airframe.COLLISION_RADIUS_M


def hull_contact(d: mjx.Data, hull_geom: int) -> jax.Array:
    """True when the hull touches any geom other than the floor."""
    c = d._impl.contact
    if c.dist.shape[0] == 0:
        return jnp.array(False)
    g1, g2 = c.geom[:, 0], c.geom[:, 1]
    other = jnp.where(g1 == hull_geom, g2, g1)
    touch = ((g1 == hull_geom) | (g2 == hull_geom)) & (other != FLOOR) & (c.dist < 0)
    return jnp.any(touch)


def physics_step(mx: mjx.Model, d: mjx.Data, thrust_n: jax.Array, drag_n_s_m: jax.Array, body: int):
    """Apply rotor commands (4,) N and linear drag, advance one ``mjx.step``."""
    drag_f = -drag_n_s_m * d.qvel[0:3]
    xfrc = d.xfrc_applied.at[body, 0:3].set(drag_f)
    return mjx.step(mx, d.replace(ctrl=thrust_n, xfrc_applied=xfrc))


PARK_Z_M = 1000.0  # parking height of idle worlds, far above any geometry


def _parked(d, idle):
    """``d`` unchanged, or (``idle``) at rest ``PARK_Z_M`` up, where nothing can touch it.

    For worlds whose result is thrown away (see ``make_rollout``): on the ground their landed
    contacts would keep MJX's batched constraint solver iterating for every world.
    """
    qpos = jnp.where(idle, d.qpos.at[2].set(PARK_Z_M), d.qpos)
    return d.replace(qpos=qpos, qvel=jnp.where(idle, 0.0, d.qvel))


@jax.custom_jvp
def _safe_arccos(x):
    """``arccos(clip(x, -1, 1))`` with a finite derivative at and beyond +-1 (a level drone has ``x = 1``)."""
    return jnp.arccos(jnp.clip(x, -1.0, 1.0))


@_safe_arccos.defjvp
def _safe_arccos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    inner = jnp.abs(x) < 1.0
    _, dy = jax.jvp(lambda v: jnp.arccos(jnp.clip(v, -1.0, 1.0)), (jnp.where(inner, x, 0.0),), (dx,))
    return _safe_arccos(x), jnp.where(inner, dy, 0.0)


def _finite_tree(tree) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves))


def _attitude_for_inner(q_true0, q_nav, q_true):
    """Attitude the inner loop sees: the truth carrying the tick's estimation error.

    Between control ticks the estimate is propagated by the (here ideal) gyro, so
    its error w.r.t. the truth stays the one of the last estimator update.
    """
    r_err = rotation.quat_to_rotmat(q_true0).T @ rotation.quat_to_rotmat(q_nav)
    return rotation.quat_to_rotmat(q_true) @ r_err


def route_yaw(wps: Waypoints, i, pos_w, back: int = 3):
    """Planned yaw (rad) at the route point nearest ``pos_w`` (3,) m, on the ``back`` segments before target ``i``.

    The target is a carrot up to ``accept_m`` ahead; taking its yaw would turn the camera early
    by the carrot's angle on every corner arc (~45 deg at a 3 m carrot on a 4 m radius). A target
    at the same place as the waypoint before it gives its own yaw (a turn on the spot).
    """
    k = jnp.maximum(i - back + jnp.arange(back), 0)  # segment starts (back,)
    a, b = wps.pos_w[k], wps.pos_w[jnp.minimum(k + 1, i)]
    ab = b - a
    t = jnp.clip(jnp.sum((pos_w - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
    dist = jnp.linalg.norm(a + t[:, None] * ab - pos_w, axis=-1)
    j = jnp.argmin(dist)
    ya, yb = wps.yaw_rad[k[j]], wps.yaw_rad[jnp.minimum(k[j] + 1, i)]
    along = rotation.wrap_angle(ya + t[j] * rotation.wrap_angle(yb - ya))
    # A target at its predecessor's place is a turn on the spot (a court pass's end, two faults
    # seen from one viewpoint): the camera takes the target's yaw.
    on_spot = (i > 0) & (jnp.linalg.norm(wps.pos_w[i] - wps.pos_w[jnp.maximum(i - 1, 0)]) < 1e-4)
    return jnp.where(on_spot, wps.yaw_rad[i], along)


def make_rollout(
    cfg,
    hull_geom: int,
    quad_body: int,
    n_obs_boxes: int,
    n_obs_cyls: int,
    hooks: Hooks | None = None,
    mx_axes=None,
    detail: bool = False,
    n_slow: int | None = None,
):
    """Batched rollout ``(mx, params, wps, state) -> (state, Trajectory)`` over worlds (leading ``(W,)`` axis).

    ``cfg`` carries the static ``SimConfig`` (``cfg.sim``); ``params`` is the per-world config tree
    with ``control`` and ``follow`` sections (and what the hooks read), ``mx_axes`` the ``vmap``
    axes of the per-world model ``mx`` (``Worlds.in_axes``; None: one model for every world).
    The slow-tick loop runs over the whole batch (its trip count is the slowest world's) and every
    world's control and physics steps are vmapped inside it; the slow hook sees the batch.

    ``detail`` adds ``Trajectory.detail`` at every record tick: body rates, rotor thrusts, clearance,
    the waypoint index and what ``hooks.probe`` returns (for recordings of a few worlds: it costs
    memory per record tick and world, and nothing the flight computes depends on it).

    ``n_slow`` flies exactly that many slow ticks with ``lax.scan`` instead of the ``while`` loop up
    to ``sim.max_time_s`` that stops once every world is done: the same steps (a done world is kept
    as it is either way), but reverse-differentiable, for gradients through a flight segment.

    The returned function's ``segment`` attribute flies the ``while`` loop in pieces:
    ``segment(mx, params, wps, state, traj, k0, stop_at) -> (state, traj, k)`` (:class:`Flight`
    uses it to drop finished worlds from the batch).
    """
    hooks = Hooks() if hooks is None else hooks
    sim: SimConfig = cfg.sim
    dt = sim.dt_s
    dt_c = dt * sim.n_sub
    n_boxes = 3 + n_obs_boxes
    analytic = sim.physics == "analytic"
    body = rigid.body_from_model(airframe.build_model(0, 0, dt)[0], dt) if analytic else None

    def step_body(mx, d, f, drag):
        """One physics step: ``(data, hull touching a geom other than the floor)``."""
        if not analytic:
            d = physics_step(mx, d, f, drag, quad_body)
            return d, hull_contact(d, hull_geom)
        clear = (lambda p: clearance_m(mx, p, n_boxes, n_obs_cyls)) if sim.contacts else None
        return rigid.step(body, d, f, drag, clear, floor=sim.contacts)

    def ray_view(mx, d):
        """``d`` with the geom frames ray casting reads (the analytic state has none of its own)."""
        if not analytic:
            return d
        xmat = jax.vmap(rotation.quat_to_rotmat)(mx.geom_quat)
        return d.replace(geom_xpos=mx.geom_pos, geom_xmat=xmat)

    def ctrl_tick(mx, params, wps: Waypoints, s: SimState, idle, sched) -> SimState:
        cc, fc = params.control, params.follow
        d0 = _parked(s.data, idle)
        truth = truth_nav(d0)
        if hooks.nav is None:
            nav, est = truth, s.est
        else:
            nav, est = hooks.nav(params, s.est, d0, sched, s.acc_mean)
        n = jnp.sum(wps.mask)
        i = jnp.minimum(s.wp_idx, n - 1)
        target = wps.pos_w[i]
        is_last = i >= n - 1
        hover = (wps.hover_s[i] > 0) & ~is_last
        precise = hover | is_last
        dist = jnp.linalg.norm(nav.pos_w - target)
        speed = jnp.linalg.norm(nav.vel_w)
        slow = speed < fc.precise_speed_mps
        radius = jnp.where(hover, fc.hover_m, fc.precise_m)
        # Landing (a last waypoint labelled planning.LAND): hold the altitude until above the pad, then
        # descend; landed (motors off) once low and slow vertically, wherever the drone is then. No
        # sideways push on the ground: that tipped drones over when the estimate jittered by more
        # than the precise radius.
        landing = is_last & (wps.phase[i] == LAND)
        touchdown = (nav.pos_w[2] - target[2] < fc.touchdown_m) & (jnp.abs(nav.vel_w[2]) < fc.precise_speed_mps)
        off_pad = jnp.linalg.norm(nav.pos_w[:2] - target[:2]) >= fc.land_radius_m
        target = jnp.where(landing & off_pad, target.at[2].set(jnp.maximum(target[2], nav.pos_w[2])), target)
        reached = jnp.where(landing, touchdown, jnp.where(precise, (dist < radius) & slow, dist < fc.accept_m))
        # At a hover waypoint the time inside accumulates (an estimate that jitters by a few
        # decimetres near a wall leaves the radius now and then); elsewhere it must be unbroken.
        hold = jnp.where(reached, s.hold_s + dt_c, jnp.where(hover, s.hold_s, 0.0))
        complete = reached & (hold >= wps.hover_s[i])
        done_now = complete & is_last & ~s.done
        wp_idx = jnp.where(complete & ~is_last, s.wp_idx + 1, s.wp_idx)
        hold = jnp.where(wp_idx != s.wp_idx, 0.0, hold)
        done = s.done | done_now

        vel_sp, cst = control.position_pid(cc, s.ctrl, nav.pos_w, nav.vel_w, target, jnp.zeros(3), dt_c)
        avoid = s.avoid
        if hooks.avoid is not None:
            scale = 1.0 if wps.avoid_scale is None else wps.avoid_scale[i]
            vel_sp, avoid, skip = hooks.avoid(params, s.avoid, nav, truth.pos_w, vel_sp, target, dt_c, scale)
            wp_idx = jnp.where(skip & ~precise & ~is_last & ~complete, wp_idx + 1, wp_idx)
        yaw_sp = route_yaw(wps, i, nav.pos_w)
        att_cmd, cst = control.velocity_loop(cc, cst, nav.vel_w, vel_sp, yaw_sp, dt_c)

        def phys(carry, _):
            d, energy, contact_steps, acc_sum, thrust_n_s, thrust_peak, rotor_peak = carry
            dn = truth_nav(d)
            rot = _attitude_for_inner(truth.quat_wxyz, nav.quat_wxyz, dn.quat_wxyz)
            f = control.attitude_rate_control(cc, att_cmd, rot, dn.angvel_b)
            # Motors off once done; also once diverged: the world is frozen (its step is thrown away),
            # and stepping it on its runaway commands slows the whole vmapped batch about tenfold.
            f = jnp.where(done | s.diverged, 0.0, f)
            d, touch = step_body(mx, d, f, cc.drag_n_s_m)
            energy = energy + airframe.rotor_power_w(d.act) * dt
            contact_steps = contact_steps | touch
            total = jnp.sum(d.act)
            thrust_n_s, thrust_peak = thrust_n_s + total * dt, jnp.maximum(thrust_peak, total)
            rotor_peak = jnp.maximum(rotor_peak, jnp.max(d.act))
            return (d, energy, contact_steps, acc_sum + d.qacc[0:6], thrust_n_s, thrust_peak, rotor_peak), None

        m = s.metrics
        carry0 = (d0, m.energy_j, jnp.array(False), jnp.zeros(6), m.thrust_n_s, m.thrust_peak_n, m.rotor_peak_n)
        (d1, energy, touching, acc_sum, thrust_n_s, thrust_peak, rotor_peak), _ = jax.lax.scan(
            phys, carry0, None, sim.n_sub
        )

        p1 = d1.qpos[0:3]
        bad = ~_finite_tree((d1.qpos, d1.qvel, d1.act))
        bad = bad | (jnp.linalg.norm(d1.qvel[0:3]) > fc.max_speed_mps)
        bad = bad | (jnp.linalg.norm(p1 - wps.pos_w[0]) > fc.max_range_m)
        bad = bad | (jnp.linalg.norm(d1.qvel[3:6]) > fc.max_angvel_rad_s)
        upside_down = rotation.quat_to_rotmat(d1.qpos[3:7])[2, 2] < 0.0
        bad = bad | (upside_down & (p1[2] > airframe.COLLISION_RADIUS_M + 0.5))
        diverged = s.diverged | bad
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(diverged, b, a), new, old)  # noqa: E731
        d1 = keep(d1, d0)
        phase = wps.phase[i]
        clear = clearance_m(mx, d1.qpos[0:3], n_boxes, n_obs_cyls)
        flying = ~(done | diverged)
        tilt = _safe_arccos(rotation.quat_to_rotmat(d1.qpos[3:7])[2, 2])
        # Hover waypoint response of the controller, on the position it flies on (the estimate, or
        # the truth): overshoot along the approach from the previous waypoint, settling from the
        # first entry into the hover radius to the last exit. (Flown on the estimate, the true body's
        # error adds the estimation error: route_dev_* and est_pos_* measure those.)
        approach = wps.pos_w[i] - wps.pos_w[jnp.maximum(i - 1, 0)]
        u = approach / jnp.maximum(jnp.linalg.norm(approach), 1e-6)
        err_nav = nav.pos_w - wps.pos_w[i]
        inside = jnp.linalg.norm(err_nav) < fc.hover_m
        at_hover = hover & flying
        wp_over = jnp.where(at_hover, jnp.maximum(m.wp_overshoot_m, jnp.dot(err_nav, u)), m.wp_overshoot_m)
        wp_in = jnp.where(at_hover & inside, jnp.minimum(m.wp_in_s, s.t_s), m.wp_in_s)
        wp_out = jnp.where(at_hover & ~inside & jnp.isfinite(wp_in), s.t_s, m.wp_out_s)
        settle = jnp.where(jnp.isfinite(wp_in), jnp.maximum(wp_out - wp_in, 0.0), 0.0)
        left = hover & complete & ~diverged
        advanced = wp_idx != s.wp_idx
        metrics = Metrics(
            path_length_m=m.path_length_m + jnp.where(diverged, 0.0, geometry.safe_norm(d1.qpos[0:3] - truth.pos_w)),
            energy_j=jnp.where(diverged, m.energy_j, energy),
            collisions=m.collisions + (touching & ~m.in_contact & ~diverged).astype(jnp.int32),
            in_contact=touching,
            min_clearance_m=jnp.minimum(m.min_clearance_m, jnp.where(diverged, jnp.inf, clear)),
            phase_time_s=m.phase_time_s.at[phase].add(jnp.where(done | diverged, 0.0, dt_c)),
            done_time_s=jnp.where(done_now, s.t_s + dt_c, m.done_time_s),
            tilt_max_rad=jnp.where(flying, jnp.maximum(m.tilt_max_rad, tilt), m.tilt_max_rad),
            thrust_n_s=jnp.where(flying, thrust_n_s, m.thrust_n_s),
            thrust_peak_n=jnp.where(flying, thrust_peak, m.thrust_peak_n),
            rotor_peak_n=jnp.where(flying, rotor_peak, m.rotor_peak_n),
            hover_n=m.hover_n + left.astype(jnp.int32),
            overshoot_max_m=jnp.where(left, jnp.maximum(m.overshoot_max_m, wp_over), m.overshoot_max_m),
            overshoot_sum_m=m.overshoot_sum_m + jnp.where(left, wp_over, 0.0),
            settle_max_s=jnp.where(left, jnp.maximum(m.settle_max_s, settle), m.settle_max_s),
            settle_sum_s=m.settle_sum_s + jnp.where(left, settle, 0.0),
            wp_overshoot_m=jnp.where(advanced, 0.0, wp_over),
            wp_in_s=jnp.where(advanced, jnp.inf, wp_in),
            wp_out_s=jnp.where(advanced, -jnp.inf, wp_out),
        )
        return s.replace(
            data=d1,
            ctrl=keep(cst, s.ctrl),
            wp_idx=wp_idx,
            hold_s=hold,
            t_s=s.t_s + dt_c,
            done=done,
            diverged=diverged,
            metrics=metrics,
            est=keep(est, s.est),
            avoid=keep(avoid, s.avoid),
            tick=s.tick + 1,
            acc_mean=jnp.where(diverged, s.acc_mean, acc_sum / sim.n_sub),
        )

    n_rec = sim.n_rec_per_slow
    n_ctrl = sim.n_ctrl_per_slow // n_rec

    def rec_tick(mx, params, wps: Waypoints, s: SimState, idle, sched0):
        s = jax.lax.fori_loop(0, n_ctrl, lambda j, x: ctrl_tick(mx, params, wps, x, idle, sched0 + j), s)
        if hooks.mid is not None:
            s = s.replace(avoid=hooks.mid(params, mx, ray_view(mx, s.data), s.avoid, s.tick))
        d = s.data
        i = jnp.minimum(s.wp_idx, jnp.sum(wps.mask) - 1)
        est_pos = d.qpos[0:3] if hooks.nav is None else s.est.est_pos_w
        extra = None
        if detail:
            extra = dict(
                angvel_b=d.qvel[3:6],
                rotor_thrust_n=d.act,
                clearance_m=clearance_m(mx, d.qpos[0:3], n_boxes, n_obs_cyls),
                wp_idx=s.wp_idx,
                done=s.done,
                diverged=s.diverged,
            )
            if hooks.probe is not None:
                extra.update(hooks.probe(params, s))
        row = Trajectory(
            t_s=s.t_s,
            pos_w=d.qpos[0:3],
            vel_w=d.qvel[0:3],
            quat_wxyz=d.qpos[3:7],
            target_w=wps.pos_w[i],
            est_pos_w=est_pos,
            phase=wps.phase[i],
            valid=jnp.array(True),
            detail=extra,
        )
        return s, row

    def world_slow_tick(mx, params, wps: Waypoints, s: SimState, idle, k):
        """One world's record ticks of slow tick ``k`` (the same in every world): ``(state, rows (n_rec, ...))``."""
        sched0 = k * sim.n_ctrl_per_slow + jnp.arange(n_rec) * n_ctrl  # control tick of the flight, per record tick
        return jax.lax.scan(lambda x, c0: rec_tick(mx, params, wps, x, idle, c0), s, sched0)

    batched_tick = jax.vmap(world_slow_tick, in_axes=(mx_axes, 0, 0, 0, 0, None))

    n_ticks = sim.n_slow if n_slow is None else int(n_slow)

    def fresh_trajectory(mx, params, wps: Waypoints, state: SimState) -> Trajectory:
        """The empty record of a flight over the whole horizon, ``(W, n_slow * n_rec, ...)``."""
        t_all = n_ticks * n_rec
        w = state.t_s.shape[0]
        extra0 = None
        if detail:  # the detailed record's layout: one slow tick's rows (W, n_rec, ...) over the horizon
            rows = jax.eval_shape(batched_tick, mx, params, wps, state, state.done, jnp.array(0))[1]
            extra0 = jax.tree_util.tree_map(lambda r: jnp.zeros((w, t_all) + r.shape[2:], r.dtype), rows.detail)
        return Trajectory(
            t_s=jnp.zeros((w, t_all)),
            pos_w=jnp.zeros((w, t_all, 3)),
            vel_w=jnp.zeros((w, t_all, 3)),
            quat_wxyz=jnp.zeros((w, t_all, 4)),
            target_w=jnp.zeros((w, t_all, 3)),
            est_pos_w=jnp.zeros((w, t_all, 3)),
            phase=jnp.zeros((w, t_all), jnp.int32),
            valid=jnp.zeros((w, t_all), bool),
            detail=extra0,
        )

    def keep(idle, new, old):
        return jnp.where(idle.reshape(idle.shape + (1,) * (new.ndim - 1)), old, new)

    def tick(mx, params, wps: Waypoints, k, s: SimState):
        """Slow tick ``k`` of the batch: ``(state, rows (W, n_rec, ...), idle (W,))``."""
        # A world done or diverged before this slow tick keeps its state and record (its new
        # ones are thrown away); meanwhile it is parked out of every contact, so it costs the
        # batch no constraint-solver iterations.
        idle = s.done | s.diverged  # (W,)
        s_new, rows = batched_tick(mx, params, wps, s, idle, k)
        s_new = jax.tree_util.tree_map(partial(keep, idle), s_new, s)
        # The slow hook after the keep: it must leave a done or diverged world as it is (the capture
        # hook does), and a buffer it alone writes (e.g. kept frames) is then never copied whole.
        if hooks.slow is not None:
            s_new = hooks.slow(params, mx, s_new, wps, mx_axes)
        return s_new, rows, idle

    def segment(mx, params, wps: Waypoints, state: SimState, traj: Trajectory | None, k0, stop_at):
        """Slow ticks from ``k0`` until every world is done, the horizon ends, or no more than
        ``stop_at`` (int32 ``()``) worlds still fly: ``(state, traj, k)``, ``k`` the next slow tick.

        ``traj`` None (and ``k0`` None) starts a flight: a fresh record, slow tick 0. A world's
        steps depend on its own state and the slow tick alone, so a batch cut down to the worlds
        still flying (:class:`Flight`) continues each of them as the whole batch would have.
        """
        if traj is None:
            traj, k0 = fresh_trajectory(mx, params, wps, state), jnp.array(0)

        def cond(c):
            k, s, _ = c
            return (k < n_ticks) & (jnp.sum(~(s.done | s.diverged)) > stop_at)

        def body(c):
            k, s, tr = c
            s, rows, idle = tick(mx, params, wps, k, s)
            put = lambda a, b: jax.lax.dynamic_update_slice_in_dim(a, b, k * n_rec, 1)  # noqa: E731
            tr_new = jax.tree_util.tree_map(put, tr, rows)
            return k + 1, s, jax.tree_util.tree_map(partial(keep, idle), tr_new, tr)

        k, state, traj = jax.lax.while_loop(cond, body, (jnp.asarray(k0, jnp.int32), state, traj))
        return state, traj, k

    def rollout(mx, params, wps: Waypoints, state: SimState):
        if n_slow is None:
            state, traj, _ = segment(mx, params, wps, state, None, None, jnp.array(0))
            return state, traj
        w = state.t_s.shape[0]

        def scan_body(s, k):
            s, rows, idle = tick(mx, params, wps, k, s)
            return s, jax.tree_util.tree_map(lambda r: keep(idle, r, jnp.zeros_like(r)), rows)

        state, rows = jax.lax.scan(scan_body, state, jnp.arange(n_ticks))  # rows (n_ticks, W, n_rec, ...)
        flat = lambda r: jnp.moveaxis(r, 0, 1).reshape((w, n_ticks * n_rec) + r.shape[3:])  # noqa: E731
        return state, jax.tree_util.tree_map(flat, rows)

    rollout.segment = segment
    return rollout


def build_worlds(cfg, scenes) -> Worlds:
    """Per-world MJX models for batched ``scenes`` under ``cfg`` (root config)."""
    nb, nc = cfg.scene.n_obstacle_boxes, cfg.scene.n_obstacle_cyls
    m, mx = airframe.build_model(nb, nc, cfg.sim.dt_s, cfg.sim.contacts)
    mxb, axes = airframe.world_models(mx, scenes)
    ids = (airframe.hull_geom_id(m), airframe.quad_body_id(m), nb, nc)
    return Worlds(mx=mxb, in_axes=axes, ids=ids, mx_single=mx, physics=cfg.sim.physics)


def initial_states(worlds: Worlds, home_w: jax.Array) -> SimState:
    """Batched rest states at ``home_w`` (W, 3)."""
    return jax.vmap(lambda h: init_state(worlds.mx_single, h, worlds.physics))(home_w)


def _like_batch(tree, like: jax.Array):
    """``tree`` with strong dtypes, committed to ``like``'s (a batched array's) placement.

    Whatever made the waypoints and the state (``initial_states``, a jitted preparation, an earlier
    flight), they then reach the rollout with the same avals, shardings and commitment, so the
    rollout compiles once for the inspection and the fault-visit flights (weak types, a replicated
    placement, or uncommitted route arrays beside committed visit arrays each add a signature).
    """

    def strong(a):
        return jax.lax.convert_element_type(a, a.dtype) if getattr(jax.typeof(a), "weak_type", False) else a

    tree = jax.tree_util.tree_map(strong, tree)
    sharding = getattr(like, "sharding", None)
    return tree if sharding is None else jax.device_put(tree, sharding)


def shrink_min_worlds(sim: SimConfig) -> int:
    """``sim.shrink_min_worlds`` resolved: its automatic value (-1) is 8 on a CPU, where a world's
    steps cost in proportion to the batch, and 0 (off) on an accelerator, where a batch below its
    width costs about the same per step and every size is one more compile of the flight."""
    if sim.shrink_min_worlds >= 0:
        return int(sim.shrink_min_worlds)
    return 8 if jax.default_backend() == "cpu" else 0


def shrunk_size(w: int, n_flying: int, w_min: int) -> int:
    """The batch a flight continues with: ``w`` halved while the ``n_flying`` worlds still fit and it
    stays at least ``w_min`` (so at most ``log2(w / w_min)`` sizes, each a compiled program)."""
    while w // 2 >= max(n_flying, w_min, 1):
        w //= 2
    return w


def _stop_at(w: int, w_min: int) -> int:
    """Flying worlds at or below which a batch of ``w`` stops to shrink (0: it flies to the end)."""
    return w // 2 if w_min > 0 and w // 2 >= w_min else 0


def _take(tree, sel):
    """Worlds ``sel`` (K,) of a batched tree ``(W, ...)``."""
    return jax.tree_util.tree_map(lambda a: a[sel], tree)


def _put(full, part, where):
    """``full`` ``(W, ...)`` with its worlds ``where`` (K,) set from ``part`` ``(K, ...)``."""
    return jax.tree_util.tree_map(lambda f, p: f.at[where].set(p), full, part)


class Flight:
    """The batched rollout of one static config and hook set, jitted once and reused.

    ``jax.jit`` compiles it on the first call and again only for new input shapes; hold one
    per mission (as :class:`uavjax.mission.pipeline.Mission` does) so both flights and every
    chunk of a sweep share the compiled program.

    No world waits for the slowest at full width (a minimum of :func:`shrink_min_worlds` > 0):
    once at most half the batch still flies (at a slow tick), the flight stops, keeps the worlds
    still flying (padded with finished ones up to :func:`shrunk_size`) and flies them on as a
    smaller batch, down to that minimum; the finished worlds' states and records are put back in
    place. Each size is a program of its own (compiled once, then cached like the first).
    """

    def __init__(
        self, cfg, worlds: Worlds, hooks: Hooks | None = None, detail: bool = False, program_key: str | None = None
    ):
        """``program_key``: what ``hooks`` close over besides ``cfg`` (e.g. the weights' digest); with
        it the rollout's trace persists between runs (:class:`uavjax.core.programs.Program`)."""
        hooks = Hooks() if hooks is None else hooks
        segment = make_rollout(cfg, *worlds.ids, hooks=hooks, mx_axes=worlds.in_axes, detail=detail).segment
        self._w_min = shrink_min_worlds(cfg.sim)
        self._n_ticks = cfg.sim.n_slow
        if program_key is None:
            self._fn = jax.jit(segment)
        else:
            key = f"{program_key}|ids={worlds.ids}|axes={worlds.in_axes!r}|detail={detail}"
            self._fn = programs.Program(segment, key, "rollout")
        axes = worlds.in_axes
        self._take_model = jax.jit(
            lambda mx, sel: jax.tree_util.tree_map(
                lambda ax, a: a if ax is None else a[sel], axes, mx, is_leaf=lambda x: x is None
            )
        )
        self._take, self._put = jax.jit(_take), jax.jit(_put)
        # (batch size, resumed) of every segment flown: each is one input signature of the rollout.
        self.segments_flown: set[tuple[int, bool]] = set()
        # (batch size, first slow tick) of each segment of the latest call.
        self.last_segments: list[tuple[int, int]] = []

    def _segment(self, w_min: int, mx, params, wps, state: SimState, traj=None, k=None):
        """One segment of the batch as it is now, recorded: ``(state, traj, k, stop_at)``."""
        w = state.t_s.shape[0]
        stop = _stop_at(w, w_min)
        self.segments_flown.add((w, traj is not None))
        self.last_segments.append((w, 0 if k is None else int(k)))
        return *self._fn(mx, params, wps, state, traj, k, np.int32(stop)), stop

    def __call__(self, params, worlds: Worlds, wps: Waypoints, state: SimState):
        """Fly ``worlds`` (batched) from ``state`` along ``wps``. Returns ``(SimState, Trajectory)``."""
        wps, state = _like_batch((wps, state), wps.mask)
        w = state.t_s.shape[0]
        w_min = self._w_min if len(getattr(state.t_s.sharding, "device_set", ())) <= 1 else 0
        mx = worlds.mx
        self.last_segments = []
        state, traj, k, stop = self._segment(w_min, mx, params, wps, state)
        if stop == 0:  # flown to the end (no host sync)
            return state, traj
        full_state, full_traj = state, traj
        where = np.arange(w, dtype=np.int32)  # the full batch's index of every world flying now
        while True:
            flying = ~(np.asarray(state.done) | np.asarray(state.diverged))
            if not flying.any() or int(k) >= self._n_ticks:
                break
            w_new = shrunk_size(flying.shape[0], int(flying.sum()), w_min)
            # The flying worlds first, then finished ones as padding (they stay as they are).
            sel = np.concatenate([np.flatnonzero(flying), np.flatnonzero(~flying)])[:w_new].astype(np.int32)
            if len(self.last_segments) > 1:  # a cut batch: its worlds go back before the next cut
                full_state, full_traj = self._put((full_state, full_traj), (state, traj), where)
            log.debug("flight: %d of %d worlds fly on at slow tick %d", int(flying.sum()), w, int(k))
            mx = self._take_model(mx, sel)
            params, wps, state, traj = self._take((params, wps, state, traj), sel)
            where = where[sel]
            state, traj, k, _ = self._segment(w_min, mx, params, wps, state, traj, k)
        if len(self.last_segments) == 1:
            return state, traj
        return self._put((full_state, full_traj), (state, traj), where)

    @property
    def n_compiled(self) -> int:
        """Programs compiled so far (one per distinct input signature)."""
        fn = self._fn
        return fn.n_compiled if isinstance(fn, programs.Program) else fn._cache_size()


def fly(cfg, params, worlds: Worlds, wps: Waypoints, state: SimState, hooks: Hooks | None = None):
    """One batched flight (builds a :class:`Flight`; hold one to fly the same config again)."""
    return Flight(cfg, worlds, hooks)(params, worlds, wps, state)
