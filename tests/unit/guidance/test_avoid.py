"""Obstacle avoidance: the paper's sector law and the field law on hand-made scans, obstacle
placement, the route-deviation metric, the building vs the 3 m threshold, and closed loops
(MJX flight, mjx.ray lidar) with a pole on the route and with movers crossing it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from flax import struct
from mujoco import mjx
from scipy import stats

from uavjax.core import phases
from uavjax.core.config import ConfigError, broadcast, from_dict
from uavjax.guidance import avoid, planning
from uavjax.sensing import lidar
from uavjax.sim import loop
from uavjax.sim.types import FollowConfig, Hooks, Nav, SimConfig, Waypoints
from uavjax.vehicle import airframe, control
from uavjax.world import obstacles
from uavjax.world.scene import SceneConfig, sample_scene

MAX_R = 20.0
LC = lidar.LidarConfig(resolution_deg=1.0, max_range_m=MAX_R)
ANG = lidar.beam_angles(LC)
ANG_DEG = np.rad2deg(np.asarray(ANG))

command = jax.jit(avoid.command, static_argnums=0)


def _scan(*patches):
    """Ranges (B,) at max range except ``(lo_deg, hi_deg, range_m)`` patches (body angles)."""
    r = np.full(ANG_DEG.shape, MAX_R, np.float32)
    for lo, hi, d in patches:
        r[(ANG_DEG >= lo) & (ANG_DEG <= hi)] = d
    return jnp.asarray(r)


def _rot(v, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _cmd(cfg, ranges, vel_path_w=(0.0, 0.0, 0.0), yaw=0.0, goal=(1.0, 0.0, 0.0), state=None, dt=0.1, **kw):
    st = avoid.AvoidState.init() if state is None else state
    v, st, act = command(cfg, st, ranges, ANG, jnp.asarray(vel_path_w), jnp.float32(yaw), jnp.asarray(goal), dt, **kw)
    return np.asarray(v), st, bool(act)


def ray_vertical_cylinder(o, d, center, radius):
    """Horizontal ray vs an infinitely tall z-axis cylinder (quadratic); inf if missed."""
    p = o[:2] - center[:2]
    a = d[0] ** 2 + d[1] ** 2
    b = 2 * (p[0] * d[0] + p[1] * d[1])
    c = p @ p - radius**2
    disc = b * b - 4 * a * c
    if disc < 0:
        return np.inf
    ts = [t for t in ((-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a)) if t >= 0]
    return min(ts) if ts else np.inf


def _pole_scan(pos, yaw, poles):
    """Scan (B,) from ``pos`` at ``yaw`` of vertical poles ``[(x, y, radius), ...]``."""
    out = np.full(ANG_DEG.shape, MAX_R, np.float32)
    for k, a in enumerate(np.asarray(ANG)):
        d = np.array([np.cos(a + yaw), np.sin(a + yaw)])
        for x, y, r in poles:
            out[k] = min(out[k], ray_vertical_cylinder(np.asarray(pos[:2]), d, np.array([x, y]), r))
    return jnp.asarray(out)


# ----------------------------------------------------------------------------- the paper's law


# The paper read literally: sectors from body +x, a front obstacle escaped to the left.
BODY = dict(frame="body", front_escape="left")
PAPER = avoid.AvoidConfig(law="paper", compose="replace", kp=1.0, **BODY)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_paper_sectors_escape_directions(yaw):
    """Obstacle right -> +y (left); left -> -y; front -> left by default; front, left and right
    -> backwards; left and right -> away from the nearer; all in the body frame, speed kp / d."""
    cases = [
        (_scan((-100, -80, 2.0)), (0.0, 0.5)),  # right
        (_scan((80, 100, 2.0)), (0.0, -0.5)),  # left
        (_scan((-10, 10, 2.0)), (0.0, 0.5)),  # front: left by default
        (_scan((-10, 10, 2.0), (-60, -45, 2.5)), (0.0, 0.5)),  # front + right
        (_scan((-10, 10, 2.0), (45, 60, 2.5)), (0.0, -0.5)),  # front + left
        (_scan((-10, 10, 2.5), (80, 100, 2.0), (-100, -80, 1.5)), (-1 / 1.5, 0.0)),  # three sides: back out
        (_scan((80, 100, 2.0), (-100, -80, 1.6)), (0.0, 1 / 1.6)),  # both sides: away from the nearer (right)
        (_scan((80, 100, 1.6), (-100, -80, 2.0)), (0.0, -1 / 1.6)),
    ]
    for ranges, v_b in cases:
        v, st, act = _cmd(PAPER, ranges, yaw=yaw)
        assert act
        np.testing.assert_allclose(v[:2], _rot(v_b, yaw), atol=1e-5)
    # Front escape to the right when configured so.
    v, _, _ = _cmd(PAPER.replace(front_escape="right"), _scan((-10, 10, 2.0)), yaw=yaw)
    np.testing.assert_allclose(v[:2], _rot((0.0, -0.5), yaw), atol=1e-5)


def test_paper_clear_scan_leaves_path_velocity_and_blind_spot_is_ignored():
    vp = (0.7, -1.2, 0.3)
    for ranges in (_scan(), _scan((-10, 10, 3.5)), _scan((136, 180, 0.5))):
        for law in ("paper", "field"):
            v, st, act = _cmd(avoid.AvoidConfig(law=law, **BODY), ranges, vel_path_w=vp, yaw=0.4)
            assert not act and not bool(st.active)
            np.testing.assert_array_equal(v, np.asarray(vp, np.float32))
    v, st, act = _cmd(avoid.AvoidConfig(law="off"), _scan((-100, -80, 0.5)), vel_path_w=vp)
    assert not act
    np.testing.assert_array_equal(v, np.asarray(vp, np.float32))


def test_paper_priority_over_path_and_altitude_kept():
    """Override (default): the escape axis is avoidance's, the other axis keeps the path's motion
    unless it heads into a front obstacle; the vertical path velocity is kept."""
    cfg = avoid.AvoidConfig(law="paper", kp=1.0, **BODY)
    v, _, _ = _cmd(cfg, _scan((-100, -80, 2.0)), vel_path_w=(1.0, -1.5, 0.4))  # right; path forward + right
    np.testing.assert_allclose(v, [1.0, 0.5, 0.4], atol=1e-5)
    v, _, _ = _cmd(cfg, _scan((-10, 10, 2.0)), vel_path_w=(1.0, 0.0, 0.0))  # front: no advance into it
    np.testing.assert_allclose(v, [0.0, 0.5, 0.0], atol=1e-5)
    v, _, _ = _cmd(cfg, _scan((-10, 10, 2.0)), vel_path_w=(-0.3, 0.0, 0.0))  # moving away is kept
    np.testing.assert_allclose(v, [-0.3, 0.5, 0.0], atol=1e-5)
    v, _, _ = _cmd(cfg, _scan((-10, 10, 2.5), (80, 100, 2.0), (-100, -80, 2.0)), vel_path_w=(1.0, 1.0, -0.2))
    np.testing.assert_allclose(v, [-0.5, 0.0, -0.2], atol=1e-5)
    v, _, _ = _cmd(PAPER, _scan((-100, -80, 2.0)), vel_path_w=(1.0, -1.5, 0.4))  # replace: path dropped
    np.testing.assert_allclose(v, [0.0, 0.5, 0.4], atol=1e-5)


def test_goal_frame_measures_sectors_from_the_goal():
    """Goal straight to the body's right: an obstacle there is 'front'; left of the goal is body +x."""
    cfg = PAPER.replace(frame="goal")
    v, st, _ = _cmd(cfg, _scan((-100, -80, 2.0)), goal=(0.0, -5.0, 0.0))
    assert int(st.case) == avoid.FRONT
    np.testing.assert_allclose(v[:2], [0.5, 0.0], atol=1e-5)


