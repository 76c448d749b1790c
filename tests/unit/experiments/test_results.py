"""Sweep statistics: per-crack long table, worlds without a value, paired differences, effective sample size."""

import numpy as np
import pandas as pd
import pytest

from uavjax.core.config import ConfigError
from uavjax.experiments import results
from uavjax.experiments.sweepfile import parse_sweep


def _table(n_b=16, n_n=2, effect=0.3, spread=2.0, noise=0.1, seed=0):
    """Two settings over the same (building, noise seed) worlds: a large building effect shared by both
    settings, a setting effect ``effect`` and small per-world noise."""
    rng = np.random.default_rng(seed)
    b_eff = rng.normal(0.0, spread, n_b)
    rows = []
    w = 0
    for s in (0, 1):
        for b in range(n_b):
            for n in range(n_n):
                y = b_eff[b] + s * effect + rng.normal(0.0, noise)
                rows.append(
                    dict(world=w, setting=s, building=b, crack_placement=0, noise_seed=n, y=y, kp=0.5 + 0.5 * s)
                )
                w += 1
    return pd.DataFrame(rows)


def test_pairing_narrows_the_ci_of_a_difference_shared_worlds_hide():
    df = _table()
    s = results.summarize(df, ["kp"], metrics=["y"], n_boot=4000)
    r = s[s["setting"] == 1].iloc[0]
    assert r["ref_setting"] == 0 and r["diff_n"] == 32
    # The true effect (0.3) is inside the paired CI, which excludes zero ...
    assert r["diff_lo"] < 0.3 < r["diff_hi"] and r["diff_lo"] > 0
    # ... while the unpaired CI (building spread 2.0) is many times wider and straddles zero.
    assert r["diff_unpaired_lo"] < 0 < r["diff_unpaired_hi"]
    assert (r["diff_unpaired_hi"] - r["diff_unpaired_lo"]) > 10 * (r["diff_hi"] - r["diff_lo"])
    # The mean difference is the plain mean of the per-world differences.
    d = df[df.setting == 1]["y"].to_numpy() - df[df.setting == 0]["y"].to_numpy()
    assert r["diff_mean"] == pytest.approx(d.mean())
    ref = s[s["setting"] == 0].iloc[0]
    assert ref["diff_n"] == 0 and np.isnan(ref["diff_mean"])  # the reference is not compared with itself


def test_reference_setting_is_taken_from_the_argument():
    df = _table()
    s = results.summarize(df, ["kp"], metrics=["y"], n_boot=200, reference=1)
    r = s[s["setting"] == 0].iloc[0]
    assert r["ref_setting"] == 1 and r["diff_mean"] < 0
    with pytest.raises(ValueError, match="reference setting 5"):
        results.summarize(df, ["kp"], metrics=["y"], reference=5)


def test_effective_sample_size_follows_the_cluster_correlation():
    rng = np.random.default_rng(1)
    cl = np.repeat(np.arange(10), 8)
    # Independent rows: the ESS is the row count (up to the ICC estimate's noise, clipped at 0).
    ess_iid = results.effective_sample_size(rng.normal(size=80), cl)
    assert 50 < ess_iid <= 80
    # Rows identical within a cluster: the ESS is the number of clusters.
    x = np.repeat(rng.normal(size=10), 8)
    assert results.effective_sample_size(x, cl) == pytest.approx(10.0)
    assert results.effective_sample_size(x, np.zeros(80)) == 1.0
    assert results.effective_sample_size(np.arange(5.0), np.arange(5)) == 5.0
    assert np.isnan(results.effective_sample_size(np.full(3, np.nan), np.arange(3)))


