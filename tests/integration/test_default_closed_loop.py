"""The shipped default in closed loop: the built-in default's configuration (flying on the aided
estimate, the CNN classifying every capture, fault visits) through ``uavjax sweep`` exactly as
``make run`` flies it (its building under its 2 gains: 2 worlds), with bounds derived from the
filter, the camera and the airframe, then ``uavjax report`` over the outputs."""

import math

import numpy as np
import pandas as pd
import pytest

from uavjax.core.constants import GRAVITY_MPS2
from uavjax.estimation.estimator import NEES_POS_3SIGMA
from uavjax.experiments import recording, results, runner, schema, sweepfile
from uavjax.mission.hooks import tile_size
from uavjax.perception.cnn import network
from uavjax.vehicle import airframe


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    from uavjax.cli import main

    try:
        network.load_model(None)
    except FileNotFoundError as e:
        pytest.skip(f"the default sweep uses the CNN: {e}")
    out = tmp_path_factory.mktemp("default") / "out"
    # The built-in default itself (no sweep file), as `make run` flies it.
    assert main.main(["sweep", "--out", str(out), "--no-progress", "--save-images"]) == 0
    plan = sweepfile.load_sweep(None)
    assert plan.cfg.mission.nav_source == "estimate" and plan.cfg.mission.classifier == "cnn"
    return plan, out, results.read_table(out)


def test_every_world_flies_the_whole_mission_safely(default_run):
    plan, _, t = default_run
    assert len(t) == plan.n_worlds == 2
    assert t["finished"].all() and not t["diverged"].any()
    assert (t["collisions"] == 0).all()
    # The avoidance law's safety stop keeps every return beyond stop_m (the hull is inside it).
    assert (t["min_clearance_m"] > plan.cfg.avoid.stop_m).all(), t["min_clearance_m"]
    # Landed within the pad's radius (the estimate lands it; the pad marker aids the landing).
    assert (t["home_error_m"] < plan.cfg.follow.land_radius_m).all(), t["home_error_m"]
    for c in ("capture_overflow", "route_overflow", "laps_capped", "visit_route_overflow"):
        assert (t[c] == 0).all(), c


def test_estimate_error_lies_within_the_filters_3_sigma_most_of_the_time(default_run):
    """A consistent filter keeps the position error inside its 3-sigma ellipsoid (position NEES under
    the 3-dof chi-square quantile of 0.9973) 99.7 % of the time. The aided filter is not that
    consistent: it models neither the GPS multipath bias's correlation in time nor wrong scan
    associations near corners, and is overconfident there (0.79-0.96 of the time inside on these
    worlds). "Most of the time" is asserted as three quarters."""
    from scipy.stats import chi2, norm

    assert NEES_POS_3SIGMA == pytest.approx(chi2.ppf(norm.cdf(3) - norm.cdf(-3), 3), abs=1e-3)
    _, _, t = default_run
    assert (t["est_in_3sigma_frac"] >= 0.75).all(), t["est_in_3sigma_frac"]
    assert (t["est_in_3sigma_frac"] <= 1.0).all()


def test_localisation_error_follows_from_the_pose_error_and_the_tile_footprint(default_run):
    """A detection is a tile centre back-projected onto the wall from the believed pose. With the
    true pose it lies within half a tile diagonal (``tile_px`` x the ground sample distance at the
    stand-off, x sqrt(2)/2) of a crack pixel in that tile; a believed position off by ``e`` moves it
    by at most ``e (1 + tan(hfov/2))`` (the part along the wall plus the depth error seen at the
    image edge). A fault averages its detections, so the median error over the matched cracks is
    under that bound at the median world's mean capture error, and the bound is tighter than the
    match gate (so the assertion says more than the matching does)."""
    plan, out, t = default_run
    cfg = plan.cfg
    half = math.radians(cfg.camera.hfov_deg) / 2
    tile_px = tile_size(cfg, network.load_model(None))
    gsd_m = 2 * cfg.route.buffer_m * math.tan(half) / cfg.camera.width_px
    tile_half_diag_m = tile_px * gsd_m * math.sqrt(2) / 2
    typical = (1 + math.tan(half)) * np.median(t["capture_pos_err_mean_m"]) + tile_half_diag_m
    assert typical < cfg.localise.gate_m, typical
    cracks = pd.read_csv(out / "cracks.csv")
    hit = cracks[cracks["matched"]]
    assert len(hit) >= 0.75 * len(cracks), "most cracks of the default worlds are found"
    assert hit["err_m"].median() <= typical, (hit["err_m"].median(), typical)


def test_control_metrics_follow_from_the_airframe(default_run):
    """Over a mission that starts and ends at rest, the mean vertical thrust equals the weight, so
    the mean thrust is the weight over the mean cos(tilt): between m g and m g / cos(peak tilt)."""
    plan, _, t = default_run
    weight_n = airframe.MASS_KG * GRAVITY_MPS2
    cos_peak = np.cos(np.deg2rad(t["tilt_max_deg"]))
    assert (t["thrust_mean_n"] > 0.97 * weight_n).all(), t["thrust_mean_n"]
    assert (t["thrust_mean_n"] < weight_n / cos_peak).all(), (t["thrust_mean_n"], t["tilt_max_deg"])
    assert (t["thrust_peak_n"] >= t["thrust_mean_n"]).all()
    assert (t["rotor_thrust_peak_n"] <= t["thrust_peak_n"]).all()
    assert (t["route_dev_rmse_m"] >= t["route_dev_mean_m"] - 1e-6).all()
    assert (t["route_dev_rmse_m"] <= t["route_dev_max_m"] + 1e-6).all()
    visited = t["hover_waypoints"] > 0  # fault viewpoints: the fault-visit flight flew
    assert visited.any()
    assert t.loc[visited, ["overshoot_mean_m", "settle_mean_s"]].notna().all().all()
    assert (t.loc[visited, "overshoot_max_m"] >= t.loc[visited, "overshoot_mean_m"]).all()