def test_pid_on_inverse_distance():
    """u = kp/d + ki int(1/d) + kd d(1/d)/dt between scans, clipped to [0, max_speed]."""
    right = lambda d: _scan((-100, -80, d))  # noqa: E731
    for kp, d in ((1.5, 2.5), (1.5, 1.0), (0.7, 2.0)):
        v, _, _ = _cmd(PAPER.replace(kp=kp), right(d))
        np.testing.assert_allclose(v[1], kp / d, rtol=1e-5)
    v, _, _ = _cmd(PAPER.replace(kp=2.0), right(0.5))  # 4 m/s clipped
    np.testing.assert_allclose(v[1], PAPER.max_speed_mps, rtol=1e-6)
    # Closer obstacles get faster escapes.
    speeds = [_cmd(PAPER, right(d))[0][1] for d in (2.9, 2.0, 1.0, 0.6)]
    assert np.all(np.diff(speeds) > 0)
    # Integral: 10 updates at d = 2 (e = 0.5 1/m), dt = 0.1 s, ki = 0.5 -> 0.25 m/s on top.
    cfg = PAPER.replace(ki=0.5)
    st = None
    for _ in range(10):
        v, st, _ = _cmd(cfg, right(2.0), state=st, dt=0.1)
    np.testing.assert_allclose(v[1], 0.5 + 0.5 * 0.5 * 0.1 * 10, rtol=1e-5)
    # Derivative: no kick on engagement; approaching 2.5 -> 2.0 m in 0.1 s is de/dt = +1 1/(m s).
    cfg = PAPER.replace(kd=0.2)
    v0, st, _ = _cmd(cfg, right(2.5), dt=0.1)
    np.testing.assert_allclose(v0[1], 0.4, rtol=1e-5)
    v1, st1, _ = _cmd(cfg, right(2.0), state=st, dt=0.1)
    np.testing.assert_allclose(v1[1], 0.5 + 0.2 * 1.0, rtol=1e-4)
    v2, _, _ = _cmd(cfg, right(2.5), state=st1, dt=0.1)  # receding: derivative brakes
    np.testing.assert_allclose(v2[1], 0.4 - 0.2 * 1.0, rtol=1e-4)
    # Between scans (new_scan False) the derivative is held and the scan interval accumulates.
    v3, st3, _ = _cmd(cfg, right(2.0), state=st1, dt=0.02, new_scan=False)
    np.testing.assert_allclose(v3[1], v1[1], rtol=1e-5)
    v4, _, _ = _cmd(cfg, right(2.5), state=st3, dt=0.08, new_scan=True)
    np.testing.assert_allclose(v4[1], 0.4 - 0.2 * 1.0, rtol=1e-4)


def test_hand_back_hysteresis_and_time_avoiding():
    cfg = PAPER.replace(release_m=0.5)
    st = None
    active = []
    for d in (4.0, 2.9, 3.2, 3.4, 3.6, 3.2, 2.5):
        v, st, act = _cmd(cfg, _scan((-100, -80, d)), vel_path_w=(1.0, 0.0, 0.0), state=st, dt=0.1)
        active.append(act)
        if not act:
            np.testing.assert_allclose(v, [1.0, 0.0, 0.0])
    assert active == [False, True, True, True, False, False, True]
    np.testing.assert_allclose(float(st.time_avoiding_s), 0.4, atol=1e-6)
    assert int(st.engagements) == 2
    np.testing.assert_allclose(float(st.min_range_m), 2.5)


def test_thresholds_gains_and_sectors_are_per_world():
    """One vmap over 4 configs that differ only in per-world leaves."""
    cfgs = [
        PAPER.replace(threshold_m=2.0),
        PAPER.replace(threshold_m=3.0),
        PAPER.replace(kp=2.0),
        PAPER.replace(front_width_deg=200.0),  # the 'right' obstacle at -90 deg falls in the front sector
    ]
    batched = jax.tree_util.tree_map(lambda *x: jnp.asarray(x, jnp.float32), *cfgs)
    ranges = _scan((-100, -80, 2.5))

    def one(c):
        return avoid.command(c, avoid.AvoidState.init(), ranges, ANG, jnp.zeros(3), 0.0, jnp.array([1.0, 0, 0]), 0.1)

    v, st, act = jax.vmap(one)(batched)
    np.testing.assert_array_equal(np.asarray(act), [False, True, True, True])
    np.testing.assert_allclose(np.asarray(v)[:, 1], [0.0, 0.4, 0.8, 0.4], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(st.case), [avoid.CLEAR, avoid.RIGHT, avoid.RIGHT, avoid.FRONT])


