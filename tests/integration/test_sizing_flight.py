"""A mission whose capture buffer the old fixed size would have overflowed flies with nothing dropped."""

import jax
import numpy as np

from uavjax.core.config import broadcast
from uavjax.mission import pipeline, settings, sizing
from uavjax.world.scene import sample_scenes

SHORT = {
    # 60 s of a default-sized building's inspection on the analytic body: ~29 capture ticks.
    "sim": {"max_time_s": 60.0, "physics": "analytic"},
    "scene": {"length_m": [8.0, 12.0], "width_m": [8.0, 12.0], "height_m": [4.0, 6.0], "n_cracks": 2},
    "camera": {"width_px": 128, "height_px": 96},
    "mission": {"classifier": "truth_mask", "nav_source": "truth", "max_captures": 8, "visit_faults": False},
    "route": {"max_waypoints": 512},
}


def test_capture_buffer_sized_from_the_horizon_drops_nothing(caplog):
    cfg = settings.from_mapping(SHORT)
    scenes = sample_scenes(jax.random.key(2), cfg.scene, 1)
    needs = sizing.world_needs(cfg, broadcast(cfg, 1), scenes)
    fitted, report = sizing.fit(cfg, needs)
    # One capture per 2-s interval over the 60-s horizon bounds the buffer: 8 slots are too few.
    assert report["buffers"]["mission.max_captures"]["need"] == 30
    assert fitted.mission.max_captures == 32
    assert "sim.max_time_s" in report["horizon"]["warning"]  # the horizon cuts this inspection
    m = pipeline.Mission(fitted).run(broadcast(fitted, 1), scenes, jax.random.key(3))
    assert m["n_captures"][0] > cfg.mission.max_captures  # the old buffer would have dropped some
    assert m["n_captures"][0] <= report["buffers"]["mission.max_captures"]["need"]
    for col in sizing.OVERFLOW_COLUMNS:
        assert np.all(m[col] == 0), col
    assert not m["finished"][0]
    counts = sizing.overflow_counts(m)
    assert counts["unfinished"] == 1 and sum(v for k, v in counts.items() if k != "unfinished") == 0
    assert sizing.overflow_warnings(counts, 1) == ["1 of 1 world(s): mission not finished within sim.max_time_s"]
