"""Route planner, fault-visit planner and coverage metric vs shapely / networkx / hand-computed values."""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest
import shapely
from buildings import fixed_building
from shapely.geometry import LineString, Polygon
from wall_reference import wall_yaw_errors

from uavjax.core import phases
from uavjax.core.config import ConfigError, from_dict
from uavjax.guidance import planning, visits
from uavjax.mission import coverage
from uavjax.world import scene as sc

N_WORLDS = 64
CAM_A = dict(hfov=math.pi / 2, width=640, height=480)  # the brief's camera
CAM_B = dict(hfov=math.radians(60.0), width=256, height=192)  # uavjax.camera defaults


def vfov_of(cam):
    return 2 * math.atan(math.tan(cam["hfov"] / 2) * cam["height"] / cam["width"])


def gsd_head_on(cam, dist_m):
    return dist_m * 2 * math.tan(cam["hfov"] / 2) / cam["width"]


# Test-only: compile at LLVM -O0 (compiling, not running, dominates this file's time on CPU).
O0 = {"xla_backend_optimization_level": 0}
_sample = jax.jit(jax.vmap(sc.sample_scene, in_axes=(0, None)), static_argnums=1, compiler_options=O0)


@functools.cache
def _scenes(key: int, n: int, **kw):
    """Same as ``sc.sample_scenes``, compiled at -O0."""
    return _sample(jax.random.split(jax.random.PRNGKey(key), n), sc.SceneConfig(**kw))


def scenes(key=0, n=N_WORLDS, **kw):
    return _scenes(key, n, **kw)


def take(scn, idx):
    return jax.tree_util.tree_map(lambda x: x[jnp.asarray(idx)], scn)


def stack(items):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def footprint(scn, w) -> Polygon:
    return Polygon(np.asarray(scn.fp_xy_w[w])[np.asarray(scn.fp_mask[w])])


def np_tree(t):
    return jax.tree_util.tree_map(np.asarray, t)


# One compiled function per static configuration, shared by the tests (compiles dominate the run time).
_buffer_batch = jax.jit(
    jax.vmap(planning.buffer_footprint, in_axes=(0, 0, None, None, None)), static_argnums=(3, 4), compiler_options=O0
)
_plan_batch = jax.jit(jax.vmap(planning.plan_inspection, in_axes=(0, None, None, None)), compiler_options=O0)
_visits_batch = jax.jit(jax.vmap(visits.plan_fault_visits, in_axes=(0, None, 0, 0, 0)), compiler_options=O0)
_captures = jax.jit(
    jax.vmap(planning.nominal_captures, in_axes=(0, 0, None, None)), static_argnums=3, compiler_options=O0
)
FINE = dict(max_points=96 * 1024, max_columns=1024, unreachable=False)  # single captures, 5-10 cm grid
COARSE = dict(max_points=4096, max_columns=256, n_route_samples=256)  # whole routes, 0.5-1 m grid
_cov = jax.jit(functools.partial(coverage.coverage, **FINE))
_cov_batch = jax.jit(  # batched over worlds and cameras (hfov, vfov, max_gsd, width_px per world)
    jax.vmap(functools.partial(coverage.coverage, **COARSE), in_axes=(0, 0, 0, 0, 0, 0, None, 0, None, 0))
)
N_CAPTURES = 256


def _mixed_scenes():
    """64 random worlds of the default ranges: all shapes, U courts narrower than 2 buffers among them."""
    return scenes(0, N_WORLDS)


def _court_width(scn, w):
    """Width of a U world's court (inf for other shapes)."""
    if int(scn.shape[w]) != sc.SHAPES.index("U"):
        return math.inf
    xy = np.asarray(scn.fp_xy_w[w])
    return abs(xy[4, 0] - xy[5, 0])


def test_scene_mix_has_narrow_courts():
    scn = _mixed_scenes()
    widths = np.array([_court_width(scn, w) for w in range(N_WORLDS)])
    assert (widths < 2 * planning.RouteConfig().buffer_m).sum() >= 3
    assert set(np.asarray(scn.shape).tolist()) == {0, 1, 2, 3}


def _plan64(scn_list, cfg, vfov, pitch=0.0):
    """Plan single scenes through the compiled 64-world batch (padded with the first scene)."""
    items = list(scn_list) + [scn_list[0]] * (N_WORLDS - len(scn_list))
    return take(_plan_batch(stack(items), cfg, vfov, pitch), np.arange(len(scn_list)))


