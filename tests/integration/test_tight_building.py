"""A U block whose 4-m court the stand-off buffer bridges: its court is flown into, nothing is dropped."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.core.config import broadcast
from uavjax.guidance import planning
from uavjax.mission import coverage, hooks, pipeline, settings, sizing
from uavjax.world.scene import SHAPES, sample_scenes

TIGHT_U = {
    "sim": {"max_time_s": 240.0, "physics": "analytic"},
    # 12 x 10 m, arms 0.33 of the length: the court is 4.1 m wide, under two 4-m stand-offs.
    "scene": {
        "length_m": [12.0, 12.0],
        "width_m": [10.0, 10.0],
        "height_m": [5.0, 5.0],
        "arm_frac": [0.33, 0.33],
        "shape_probs": [1.0 if s == "U" else 0.0 for s in SHAPES],
        "offset_m": 0.0,
        "n_cracks": 2,
    },
    "camera": {"width_px": 128, "height_px": 96},
    # 8 capture slots: far fewer than the ~60 captures of the flight (the sizing raises them).
    "mission": {
        "classifier": "truth_mask",
        "nav_source": "truth",
        "max_captures": 8,
        "coverage_max_gsd_m": 0.08,
        "visit_faults": False,
    },
}


@pytest.fixture(scope="module")
def flown():
    cfg = settings.from_mapping(TIGHT_U)
    scenes = sample_scenes(jax.random.key(2), cfg.scene, 1)
    fitted, report = sizing.fit(cfg, sizing.world_needs(cfg, broadcast(cfg, 1), scenes))
    m = pipeline.Mission(fitted).run(broadcast(fitted, 1), scenes, jax.random.key(3))
    return cfg, fitted, report, scenes, m


def test_capture_buffer_sized_from_the_horizon_drops_nothing(flown):
    cfg, fitted, report, _, m = flown
    # One capture per 2-s interval over the 240-s horizon (120 camera ticks) bounds the buffer.
    assert report["buffers"]["mission.max_captures"]["need"] == 120
    assert fitted.mission.max_captures == 128
    assert m["n_captures"][0] > cfg.mission.max_captures  # the old buffer would have dropped some
    for col in sizing.OVERFLOW_COLUMNS:
        assert np.all(m[col] == 0), col
    assert sizing.overflow_counts(m) == dict.fromkeys([*sizing.OVERFLOW_COLUMNS, "unfinished"], 0)


def test_court_pass_flies_safely_and_sees_the_court(flown):
    _, fitted, _, scenes, m = flown
    s0 = jax.tree_util.tree_map(lambda x: x[0], scenes)
    c = planning.court(s0.fp_xy_w, s0.fp_mask, fitted.route.buffer_m, fitted.route.court_min_standoff_m)
    assert bool(c["ok"]) and 2.0 <= float(c["standoff_m"]) < 2.1
    assert m["finished"][0] and not m["diverged"][0]
    assert m["collisions"][0] == 0
    # ~2 m from the court walls, under an avoidance threshold of 3 x 2.04 / 4 = 1.53 m there: the
    # hull (0.35 m) keeps well over a metre of clearance.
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
