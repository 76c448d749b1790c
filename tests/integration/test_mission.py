"""The two-phase mission end to end on a batch of worlds (route, captures, localisation, visits)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shapely.geometry import Polygon
from wall_reference import wall_yaw_errors

from uavjax.core import phases, rotation
from uavjax.core.config import broadcast
from uavjax.experiments import rule
from uavjax.mission import coverage, hooks, pipeline, settings
from uavjax.perception import localise
from uavjax.sensing import camera
from uavjax.world.scene import SHAPES, sample_scenes

# 32 worlds keep the suite within the 2-core CI budget; UAVJAX_TEST_WORLDS=256 for a full check.
N_WORLDS = int(__import__("os").environ.get("UAVJAX_TEST_WORLDS", "32"))
N_EMPTY = 8
SMALL = {
    # The analytic body: this module checks the mission around the physics, and its 32 worlds fly
    # in ~0.4x MJX's time with the same counts, recall and coverage, mission time within 0.06 s
    # (MJX flies the built-in default in test_default_closed_loop.py).
    "sim": {"max_time_s": 240.0, "physics": "analytic"},
    # The default sweep's buildings (uavjax/default_sweep.toml).
    "scene": {"length_m": [8.0, 12.0], "width_m": [8.0, 12.0], "height_m": [4.0, 6.0], "n_cracks": 2},
    # 128 px wide at 60 deg: 36 mm/px at the 4 m stand-off (x2 at the image edge, oblique), so
    # coverage counts cells seen at up to 80 mm/px here; test_coverage_at_the_default_camera
    # re-counts the same capture poses for the default 384 x 288 camera (same 4:3 field of view,
    # so the same laps and the same flight).
    "camera": {"width_px": 128, "height_px": 96},
    "mission": {"classifier": "truth_mask", "nav_source": "truth", "max_captures": 96, "coverage_max_gsd_m": 0.08},
    "route": {"max_waypoints": 512, "max_faults": 8},
}


@pytest.fixture(scope="module")
def truth_run():
    """Perfect estimation (truth switch) and the CNN replaced by the true crack mask."""
    cfg = settings.from_mapping(SMALL)
    scenes = sample_scenes(jax.random.key(3), cfg.scene, N_WORLDS)
    # The first 8 worlds have no cracks at all.
    scenes = scenes.replace(crack_mask=scenes.crack_mask.at[:N_EMPTY].set(False))
    params = broadcast(cfg, N_WORLDS)
    mission = pipeline.Mission(cfg)
    metrics, out = mission.run_with_traces(params, scenes, jax.random.key(4))
    _SIGNATURES_ADDED["truth_run"] = mission.flight.n_compiled
    _SEGMENTS_FLOWN["truth_run"] = sorted(mission.flight.segments_flown)
    return cfg, scenes, metrics, out


_SIGNATURES_ADDED: dict[str, int] = {}
_SEGMENTS_FLOWN: dict[str, list[tuple[int, bool]]] = {}


def test_both_phases_complete_without_collisions(truth_run):
    cfg, scenes, m, out = truth_run
    assert not m["diverged"].any()
    assert m["finished"].all(), np.nonzero(~m["finished"])
    assert m["collisions"].sum() == 0
    assert m["min_clearance_m"].min() > 0.5
    assert m["home_error_m"].max() < 0.5
    # Mission time is the flown time of both flights, phase by phase.
    flown = sum(m[f"time_{name}_s"] for name in phases.PHASE_NAMES)
    np.testing.assert_allclose(m["mission_time_s"], flown, atol=0.5)  # float32 sums of 0.02-s ticks
    assert (m["inspection_time_s"] < m["mission_time_s"]).all()
    # Every world that reported faults flew to them (a world whose cracks all lie on walls no capture
    # saw, e.g. in a U court, reports none and flies no visit).
    has = m["n_faults"] > 0
    assert has[N_EMPTY:].mean() > 0.9 and (m["time_visit_s"][has] > 0).all()
    assert (m["time_visit_s"][~has] == 0).all()
    assert not m["capture_overflow"].any() and not m["route_overflow"].any()
    # No obstacles here: the building alone never engages the (default, paper's) avoidance law in
    # flight, inspection laps and fault visits alike (the buffer exceeds its 3 m threshold).
    assert cfg.avoid.law == "paper" and m["avoid_engagements"].sum() == 0, np.nonzero(m["avoid_engagements"])


def test_both_flights_share_one_compiled_rollout(truth_run):
    """The fault-visit flight reuses the inspection flight's compiled rollouts: the truth run adds one
    signature to the jitted rollouts of its config per batch size it flies (a weak-typed, replicated
    prepared state made it compile twice, about 100 s more per mission program on a 2-core CPU; so
    did uncommitted route arrays beside committed visit arrays). Both flights start at full width
    and, on a CPU, as finished worlds leave the batch (``sim.shrink_min_worlds``), fly on in halves
    of it (32 worlds: 16, then 8), one signature each."""
    assert truth_run[2]["time_visit_s"].max() > 0  # the second flight flew
    assert _SEGMENTS_FLOWN["truth_run"][-1] == (N_WORLDS, False)
    assert _SIGNATURES_ADDED["truth_run"] == len(_SEGMENTS_FLOWN["truth_run"])


def test_coverage_is_bounded_by_the_reachable_wall(truth_run):
    """The seen reachable area is part of the seen area, and what the captures saw beyond it lies in
    the unreachable share: cov_reach * reach <= coverage <= cov_reach * reach + unreachable. Laps
    spaced for 30 % image overlap see most of the reachable wall."""
    _, _, m, _ = truth_run
    reach = 1.0 - m["unreachable_frac"]
    seen_reach = m["coverage_reachable"] * reach
    assert np.all(seen_reach <= m["coverage"] + 1e-5)
    assert np.all(m["coverage"] <= seen_reach + m["unreachable_frac"] + 1e-5)
    assert np.median(m["coverage_reachable"]) > 0.7, m["coverage_reachable"]


def _default_camera_coverage(cfg, scenes, caps, every: int = 1):
    """Coverage of the flown captures (true poses) for the default camera and coverage threshold."""
    cam, d = camera.CameraConfig(), settings.from_mapping({}).mission
    hfov, vfov = jnp.deg2rad(cam.hfov_deg), hooks.vfov_rad(cam)
    assert abs(float(vfov) - float(hooks.vfov_rad(cfg.camera))) < 1e-6  # same laps as the flight

    def one(scene, c):
        keep = c.mask & (jnp.arange(c.mask.shape[0]) % every == 0)
        yaw = jax.vmap(rotation.yaw_of)(c.true_quat)
        return coverage.coverage(
            scene,
            c.true_pos_w,
            yaw,
            keep,
            hfov,
            vfov,
            0.0,
            d.coverage_max_gsd_m,
            d.coverage_grid_m,
            cam.width_px,
            route_cfg=cfg.route,
        )

    return {k: np.asarray(v) for k, v in jax.jit(jax.vmap(one))(scenes, caps).items()}


def test_coverage_at_the_default_camera(truth_run):
    """Default camera (384 x 288, 60 deg) and threshold (25 mm/px) on the flown capture poses: the
    median world covers >= 90% of its wall area, rectangles all but completely; L/T/U lose the
    strips next to concave corners, and U courts narrower than twice the buffer are unreachable
    from the buffered laps (counted in the wall area, reported as unreachable_frac). The paper's
    10 s interval (every 5th capture of the 2 s schedule: the same flight) covers less."""
    cfg, scenes, _, out = truth_run
    c2 = _default_camera_coverage(cfg, scenes, out.caps1)
    c10 = _default_camera_coverage(cfg, scenes, out.caps1, every=5)
    shape = np.asarray(scenes.shape)
    for k, name in enumerate(SHAPES):
        sel = shape == k
        if sel.any():
            med = {k: np.median(c2[k][sel]) for k in ("coverage", "coverage_reachable", "unreachable_frac")}
            print(
                f"{name:>5} n {sel.sum():3d}: coverage median {med['coverage']:.3f} min "
                f"{c2['coverage'][sel].min():.3f}, reachable walls {med['coverage_reachable']:.3f}, "
                f"unreachable {med['unreachable_frac']:.3f}; at 10 s {np.median(c10['coverage'][sel]):.3f}"
            )
    med2, med10 = np.median(c2["coverage"]), np.median(c10["coverage"])
    print(
        f"all: coverage median {med2:.3f} (reachable walls {np.median(c2['coverage_reachable']):.3f}); "
        f"paper's 10 s interval {med10:.3f} ({med2 - med10:.3f} lower)"
    )
    assert med2 >= 0.9
    assert np.median(c2["coverage_reachable"]) >= 0.95
    assert np.min(c2["coverage"][shape == 0]) >= 0.97
    assert med10 < med2 - 0.1
    assert not c2["overflow"].any()


def test_flown_capture_yaw_faces_the_wall_on_straight_segments(truth_run):
    """Inspection captures on the laps (within 0.5 m of the stand-off) whose nearest wall is unique
    by > 1 m (away from corners, where the planned yaw turns) were taken with the camera (body +x,
    TRUE yaw) within 5 deg of the direction to that wall (shapely)."""
    cfg, scenes, _, out = truth_run
    c = jax.tree_util.tree_map(np.asarray, out.caps1)
    errs, margins, offs = [], [], []
    for w in range(N_WORLDS):
        fp = Polygon(np.asarray(scenes.fp_xy_w[w])[np.asarray(scenes.fp_mask[w])])
        yaw = np.asarray(jax.vmap(rotation.yaw_of)(c.true_quat[w][c.mask[w]]))
        err, margin, dist = wall_yaw_errors(c.true_pos_w[w][c.mask[w]], yaw, fp)
        errs.append(err)
        margins.append(margin)
        offs.append(np.abs(dist - cfg.route.buffer_m))
    err, margin, off = (np.concatenate(x) for x in (errs, margins, offs))
    for m_min in (0.1, 0.5, 1.0, 2.0):
        e = err[(margin > m_min) & (off < 0.5)]
        print(
            f"flown capture yaw error, nearest wall unique by > {m_min} m, on the laps: n {e.size}, "
            f"median {np.median(e):.2f} deg, p99 {np.percentile(e, 99):.2f}, max {e.max():.2f}"
        )
    sel = (margin > 1.0) & (off < 0.5)
    assert sel.sum() > 5 * N_WORLDS and err[sel].max() < 5.0


def test_wall_projection_error_below_pixel_bound(truth_run):
    """With true poses and the true mask, a wall-projected detection lies on the wall inside
    its tile's footprint: the error to the crack polyline is at most the tile's half-diagonal
    on the wall plus the clustering spread. At stand-off r and focal length f (px), a tile of
    t px spans t r / f m; the bound is sqrt(2)/2 t r_max / f + cluster_radius (r_max: 2 buffer
    for oblique views). The median must also stay below one tile footprint."""
    cfg, _, m, _ = truth_run
    f = float(camera.focal_px(cfg.camera))
    tile_m = 32 * cfg.route.buffer_m / f
    bound = 0.5 * np.sqrt(2) * 32 * 2 * cfg.route.buffer_m / f + cfg.localise.cluster_radius_m
    err = m["loc_err_median_m"][N_EMPTY:]
    assert np.isfinite(err).mean() > 0.9
    assert np.nanmax(m["loc_err_max_m"]) < bound
    assert np.nanmedian(err) < tile_m
    # Cracks on wall strips no capture saw sharply cannot be found (coverage < 1 here).
    assert np.nanmean(m["recall"][N_EMPTY:]) > 0.75
    print(
        f"truth-mask recall {np.nanmean(m['recall'][N_EMPTY:]):.3f}, wall-projection median error "
        f"{np.nanmedian(err):.3f} m (bound {bound:.2f} m, tile {tile_m:.2f} m)"
    )


def test_drone_position_error_is_about_the_standoff(truth_run):
    """The paper's method reports where the UAV was: about the stand-off from the wall."""
    cfg, scenes, m, out = truth_run
    centers = jnp.asarray(np.zeros((1, 2)))
    lc = cfg.localise.replace(method="drone_position")
    c = out.caps1

    def one(scene, probs, pos, quat, mask):
        pts, w = localise.detection_points(lc, cfg.camera, scene, probs, pos, quat, mask, centers)
        return localise.cluster(pts, w, cfg.localise.cluster_radius_m, cfg.route.max_faults, 1.0)

    probs = jnp.max(jnp.asarray(c.probs), axis=1, keepdims=True)
    faults, _, _, fmask, _, _ = jax.vmap(one)(scenes, probs, c.est_pos_w, c.est_quat, c.mask)
    dist = jax.vmap(localise.fault_crack_distances)(scenes, faults)
    res = localise.match_metrics(
        np.asarray(dist), np.asarray(fmask), np.asarray(scenes.crack_mask), np.full(N_WORLDS, 2.0 * cfg.route.buffer_m)
    )
    med = np.nanmedian(res["loc_err_median_m"])
    assert abs(med - cfg.route.buffer_m) < 1.5, med
    # The mission scores the other method from the same captures beside the configured one.
    assert cfg.localise.method == "wall_projection"
    med_col = np.nanmedian(m["loc_err_median_m_drone_position"])
    assert abs(med_col - cfg.route.buffer_m) < 1.5, med_col
    assert np.nanmean(m["recall_drone_position"][N_EMPTY:]) > 0.75