# ----------------------------------------------------------------------------- buffered footprint


@pytest.mark.parametrize("style", planning.CORNER_STYLES)
def test_buffer_matches_shapely(style):
    scn = _mixed_scenes()
    cp = 5
    for d in (4.0, 7.5):  # 7.5 m: arms thinner than the buffer, courts filled, overlapping joins
        poly, mask = np_tree(_buffer_batch(scn.fp_xy_w, scn.fp_mask, d, style, cp))
        assert poly.shape[1] == planning.buffer_size(style, cp)
        worst_area = worst_haus = 0.0
        for w in range(poly.shape[0]):
            mine = Polygon(poly[w][mask[w]])
            assert mine.is_valid, (style, d, w)
            ref = footprint(scn, w).buffer(d, join_style=planning.SHAPELY_JOIN[style], quad_segs=cp - 1)
            worst_area = max(worst_area, abs(mine.area - ref.area))
            worst_haus = max(worst_haus, shapely.hausdorff_distance(mine.exterior, ref.exterior, densify=0.05))
        assert worst_area < 0.01 and worst_haus < 0.01, (style, d, worst_area, worst_haus)


def test_buffer_round_vs_fine_arcs():
    """Round joins vs shapely with 64 segments per quarter circle.

    Chords of ``corner_points - 1`` per quarter circle lie between the circle of radius
    ``d`` and the one of radius ``d - sagitta``, so the buffer lies between the fine
    buffers at those two distances; the tolerance is their Hausdorff distance (the
    sagitta, or more where two corner arcs meet at a shallow angle over a narrow court).
    """
    scn = _mixed_scenes()
    d, cp = 4.0, 5
    poly, mask = np_tree(_buffer_batch(scn.fp_xy_w, scn.fp_mask, d, "round", cp))
    sagitta = d * (1 - math.cos((math.pi / 2) / (cp - 1) / 2))
    for w in range(poly.shape[0]):
        fp = footprint(scn, w)
        mine = Polygon(poly[w][mask[w]])
        outer = fp.buffer(d, join_style="round", quad_segs=64)
        inner = fp.buffer(d - sagitta, join_style="round", quad_segs=64)
        assert inner.buffer(-1e-3).within(mine) and mine.within(outer.buffer(1e-3)), w
        tol = shapely.hausdorff_distance(inner.exterior, outer.exterior, densify=0.05) + 1e-3
        assert tol >= sagitta
        assert shapely.hausdorff_distance(mine.exterior, outer.exterior, densify=0.05) <= tol, w
        assert 0.0 <= outer.area - mine.area <= outer.area - inner.area + 1e-3, w


# ----------------------------------------------------------------------------- inspection route


def _lap_reference(height, cfg, vfov, pitch):
    """Lap count and spacing derived by hand from the camera's vertical footprint."""
    d = cfg.buffer_m
    below = d * math.tan(pitch + vfov / 2)
    above = d * math.tan(vfov / 2 - pitch)
    step = (1 - cfg.overlap) * (below + above)
    top = max(height - above, cfg.min_alt_m)
    n = 1 + math.ceil((top - cfg.min_alt_m) / step - 1e-4)
    return min(n, cfg.max_laps), above, step


def _check_route_clearance(scn, route, cfg, w):
    """Every waypoint and flown leg keeps the buffer distance in the corner style's metric."""
    fp = footprint(scn, w)
    m = route.mask[w]
    pos = route.pos_w[w][m]
    d = cfg.buffer_m
    if cfg.corner_style == "manhattan":
        # L1 offset: the chamfer comes within d / sqrt(2) of a corner (Euclidean), never inside
        # the bevel buffer; straight parts keep the full Euclidean distance.
        keep_out = fp.buffer(d - 0.01, join_style="bevel")
        euclid_min = d / math.sqrt(2) - 1e-3
    else:
        theta = (math.pi / 2) / (cfg.corner_points - 1)
        tol = d * (1 - math.cos(theta / 2)) if cfg.corner_style == "round" else 0.0
        keep_out = fp.buffer(d - tol - 0.01, join_style="round", quad_segs=64)
        euclid_min = d - tol - 1e-3
    dist = shapely.distance(shapely.points(pos[:, :2]), fp)
    assert dist.min() >= euclid_min, (w, dist.min())
    legs = [
        LineString([a[:2], b[:2]])
        for a, b in zip(pos[:-1], pos[1:], strict=True)
        if np.linalg.norm(a[:2] - b[:2]) > 1e-6
    ]
    assert not any(shapely.intersects(legs, keep_out)), w
    return pos, fp


