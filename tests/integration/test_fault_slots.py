"""More qualifying fault clusters than ``route.max_faults`` slots: the slots grow after the inspection,
every fault is reported and visited, and nothing is counted as left out."""

import jax
import numpy as np
import pytest
from buildings import fixed_building

from uavjax.core.config import broadcast
from uavjax.mission import hooks, pipeline, settings, sizing
from uavjax.perception import localise
from uavjax.world.scene import sample_scenes

# Six cracks on a 10 x 8 x 4 m block, seen by the true crack mask: more clusters than 2 slots.
SIX_CRACKS = {
    "sim": {"max_time_s": 300.0, "physics": "analytic"},
    "camera": {"width_px": 128, "height_px": 96},
    "mission": {"classifier": "truth_mask", "nav_source": "truth", "coverage_max_gsd_m": 0.08},
    "route": {"max_faults": 2},
}


@pytest.fixture(scope="module")
def flown():
    cfg = settings.from_mapping(SIX_CRACKS)
    cfg = cfg.replace(scene=fixed_building("rect", 10.0, 8.0, 4.0, n_cracks=6))
    scenes = sample_scenes(jax.random.key(5), cfg.scene, 1)
    fitted, _ = sizing.fit(cfg, sizing.world_needs(cfg, broadcast(cfg, 1), scenes))
    mission = pipeline.Mission(fitted)
    params = mission.resolve(broadcast(fitted, 1))  # the detection rule the flight used
    m, out = mission.run_with_traces(params, scenes, jax.random.key(3))
    return fitted, params, m, out


def test_every_qualifying_cluster_gets_a_slot_and_a_visit(flown):
    cfg, _, m, out = flown
    assert cfg.route.max_faults == 2
    n = int(m["n_faults"][0])
    assert n > cfg.route.max_faults
    assert np.asarray(out.faults).shape[1] == sizing.FAULT_QUANTUM  # grown to the quantum, not to the limit
    for col in sizing.OVERFLOW_COLUMNS:
        assert np.all(m[col] == 0), col
    assert m["finished"][0] and m["collisions"][0] == 0
    # The visit flight flies to a viewpoint of every reported fault.
    visited = set(np.asarray(out.visits.fault_index)[0].tolist()) - {-1}
    skipped = set(np.nonzero(np.asarray(out.visits.fault_skipped)[0])[0].tolist())
    assert visited | skipped == set(range(n)) and not skipped
    assert int(np.sum(np.asarray(out.caps2.mask)[0])) >= n


def test_the_configured_slots_alone_would_have_left_faults_out(flown):
    """The same captures clustered into the configured 2 slots: the rest counted as left out, and the
    two kept are the best supported of the grown list."""
    cfg, params, m, out = flown
    centers, _ = hooks.tile_centers(cfg, hooks.tile_size(cfg, None))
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
