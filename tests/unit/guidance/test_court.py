"""Court passes: a U's court narrower than two stand-offs is flown into, checked against shapely."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from buildings import fixed_building
from shapely.geometry import LineString, Point, Polygon

from uavjax.core import phases
from uavjax.core.config import broadcast
from uavjax.guidance import planning
from uavjax.mission import coverage, hooks, settings
from uavjax.world import scene as sc


def _u(lx=30.0, ly=24.0, h=8.0, arm=0.38, shape="U"):
    scenes = sc.sample_scenes(jax.random.key(5), fixed_building(shape, lx, ly, h, arm), 1)
    return jax.tree_util.tree_map(lambda x: x[0], scenes)


def _cfg(**route):
    cfg = settings.from_mapping({"route": route} if route else {})
    _, vfov, pitch = hooks.camera_angles(broadcast(cfg, 1))
    return cfg, float(vfov[0]), float(pitch[0])


_plan = jax.jit(planning.plan_inspection)


def _fp(scene) -> Polygon:
    return Polygon(np.asarray(scene.fp_xy_w)[np.asarray(scene.fp_mask)])


def test_court_pass_geometry_against_shapely():
    scene = _u()  # court 7.2 m wide (< 2 x 4 m), 15 m deep
    cfg, vfov, pitch = _cfg()
    rc = cfg.route
    c = {k: np.asarray(v) for k, v in planning.court(scene.fp_xy_w, scene.fp_mask, rc.buffer_m, 3.25).items()}
    fp = _fp(scene)
    assert bool(c["ok"])
    np.testing.assert_allclose(c["width_m"], 30.0 - 2 * 0.38 * 30.0, rtol=1e-5)
    # The plain lap cannot reach the pass's end: it lies inside the 4-m buffer of the footprint.
    assert fp.buffer(rc.buffer_m).contains(Point(c["end_xy"]))
    route = _plan(scene, rc, vfov, pitch)
    n = int(route.n)
    pos, yaw = np.asarray(route.pos_w)[:n], np.asarray(route.yaw_rad)[:n]
    hover, phase = np.asarray(route.hover_s)[:n], np.asarray(route.phase)[:n]
    assert not bool(route.overflow)
    # Every waypoint keeps the court stand-off (3.6 m) from the building; the pass reaches it.
    dist = np.array([fp.exterior.distance(Point(p[:2])) for p in pos])
    assert dist.min() >= float(c["standoff_m"]) - 1e-3
    at_end = np.linalg.norm(pos[:, :2] - c["end_xy"], axis=1) < 1e-4
    base = LineString(np.asarray(scene.fp_xy_w)[np.asarray(c["walls"])[1] + np.arange(2)])
    assert math.isclose(base.distance(Point(c["end_xy"])), float(c["standoff_m"]), abs_tol=1e-4)
    centre = LineString([c["mouth_xy"], c["end_xy"]])
    in_court = np.array([centre.distance(Point(p[:2])) < 1e-3 for p in pos])
    # The avoidance threshold shrinks with the stand-off in the court only.
    scale = np.asarray(route.avoid_scale)[:n]
    np.testing.assert_allclose(scale[at_end], float(c["standoff_m"]) / rc.buffer_m, rtol=1e-6)
    assert (scale[dist > rc.buffer_m - 0.2] == 1.0).all()
    # One hover facing the base per lap, at that lap's altitude, in the inspection phase.
    held = at_end & (hover > 0) & np.isclose(yaw, c["yaw_base"], atol=1e-6)
    assert held.sum() == int(route.n_laps) and (phase[hover > 0] == phases.INSPECT).all()
    assert len(np.unique(np.round(pos[held, 2], 3))) == int(route.n_laps)
    # Camera stops along each side wall, one capture interval each, no further apart than the
    # image's vertical footprint at the court stand-off times (1 - overlap).
    span = math.tan(vfov / 2 - pitch) + math.tan(vfov / 2 + pitch)
    step = (1 - rc.overlap) * float(c["standoff_m"]) * span
    for want in (c["yaw_in"], c["yaw_out"]):
        stop = (hover >= rc.capture_interval_s) & np.isclose(yaw, want, atol=1e-6) & in_court
        per_lap = stop.sum() / int(route.n_laps)
        assert per_lap >= float(np.linalg.norm(c["end_xy"] - c["mouth_xy"])) / step
        gaps = np.linalg.norm(np.diff(pos[stop][: int(per_lap), :2], axis=0), axis=1)
        assert gaps.max() <= step + 1e-4
    # Going in the camera faces one side wall, coming out the other: a ray along the yaw from the
    # centreline hits that wall (shapely) at the court's half width.
    walls = [LineString(np.asarray(scene.fp_xy_w)[[w, (w + 1) % 8]]) for w in np.asarray(c["walls"])]
    for target, want in ((walls[0], c["yaw_in"]), (walls[2], c["yaw_out"])):
        on = np.isclose(yaw, want, atol=1e-6) & in_court & ~at_end
        assert on.sum() >= 2 * int(route.n_laps)
        for p in pos[on]:
            ray = LineString([p[:2], p[:2] + 50.0 * np.array([math.cos(want), math.sin(want)])])
            hit = ray.intersection(fp.exterior)
            first = min(hit.geoms, key=lambda g: Point(p[:2]).distance(g)) if hasattr(hit, "geoms") else hit
            assert target.distance(first) < 1e-3
            assert math.isclose(Point(p[:2]).distance(first), float(c["width_m"]) / 2, rel_tol=1e-3)


@pytest.mark.parametrize(
    "shape,arm",
    [("rect", 0.3), ("L", 0.4), ("T", 0.4), ("U", 0.2), ("U", 0.45)],
    ids=["rect", "L", "T", "U-wide", "U-too-narrow"],
)
def test_no_court_pass_leaves_the_route_unchanged(shape, arm):
    # No court (rect, L, T), a court the lap enters anyway (18 m wide) or one narrower than two
    # minimum stand-offs (3 m): the route is the plain lap's, bit for bit.
    scene = _u(shape=shape, arm=arm)
    cfg_on, vfov, pitch = _cfg()
    cfg_off, _, _ = _cfg(court_pass=False)
    a = _plan(scene, cfg_on.route, vfov, pitch)
    b = _plan(scene, cfg_off.route, vfov, pitch)
    assert not bool(planning.court(scene.fp_xy_w, scene.fp_mask, 4.0, cfg_on.route.court_min_standoff_m)["ok"])
    for name in ("pos_w", "yaw_rad", "phase", "capture", "hover_s", "mask", "n"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)


def _planned_coverage(scene, cfg, vfov, pitch):
    """Coverage of the planned captures (nominal poses along the laps, and one at each hover)."""
    rc = cfg.route
    route = _plan(scene, rc, vfov, pitch)
    pos, yaw, mask, _ = planning.nominal_captures(route, rc, cfg.control.max_speed_mps, 512)
    held = np.asarray(route.hover_s) > 0
    pos = jnp.concatenate([pos, route.pos_w[held]])
    yaw = jnp.concatenate([yaw, route.yaw_rad[held]])
    mask = jnp.concatenate([mask, jnp.ones(int(held.sum()), bool)])
    hfov = math.radians(cfg.camera.hfov_deg)
    return _coverage(
        scene,
        pos,
        yaw,
        mask,
        hfov,
        vfov,
        pitch,
        cfg.mission.coverage_max_gsd_m,
        cfg.mission.coverage_grid_m,
        width_px=cfg.camera.width_px,
        route_cfg=rc,
    )


_coverage = jax.jit(coverage.coverage, static_argnames=("width_px",))


def test_court_pass_inspects_the_court_walls():
    scene = _u()
    cfg_on, vfov, pitch = _cfg()
    cfg_off, _, _ = _cfg(court_pass=False)
    on = _planned_coverage(scene, cfg_on, vfov, pitch)
    off = _planned_coverage(scene, cfg_off, vfov, pitch)
    walls = np.asarray(planning.court(scene.fp_xy_w, scene.fp_mask, 4.0, 3.25)["walls"])
    court_off, court_on = np.asarray(off["coverage_wall"])[walls], np.asarray(on["coverage_wall"])[walls]
    # Seen sharply (25 mm/px at most): a capture at 3.6 m covers +-2.1 m of wall around its
    # axis, so of the 7.2-m base only the middle ~4.2 m is sharp from the pass's end.
    assert court_off.max() < 0.05 and court_on[[0, 2]].min() > 0.85 and court_on[1] > 0.55, (court_off, court_on)
    u_on, u_off = float(on["unreachable_frac"]), float(off["unreachable_frac"])
    assert u_on < 0.25 * u_off and u_off > 0.1, (u_on, u_off)
    assert float(on["coverage"]) > float(off["coverage"]) + 0.1
    print(
        f"court walls {court_off} -> {court_on}; unreachable {u_off:.3f} -> {u_on:.3f}; "
        f"coverage {float(off['coverage']):.3f} -> {float(on['coverage']):.3f}"
    )
    # The other walls are flown as before.
    rest = np.setdiff1d(np.arange(8), walls)
    np.testing.assert_allclose(np.asarray(on["coverage_wall"])[rest], np.asarray(off["coverage_wall"])[rest], atol=0.02)