def _yaw_errors_on_straight(pos, yaw, fp):
    """Yaw error (deg) vs the direction to the nearest wall, at points whose nearest wall is unique."""
    err, margin, _ = wall_yaw_errors(pos, yaw, fp)
    straight = margin > 0.1
    return err[straight], straight


@pytest.mark.parametrize("style", planning.CORNER_STYLES)
def test_inspection_route(style):
    scn = _mixed_scenes() if style == "manhattan" else take(_mixed_scenes(), np.arange(40, 56))
    # The laps alone (each traces the shapely buffer); court passes: test_court.py.
    cfg = planning.RouteConfig(corner_style=style, court_pass=False)
    vfov, pitch = vfov_of(CAM_A), math.radians(5.0)
    route = np_tree(_plan_batch(scn, cfg, vfov, pitch))
    assert route.pos_w.shape == (scn.shape.shape[0], cfg.max_waypoints, 3)
    assert not route.overflow.any()
    n_straight = 0
    for w in range(scn.shape.shape[0]):
        m = route.mask[w]
        n = int(route.n[w])
        assert m.sum() == n and m[:n].all()
        ph = route.phase[w][m]
        assert ph[0] == phases.TAKEOFF and ph[-1] == phases.LAND and (np.diff(ph) >= 0).all()
        assert set(np.unique(ph)) == {phases.TAKEOFF, phases.INSPECT, phases.RETURN, phases.LAND}
        assert (route.phase[w][~m] == phases.DONE).all()
        pos, fp = _check_route_clearance(scn, route, cfg, w)
        home = np.asarray(scn.home_w[w])
        np.testing.assert_allclose(pos[0], [home[0], home[1], cfg.takeoff_alt_m], atol=1e-4)
        np.testing.assert_allclose(pos[-1], [home[0], home[1], cfg.land_alt_m], atol=1e-4)
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        assert steps.max() <= cfg.spacing_m + 1e-4

        # Laps: altitudes from the camera footprint; each lap traces the shapely buffer.
        cap = route.capture[w][m]
        alts, counts = np.unique(np.round(pos[cap, 2], 4), return_counts=True)
        alts = alts[counts >= 4]  # laps (climb waypoints between laps are single)
        n_ref, above, step = _lap_reference(float(scn.height_m[w]), cfg, vfov, pitch)
        assert len(alts) == n_ref == route.n_laps[w] and not route.laps_capped[w]
        assert abs(alts[0] - cfg.min_alt_m) < 1e-4
        assert alts[-1] + above >= float(scn.height_m[w]) - 1e-3
        assert (np.diff(alts) <= step + 1e-3).all()
        ref = fp.buffer(cfg.buffer_m, join_style=planning.SHAPELY_JOIN[style], quad_segs=cfg.corner_points - 1)
        for z in (alts[0], alts[-1]):
            lap = pos[cap & (np.abs(pos[:, 2] - z) < 1e-4)]
            ring = Polygon(lap[:, :2])
            assert shapely.hausdorff_distance(ring.exterior, ref.exterior, densify=0.05) < 0.01
            assert abs(ring.area - ref.area) < 0.01

        # Camera (body +x) faces the wall on straight segments.
        yaw = route.yaw_rad[w][m]
        err, straight = _yaw_errors_on_straight(pos[cap], yaw[cap], fp)
        n_straight += straight.sum()
        assert err.max() < 5.0, (w, err.max())
        # Away from corners every style keeps the full Euclidean stand-off.
        on_straight = shapely.distance(shapely.points(pos[cap][straight][:, :2]), fp)
        assert on_straight.min() >= cfg.buffer_m - 1e-3
    assert n_straight > 1000


def test_inspection_yaw_turns_smoothly():
    """Yaw turns in small steps along convex-corner arcs; it steps (<= 45 deg) only next to a
    waypoint with two distinct nearest wall points (a concave corner, or the notch over a
    filled narrow court), where it takes the mean direction."""
    scn = take(_mixed_scenes(), np.arange(40, 56))
    cfg = planning.RouteConfig(corner_style="round", spacing_m=1.0)
    route = np_tree(_plan_batch(scn, cfg, vfov_of(CAM_A), 0.0))
    chord_deg = 90.0 / (cfg.corner_points - 1)
    n_ties = 0
    for w in range(scn.shape.shape[0]):
        m = route.mask[w] & route.capture[w]
        pos, yaw = route.pos_w[w][m], np.unwrap(route.yaw_rad[w][m])
        jumps = np.degrees(np.abs(np.diff(yaw)))
        big = np.nonzero(jumps > chord_deg + 1.0)[0]
        if len(big) == 0:
            continue
        tie = _two_nearest_points(pos[:, :2], footprint(scn, w))
        for i in big:
            assert jumps[i] < 45.0 + 1e-2 and (tie[i] or tie[i + 1]), (w, i, jumps[i])
        n_ties += len(big)
    assert n_ties > 0