def _crack_df():
    # Two worlds, three crack slots: world 0 found slot 0 (0.2 m) and missed slot 1; slot 2 empty.
    # World 1 found nothing: its loc_err is NaN.
    return pd.DataFrame(
        {
            "world": [0, 1],
            "seed": [0, 0],
            "setting": [0, 0],
            "building": [0, 1],
            "crack_placement": [0, 0],
            "noise_seed": [0, 0],
            "recall": [0.5, 0.0],
            "loc_err_median_m": [0.2, np.nan],
            "crack_matched[0]": [1, 0],
            "crack_matched[1]": [0, 0],
            "crack_matched[2]": [-1, 0],
            "crack_err_m[0]": [0.2, np.nan],
            "crack_err_m[1]": [np.nan, np.nan],
            "crack_err_m[2]": [np.nan, np.nan],
        }
    )


def test_crack_table_keeps_every_true_crack_and_summary_counts_worlds_without_a_match():
    df = _crack_df()
    ct = results.crack_table(df)
    assert len(ct) == 5  # 2 + 3 true cracks; the empty slot is left out
    assert ct["matched"].sum() == 1 and ct.loc[ct["matched"], "err_m"].tolist() == [0.2]
    s = results.summarize(df, [], metrics=["loc_err_median_m", "recall"], n_boot=100, cracks=ct).set_index("metric")
    le = s.loc["loc_err_median_m"]
    assert le["n"] == 2 and le["n_valid"] == 1 and le["n_missing"] == 1
    assert le["recall_pooled"] == pytest.approx(1 / 5)
    assert np.isnan(s.loc["recall", "recall_pooled"])  # recall is not an error statistic
    pooled = s.loc["crack_err_m"]
    assert pooled["n"] == 5 and pooled["n_valid"] == 1 and pooled["mean"] == pytest.approx(0.2)
    assert s.loc["recall", "n_buildings"] == 2


def test_sweep_reference_by_values_and_its_errors():
    raw = {"sweep": {"axes": {"control.pid.kp": [0.5, 1.0, 2.0]}, "reference": {"control.pid.kp": 1.0}}}
    assert parse_sweep(raw).reference == 1
    assert parse_sweep({"sweep": {"axes": {"control.pid.kp": [0.5, 1.0]}}}).reference == 0
    with pytest.raises(ConfigError, match="sweep.reference: setting 3"):
        parse_sweep({"sweep": {"axes": {"control.pid.kp": [0.5, 1.0]}, "reference": 3}})
    with pytest.raises(ConfigError, match="matches 0 settings"):
        parse_sweep({"sweep": {"axes": {"control.pid.kp": [0.5, 1.0]}, "reference": {"control.pid.kp": 3.0}}})


def _imu_only(axes, **sweep):
    off = {f"use_{s}": 0.0 for s in ("baro", "range", "gps", "pad", "scan")}
    return {"estimation": off, "sweep": {"mode": "grid", "axes": axes, **sweep}}


def test_an_axis_that_cannot_act_is_refused_naming_it():
    # IMU-only: no update uses Q, so only the covariance would change.
    with pytest.raises(ConfigError, match=r"sweep.axes.estimation.q_accel_mps2_rthz: cannot change the mission"):
        parse_sweep(_imu_only({"estimation.q_accel_mps2_rthz": [0.001, 0.01]}))
    # A sensor's R acts only through that sensor's update, even with others on.
    raw = _imu_only({"estimation.r_baro_m": [0.05, 0.5]})
    raw["estimation"]["use_gps"] = 1.0
    with pytest.raises(ConfigError, match="estimation.use_baro = 0"):
        parse_sweep(raw)
    raw["estimation"]["use_baro"] = 1.0
    assert parse_sweep(raw).warnings == []
    # The true IMU noise acts (the dead-reckoned estimate drifts with it).
    assert parse_sweep(_imu_only({"sensors.imu1.accel_bias_sigma_mps2": [0.01, 0.02]})).warnings == []
    # An acknowledged filter-consistency study: a warning, not a refusal.
    plan = parse_sweep(_imu_only({"estimation.p0_pos_m": [0.1, 1.0]}, allow_inert=["estimation.p0_pos_m"]))
    assert len(plan.warnings) == 1 and "nees_mean" in plan.warnings[0]
    # Flying on the truth, the estimator's settings move only its own columns: a warning.
    plan = parse_sweep({"mission": {"nav_source": "truth"}, "sweep": {"axes": {"estimation.r_baro_m": [0.1, 1.0]}}})
    assert "nav_source" in plan.warnings[0]
    with pytest.raises(ConfigError, match="allow_inert"):
        parse_sweep(_imu_only({"estimation.r_baro_m": [0.1, 1.0]}, allow_inert="yes"))