@pytest.mark.parametrize("yaw", [0.0, 1.1, -2.5])
def test_safety_stop_never_closes_in_on_a_near_return(yaw):
    """Inside ``stop_m`` of the nearest return the velocity towards it is removed and a push away
    added; the velocity along it and the vertical are kept; outside ``stop_m`` nothing changes."""
    angles = jnp.linspace(-jnp.pi, jnp.pi, 360, endpoint=False)
    beam = 90  # the return is at body angle angles[beam]
    ranges = jnp.full(360, 20.0).at[beam].set(0.8)
    u = np.array([np.cos(angles[beam] + yaw), np.sin(angles[beam] + yaw)])
    t = np.array([-u[1], u[0]])
    vel = jnp.asarray(np.r_[2.0 * u + 0.7 * t, 0.3], jnp.float32)
    out, on = avoid.safety_stop(vel, ranges, angles, yaw, 1.5, 1.0)
    assert bool(on)
    np.testing.assert_allclose(np.asarray(out[:2]) @ u, -1.0 * (1.5 - 0.8), atol=1e-5)  # pushed away
    np.testing.assert_allclose(np.asarray(out[:2]) @ t, 0.7, atol=1e-5)
    assert float(out[2]) == pytest.approx(0.3)
    away = jnp.asarray(np.r_[-2.0 * u, 0.0], jnp.float32)  # already leaving: only the push is added
    out_away = np.asarray(avoid.safety_stop(away, ranges, angles, yaw, 1.5, 1.0)[0][:2])
    np.testing.assert_allclose(out_away @ u, -2.7, atol=1e-5)
    far, on_far = avoid.safety_stop(vel, ranges.at[beam].set(1.6), angles, yaw, 1.5, 1.0)
    assert not bool(on_far)
    np.testing.assert_array_equal(np.asarray(far), np.asarray(vel))


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="avoid.law"):
        from_dict(avoid.AvoidConfig, {"law": "potential"}, "avoid")
    with pytest.raises(ConfigError, match="avoid.frame"):
        from_dict(avoid.AvoidConfig, {"frame": "world"}, "avoid")
    with pytest.raises(ConfigError, match="avoid.safe_m"):
        from_dict(avoid.AvoidConfig, {"law": "field", "safe_m": 3.5}, "avoid")
    with pytest.raises(ConfigError, match="avoid.threshold_m"):
        from_dict(avoid.AvoidConfig, {"threshold_m": -1.0}, "avoid")
    with pytest.raises(ConfigError, match="obstacles.pole_radius_m"):
        from_dict(obstacles.ObstacleConfig, {"pole_radius_m": [0.5, 0.1]}, "obstacles")
    with pytest.raises(ConfigError, match="obstacles.mover_path"):
        from_dict(obstacles.ObstacleConfig, {"mover_path": "zigzag"}, "obstacles")


# ----------------------------------------------------------------------------- the field law


FIELD = avoid.AvoidConfig(law="field")


def test_field_turns_a_head_on_pole_into_a_slide():
    """Pole straight ahead inside safe_m: no velocity component left towards it, the drone slides
    at about path speed, to the left when the goal is straight behind the pole (the default) and
    to the goal's side otherwise."""
    pos = np.array([0.0, 0.0])
    pole = (1.45, 0.0, 0.25)  # surface 1.2 m ahead
    ranges = _pole_scan(pos, 0.0, [pole])
    vp = (2.0, 0.0, 0.0)
    v, st, act = _cmd(FIELD, ranges, vel_path_w=vp, goal=(5.0, 0.0, 0.0))
    assert act
    assert v[0] <= 1e-6  # nothing towards the pole (+x)
    assert v[1] > 1.5 and np.linalg.norm(v[:2]) > 0.9 * 2.0
    v, _, _ = _cmd(FIELD, ranges, vel_path_w=(2.0, -0.3, 0.0), goal=(5.0, -2.0, 0.0))
    assert v[1] < -1.5 and v[0] <= 1e-6
    # The side is kept while the path stays head-on (no dithering between scans).
    _, st1, _ = _cmd(FIELD, ranges, vel_path_w=vp, goal=(5.0, 0.0, 0.0))
    v2, _, _ = _cmd(FIELD, ranges, vel_path_w=vp, goal=(5.0, -0.01, 0.0), state=st1)
    assert v2[1] > 1.5


def test_field_leaves_a_pole_beside_the_path_nearly_alone():
    ranges = _pole_scan(np.zeros(2), 0.0, [(0.5, -2.7, 0.2)])  # 2.5 m to the right, path along +x
    v, _, act = _cmd(FIELD, ranges, vel_path_w=(2.0, 0.0, 0.0), goal=(5.0, 0.0, 0.0))
    assert act
    assert np.linalg.norm(v[:2] - [2.0, 0.0]) < 0.35 and v[1] > 0  # pushed a little away (left)


def _kinematic_crossing(cfg, mover_dir, t_offset_s, speed=1.5, fov=135.0):
    """A drone flying +x at 2 m/s (body facing +y, so it flies sideways as on a lap) while a
    mover crosses its line at x = 10 along ``mover_dir`` (+-y). First-order velocity response
    (tau 1/3 s, 4 m/s^2), scans at 5 Hz, law at 50 Hz. Returns the min hull clearance (m) and
    whether the tracker flagged a mover."""
    lc = lidar.LidarConfig(resolution_deg=3.0, fov_min_deg=-fov, fov_max_deg=fov)
    ang = lidar.beam_angles(lc)
    t_cross = 5.0 + t_offset_s
    per = 4 * 20.0 / speed
    mv = obstacles.Movers.empty(1).replace(
        center_w=jnp.array([[10.0, 0.0, 2.0]]),
        axis_w=jnp.array([[0.0, mover_dir, 0.0]]),
        extent_m=jnp.array([20.0]),
        radius_m=jnp.array([0.3]),
        half_h_m=jnp.array([1.0]),
        speed_mps=jnp.array([speed]),
        phase=jnp.array([(0.25 - t_cross / per) % 1.0]),
        mask=jnp.array([True]),
    )
    yaw = np.pi / 2
    ray = jax.jit(lambda t, p: jnp.minimum(obstacles.mover_ray_m(mv, t, p, lidar.beam_dirs_w(ang, yaw)), MAX_R))
    p, v = np.array([0.0, 0.0, 2.0]), np.array([2.0, 0.0, 0.0])
    st, ranges, clear, flagged = avoid.AvoidState.init(), None, np.inf, False
    for i in range(int(9 / 0.02)):
        t = i * 0.02
        fresh = i % 10 == 0
        if fresh:
            ranges = ray(t, jnp.asarray(p))
        goal = np.array([30.0, 0.0, 2.0]) - p
        vp = goal * min(1.0, 2.0 / np.linalg.norm(goal))
        vc, st, _ = command(cfg, st, ranges, ang, jnp.asarray(vp), yaw, jnp.asarray(goal), 0.02, fresh, jnp.asarray(v))
        dv = (np.asarray(vc) - v) * 3.0 * 0.02
        dv *= min(1.0, 4.0 * 0.02 / max(np.linalg.norm(dv), 1e-9))
        v = v + dv
        p = p + v * 0.02
        c = np.asarray(obstacles.mover_pos(mv, t))[0]
        clear = min(clear, np.hypot(*(p[:2] - c[:2])) - 0.3 - airframe.COLLISION_RADIUS_M)
        flagged |= bool(st.obs_moving)
    return clear, flagged