def _two_nearest_points(xy, fp: Polygon):
    """Whether each point has two distinct nearest points on the footprint boundary (1 mm)."""
    c = np.asarray(fp.exterior.coords)
    pts = shapely.points(xy)
    near, dist = [], []
    for i in range(len(c) - 1):
        e = LineString([c[i], c[i + 1]])
        dist.append(shapely.distance(pts, e))
        near.append(shapely.get_coordinates(shapely.shortest_line(pts, e)).reshape(-1, 2, 2)[:, 1])
    dist, near = np.stack(dist, 1), np.stack(near, 1)
    close = dist <= dist.min(axis=1, keepdims=True) + 1e-3
    out = np.zeros(len(xy), bool)
    for k in range(len(xy)):
        p = near[k][close[k]]
        out[k] = np.linalg.norm(p - p[0], axis=1).max() > 1e-2
    return out


def test_default_waypoints_fit_largest_scenes():
    big = dict(length_m=(40.0, 40.0), width_m=(40.0, 40.0), height_m=(30.0, 30.0), arm_frac=(0.3, 0.3))
    scn = scenes(4, N_WORLDS, **big)
    cfg = planning.RouteConfig()
    for cam in (CAM_A, CAM_B):
        route = _plan_batch(scn, cfg, vfov_of(cam), 0.0)
        assert not bool(route.overflow.any()), int(route.n.max())
        assert not bool(route.laps_capped.any())
    # A narrow camera needs more laps than max_laps on tall buildings: flagged.
    scn = take(_mixed_scenes(), np.arange(40, 56))
    cfg = planning.RouteConfig(corner_style="round")
    route = np_tree(_plan_batch(scn, cfg, math.radians(10.0), 0.0))
    for w in range(16):
        d, lap = cfg.buffer_m, (1 - cfg.overlap) * 2 * cfg.buffer_m * math.tan(math.radians(5.0))
        need = 1 + math.ceil((float(scn.height_m[w]) - d * math.tan(math.radians(5.0)) - cfg.min_alt_m) / lap - 1e-4)
        assert route.laps_capped[w] == (need > cfg.max_laps) and route.n_laps[w] == min(need, cfg.max_laps)
    assert route.laps_capped.any() and not route.laps_capped.all()
    dense = planning.RouteConfig(spacing_m=0.05)
    route = _plan_batch(scn, dense, vfov_of(CAM_A), 0.0)
    assert bool(route.overflow.all()) and (np.asarray(route.n) == dense.max_waypoints).all()
    assert np.asarray(route.mask).all()
    with pytest.raises(ConfigError, match="max_waypoints"):
        planning.assert_fits(route)


# ----------------------------------------------------------------------------- fault visits


def _naive_viewpoint(fp: Polygon, f_xy, s):
    """Nearest wall point + s * outward normal, with shapely."""
    coords = np.asarray(fp.exterior.coords)
    best = None
    for i in range(len(coords) - 1):
        e = LineString([coords[i], coords[i + 1]])
        dd = e.distance(shapely.Point(f_xy))
        if best is None or dd < best[0]:
            best = (dd, i, e)
    _, i, e = best
    near = np.asarray(e.interpolate(e.project(shapely.Point(f_xy))).coords[0])
    t = coords[i + 1] - coords[i]
    t = t / np.linalg.norm(t)
    return near + s * np.array([t[1], -t[0]])