def _sweep_dir(path, y, length=None):
    """A one-setting sweep directory with the table columns compare_sweeps reads."""
    n = len(y)
    df = pd.DataFrame(
        {
            "world": np.arange(n),
            "seed": 0,
            "setting": 0,
            "building": np.arange(n),
            "crack_placement": 0,
            "noise_seed": 0,
            "building_length_m": np.arange(n, dtype=float) if length is None else length,
            "building_width_m": 10.0,
            "building_height_m": 5.0,
            "recall": 1.0,
            "mission_time_s": y,
            "crack_matched[0]": 1,
            "crack_err_m[0]": y / 100.0,
        }
    )
    path.mkdir()
    results.write_table(df, path)
    return path


def test_compare_pairs_sweeps_world_by_world_and_refuses_other_worlds(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.normal(100.0, 30.0, 24)  # building-to-building spread
    a = _sweep_dir(tmp_path / "a", base)
    b = _sweep_dir(tmp_path / "b", base + 5.0 + rng.normal(0, 0.5, 24))
    t = results.compare_sweeps([a, b], metrics=["mission_time_s", "crack_err_m", "recall"], n_boot=1000)
    r = t[(t.sweep == "b") & (t.metric == "mission_time_s")].iloc[0]
    assert r["diff_n"] == 24 and 4.5 < r["diff_lo"] < 5.0 < r["diff_hi"] < 5.5
    assert r["diff_unpaired_lo"] < 0 < r["diff_unpaired_hi"]  # the spread hides it unpaired
    c = t[(t.sweep == "b") & (t.metric == "crack_err_m")].iloc[0]
    assert c["diff_mean"] == pytest.approx(0.05, abs=0.01) and c["recall_pooled"] == 1.0
    assert np.isnan(t[(t.sweep == "a") & (t.metric == "mission_time_s")].iloc[0]["diff_mean"])
    md = results.compare_markdown(t)
    assert md.count("\n") == 4 and "| mission_time_s |" in md and "diff +" in md
    other = _sweep_dir(tmp_path / "c", base, length=np.full(24, 99.0))
    with pytest.raises(ValueError, match="not the same worlds"):
        results.compare_sweeps([a, other])


def test_set_overrides_parse_toml_values():
    from uavjax.experiments.sweepfile import parse_override

    assert parse_override("sweep.buildings=4") == ("sweep.buildings", 4)
    assert parse_override("control.pid.kp = 0.5") == ("control.pid.kp", 0.5)
    assert parse_override('mission.nav_source="truth"') == ("mission.nav_source", "truth")
    assert parse_override("mission.nav_source=truth") == ("mission.nav_source", "truth")
    assert parse_override("scene.length_m=[8.0, 12.0]") == ("scene.length_m", [8.0, 12.0])
    with pytest.raises(ConfigError, match="--set"):
        parse_override("sweep.buildings")
    with pytest.raises(ConfigError, match="not a TOML value"):
        parse_override("a.b=1 2")


def test_overrides_change_the_plan_and_its_fingerprint():
    from uavjax.experiments.sweepfile import load_sweep

    base = load_sweep(None)
    small = load_sweep(None, [("sweep.buildings", 3), ("mission.classifier", "truth_mask")])
    assert small.n_worlds == 3 * base.n_worlds and small.cfg.mission.classifier == "truth_mask"
    assert small.fingerprint() != base.fingerprint()
    with pytest.raises(ConfigError, match="sweep.buildings"):
        load_sweep(None, [("sweep.buildings", 0)])