@pytest.mark.parametrize("mover_dir", [-1.0, 1.0])
def test_field_dodges_a_crossing_mover(mover_dir):
    """Movers crossing from the front (wall side) and from behind (through the blind spot),
    arriving when the drone does: without avoidance they hit; the field law's tracked dodge keeps
    a clearance, and the tracker flags the mover as moving."""
    offs = (-0.25, 0.0, 0.25)
    off = [_kinematic_crossing(avoid.AvoidConfig(law="off"), mover_dir, o)[0] for o in offs]
    fld = [_kinematic_crossing(FIELD, mover_dir, o) for o in offs]
    assert max(off) < 0.0
    assert min(c for c, _ in fld) > 0.0, fld
    assert all(f for _, f in fld)


def test_tracker_does_not_take_a_passed_pole_for_a_mover():
    cmd = command
    for lat, r in ((0.8, 0.1), (1.6, 0.4), (2.2, 0.25)):
        st = avoid.AvoidState.init()
        flagged = False
        for i in range(50):
            p = np.array([0.4 * i, 0.0])  # 2 m/s past the pole, a scan every 0.2 s
            ranges = _pole_scan(p, np.pi / 2, [(10.0, -lat, r)])
            vel = jnp.array([2.0, 0.0, 0.0])
            _, st, _ = cmd(FIELD, st, ranges, ANG, vel, np.pi / 2, jnp.array([1.0, 0, 0]), 0.2, True, vel)
            flagged |= bool(st.obs_moving)
        assert not flagged, (lat, r)


# ----------------------------------------------------------------------------- metrics


def test_route_deviation_matches_shapely_and_dense_sampling():
    rng = np.random.default_rng(0)
    route = np.cumsum(rng.normal(0, 3, (12, 3)), axis=0)
    n_valid = 9
    mask = np.arange(12) < n_valid
    pts = route[:n_valid].mean(0) + rng.normal(0, 5, (40, 3))
    valid = rng.uniform(size=40) > 0.2
    dev = np.asarray(
        avoid.route_deviation_m(jnp.asarray(pts), jnp.asarray(valid), jnp.asarray(route), jnp.asarray(mask))
    )
    # 3-D: dense sampling of the valid polyline.
    s = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([route[i] + s * (route[i + 1] - route[i]) for i in range(n_valid - 1)])
    ref3 = np.min(np.linalg.norm(pts[:, None] - dense[None], axis=-1), axis=1)
    np.testing.assert_allclose(dev[valid], ref3[valid], atol=2e-3)
    assert np.all(dev[~valid] == 0)
    # 2-D (z = 0): shapely's point-to-linestring distance.
    flat = lambda a: np.concatenate([a[..., :2], np.zeros_like(a[..., :1])], -1)  # noqa: E731
    dev2 = np.asarray(
        avoid.route_deviation_m(jnp.asarray(flat(pts)), jnp.ones(40, bool), jnp.asarray(flat(route)), jnp.asarray(mask))
    )
    line = shapely.LineString(route[:n_valid, :2])
    ref2 = np.array([line.distance(shapely.Point(p[:2])) for p in pts])
    np.testing.assert_allclose(dev2, ref2, atol=1e-4)
    mx, mean, rms = avoid.deviation_summary(jnp.asarray(pts), jnp.asarray(valid), jnp.asarray(route), jnp.asarray(mask))
    ref_rms = np.sqrt(np.mean(ref3[valid] ** 2))
    np.testing.assert_allclose(
        [float(mx), float(mean), float(rms)], [ref3[valid].max(), ref3[valid].mean(), ref_rms], atol=2e-3
    )


# ----------------------------------------------------------------------------- the building vs the threshold


@jax.jit
def _plan_routes(scenes, rc):
    return jax.vmap(lambda sc: planning.plan_inspection(sc, rc, jnp.deg2rad(60.0), 0.0))(scenes)


def _min_scan_from_route(corner_style, buffer_m, n_worlds=4, seed=0):
    """Nearest lidar return (building only) from every inspection waypoint of planned routes, per world."""
    scfg = SceneConfig(length_m=(8.0, 20.0), width_m=(8.0, 20.0), height_m=(5.0, 9.0), n_cracks=1)
    rc = planning.RouteConfig(corner_style=corner_style, max_waypoints=256, max_laps=2)
    rc = rc.replace(buffer_m=jnp.float32(buffer_m))  # a traced leaf: one compile per corner style
    scenes = jax.jit(jax.vmap(lambda k: sample_scene(k, scfg)))(jax.random.split(jax.random.key(seed), n_worlds))
    routes = _plan_routes(scenes, rc)
    assert not np.asarray(routes.overflow).any()
    m, mx = airframe.build_model(0, 0, 0.002)
    mxb, axes = airframe.world_models(mx, scenes)
    return np.asarray(_route_scan(mxb, axes, airframe.quad_body_id(m))(mxb, routes)), np.asarray(scenes.shape)


_SCANNERS = {}


def _route_scan(mxb, axes, body):
    """Jitted (batched model, routes) -> (W,) nearest return over the valid INSPECT waypoints."""
    key = (jax.tree_util.tree_structure(axes), body)
    if key not in _SCANNERS:
        cfg = lidar.LidarConfig()

        def one(mx1, route):
            d = mjx.kinematics(mx1, mjx.make_data(mx1))
            r, _ = jax.vmap(lambda p, y: lidar.true_ranges(cfg, mx1, d, p, y, body))(route.pos_w, route.yaw_rad)
            sel = route.mask & (route.phase == phases.INSPECT)
            return jnp.min(jnp.where(sel[:, None], r, jnp.inf))

        _SCANNERS[key] = jax.jit(jax.vmap(one, in_axes=(axes, 0)))
    return _SCANNERS[key]