def test_fault_visits_match_networkx():
    nf = 3
    scn = take(_mixed_scenes(), np.arange(8))
    key = jax.random.PRNGKey(7)
    noise = 0.3 * jax.random.normal(key, scn.crack_center_w.shape)
    faults = np.asarray(scn.crack_center_w + noise)
    fmask = np.ones((8, nf), bool)
    fmask[1, 2] = fmask[3, 0] = fmask[5, 1] = False
    cfg = planning.RouteConfig(max_faults=nf, corner_style="manhattan")  # exact in shapely (round uses chords)
    route = np_tree(_visits_batch(scn, cfg, jnp.asarray(faults), jnp.asarray(fmask), scn.home_w))
    d = s = cfg.buffer_m
    join = planning.SHAPELY_JOIN[cfg.corner_style]
    n_checked_vp = 0
    for w in range(8):
        m = route.mask[w]
        pos = route.pos_w[w][m]
        fi = route.fault_index[w][m]
        ph = route.phase[w][m]
        fp = footprint(scn, w)
        home = np.asarray(scn.home_w[w])
        assert not route.overflow[w] and not route.fault_skipped[w].any()
        assert ph[0] == phases.TAKEOFF and ph[-1] == phases.LAND and ph[-2] == phases.RETURN
        assert set(np.unique(ph[1:-2])) <= {phases.VISIT, phases.RETURN}
        stops = np.nonzero(fi >= 0)[0]
        assert sorted(fi[stops]) == sorted(np.nonzero(fmask[w])[0])
        np.testing.assert_allclose(route.hover_s[w][m][stops], cfg.hover_s)
        assert (route.hover_s[w][m][fi < 0] == 0).all()

        # Viewpoints: at the stand-off, facing the fault, at its height.
        for k in stops:
            f = faults[w, fi[k]]
            assert fp.buffer(s - 1e-3, join_style=join).disjoint(shapely.Point(pos[k, :2]))
            vec = f[:2] - pos[k, :2]
            yaw_err = (route.yaw_rad[w][m][k] - math.atan2(vec[1], vec[0]) + math.pi) % (2 * math.pi) - math.pi
            assert abs(yaw_err) < 1e-3
            assert abs(pos[k, 2] - max(f[2], cfg.min_alt_m)) < 1e-4
            naive = _naive_viewpoint(fp, f[:2], s)
            if fp.buffer(s - 1e-3, join_style=join).disjoint(shapely.Point(naive)):
                np.testing.assert_allclose(pos[k, :2], naive, atol=2e-3)
                n_checked_vp += 1

        # Flown legs stay out of the footprint (and out of the buffer, bar the 1 cm visibility margin).
        legs = [
            LineString([a[:2], b[:2]])
            for a, b in zip(pos[:-1], pos[1:], strict=True)
            if np.linalg.norm(a[:2] - b[:2]) > 1e-6
        ]
        assert not any(shapely.intersects(legs, fp))
        assert not any(shapely.intersects(legs, fp.buffer(d - 0.02, join_style=join)))
        assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() <= cfg.spacing_m + 1e-4

        # Reference visibility graph (shapely) and Dijkstra (networkx).
        obst = fp.buffer(min(d, s) - 0.01, join_style=join)
        ring = np.asarray(fp.buffer(d, join_style=join).exterior.coords)[:-1]
        nodes = [tuple(home[:2])] + [tuple(pos[k, :2]) for k in stops] + [tuple(p) for p in ring]
        g = nx.Graph()
        for i, a in enumerate(nodes):
            for j in range(i + 1, len(nodes)):
                b = nodes[j]
                if not LineString([a, b]).intersects(obst):
                    g.add_edge(i, j, weight=float(np.hypot(a[0] - b[0], a[1] - b[1])))
        bounds = [0, *stops, len(pos) - 2]  # take-off, viewpoints, the return point above home
        ends = [0, *range(1, len(stops) + 1), 0]
        for (i0, i1), (n0, n1) in zip(
            zip(bounds[:-1], bounds[1:], strict=True), zip(ends[:-1], ends[1:], strict=True), strict=True
        ):
            flown = np.linalg.norm(np.diff(pos[i0 : i1 + 1, :2], axis=0), axis=1).sum()
            ref = nx.dijkstra_path_length(g, n0, n1)
            assert abs(flown - ref) < 5e-3, (w, flown, ref)
            z = pos[i0 : i1 + 1, 2]
            along = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pos[i0 : i1 + 1, :2], axis=0), axis=1))])
            if along[-1] > 1e-3:  # climb linearly along the path (a zero-length leg is a vertical move)
                np.testing.assert_allclose(z, z[0] + (z[-1] - z[0]) * along / along[-1], atol=1e-3)

        # Visit order: no worse than the nearest-neighbour tour on the reference distances.
        zs = [cfg.takeoff_alt_m] + [pos[k, 2] for k in stops]
        dist = dict(nx.all_pairs_dijkstra_path_length(g))
        cost = lambda a, b: math.hypot(dist[a][b], zs[a] - zs[b])
        ours = sum(cost(a, b) for a, b in zip(ends[:-1], ends[1:], strict=True))
        left, cur, nn_cost = set(range(1, len(stops) + 1)), 0, 0.0
        while left:
            nxt = min(left, key=lambda j: cost(cur, j))
            nn_cost += cost(cur, nxt)
            left.remove(nxt)
            cur = nxt
        nn_cost += cost(cur, 0)
        assert ours <= nn_cost + 1e-3
    assert n_checked_vp >= 8