def test_outputs_summary_pairs_and_report(default_run):
    """Every output of the sweep is there; the summary pairs the two gains world by world; ``uavjax
    report`` re-makes the same summary from the saved tables."""
    from uavjax.cli import main

    plan, out, table = default_run
    assert set(schema.METRICS) <= set(table.columns)
    assert table["coverage"].between(0, 1).all()
    m = runner.read_manifest(out)
    assert m["status"] == "done" and m["warnings"] == []
    s = pd.read_csv(out / "summary.csv")
    assert set(s["control.pid.kp"]) == {0.5, 1.0}
    row = s[(s["setting"] == 1) & (s["metric"] == "mission_time_s")].iloc[0]
    assert row["ref_setting"] == 0 and row["diff_n"] == 1 and row["n_buildings"] == 1
    d = table[table.setting == 1]["mission_time_s"].to_numpy() - table[table.setting == 0]["mission_time_s"].to_numpy()
    assert row["diff_mean"] == pytest.approx(d.mean(), rel=1e-6)
    pooled = s[(s["setting"] == 0) & (s["metric"] == "crack_err_m")].iloc[0]
    assert pooled["n"] == (pd.read_csv(out / "cracks.csv")["setting"] == 0).sum()
    pngs = sorted((out / "plots").glob("*.png"))
    assert {"paired.png", "rates.png"} <= {p.name for p in pngs}
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
    counts = recording.read_recording(out / "recording.rrd")
    assert recording.has_blueprint(out / "recording.rrd")
    for label, w in m["recorded"].items():
        if label != "record":
            assert any(f"{label}" in k and k.endswith(f"_w{w}/drone/true") for k in counts), (label, w)
    (out / "summary.csv").unlink()
    assert main.main(["report", str(out)]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(out / "summary.csv"), s)


def test_recording_and_image_log_show_what_the_drone_saw_and_believed(default_run):
    """The recorded worlds' recording holds every capture's frame, the scans at the lidar rate and
    the estimate's covariance; their image logs hold a PNG per capture, one CSV row each, and the
    CSV's true pose and noise key re-render the PNG pixel for pixel."""
    import cv2
    import jax

    from uavjax.experiments import imagelog
    from uavjax.mission import pipeline

    plan, out, table = default_run
    cfg = plan.cfg
    assert cfg.lidar.rate_hz == cfg.sim.record_hz  # the scan runs at every record tick
    counts = recording.read_recording(out / "recording.rrd")
    names = sorted({k.split("/")[1] for k in counts if k.count("/") > 1})
    assert names
    row_of = table.set_index("world")
    for name in names:
        w = int(name.rsplit("_w", 1)[1])
        n_caps = int(row_of.loc[w, "n_captures"] + row_of.loc[w, "n_visit_captures"])
        assert n_caps > 0
        root = f"/{name}"
        for ent in ("camera/true/image", "camera/true/tiles", "camera/true", "camera/est"):
            assert counts[f"{root}/{ent}"] == n_caps, (name, ent)
        ticks = counts[f"{root}/drone/true"]
        assert counts[f"{root}/scan"] == ticks and counts[f"{root}/estimate/cov"] == ticks
        assert counts[f"{root}/series/estimate/nees_pos"] == ticks
        assert counts[f"{root}/events"] > 0 and (out / "facade_maps" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"

        log_dir = out / "images" / name
        rows = pd.read_csv(log_dir / imagelog.CSV_NAME, dtype={"noise_key": str})
        assert len(rows) == len(list(log_dir.glob("*.png"))) == n_caps
        assert (rows["prob_repro_err"] < 1e-4).all(), rows["prob_repro_err"].max()

    # Re-render two captures of the last world from the CSV alone: the flight kept these frames (the
    # default is small enough), so this is also the check that a kept frame, its crack coverage and
    # its tile probabilities are what rendering the pose again gives.
    params, scenes, keys = runner.world_inputs(plan, np.array([w]))
    flown = jax.device_get(pipeline.Mission(cfg).flown_scenes(params, scenes, keys))
    renderer = imagelog.Renderer(cfg)
    p_w, s_w = imagelog.world_of(jax.device_get(params), 0), imagelog.world_of(flown, 0)
    for _, r in rows.iloc[[0, -1]].iterrows():
        pose = [np.float32(r[f"true_{a}"]) for a in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        vel = [np.float32(r[f"true_v{a}"]) for a in "xyz"]
        img, cov, probs = renderer.see_pose(p_w, s_w, pose[:3], pose[3:], vel, imagelog.parse_key(r["noise_key"]))
        png = cv2.imread(str(log_dir / r["image"]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(imagelog.to_png_u8(img), png)
        assert float(probs.max()) == pytest.approx(r["crack_prob"], abs=1e-4)
        assert float(cov.mean()) == pytest.approx(r["crack_frac"], rel=1e-4, abs=1e-9)
        assert int(cov.max() > 0) == r["crack_in_view"]
