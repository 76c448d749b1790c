"""rerun recordings: written with the column API, read back with rerun's own reader."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from uavjax.experiments import recording
from uavjax.mission import types as mission_types


def _output(**fields) -> mission_types.MissionOutput:
    """A MissionOutput holding only ``fields`` (the rest None), as the recorder reads it."""
    names = [f.name for f in dataclasses.fields(mission_types.MissionOutput)]
    return mission_types.MissionOutput(**{n: fields.get(n) for n in names})


def _traces(n_worlds=3, n_ticks=25, n_valid=(25, 18, 7)):
    """Synthetic mission output: one flight, routes, boxes, cracks, captures and faults."""
    rng = np.random.default_rng(0)
    t = np.tile(np.arange(n_ticks) * 0.5, (n_worlds, 1))
    ang = t / 3.0
    pos = np.stack([8 * np.cos(ang), 8 * np.sin(ang), 1 + 0.1 * t], -1)
    valid = np.arange(n_ticks)[None] < np.asarray(n_valid)[:, None]
    box_mask = np.array([[True, False, False], [True, True, False], [True, True, True]])
    traj = SimpleNamespace(
        t_s=t,
        pos_w=pos,
        est_pos_w=pos + rng.normal(0, 0.1, pos.shape),
        quat_wxyz=np.tile([1.0, 0, 0, 0], (n_worlds, n_ticks, 1)),
        vel_w=np.zeros_like(pos),
        phase=np.ones((n_worlds, n_ticks), np.int32),
        valid=valid,
    )
    scenes = SimpleNamespace(
        box_center_w=rng.normal(0, 1, (n_worlds, 3, 3)),
        box_half_m=np.ones((n_worlds, 3, 3)),
        box_mask=box_mask,
        obs_box_center_w=np.zeros((n_worlds, 0, 3)),
        obs_box_half_m=np.zeros((n_worlds, 0, 3)),
        obs_box_mask=np.zeros((n_worlds, 0), bool),
        crack_center_w=rng.normal(0, 3, (n_worlds, 2, 3)),
        crack_mask=np.ones((n_worlds, 2), bool),
    )
    return _output(
        traj1=traj,
        routes=SimpleNamespace(pos_w=pos[:, ::5], mask=np.tile([True] * 4 + [False], (n_worlds, 1))),
        scenes=scenes,
        caps1=SimpleNamespace(true_pos_w=pos[:, ::4], mask=np.ones((n_worlds, 7), bool)),
        faults=rng.normal(0, 3, (n_worlds, 4, 3)),
        fault_mask=np.array([[True, True, False, False]] * n_worlds),
    )


def test_record_sweep_reads_back(tmp_path):
    tr = _traces()
    path = tmp_path / "recording.rrd"
    rows = pd.DataFrame({"world": [4, 9, 1], "loc_err_median_m": [0.1, 0.5, 2.0]})
    sent = recording.record_sweep(path, tr, ["best_w4", "median_w9", "worst_w1"], rows)
    counts = recording.read_recording(path)
    assert recording.has_blueprint(path)
    for name, n in (("best_w4", 25), ("median_w9", 18), ("worst_w1", 7)):
        for ent in ("drone/true", "drone/est", "series/pos_err_m", "series/height_m", "series/phase"):
            assert counts[f"/{name}/{ent}"] == n, (name, ent)
        for ent in ("building", "route", "path/true", "path/est", "captures", "cracks/true", "cracks/found", "info"):
            assert counts[f"/{name}/{ent}"] == 1, (name, ent)
    assert {k: v for k, v in counts.items() if k != "/__properties"} == sent


def test_record_content_matches_the_traces(tmp_path):
    tr = _traces()
    path = tmp_path / "one.rrd"
    walls = np.array([[0.1, 0.2], [0.25, 0.75], [0.3, 0.4]])  # a per-wall column, (W, K)
    recording.record_mission(path, tr, world=1, metrics={"recall": np.array([0.0, 0.5, 1.0]), "coverage_wall": walls})
    by_entity = {}
    for ch in RrdReader(str(path)).stream().to_chunks():
        by_entity.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    # true positions over time: 18 valid ticks of world 1, in time order
    rb = by_entity["/world_1/drone/true"][0]
    t = np.asarray(rb.column("t_s").cast("int64").to_pylist(), np.float64) * 1e-9
    np.testing.assert_allclose(t, tr.traj1.t_s[1, :18])
    pos = np.array([p[0] for p in rb.column("Points3D:positions").to_pylist()])
    np.testing.assert_allclose(pos, tr.traj1.pos_w[1, :18], rtol=1e-6)
    # two building boxes (masked), 4 route points, 2 found faults
    boxes = by_entity["/world_1/building"][0].column("Boxes3D:centers").to_pylist()[0]
    assert len(boxes) == 2
    strip = by_entity["/world_1/route"][0].column("LineStrips3D:strips").to_pylist()[0][0]
    assert len(strip) == 4
    faults = by_entity["/world_1/cracks/found"][0].column("Points3D:positions").to_pylist()[0]
    assert len(faults) == 2
    text = by_entity["/world_1/info"][0].column("TextDocument:text").to_pylist()[0][0]
    assert "recall" in text and "0.5" in text
    assert "**coverage_wall**: 0.25, 0.75" in text


def test_trace_arrays_skip_what_the_mission_did_not_produce():
    """Without the fault visits (visits, traj2, caps2, faults_refined None) those arrays are absent
    and the trajectory is the inspection flight alone; with traj2 the flights are concatenated."""
    tr = _traces()
    arr = recording.trace_arrays(tr, 1)
    assert not {"visit_pos_w", "visit_mask", "revisit_capture_pos_w", "refined_pos_w"} & set(arr)
    assert arr["t_s"].shape == (25,) and arr["route_pos_w"].shape == (5, 3)
    both = recording.trace_arrays(tr.replace(traj2=tr.traj1), 1)
    np.testing.assert_array_equal(both["pos_w"], np.concatenate([tr.traj1.pos_w[1]] * 2))


@pytest.mark.parametrize("n_valid", [0, 1])
def test_short_or_empty_flights_still_record(tmp_path, n_valid):
    tr = _traces(n_valid=(n_valid, n_valid, n_valid))
    path = tmp_path / "short.rrd"
    recording.record_mission(path, tr, world=0)
    counts = recording.read_recording(path)
    assert counts["/world_0/building"] == 1
    assert counts.get("/world_0/drone/true", 0) == n_valid