def test_building_alone_never_triggers_avoidance_on_the_default_route():
    """Default route (round corners, buffer 4 m): every return from the building seen from the
    lap waypoints is farther than the 3 m threshold (>= the buffer, less the chord sag of the
    rounded corner); with the buffer under the threshold it triggers. The paper's Manhattan
    (chamfered) corners come as close as buffer / sqrt(2) = 2.83 m: under the threshold."""
    thr = avoid.AvoidConfig().threshold_m
    rc = planning.RouteConfig()
    assert rc.corner_style == "round" and rc.buffer_m > thr
    near, _ = _min_scan_from_route("round", rc.buffer_m)
    assert near.min() > thr and near.min() > rc.buffer_m * np.cos(np.pi / 4 / (rc.corner_points - 1)) - 0.01
    low, _ = _min_scan_from_route("round", 2.5)
    assert low.max() < thr
    manh, _ = _min_scan_from_route("manhattan", rc.buffer_m)
    assert manh.min() < thr and manh.min() >= rc.buffer_m / np.sqrt(2) - 0.01
    print(
        f"nearest building return from lap waypoints: round {near.min():.2f} m, manhattan {manh.min():.2f} m, "
        f"round at buffer 2.5 m {low.max():.2f} m (threshold {thr} m)"
    )


# ----------------------------------------------------------------------------- obstacle placement


def _placed(n_worlds=32, **ocfg):
    scfg = SceneConfig(
        n_obstacle_boxes=3,
        n_obstacle_cyls=3,
        length_m=(8.0, 16.0),
        width_m=(8.0, 16.0),
        height_m=(4.0, 8.0),
        n_cracks=1,
    )
    rc = planning.RouteConfig(max_waypoints=512, max_laps=3)
    oc = obstacles.ObstacleConfig(**ocfg)
    return oc, rc, _sample_placed(scfg, rc, oc, 5, n_worlds)


def _sample_placed(scfg, rc, oc, seed, n):
    """(scenes, routes, movers) of ``n`` worlds: scenes sampled, laps planned, obstacles placed around them."""

    def one(k):
        s = sample_scene(k, scfg)
        r = planning.plan_inspection(s, rc, jnp.deg2rad(60.0), 0.0)
        s = obstacles.place_obstacles(jax.random.fold_in(k, 1), s, r, oc)
        return s, r, obstacles.place_movers(jax.random.fold_in(k, 2), s, r, oc)

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(seed), n))


def _np(t):
    return jax.tree_util.tree_map(np.asarray, t)


def test_poles_stand_on_the_laps_within_their_offset():
    oc, rc, (s, r, _) = _placed(n_poles=3, pole_offset_m=(-1.0, 1.0))
    s, r = _np(s), _np(r)
    for w in range(s.shape.shape[0]):
        a, b, _, ok = (np.asarray(x) for x in obstacles.lap_segments(jax.tree_util.tree_map(lambda x: x[w], r)))
        lap = shapely.MultiLineString([[a[i, :2], b[i, :2]] for i in np.nonzero(ok)[0]])
        fp = shapely.Polygon(s.fp_xy_w[w][s.fp_mask[w]])
        for k in range(3):
            assert s.obs_cyl_mask[w, k]
            c, rad, hh = s.obs_cyl_center_w[w, k], s.obs_cyl_radius_m[w, k], s.obs_cyl_half_h_m[w, k]
            assert oc.pole_radius_m[0] <= rad <= oc.pole_radius_m[1]
            assert abs(c[2] - hh) < 1e-5 and oc.pole_height_m[0] <= 2 * hh <= oc.pole_height_m[1] + 1e-5
            assert lap.distance(shapely.Point(c[:2])) <= 1.0 + 1e-3  # |offset| <= 1 m
            assert fp.exterior.distance(shapely.Point(c[:2])) >= rad + oc.pole_wall_gap_m - 1e-3
            assert not fp.contains(shapely.Point(c[:2]))
    assert not s.obs_box_mask.any()  # no ledges asked for


def test_ledges_hang_on_walls_and_stay_clear_of_the_laps():
    oc, rc, (s, r, _) = _placed(n_poles=0, n_ledges=3)
    s, r = _np(s), _np(r)
    for w in range(s.shape.shape[0]):
        fp = shapely.Polygon(s.fp_xy_w[w][s.fp_mask[w]])
        a, b, _, ok = (np.asarray(x) for x in obstacles.lap_segments(jax.tree_util.tree_map(lambda x: x[w], r)))
        lap = shapely.MultiLineString([[a[i, :2], b[i, :2]] for i in np.nonzero(ok)[0]])
        for k in range(3):
            if not s.obs_box_mask[w, k]:
                continue
            c, h = s.obs_box_center_w[w, k], s.obs_box_half_m[w, k]
            box = shapely.box(c[0] - h[0], c[1] - h[1], c[0] + h[0], c[1] + h[1])
            assert box.buffer(1e-3).intersection(fp.exterior).length > 0.5  # attached along a wall
            assert box.difference(fp).area > 0.9 * box.area  # outside the building
            assert lap.distance(box) >= oc.ledge_route_gap_m - 1e-3
            depth = min(2 * h[0], 2 * h[1])
            assert depth < rc.buffer_m
            assert 0.0 <= c[2] - h[2] and c[2] + h[2] <= s.height_m[w] + 1e-4
    assert s.obs_box_mask.mean() > 0.9