def test_tour_order_vs_brute_force():
    """Nearest neighbour + 2-opt vs the optimal closed tour (all permutations) on random points."""
    rng = np.random.default_rng(0)
    nf, trials = 6, 100
    order = jax.jit(jax.vmap(lambda c, a: visits.tour_order(c, a, nf * nf + 1)), compiler_options=O0)
    pts = rng.uniform(0.0, 50.0, (trials, nf + 1, 2))
    cost = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
    active = rng.uniform(size=(trials, nf)) < 0.8
    seq, k = np_tree(order(jnp.asarray(cost, jnp.float32), jnp.asarray(active)))
    optimal = 0
    for t in range(trials):
        tour = list(seq[t][: k[t] + 2])
        nodes = [int(i) + 1 for i in np.nonzero(active[t])[0]]
        assert tour[0] == 0 and tour[-1] == 0 and sorted(tour[1:-1]) == nodes
        length = lambda p: sum(cost[t][a, b] for a, b in zip(p[:-1], p[1:], strict=True))
        best = min(length([0, *p, 0]) for p in itertools.permutations(nodes))
        left, cur, nn = set(nodes), 0, [0]
        while left:
            cur = min(left, key=lambda j: cost[t][cur, j])
            left.remove(cur)
            nn.append(cur)
        assert best - 1e-3 <= length(tour) <= length([*nn, 0]) + 1e-3
        optimal += length(tour) <= best + 1e-3
    assert optimal >= 0.9 * trials, optimal


# ----------------------------------------------------------------------------- coverage


def _box_scene(shape, lx, ly, h, arm=0.4):
    return sc.sample_scene(jax.random.PRNGKey(11), fixed_building(shape, lx, ly, h, arm))


def _single(pos, yaw):
    return jnp.asarray([pos], jnp.float32), jnp.asarray([yaw], jnp.float32), jnp.ones(1, bool)


def test_coverage_single_capture_frustum_and_gsd_by_hand():
    scn = _box_scene("rect", 12.0, 8.0, 6.0)  # x in [-6, 6], y in [-4, 4]
    dist, hfov, vfov, width, grid = 3.0, math.radians(60), math.radians(40), 640, 0.05
    cam = (0.5, -4.0 - dist, 3.0)  # facing the y = -4 wall (+y)
    args = (*_single(cam, math.pi / 2), hfov, vfov, 0.0)
    out = _cov(scn, *args, 1e3, grid, width)
    w_m, h_m = 2 * dist * math.tan(hfov / 2), 2 * dist * math.tan(vfov / 2)
    # Counting cells: only cells cut by the frustum outline can be wrong.
    tol = 2 * (w_m + h_m) * grid + 4 * grid**2
    assert abs(float(out["seen_area_m2"]) - w_m * h_m) < tol
    assert abs(float(out["wall_area_m2"]) - 40.0 * 6.0) < 1e-3
    assert not bool(out["overflow"])

    # GSD limit: on a frontal wall GSD = range^2 * pix / dist, so the sharp part is a disc.
    pix = 2 * math.tan(hfov / 2) / width
    radius = 1.0
    max_gsd = (radius**2 + dist**2) * pix / dist
    out = _cov(scn, *args, max_gsd, grid, width)
    tol = 2 * math.pi * radius * grid + 4 * grid**2
    assert abs(float(out["seen_area_m2"]) - math.pi * radius**2) < tol


