"""One flight whose fixed buffers are all too small, sized by :mod:`uavjax.mission.sizing`: a U block
whose 4-m court the stand-off buffer bridges (its court is flown into), 8 capture slots for the
inspection's ~60 captures, and six cracks for 2 fault slots (the slots grow after the inspection,
every fault is reported and visited). Nothing is dropped and nothing is counted as left out. One
world, one compiled mission: the claims share the flight."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.core.config import broadcast
from uavjax.guidance import planning
from uavjax.mission import coverage, hooks, pipeline, settings, sizing
from uavjax.perception import localise
from uavjax.world.scene import SHAPES, sample_scenes

TIGHT_U = {
    "sim": {"max_time_s": 300.0, "physics": "analytic"},
    # 12 x 10 m, arms 0.33 of the length: the court is 4.1 m wide, under two 4-m stand-offs.
    "scene": {
        "length_m": [12.0, 12.0],
        "width_m": [10.0, 10.0],
        "height_m": [5.0, 5.0],
        "arm_frac": [0.33, 0.33],
        "shape_probs": [1.0 if s == "U" else 0.0 for s in SHAPES],
        "offset_m": 0.0,
        "n_cracks": 6,
    },
    "camera": {"width_px": 128, "height_px": 96},
    # 8 capture slots: far fewer than the inspection's ~60 captures (the sizing raises them).
    "mission": {"classifier": "truth_mask", "nav_source": "truth", "max_captures": 8, "coverage_max_gsd_m": 0.08},
    # 2 fault slots: fewer than the clusters the true crack mask gives for six cracks.
    "route": {"max_faults": 2},
}


@pytest.fixture(scope="module")
def flown():
    cfg = settings.from_mapping(TIGHT_U)
    scenes = sample_scenes(jax.random.key(2), cfg.scene, 1)
    fitted, report = sizing.fit(cfg, sizing.world_needs(cfg, broadcast(cfg, 1), scenes))
    mission = pipeline.Mission(fitted)
    params = mission.resolve(broadcast(fitted, 1))  # the detection rule the flight used
    m, out = mission.run_with_traces(params, scenes, jax.random.key(3))
    return cfg, fitted, report, scenes, params, m, out


def test_capture_buffer_sized_from_the_horizon_drops_nothing(flown):
    cfg, fitted, report, _, _, m, _ = flown
    # One capture per 2-s interval over the 300-s horizon (150 camera ticks) bounds the buffer,
    # rounded up to the sizing's quantum of 32 slots.
    assert cfg.route.capture_mode == "time" and cfg.route.capture_interval_s == 2.0
    assert report["buffers"]["mission.max_captures"]["need"] == 150
    assert fitted.mission.max_captures == 160
    assert m["n_captures"][0] > cfg.mission.max_captures  # the old buffer would have dropped some
    for col in sizing.OVERFLOW_COLUMNS:
        assert np.all(m[col] == 0), col
    assert sizing.overflow_counts(m) == dict.fromkeys([*sizing.OVERFLOW_COLUMNS, "unfinished"], 0)


def test_court_pass_flies_safely_and_sees_the_court(flown):
    _, fitted, _, scenes, _, m, _ = flown
    s0 = jax.tree_util.tree_map(lambda x: x[0], scenes)
    c = planning.court(s0.fp_xy_w, s0.fp_mask, fitted.route.buffer_m, fitted.route.court_min_standoff_m)
    assert bool(c["ok"]) and 2.0 <= float(c["standoff_m"]) < 2.1
    assert m["finished"][0] and not m["diverged"][0]
    assert m["collisions"][0] == 0
    # ~2 m from the court walls, under an avoidance threshold of 3 x 2.04 / 4 = 1.53 m there: the
    # hull (0.35 m) keeps well over a metre of clearance, on the laps and on the fault visits.
    assert m["min_clearance_m"][0] > 1.3, m["min_clearance_m"]
    walls = np.asarray(c["walls"])
    court = np.array([m["coverage_wall"][0][w] for w in walls])
    assert court.min() > 0.5, court
    # The wall no viewpoint of the route sees sharply: with the pass a fraction of what it is without.
    hfov, vfov, pitch = (float(x[0]) for x in hooks.camera_angles(broadcast(fitted, 1)))
    none = (jnp.zeros((1, 3)), jnp.zeros(1), jnp.zeros(1, bool))

    def unreachable(rc):
        mc = fitted.mission
        args = (*none, hfov, vfov, pitch, mc.coverage_max_gsd_m, mc.coverage_grid_m)
        return float(_coverage(s0, *args, width_px=fitted.camera.width_px, route_cfg=rc)["unreachable_frac"])

    without, with_pass = unreachable(fitted.route.replace(court_pass=False)), unreachable(fitted.route)
    np.testing.assert_allclose(m["unreachable_frac"][0], with_pass, rtol=1e-5)
    assert with_pass < 0.4 * without, (with_pass, without)


_coverage = jax.jit(coverage.coverage, static_argnames=("width_px",))


def test_every_qualifying_cluster_gets_a_slot_and_a_visit(flown):
    _, fitted, _, _, _, m, out = flown
    assert fitted.route.max_faults == 2
    n = int(m["n_faults"][0])
    assert n > fitted.route.max_faults
    assert np.asarray(out.faults).shape[1] == sizing.FAULT_QUANTUM  # grown to the quantum, not to the limit
    # The visit flight flies to a viewpoint of every reported fault.
    visited = set(np.asarray(out.visits.fault_index)[0].tolist()) - {-1}
    skipped = set(np.nonzero(np.asarray(out.visits.fault_skipped)[0])[0].tolist())
    assert visited | skipped == set(range(n)) and not skipped
    assert int(np.sum(np.asarray(out.caps2.mask)[0])) >= n


def test_the_configured_slots_alone_would_have_left_faults_out(flown):
    """The same captures clustered into the configured 2 slots: the rest counted as left out, and the
    two kept are the best supported of the grown list."""
    _, fitted, _, _, params, m, out = flown
    centers, _ = hooks.tile_centers(fitted, hooks.tile_size(fitted, None))
    c = jax.tree_util.tree_map(lambda x: x[0], out.caps1)
    p0 = jax.tree_util.tree_map(lambda x: x[0], params)
    s0 = jax.tree_util.tree_map(lambda x: x[0], out.scenes)
    pts, w = localise.detection_points(p0.localise, p0.camera, s0, c.probs, c.est_pos_w, c.est_quat, c.mask, centers)
    lc = p0.localise
    args = (pts, w, lc.cluster_radius_m)
    kw = dict(min_captures=lc.min_captures, points_per_capture=c.probs.shape[1])
    f2, _, _, mask2, w2, dropped2 = localise.cluster(*args, 2, lc.min_votes, **kw)
    f16, _, _, mask16, w16, dropped16 = localise.cluster(*args, sizing.FAULT_QUANTUM, lc.min_votes, **kw)
    n = int(m["n_faults"][0])
    assert int(dropped16) == 0 and int(np.sum(mask16)) == n
    assert int(dropped2) == n - 2 and bool(np.all(mask2))
    np.testing.assert_allclose(np.asarray(f16), np.asarray(out.faults)[0], atol=1e-5)
    kept = np.sort(np.asarray(w2))
    np.testing.assert_allclose(kept, np.sort(np.asarray(w16)[np.asarray(mask16)])[-2:], rtol=1e-6)