def test_movers_cross_the_route_when_the_drone_arrives():
    """Synced straight and circular movers: at the drone's nominal arrival time they sit on the
    lap line, their paths cross it, and they never enter the building (plus the wall gap)."""
    for path in ("straight", "circular"):
        oc, rc, (s, r, mv) = _placed(
            n_poles=0, n_movers=2, mover_path=path, mover_sync_speed_mps=1.5, mover_time_jitter_s=0.0
        )
        for w in range(8):
            r1 = jax.tree_util.tree_map(lambda x: x[w], r)
            m1 = jax.tree_util.tree_map(lambda x: x[w], mv)
            s1 = jax.tree_util.tree_map(lambda x: np.asarray(x[w]), s)
            a, b, _, ok = (np.asarray(x) for x in obstacles.lap_segments(r1))
            lap = shapely.MultiLineString([[a[i, :2], b[i, :2]] for i in np.nonzero(ok)[0]])
            fp = shapely.Polygon(s1.fp_xy_w[s1.fp_mask])
            t_arr = np.asarray(obstacles.route_arrival_s(r1, 1.5))
            ts = np.linspace(0.0, 200.0, 2001)
            track = np.asarray(jax.vmap(lambda t: obstacles.mover_pos(m1, t))(jnp.asarray(ts)))
            assert np.asarray(m1.mask).all()
            for k in range(2):
                d_lap = np.array([lap.distance(shapely.Point(p[:2])) for p in track[:, k]])
                assert d_lap.min() < 0.1  # its path crosses the lap line (sampled every 0.1 s)
                z = float(m1.center_w[k, 2])
                assert np.any(np.abs(a[ok, 2] - z) < 1e-4)  # at a lap altitude
                d_fp = np.array([fp.exterior.distance(shapely.Point(p[:2])) for p in track[:, k]])
                inside = np.array([fp.contains(shapely.Point(p[:2])) for p in track[:, k]])
                assert not inside.any() and d_fp.min() >= float(m1.radius_m[k]) + oc.mover_wall_gap_m - 0.05
            # A drone flying the route at the sync speed meets each mover (no jitter here).
            valid = np.asarray(r1.mask)
            tt = np.linspace(0.0, t_arr[valid].max(), 4001)
            wp = np.asarray(r1.pos_w)[valid]
            drone = np.stack([np.interp(tt, t_arr[valid], wp[:, i]) for i in range(3)], -1)
            mover = np.asarray(jax.vmap(lambda t: obstacles.mover_pos(m1, t))(jnp.asarray(tt)))
            gap = np.linalg.norm(mover - drone[:, None], axis=-1).min(axis=0)
            assert np.all(gap < 0.05), gap


def test_mover_ray_and_distance_match_geometry():
    mv = obstacles.Movers.empty(2).replace(
        center_w=jnp.array([[3.0, 0.0, 2.0], [0.0, -4.0, 2.0]]),
        extent_m=jnp.array([0.0, 0.0]),
        radius_m=jnp.array([0.5, 0.3]),
        half_h_m=jnp.array([1.0, 0.2]),
        mask=jnp.array([True, False]),
    )
    dirs = lidar.beam_dirs_w(ANG, 0.0)
    ray = jax.jit(obstacles.mover_ray_m)
    dist = jax.jit(obstacles.mover_distance_m)
    r = np.asarray(ray(mv, 0.0, jnp.array([0.0, 0.0, 2.0]), dirs))
    ref = np.array([ray_vertical_cylinder(np.zeros(2), np.asarray(d[:2]), np.array([3.0, 0.0]), 0.5) for d in dirs])
    np.testing.assert_allclose(r, ref, atol=1e-5)  # the masked mover at -90 deg is invisible
    np.testing.assert_allclose(float(dist(mv, 0.0, jnp.array([0.0, 0.0, 2.0]))), 2.5, atol=1e-6)
    np.testing.assert_allclose(float(dist(mv, 0.0, jnp.array([3.0, 0.0, 4.0]))), 1.0, atol=1e-6)
    assert np.all(np.asarray(ray(mv, 0.0, jnp.array([0.0, 0.0, 3.5]), dirs)) == np.inf)
    assert obstacles.Movers.empty(0).mask.shape == (0,)


def test_obstacle_slot_count_errors():
    scene = sample_scene(jax.random.key(0), SceneConfig(n_obstacle_cyls=1))
    route = Waypoints.from_list([[0.0, 0.0, 2.0], [5.0, 0.0, 2.0]], phase=[phases.INSPECT] * 2)
    with pytest.raises(ConfigError, match="obstacles.n_poles"):
        obstacles.place_obstacles(jax.random.key(1), scene, route, obstacles.ObstacleConfig(n_poles=2))
    with pytest.raises(ConfigError, match="obstacles.n_ledges"):
        obstacles.place_obstacles(jax.random.key(1), scene, route, obstacles.ObstacleConfig(n_poles=0, n_ledges=1))


# ----------------------------------------------------------------------------- closed loops (MJX)


@struct.dataclass
class _Params:
    control: control.ControlConfig
    follow: FollowConfig
    lidar: lidar.LidarConfig
    avoid: avoid.AvoidConfig


@struct.dataclass
class _Root:
    sim: SimConfig
    scene: SceneConfig


# Tiny worlds for the 2-core CI: small box buildings, one lap at 2 m, 200 Hz physics without
# contact dynamics (a collision is the hull overlapping an obstacle: sim's clearance < 0, or a
# mover closer than the hull radius), 270-deg lidar at 3 deg / 5 Hz.
SIM = SimConfig(dt_s=0.005, ctrl_hz=50.0, slow_hz=0.5, record_hz=5.0, max_time_s=60.0, contacts=False)
LIDAR_CL = lidar.LidarConfig(resolution_deg=3.0, rate_hz=5.0)
SCENE_CL = SceneConfig(
    length_m=(8.0, 10.0),
    width_m=(8.0, 10.0),
    height_m=(3.0, 4.0),
    shape_probs=(1.0, 0, 0, 0),
    n_obstacle_cyls=1,
    n_cracks=1,
)


def _worlds(n, seed, **ocfg):
    rc = planning.RouteConfig(max_waypoints=128, max_laps=1)
    return _sample_placed(SCENE_CL, rc, obstacles.ObstacleConfig(**ocfg), seed, n)


def _flight(scenes, wps, movers, acfg, lc=LIDAR_CL, sim_cfg=SIM, key=99, params=None, nav=None, est=None):
    """One batched flight over waypoints ``wps`` -> (final state, trace).

    ``params`` (default: the default control and follow configs with ``lc``, ``acfg``), ``nav``
    (a navigation hook; default the truth) and ``est`` (the initial estimator state) replace the defaults."""
    n = scenes.home_w.shape[0]
    root = _Root(sim_cfg, SCENE_CL)
    worlds = loop.build_worlds(root, scenes)
    m, _ = airframe.build_model(0, SCENE_CL.n_obstacle_cyls, sim_cfg.dt_s, sim_cfg.contacts)
    mid, avoid_hook = avoid.make_hooks(lc, airframe.quad_body_id(m))
    hooks = Hooks(avoid=avoid_hook) if acfg.law == "off" else Hooks(mid=mid, avoid=avoid_hook)
    if nav is not None:
        hooks = hooks.replace(nav=nav)
    if params is None:
        params = broadcast(_Params(control.ControlConfig(), FollowConfig(), lc, acfg), n)
    st0 = loop.initial_states(worlds, scenes.home_w)
    keys = jax.random.split(jax.random.key(key), n)
    aux = jax.vmap(lambda k, mv: avoid.ScanAvoidState.init(k, lc.n_beams, lc.max_range_m, mv))(keys, movers)
    st0 = st0.replace(avoid=aux) if est is None else st0.replace(avoid=aux, est=est)
    return loop.fly(root, params, worlds, wps, st0, hooks)