def test_coverage_occlusion_by_hand():
    # L: local (0,0) (20,0) (20,8) (8,8) (8,20) (0,20), shifted by (-10, -10); height 4.
    scn = _box_scene("L", 20.0, 20.0, 4.0, arm=0.4)
    local = np.array([[0, 0], [20, 0], [20, 8], [8, 8], [8, 20], [0, 20]]) - 10.0
    np.testing.assert_allclose(np.asarray(scn.fp_xy_w[:6]), local, atol=1e-4)
    cam = (30.0 - 10, 4.0 - 10, 2.0)
    out = _cov(scn, *_single(cam, math.pi), math.radians(100), math.radians(90), 0.0, 1e3, 0.1, 640)
    # Seen: the arm's end face (8 m), and the x = 8 inner wall above y* = 4 + 4 * 22 / 10 = 12.8 (the
    # rest is hidden behind the arm); every other wall faces away.
    want = (8.0 + (20.0 - 12.8)) * 4.0
    assert abs(float(out["seen_area_m2"]) - want) < 4.0 * 0.1 + 1e-3


def _route_captures(routes, cfgs, speed=2.0):
    return _captures(routes, config_stack(cfgs), speed, N_CAPTURES)


def config_stack(cfgs):
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs, jnp.float32), *cfgs)


def test_route_coverage_on_rectangle():
    """Default capture interval: coverage >= 0.9 at 2 m/s for both cameras; 10 s leaves gaps."""
    scn = _box_scene("rect", 20.0, 12.0, 10.0)
    cfg = planning.RouteConfig()
    cases = [(CAM_A, cfg.capture_interval_s), (CAM_A, 10.0), (CAM_B, cfg.capture_interval_s), (CAM_B, 10.0)]
    route_a, route_b = (take(_plan64([scn], cfg, vfov_of(cam)), 0) for cam in (CAM_A, CAM_B))
    routes = [route_a, route_a, route_b, route_b]
    cfgs = [cfg.replace(capture_interval_s=iv) for _, iv in cases]
    pos, yaw, mask, over = _route_captures(stack(routes), cfgs)
    assert not np.asarray(over).any()
    for i, (r, c) in enumerate(zip(routes, cfgs, strict=True)):
        # Capture count = capture-path length / (speed * interval), rounded up.
        r = np_tree(r)
        legs = r.capture[:-1] & r.capture[1:] & r.mask[1:]
        length = np.linalg.norm(np.diff(r.pos_w, axis=0), axis=1)[legs].sum()
        assert int(mask[i].sum()) == math.ceil(length / (2.0 * c.capture_interval_s))
    cams = [cam for cam, _ in cases]
    out = np_tree(
        _cov_batch(
            stack([scn] * 4),
            pos,
            yaw,
            mask,
            jnp.array([c["hfov"] for c in cams]),
            jnp.array([vfov_of(c) for c in cams]),
            0.0,
            jnp.array([1.5 * gsd_head_on(c, cfg.buffer_m) for c in cams]),
            0.5,
            jnp.array([float(c["width"]) for c in cams]),
        )
    )
    assert not out["overflow"].any()
    assert (out["unreachable_frac"] == 0.0).all()
    cov = out["coverage"]
    assert cov[0] >= 0.9 and cov[2] >= 0.9, cov
    assert cov[1] < 0.6 and cov[3] < 0.6, cov  # the paper's 10 s interval leaves gaps at 2 m/s


def test_unreachable_narrow_u_court():
    # U 20 x 20, arms 9 m: court 2 m wide (< 2 buffers, filled by the buffer), 11 m deep; height 6.
    # Also: the same U with 4 m arms (12 m court, wider than 2 buffers): everything reachable.
    narrow = _box_scene("U", 20.0, 20.0, 6.0, arm=0.45)
    wide = _box_scene("U", 20.0, 20.0, 6.0, arm=0.2)
    cam = CAM_A
    pix = 2 * math.tan(cam["hfov"] / 2) / cam["width"]
    max_gsd = 0.015
    none = (jnp.zeros((4, N_CAPTURES, 3)), jnp.zeros((4, N_CAPTURES)), jnp.zeros((4, N_CAPTURES), bool))
    out = np_tree(
        _cov_batch(
            stack([narrow, wide, narrow, wide]),
            *none,
            jnp.full(4, cam["hfov"]),
            jnp.full(4, vfov_of(cam)),
            0.0,
            jnp.full(4, max_gsd),
            0.5,
            jnp.full(4, float(cam["width"])),
        )
    )
    court_w, depth, h = 2.0, 11.0, 6.0
    wall_area = (80.0 + 2 * depth) * h
    assert abs(out["wall_area_m2"][0] - wall_area) < 1e-2
    assert (out["seen_area_m2"] == 0.0).all() and not out["overflow"].any()
    # Any view into the court passes its mouth, so a wall point t m deep is >= t m away and needs
    # t * pix <= max_gsd: the bottom and the side walls deeper than max_gsd / pix are out of reach.
    reach = max_gsd / pix
    lo = (court_w + 2 * (depth - reach)) * h
    hi = (court_w + 2 * depth) * h
    frac = out["unreachable_frac"][0]
    assert lo / wall_area - 0.01 <= frac <= hi / wall_area + 0.01, (frac, lo / wall_area, hi / wall_area)
    # Wide court: only strips next to its two concave corners are out of reach. The nearest route
    # point to a wall point s m from such a corner is the lap's corner vertex (d, d) away from the
    # corner: GSD = ((d - s)^2 + d^2) * pix / d <= max_gsd holds for s >= s*.
    d = planning.RouteConfig().buffer_m
    s_star = d - math.sqrt(max_gsd * d / pix - d * d)
    wide_area = (80.0 + 2 * 16.0) * h
    assert abs(out["unreachable_frac"][1] * wide_area - 4 * s_star * h) <= 4 * 0.5 * h + 1e-3
    assert out["unreachable_frac"][1] > 0.0


