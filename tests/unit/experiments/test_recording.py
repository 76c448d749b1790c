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


def test_record_sweep_positions_index_the_traces(tmp_path):
    """Worlds named in another order than the traces hold them: ``positions`` picks each one's trace."""
    tr = _traces()
    path = tmp_path / "recording.rrd"
    counts = recording.record_sweep(path, tr, ["worst_w1", "best_w4"], positions=[2, 0])
    assert counts["/worst_w1/drone/true"] == 7  # trace 2's 7 valid ticks
    assert counts["/best_w4/drone/true"] == 25  # trace 0's 25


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


def _detailed(n_worlds=3, n_ticks=25, n_beams=9):
    """The synthetic traces with a detailed record: scans, covariance, NIS and rejection counters."""
    tr = _traces(n_worlds, n_ticks)
    rng = np.random.default_rng(1)
    rej = np.zeros((n_worlds, n_ticks, 5), np.int32)
    rej[:, 5:8, 4] = [1, 2, 3]  # three scan rejections on consecutive ticks: one run
    rej[:, 8:, 4] = 3
    rej[:, 15:, 1] = 1  # one range rejection
    detail = dict(
        scan_m=rng.uniform(1.0, 12.0, (n_worlds, n_ticks, n_beams)).astype(np.float32),
        pos_cov_m2=np.tile(np.diag([4.0, 1.0, 0.25]), (n_worlds, n_ticks, 1, 1)),
        nees_pos=rng.uniform(0, 5, (n_worlds, n_ticks)),
        nis=rng.uniform(0, 5, (n_worlds, n_ticks, 5)),
        n_rejected=rej,
        n_resets=np.zeros((n_worlds, n_ticks), np.int32),
        est_quat_wxyz=np.tile([1.0, 0, 0, 0], (n_worlds, n_ticks, 1)),
        angvel_b=np.zeros((n_worlds, n_ticks, 3)),
        rotor_thrust_n=np.full((n_worlds, n_ticks, 4), 1.2),
        clearance_m=np.full((n_worlds, n_ticks), 3.0),
        avoid_active=np.zeros((n_worlds, n_ticks), bool),
        avoid_engagements=np.zeros((n_worlds, n_ticks), np.int32),
    )
    tr = tr.replace(traj1=SimpleNamespace(**vars(tr.traj1), detail=detail))
    # Fault 0 lies 0.3 m from crack 1; fault 1 is far from both.
    crack = tr.scenes.crack_center_w
    faults = np.array(tr.faults)
    faults[:, 0] = crack[:, 1] + [0.3, 0.0, 0.0]
    faults[:, 1] = crack[:, 0] + 50.0
    dist = np.linalg.norm(faults[:, :, None] - crack[:, None], axis=-1)
    return tr.replace(faults=faults, dist_fc=dist)


def _ctx(n_beams=9):
    return dict(
        focal_px=100.0,
        width_px=64,
        height_px=48,
        cam_from_body=np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]),
        tile_px=16,
        tile_centers_px=np.stack(np.meshgrid(np.arange(4) * 16 + 8.0, np.arange(3) * 16 + 8.0), -1).reshape(-1, 2),
        threshold=0.9,
        beam_angles_rad=np.linspace(-2.3, 2.3, n_beams),
        lidar_max_range_m=10.0,
        avoid_threshold_m=3.0,
        gate_m=2.0,
    )


def _frames(n=4):
    rng = np.random.default_rng(2)
    out = []
    for i in range(n):
        row = {f"{p}_{a}": 0.1 * i for p in ("true", "est") for a in "xyz"}
        row.update({f"{p}_q{a}": float(a == "w") for p in ("true", "est") for a in "wxyz"})
        probs = rng.uniform(0, 1, 12)
        row.update(
            image=f"capture_{i:04d}.png",
            t_s=0.5 * (i + 1),
            fault=-1 if i < n - 1 else 0,
            crack_prob=f"{probs.max():.6f}",
            crack_verdict=int(probs.max() > 0.9),
            tiles_over=int((probs > 0.9).sum()),
            _image=rng.uniform(0, 1, (48, 64)).astype(np.float32),
            _crack_cov=(rng.uniform(0, 1, (48, 64)) > 0.95).astype(np.float32),
            _probs=probs,
        )
        out.append(row)
    return out


def test_detailed_record_and_frames_are_logged(tmp_path):
    """Frames (image, tiles, mask, both frustums) once per capture, scan and covariance once per
    record tick, the rejection run as one event, and the matched fault's line to its crack."""
    tr, frames = _detailed(), _frames()
    path = tmp_path / "detail.rrd"
    sent = recording.record_mission(path, tr, world=0, frames=frames, ctx=_ctx())
    counts = recording.read_recording(path)
    assert {k: v for k, v in counts.items() if k != "/__properties"} == sent
    for ent in ("camera/true/image", "camera/true/tiles", "camera/true", "camera/est"):
        assert counts[f"/world_0/{ent}"] == len(frames), ent
    for ent in ("scan", "estimate/cov", "series/estimate/nees_pos", "series/estimate/nis/scan", "series/clearance_m"):
        assert counts[f"/world_0/{ent}"] == 25, ent
    by_entity = {}
    for ch in RrdReader(str(path)).stream().to_chunks():
        by_entity.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    texts = [x[0] for rb in by_entity["/world_0/events"] for x in rb.column("TextLog:text").to_pylist()]
    assert sum("scan: 3 fix(es) rejected" in x for x in texts) == 1, texts
    assert sum("range: 1 fix(es) rejected" in x for x in texts) == 1, texts
    assert sum("re-imaged fault 0" in x for x in texts) == 1
    labels = by_entity["/world_0/faults/matches"][0].column("LineStrips3D:labels").to_pylist()[0]
    assert labels == ["fault 0 -> crack 1: 0.30 m"]
    # Scan returns: only beams short of the maximum range, placed at range along the beam.
    pts = by_entity["/world_0/scan"][0].column("Points3D:positions").to_pylist()
    assert len(pts[0]) == int((tr.traj1.detail["scan_m"][0, 0] < 9.99).sum())


def test_covariance_ellipsoids_follow_the_eigen_decomposition():
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("zyx", [0.4, -0.2, 0.1])
    cov = rot.as_matrix() @ np.diag([0.25, 1.0, 4.0]) @ rot.as_matrix().T
    half, q = recording._cov_ellipsoids(cov[None])
    np.testing.assert_allclose(half[0], 3.0 * np.sqrt([0.25, 1.0, 4.0]), rtol=1e-9)
    r = Rotation.from_quat(q[0]).as_matrix()
    np.testing.assert_allclose(r @ np.diag((half[0] / 3.0) ** 2) @ r.T, cov, atol=1e-9)