def _fly(scenes, routes, movers, acfg, lc=LIDAR_CL):
    """One batched flight along the routes; returns per-world numpy metrics."""
    n = scenes.home_w.shape[0]
    wps = Waypoints(
        pos_w=routes.pos_w, yaw_rad=routes.yaw_rad, hover_s=routes.hover_s, phase=routes.phase, mask=routes.mask
    )
    st, tr = _flight(scenes, wps, movers, acfg, lc)
    mc = np.asarray(st.metrics.min_clearance_m)
    pos, val, ph = np.asarray(tr.pos_w), np.asarray(tr.valid), np.asarray(tr.phase)
    c = np.asarray(scenes.obs_cyl_center_w[:, 0])
    rad = np.asarray(scenes.obs_cyl_radius_m[:, 0])
    dd = np.where(val, np.linalg.norm(pos[..., :2] - c[:, None, :2], axis=-1) - rad[:, None], np.inf)
    on_lap = tr.valid & (tr.phase == phases.INSPECT)  # (a done world falls through the contact-free floor)
    dev_max, _, _ = avoid.deviation_summary_batch(tr.pos_w, on_lap, routes.pos_w, routes.mask)
    return dict(
        static_hit=mc < 0,
        mover_hit=np.asarray(st.avoid.mover_contacts) > 0,
        done=np.asarray(st.done),
        t_done=np.asarray(st.metrics.done_time_s),
        avoid_s=np.asarray(st.avoid.avoid.time_avoiding_s),
        phase_at_nearest=ph[np.arange(n), np.argmin(dd, axis=1)],
        dev_max=np.asarray(dev_max),
    )


PAPER_CL = avoid.AvoidConfig(law="paper")  # the default: sectors from the goal, front escape right


def _report(name, r):
    print(
        f"{name:>20}: collide {np.mean(r['static_hit'] | r['mover_hit']):.3f} "
        f"(static {r['static_hit'].mean():.3f}, movers {r['mover_hit'].mean():.3f}), finished {r['done'].mean():.3f}, "
        f"median time {np.median(r['t_done'][r['done']]) if r['done'].any() else np.nan:.1f} s, "
        f"avoiding {r['avoid_s'].mean():.1f} s, max lap deviation from the route (median) "
        f"{np.median(r['dev_max']):.2f} m"
    )


@pytest.mark.slow
def test_closed_loop_pole_on_the_route():
    """256 worlds, a pole (r 0.1-0.4 m) within 0.3 m of the lap line. Without avoidance most
    worlds collide; the paper's law (sectors from the goal direction, front escape outwards) and
    the field law bring collisions down by an order of magnitude and the missions complete. The
    residual collisions happen on the way home, where the drone flies backwards (camera on the
    wall) and the pole is in the 90-deg blind spot. The paper's law read literally (sectors from
    body +x) backs away from a pole that lies in the direction of (sideways) travel and re-approaches
    at 3 m forever: such missions never finish."""
    n = 256
    scenes, routes, movers = _worlds(n, 0, n_poles=1, pole_offset_m=(-0.3, 0.3))
    off = _fly(scenes, routes, movers, avoid.AvoidConfig(law="off"))
    paper = _fly(scenes, routes, movers, PAPER_CL)
    field = _fly(scenes, routes, movers, avoid.AvoidConfig(law="field"))
    sub = jax.tree_util.tree_map(lambda x: x[:64], (scenes, routes, movers))
    literal = _fly(*sub, avoid.AvoidConfig(law="paper", **BODY))
    for name, r in (("off", off), ("paper (goal frame)", paper), ("field", field), ("paper (body, 64)", literal)):
        _report(name, r)
    assert off["static_hit"].mean() > 0.5 and off["done"].all()
    for r in (paper, field):
        assert r["done"].mean() > 0.97
        assert r["static_hit"].mean() < 0.1 * off["static_hit"].mean() + 0.02
        # Residual collisions: on the way home / landing (blind spot), not on the laps.
        lap_hits = r["static_hit"] & (r["phase_at_nearest"] == phases.INSPECT)
        assert lap_hits.sum() <= max(1, 0.2 * r["static_hit"].sum())
    assert literal["done"].mean() < 0.5


@pytest.mark.slow
def test_closed_loop_movers_crossing_the_route():
    """256 worlds, one fast mover (1.5-2.5 m/s, r 0.2-0.5 m) crossing the lap on a straight path,
    timed to meet the drone (+-2 s). Same worlds and seeds for every law: the field law (tracked
    obstacles, dodge across the mover's track) collides in fewer worlds than the paper's law
    (paired sign test), which does little better than no avoidance: at 3 m a mover closing at up
    to 4.5 m/s leaves it under a second.

    The scanner here sees all round (360 deg at 2 deg). With the paper's 270-deg scanner the
    drone, flying sideways with its camera on the wall, has its blind spot across the movers'
    paths: about half of the remaining collisions then come from behind and no reactive law can
    avoid them (measured on these worlds: off 0.37, paper 0.35, field 0.31, sign test p 0.12)."""
    n = 256
    scenes, routes, movers = _worlds(
        n,
        1,
        n_poles=0,
        n_movers=1,
        mover_path="straight",
        mover_speed_mps=(1.5, 2.5),
        mover_sync_speed_mps=1.6,
        mover_time_jitter_s=2.0,
    )
    lc = lidar.LidarConfig(rate_hz=5.0, resolution_deg=2.0, fov_min_deg=-180.0, fov_max_deg=180.0)
    off = _fly(scenes, routes, movers, avoid.AvoidConfig(law="off"), lc)
    # The laws themselves, without the safety stop (avoid.stop_m) both would share ...
    paper = _fly(scenes, routes, movers, PAPER_CL.replace(stop_m=0.0), lc)
    field = _fly(scenes, routes, movers, avoid.AvoidConfig(law="field", stop_m=0.0), lc)
    # ... and the default paper law with it: the stop never adds collisions.
    paper_stop = _fly(scenes, routes, movers, PAPER_CL, lc)
    for name, r in (("off", off), ("paper (goal frame)", paper), ("field", field), ("paper + stop", paper_stop)):
        _report(name, r)
    hit = {k: r["mover_hit"] | r["static_hit"] for k, r in (("off", off), ("paper", paper), ("field", field))}
    hit_stop = paper_stop["mover_hit"] | paper_stop["static_hit"]
    assert hit_stop.mean() <= hit["paper"].mean() and paper_stop["done"].mean() > 0.97
    only_paper = int(np.sum(hit["paper"] & ~hit["field"]))
    only_field = int(np.sum(hit["field"] & ~hit["paper"]))
    p = stats.binomtest(only_paper, only_paper + only_field, 0.5, alternative="greater").pvalue
    print(f"paired: paper-only collisions {only_paper}, field-only {only_field}, sign test p = {p:.4f}")
    assert hit["off"].mean() > 0.25
    assert hit["field"].mean() < hit["paper"].mean() <= hit["off"].mean()
    assert p < 0.05
    assert field["done"].mean() > 0.97 and paper["done"].mean() > 0.97