def test_coverage_vmaps_over_worlds():
    scn = _mixed_scenes()
    cfg = planning.RouteConfig()
    vfov = vfov_of(CAM_B)
    all_routes = _plan_batch(scn, cfg, vfov, 0.0)
    n = np.asarray(all_routes.n)
    # The four shortest routes (they fit N_CAPTURES); one of them a U, L or T.
    shortest = np.argsort(n)
    concave = [int(w) for w in shortest if int(scn.shape[w]) != 0][0]
    idx = np.array([*[int(w) for w in shortest if int(w) != concave][:3], concave])
    routes = take(all_routes, idx)
    pos, yaw, mask, over = _route_captures(routes, [cfg] * 4)
    args = (jnp.full(4, CAM_B["hfov"]), jnp.full(4, vfov), 0.0, jnp.full(4, 1.5 * gsd_head_on(CAM_B, 4.0)))
    out = np_tree(_cov_batch(take(scn, idx), pos, yaw, mask, *args, 1.0, jnp.full(4, 256.0)))
    assert out["coverage"].shape == (4,)
    assert not out["overflow"].any() and not np.asarray(over).any()
    assert (out["coverage"] > 0.7).all(), out["coverage"]
    assert (out["coverage"] <= 1.0 - out["unreachable_frac"] + 1e-6).all()
    assert out["unreachable_frac"][3] > 0.0  # the strips next to concave corners (see the U test)


# ----------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "data, field",
    [
        ({"buffer_m": 0.0}, "buffer_m"),
        ({"buffer_m": -2.0}, "buffer_m"),
        ({"capture_interval_s": 0.0}, "capture_interval_s"),
        ({"corner_style": "hex"}, "corner_style"),
        ({"capture_mode": "sometimes"}, "capture_mode"),
        ({"overlap": 0.95}, "overlap"),
        ({"spacing_m": 0.0}, "spacing_m"),
        ({"corner_points": 1}, "corner_points"),
        ({"bogus": 1.0}, "bogus"),
    ],
)
def test_bad_config_raises(data, field):
    with pytest.raises(ConfigError, match=field):
        from_dict(planning.RouteConfig, data, "route")
    if field != "bogus":
        with pytest.raises(ConfigError, match=f"route.{field}"):
            from_dict(planning.RouteConfig, data, "route")


def test_bad_inputs_raise():
    scn = sc.world_slice(_mixed_scenes(), 0)
    with pytest.raises(ConfigError, match="buffer_m"):
        from_dict(planning.RouteConfig, {"buffer_m": -1.0}, "route")
    with pytest.raises(ConfigError, match="capture_interval_s"):
        planning.RouteConfig(capture_interval_s=0.0).check()
    with pytest.raises(ConfigError, match="corner_style"):
        planning.buffer_footprint(scn.fp_xy_w, scn.fp_mask, 4.0, "hex")
    with pytest.raises(ConfigError, match="vfov_rad"):
        planning.plan_inspection(scn, planning.RouteConfig(), 0.0, 0.0)
    with pytest.raises(ConfigError, match="mount_pitch_rad"):
        planning.plan_inspection(scn, planning.RouteConfig(), 1.2, 1.2)
    with pytest.raises(ConfigError, match="max_faults"):
        visits.plan_fault_visits(
            scn, planning.RouteConfig(max_faults=4), jnp.zeros((3, 3)), jnp.ones(3, bool), scn.home_w
        )