def test_world_without_cracks_reports_nothing_under_the_truth_mask(truth_run):
    """The truth-mask classifier fires only on crack pixels: a world without cracks reports no fault
    at all (so none is flown to), and its recall is undefined rather than 0."""
    _, _, m, out = truth_run
    assert np.all(m["n_faults"][:N_EMPTY] == 0) and np.all(m["false_alarms"][:N_EMPTY] == 0)
    assert not np.asarray(out.fault_mask)[:N_EMPTY].any()
    assert np.all(np.isnan(m["recall"][:N_EMPTY]))


def test_stored_captures_localise_again_as_flown_and_support_prunes_monotonically(truth_run):
    """`uavjax cnn rule` scores rules on stored captures: re-localising them under the flight's rule
    gives the flight's faults, and a stricter support rule only removes faults."""
    cfg, scenes, m, out = truth_run
    mission = pipeline.Mission(cfg)
    params = broadcast(cfg, N_WORLDS)
    faults, fmask, dist = mission.faults_from(params, out.scenes, out.caps1)
    np.testing.assert_array_equal(fmask, out.fault_mask)
    np.testing.assert_array_equal(
        np.where(fmask[..., None], faults, 0), np.where(out.fault_mask[..., None], out.faults, 0)
    )
    np.testing.assert_array_equal(dist, out.dist_fc)
    counts = []
    for votes in (1.0, 2.0, 4.0):
        p = params.replace(localise=params.localise.replace(min_votes=jnp.full(N_WORLDS, votes)))
        counts.append(np.asarray(mission.faults_from(p, out.scenes, out.caps1)[1]).sum(1))
    assert (counts[1] <= counts[0]).all() and (counts[2] <= counts[1]).all()
    assert counts[2].sum() < counts[0].sum()  # the truth mask's single-tile edges are real support


def test_rule_table_rows_are_the_missions_own_columns(truth_run):
    """`uavjax cnn rule`'s table, scored on the flight's stored captures, has the mission's
    (pre-revisit) false alarms and recall in the row of the rule the mission flew under."""
    cfg, scenes, m, out = truth_run
    chunks = [dict(params=broadcast(cfg, N_WORLDS), scenes=out.scenes, caps=out.caps1)]
    table = rule.rule_table(cfg, chunks, [""], [localise.FALLBACK_RULE, (0.5, 2.0, 2.0)], progress=False)
    flown = table.iloc[0]  # the truth_mask classifier's rule is the fallback
    assert flown.false_alarms_per_world == np.mean(m["false_alarms"])
    assert flown.recall == np.nanmean(m["recall"])
    assert flown.n_worlds == N_WORLDS and flown.n_worlds_with_cracks == N_WORLDS - N_EMPTY