@struct.dataclass
class _Drift:
    est_pos_w: jax.Array  # (3,) the drifting estimate (the trajectory records it)


def test_safety_stop_brakes_a_drone_whose_velocity_estimate_is_wrong():
    """The estimate run-away near a wall (issue 3): the drone believes it hovers while it drifts at
    1.5 m/s towards the building (its estimated velocity is off by that much, its estimated position
    drifts with it). The inner loop then regulates the wrong velocity, so removing the setpoint's
    approach is not enough (it would settle where the push balances the drift, at the wall);
    the scan's closing rate measures the real approach and the guard takes the excess off: no
    contact, and the drone stays over 0.5 m off the wall (0.60-0.92 m measured; the guard without
    the closing rate let it come within 0.07-0.20 m)."""
    n, drift = 4, 1.5
    scenes, _, movers = _worlds(n, 3)
    fp = np.asarray(scenes.fp_xy_w)
    centre = np.stack([fp[w][np.asarray(scenes.fp_mask[w])].mean(0) for w in range(n)])
    home = np.asarray(scenes.home_w)
    to_wall = centre - home[:, :2]
    u = to_wall / np.linalg.norm(to_wall, axis=1, keepdims=True)
    bias = jnp.asarray(np.c_[drift * u, np.zeros(n)], jnp.float32)  # (W, 3) real minus believed velocity
    yaw = np.arctan2(u[:, 1], u[:, 0])  # facing the wall (inside the lidar's field of view)
    hover = np.c_[home[:, :2], np.full(n, 2.0)]
    wps = jax.vmap(lambda p, y: Waypoints.from_list(jnp.stack([p, p]), jnp.stack([y, y]), jnp.array([0.0, 40.0])))(
        jnp.asarray(hover, jnp.float32), jnp.asarray(yaw, jnp.float32)
    )
    dt_c = 1.0 / SIM.ctrl_hz

    def nav(params, est, d, tick, acc_mean):
        tr = loop.truth_nav(d)
        off = params.bias * (tick * dt_c)
        return tr.replace(pos_w=tr.pos_w - off, vel_w=tr.vel_w - params.bias), est.replace(est_pos_w=tr.pos_w - off)

    @struct.dataclass
    class P(_Params):
        bias: jax.Array

    base = broadcast(_Params(control.ControlConfig(), FollowConfig(), LIDAR_CL, PAPER_CL), n)
    params = P(base.control, base.follow, base.lidar, base.avoid, bias)
    st, tr = _flight(
        scenes,
        wps,
        movers,
        PAPER_CL,
        sim_cfg=SIM.replace(max_time_s=40.0),
        key=5,
        params=params,
        nav=nav,
        est=_Drift(jnp.zeros((n, 3))),
    )
    clear = np.asarray(st.metrics.min_clearance_m)
    believed_drift = np.linalg.norm(np.asarray(tr.est_pos_w - tr.pos_w)[:, -1, :2], axis=-1)
    print("min clearance", clear, "estimate off at the end", believed_drift)
    assert (believed_drift > 20.0).all()  # the estimate ran away all along
    assert (clear > 0.5).all() and (np.asarray(st.metrics.collisions) == 0).all()


@struct.dataclass
class _AvoidParams:
    lidar: lidar.LidarConfig
    avoid: avoid.AvoidConfig


def test_mover_contacts_are_scored_on_the_true_position():
    """A mover parked on the drone's TRUE position is a hit even when the estimate is 5 m off, and a
    mover at the (wrong) ESTIMATED position is not: contacts come from the truth, as building
    contacts do."""
    lc = lidar.LidarConfig(resolution_deg=10.0)
    _, avoid_hook = avoid.make_hooks(lc, body_exclude=1)
    params = _AvoidParams(lidar=lc, avoid=avoid.AvoidConfig(law="off"))
    true_w, est_w = jnp.array([3.0, 2.0, 2.0]), jnp.array([8.0, 2.0, 2.0])
    nav = Nav(pos_w=est_w, vel_w=jnp.zeros(3), quat_wxyz=jnp.array([1.0, 0, 0, 0]), angvel_b=jnp.zeros(3))

    def contacts(mover_w):
        mv = obstacles.Movers.empty(1).replace(
            center_w=mover_w[None],
            axis_w=jnp.array([[1.0, 0.0, 0.0]]),
            extent_m=jnp.array([1.0]),
            radius_m=jnp.array([0.3]),
            half_h_m=jnp.array([1.0]),
            speed_mps=jnp.array([0.0]),
            phase=jnp.array([0.25]),  # parked mid-path: mover_pos is center_w at every time
            mask=jnp.array([True]),
        )
        st = avoid.ScanAvoidState.init(jax.random.PRNGKey(0), int(lidar.beam_angles(lc).shape[0]), lc.max_range_m, mv)
        np.testing.assert_allclose(obstacles.mover_pos(mv, 0.02)[0], mover_w, atol=1e-6)
        _, st, _ = avoid_hook(params, st, nav, true_w, jnp.zeros(3), true_w + jnp.array([1.0, 0, 0]), 0.02)
        return int(st.mover_contacts), float(st.mover_clearance_m)

    hits, clear = contacts(true_w)
    assert hits == 1 and clear == pytest.approx(-0.3 - airframe.COLLISION_RADIUS_M, abs=1e-5)
    hits, clear = contacts(est_w)
    assert hits == 0 and clear == pytest.approx(5.0 - 0.3 - airframe.COLLISION_RADIUS_M, abs=1e-5)
