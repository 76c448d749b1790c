"""Sweeps: file validation, expansion, per-world keys and scenes, statistics, and the runner end to end."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
import scipy.stats

from uavjax.core.config import ConfigError
from uavjax.core.geometry import wall_frames
from uavjax.experiments import recording, report, results, runner, schema, sweepfile, tune

ROOT = Path(__file__).resolve().parents[2]
BAD = sorted((ROOT / "tests" / "sweeps_bad").glob("*.toml"))


def _plan(sweep_table: dict, **sections) -> sweepfile.Plan:
    raw = dict(sections)
    raw["sweep"] = sweep_table
    return sweepfile.parse_sweep(raw)


# --------------------------------------------------------------------------------------------------
# Validation


def test_bad_corpus_is_big_enough():
    assert len(BAD) >= 10


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_bad_file_fails_naming_the_field(path: Path):
    expect = re.search(r"# expect: (.*)", path.read_text())
    assert expect, f"{path.name} has no '# expect:' line"
    with pytest.raises(ConfigError) as e:
        sweepfile.load_sweep(path)
    msg = str(e.value)
    assert expect.group(1) in msg, msg
    assert msg.startswith(str(path)), msg


def test_bad_file_fails_before_running(tmp_path):
    def must_not_run(*a):
        raise AssertionError("the mission ran for an invalid sweep file")

    with pytest.raises(ConfigError, match=r"sweep.axes.control.pid.kp\[2\]"):
        runner.run_sweep(ROOT / "tests/sweeps_bad/axis_out_of_range.toml", tmp_path / "out", fn=must_not_run)
    assert not (tmp_path / "out" / "chunks").exists()


def test_shipped_sweeps_validate():
    files = sorted((ROOT / "sweeps").glob("*.toml"))
    assert {"pid_gains", "filter_noise_aided", "imu_noise", "sensor_suites", "paper", "paper_literal"} <= {
        f.stem for f in files
    }
    for f in files:
        if f.stem.startswith("tune_"):  # tune files (uavjax tune): a sweep file plus [tune]
            spec = tune.load_tune(f)
            assert spec.train.n_worlds >= 1 and spec.heldout.n_worlds >= 1
            continue
        plan = sweepfile.load_sweep(f)
        assert plan.n_worlds >= 1


def test_builtin_default_is_the_file_in_the_package():
    plan = sweepfile.load_sweep(None)
    assert plan.source == str(sweepfile.BUILTIN) and plan.n_worlds == sweepfile.load_sweep(sweepfile.BUILTIN).n_worlds


def test_setting_values_are_range_checked_per_world():
    with pytest.raises(ConfigError, match=r"sweep.axes.follow.accept_m\[1\] = 0.0: follow.accept_m: must be > 0"):
        _plan({"axes": {"follow.accept_m": [1.0, 0.0]}})
    with pytest.raises(ConfigError, match=r"sweep.axes.control.max_speed_mps: expected a list"):
        _plan({"axes": {"control.max_speed_mps": 2.0}})


# --------------------------------------------------------------------------------------------------
# Expansion


def test_grid_expansion_order_and_world_configs():
    plan = _plan(
        {
            "buildings": 2,
            "crack_placements": 3,
            "noise_seeds": 2,
            "axes": {"control.pid.kp": [0.5, 2.0], "control.pid.kd": [0.1, 0.3, 0.9]},
        },
        control={"max_speed_mps": 3.0},
    )
    assert len(plan.settings) == 6 and plan.n_worlds == 6 * 12
    assert plan.settings[0] == {"control.pid.kp": 0.5, "control.pid.kd": 0.1}
    assert plan.settings[5] == {"control.pid.kp": 2.0, "control.pid.kd": 0.9}
    w = np.arange(plan.n_worlds)
    ix = plan.world_index(w)
    recon = ((ix["setting"] * 2 + ix["building"]) * 3 + ix["crack_placement"]) * 2 + ix["noise_seed"]
    np.testing.assert_array_equal(recon, w)
    c = plan.world_config(37)  # setting 37 // 12 = 3 -> kp 2.0, kd 0.1
    assert (c.control.pid.kp, c.control.pid.kd, c.control.max_speed_mps) == (2.0, 0.1, 3.0)
    params, _, keys = sweepfile.world_inputs(plan, np.array([0, 37, 71]))
    np.testing.assert_allclose(params.control.pid.kp, [0.5, 2.0, 2.0])
    np.testing.assert_allclose(params.control.pid.kd, [0.1, 0.1, 0.9])
    np.testing.assert_allclose(params.control.max_speed_mps, [3.0, 3.0, 3.0])
    assert keys.shape == (3,)


def test_random_expansion_is_seeded_and_in_bounds():
    table = {
        "mode": "random",
        "samples": 200,
        "seed": 3,
        "axes": {
            "control.pid.kp": {"uniform": [0.5, 2.0]},
            "control.pid.ki": {"log_uniform": [1e-5, 1e-2]},
            "control.pid.kd": [0.1, 0.5],
        },
    }
    a, b = _plan(table), _plan(table)
    assert a.settings == b.settings
    kp = np.array([s["control.pid.kp"] for s in a.settings])
    ki = np.array([s["control.pid.ki"] for s in a.settings])
    kd = np.array([s["control.pid.kd"] for s in a.settings])
    assert kp.min() >= 0.5 and kp.max() <= 2.0
    assert ki.min() >= 1e-5 and ki.max() <= 1e-2
    assert set(kd) == {0.1, 0.5}
    # log-uniform: log10(ki) uniform on [-5, -2] (KS test against the exact distribution)
    assert scipy.stats.kstest(np.log10(ki), scipy.stats.uniform(-5, 3).cdf).pvalue > 1e-3
    assert scipy.stats.kstest(kp, scipy.stats.uniform(0.5, 1.5).cdf).pvalue > 1e-3
    other = _plan(dict(table, seed=4))
    assert other.settings != a.settings


def test_world_inputs_do_not_depend_on_the_batch():
    plan = _plan({"buildings": 3, "crack_placements": 2, "noise_seeds": 2, "axes": {"control.pid.kp": [0.5, 1.0]}})
    full_p, full_s, full_k = sweepfile.world_inputs(plan, np.arange(plan.n_worlds))
    sub = np.array([17, 3, 9])
    p, s, k = sweepfile.world_inputs(plan, sub)
    np.testing.assert_array_equal(jax.random.key_data(k), jax.random.key_data(full_k)[sub])
    for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(full_s), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[sub])
    np.testing.assert_array_equal(p.control.pid.kp, full_p.control.pid.kp[sub])
    ix = plan.world_index(np.arange(plan.n_worlds))
    fp = np.asarray(full_s.fp_xy_w)
    cr = np.asarray(full_s.crack_center_w)
    kd = jax.random.key_data(full_k)
    for i in range(plan.n_worlds):
        for j in range(plan.n_worlds):
            same_b = ix["building"][i] == ix["building"][j]
            same_bc = same_b and ix["crack_placement"][i] == ix["crack_placement"][j]
            same_bcn = same_bc and ix["noise_seed"][i] == ix["noise_seed"][j]
            assert np.array_equal(fp[i], fp[j]) == same_b
            assert np.array_equal(cr[i], cr[j]) == same_bc
            assert np.array_equal(kd[i], kd[j]) == same_bcn  # noise shared across settings only


def test_place_cracks_lie_on_their_walls_with_length_weighted_walls():
    cfg = sweepfile.parse_sweep({"scene": {"n_cracks": 64, "crack_margin_m": 0.5}}).cfg.scene
    n = 64
    kb = jax.random.split(jax.random.key(1), 1)
    kb = jax.numpy.repeat(kb, n, axis=0)  # one building
    kc = jax.random.split(jax.random.key(2), n)
    sc = sweepfile.world_scenes(cfg, kb, kc)
    p0, _, length, tangent, normal, wmask = (np.asarray(x) for x in wall_frames(sc.fp_xy_w[0], sc.fp_mask[0]))
    wall = np.asarray(sc.crack_wall).ravel()
    uv = np.asarray(sc.crack_uv_m).reshape(-1, 2)
    c = np.asarray(sc.crack_center_w).reshape(-1, 3)
    h = float(sc.height_m[0])
    # on the wall line, inside its margins, at a height inside the margins
    rel = c[:, :2] - p0[wall]
    np.testing.assert_allclose(np.sum(rel * normal[wall], -1), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.sum(rel * tangent[wall], -1), uv[:, 0], atol=1e-4)
    assert np.all(uv[:, 0] >= 0.5 - 1e-5) and np.all(uv[:, 0] <= length[wall] - 0.5 + 1e-4)
    assert np.all(c[:, 2] >= 0.5) and np.all(c[:, 2] <= h - 0.5) and np.allclose(c[:, 2], uv[:, 1])
    # wall frequencies follow usable length (chi-square against the exact probabilities)
    usable = np.where(wmask, np.maximum(length - 1.0, 0.0), 0.0)
    prob = usable / usable.sum()
    counts = np.bincount(wall, minlength=len(prob))
    keep = prob > 0
    assert counts[~keep].sum() == 0
    assert scipy.stats.chisquare(counts[keep], prob[keep] * counts.sum()).pvalue > 1e-3
    # building unchanged by the crack key
    np.testing.assert_array_equal(np.asarray(sc.fp_xy_w[0]), np.asarray(sc.fp_xy_w[-1]))


def test_building_columns_match_shapely():
    shapely = pytest.importorskip("shapely.geometry")
    plan = _plan({"buildings": 12})
    _, sc, _ = sweepfile.world_inputs(plan, np.arange(12))
    cols = schema.building_columns(sc)
    for i in range(12):
        m = np.asarray(sc.fp_mask[i])
        poly = shapely.Polygon(np.asarray(sc.fp_xy_w[i])[m])
        x0, y0, x1, y1 = poly.bounds
        assert math.isclose(cols["building_area_m2"][i], poly.area, rel_tol=1e-5)
        assert math.isclose(cols["building_perimeter_m"][i], poly.length, rel_tol=1e-5)
        assert math.isclose(cols["building_length_m"][i], x1 - x0, rel_tol=1e-6)
        assert math.isclose(cols["building_width_m"][i], y1 - y0, rel_tol=1e-6)


# --------------------------------------------------------------------------------------------------
# Statistics


def test_bootstrap_ci_agrees_with_scipy():
    rng = np.random.default_rng(0)
    x = rng.lognormal(0.0, 0.5, 80)
    for stat in (np.mean, np.median):
        lo, hi = results.bootstrap_ci(x, stat, n_boot=4000, rng=np.random.default_rng(1))
        ref = scipy.stats.bootstrap((x,), stat, n_resamples=4000, method="percentile", random_state=2)
        assert abs(lo - ref.confidence_interval.low) < 0.03 * x.std()
        assert abs(hi - ref.confidence_interval.high) < 0.03 * x.std()
    # mean of normal data: CI near mean +- 1.96 sigma / sqrt(n)
    y = rng.normal(5.0, 2.0, 400)
    lo, hi = results.bootstrap_ci(y, np.mean, n_boot=4000)
    half = 1.96 * y.std(ddof=1) / math.sqrt(len(y))
    assert abs((hi - lo) / 2 - half) < 0.1 * half
    assert math.isnan(results.bootstrap_ci(np.array([np.nan]))[0])


def test_summary_statistics_per_setting():
    rng = np.random.default_rng(5)
    df = pd.DataFrame(
        {
            "world": np.arange(40),
            "setting": np.repeat([0, 1], 20),
            "control.pid.kp": np.repeat([0.5, 1.0], 20),
            "building_height_m": rng.uniform(5, 6, 40),
            "loc_err_median_m": np.r_[rng.normal(1.0, 0.1, 19), np.nan, rng.normal(2.0, 0.1, 20)],
            "collisions": rng.integers(0, 2, 40),
        }
    )
    s = results.summarize(df, ["control.pid.kp"], n_boot=500, seed=1)
    assert set(s["metric"]) == {"loc_err_median_m", "collisions"}
    r = s[(s["setting"] == 0) & (s["metric"] == "loc_err_median_m")].iloc[0]
    v = df["loc_err_median_m"][:19].to_numpy()
    assert (r["n"], r["n_valid"]) == (20, 19)
    assert math.isclose(r["mean"], v.mean()) and math.isclose(r["median"], np.median(v))
    assert math.isclose(r["p95"], np.quantile(v, 0.95))
    assert r["mean_lo"] < r["mean"] < r["mean_hi"] and r["median_lo"] <= r["median"] <= r["median_hi"]
    assert results.summarize(df, ["control.pid.kp"], n_boot=500, seed=1).equals(s)


def test_pick_worlds():
    df = pd.DataFrame({"world": [0, 1, 2, 3, 4], "loc_err_median_m": [0.5, np.nan, 0.1, 0.9, 0.3]})
    assert results.pick_worlds(df, "loc_err_median_m") == {"best": 2, "median": 0, "worst": 1}
    df["recall"] = [0.2, 0.9, 0.5, 0.1, 1.0]
    assert results.pick_worlds(df, "recall") == {"best": 4, "median": 2, "worst": 3}


def test_auto_chunk_size_divides_the_work_evenly():
    cfg = sweepfile.load_sweep(None).cfg
    cpu = jax.devices()[0]
    assert runner.auto_chunk_size(cfg, 10, [cpu]) == 10
    size = runner.auto_chunk_size(cfg, 1000, [cpu])
    assert size <= runner.CPU_CHUNK_CAP and math.ceil(1000 / size) * size - 1000 < math.ceil(1000 / size)
    assert runner.auto_chunk_size(cfg, 10, [cpu] * 4) == 12
    # Processes sharing the chunks (--workers): at least one chunk each, in equal numbers.
    assert runner.auto_chunk_size(cfg, 10, [cpu], n_proc=2) == 5
    assert runner.auto_chunk_size(cfg, 1000, [cpu], n_proc=3) == math.ceil(1000 / 6)
    assert runner.auto_chunk_size(cfg, 1, [cpu], n_proc=2) == 1


# --------------------------------------------------------------------------------------------------
# The runner with the real mission (tiny worlds: small buildings, a short horizon, the analytic body;
# the built-in default, MJX, goes through the runner in test_default_closed_loop.py)

TINY_SWEEP = """
[sim]
max_time_s = 6.0
physics = "analytic"

[scene]
length_m = [8.0, 9.0]
width_m = [8.0, 9.0]
height_m = [4.0, 5.0]
n_cracks = 1

[mission]
classifier = "truth_mask"
visit_faults = false

[sweep]
seed = 7
buildings = 2
noise_seeds = 1

[sweep.axes]
"control.pid.kp" = [0.5, 1.0]
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny sweep run once, uninterrupted, in chunks of 2 worlds on 1 device."""
    d = tmp_path_factory.mktemp("tiny")
    f = d / "tiny.toml"
    f.write_text(TINY_SWEEP)
    table = runner.run_sweep(f, d / "ref", chunk=2, progress=False)
    return f, d / "ref", table


def test_tiny_sweep_outputs(tiny):
    f, out, table = tiny
    assert len(table) == 4 and list(table["world"]) == [0, 1, 2, 3]
    cols = list(table.columns)
    assert cols[:7] == ["world", "seed", "setting", "building", "crack_placement", "noise_seed", "control.pid.kp"]
    assert cols[7 : 7 + len(schema.BUILDING_COLUMNS)] == list(schema.BUILDING_COLUMNS)
    assert set(schema.METRICS) <= set(cols)
    np.testing.assert_array_equal(table["control.pid.kp"], [0.5, 0.5, 1.0, 1.0])
    # same building draws for both settings, different buildings within a setting
    np.testing.assert_array_equal(table["building_height_m"][:2], table["building_height_m"][2:])
    assert table["building_height_m"][0] != table["building_height_m"][1]
    on_disk = results.read_table(out)
    pd.testing.assert_frame_equal(on_disk, table)
    pd.testing.assert_frame_equal(pd.read_csv(out / "results.csv"), table, check_dtype=False, atol=1e-6)
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "done" and m["n_worlds"] == 4 and m["chunk_size"] == 2 and m["n_chunks"] == 2
    assert m["versions"]["jax"] == jax.__version__ and m["versions"]["mujoco"] and m["versions"]["flax"]
    assert m["devices"] == [str(d) for d in jax.local_devices()]
    assert m["axes"] == [{"path": "control.pid.kp", "kind": "grid", "values": [0.5, 1.0]}]
    assert m["timings"]["worlds_per_s"] > 0 and len(m["timings"]["chunks"]) == 2
    s = pd.read_csv(out / "summary.csv")
    assert set(s["setting"]) == {0, 1} and {"mean", "mean_lo", "mean_hi", "median", "p95"} <= set(s.columns)
    # Every metric column, and the pooled per-crack error (cracks.parquet).
    assert len(s) == 2 * (len(results.metric_columns(table, ["control.pid.kp"])) + 1)
    for p in ("loc_err_cdf.png", "rates.png", "loc_err_median_m_vs_control.pid.kp.png"):
        assert (out / "plots" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    counts = recording.read_recording(out / "recording.rrd")
    picks = m["recorded"]
    for label in ("best", "median", "worst"):
        w = picks[label]
        roots = [k for k in counts if k.split("/")[1].endswith(f"_w{w}") and label in k.split("/")[1]]
        assert roots, (label, w, sorted(counts))
    assert any(k.endswith("/building") for k in counts) and any(k.endswith("/drone/true") for k in counts)


def test_resume_after_kill_gives_the_same_table(tmp_path):
    """A run killed after its first chunk, resumed: only the unfinished chunk flies again, and the
    table equals the uninterrupted run's. The missions are stand-ins (tests/fake_mission.py), since
    resuming is the runner's bookkeeping; the real mission's chunks are the tiny sweep's."""
    import fake_mission

    f = tmp_path / "tiny.toml"
    f.write_text(TINY_SWEEP)
    kw = dict(chunk=2, progress=False, recording=False, make_plots=False)
    table = runner.run_sweep(f, tmp_path / "ref", fn=fake_mission.run_batch, **kw)
    out = tmp_path / "killed"

    class Killed(Exception):
        pass

    def kill(k):
        raise Killed(k)

    with pytest.raises(Killed):
        runner.run_sweep(f, out, fn=fake_mission.run_batch, on_chunk=kill, **kw)
    assert runner.chunk_path(out, 0).exists() and not runner.chunk_path(out, 1).exists()
    assert not (out / "results.parquet").exists()

    ran = []

    def counting(params, scenes, keys):
        ran.append(1)
        return fake_mission.run_batch(params, scenes, keys)

    kw.pop("chunk")
    flown = runner.run_sweep(f, out, resume=True, fn=counting, fly_only=True, **kw)
    assert flown is None and len(ran) == 1  # only the unfinished chunk ran again
    assert runner.chunk_path(out, 1).exists() and not (out / "results.parquet").exists()
    assert runner.read_manifest(out)["status"] == "flown"
    resumed = runner.run_sweep(f, out, resume=True, fn=counting, **kw)
    assert len(ran) == 1  # every chunk was finished: the tables come from the files
    pd.testing.assert_frame_equal(resumed, table)
    assert table["recall"].nunique() == 4  # the stand-in tells the worlds apart
    with pytest.raises(ConfigError, match="--chunk 4"):
        runner.run_sweep(f, out, resume=True, chunk=4, fn=counting, **kw)


def test_four_host_devices_shard_each_chunk(tmp_path):
    """Each chunk is sharded over the local devices along the world axis, and a chunk that does not
    divide among them is rounded up to a multiple of their count: four host devices give the
    one-device table. The missions are stand-ins (tests/fake_mission.py) that check their inputs'
    sharding; test_four_host_devices_give_the_same_table (``make test-slow``) flies the real program."""
    import fake_mission

    f = tmp_path / "tiny.toml"
    f.write_text(TINY_SWEEP)
    kw = dict(progress=False, recording=False, make_plots=False)
    ref = runner.run_sweep(f, tmp_path / "one", chunk=4, fn=fake_mission.run_batch, **kw)
    out = tmp_path / "dev4"
    code = f"""
import sys, jax
sys.path.insert(0, {str(ROOT / "tests")!r})
import fake_mission
from uavjax.experiments import runner
assert len(jax.devices()) == 4, jax.devices()

def fn(params, scenes, keys):
    if {{x.sharding.num_devices for x in jax.tree_util.tree_leaves((params, scenes, keys))}} != {{4}}:
        sys.exit("an input of the mission is not sharded over the 4 devices")
    return fake_mission.run_batch(params, scenes, keys)

runner.run_sweep({str(f)!r}, {str(out)!r}, chunk=3, fn=fn, progress=False, recording=False, make_plots=False)
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    m = runner.read_manifest(out)
    assert len(m["devices"]) == 4 and m["chunk_size"] == 4 and m["n_chunks"] == 1
    pd.testing.assert_frame_equal(results.read_table(out), ref)
    assert ref["recall"].nunique() == 4  # the stand-in tells the worlds apart


@pytest.mark.slow
def test_four_host_devices_give_the_same_table(tiny):
    f, ref, table = tiny
    out = ref.parent / "dev4"
    code = (
        "import jax, sys; from uavjax.experiments import runner; assert len(jax.devices()) == 4, jax.devices();"
        f"runner.run_sweep({str(f)!r}, {str(out)!r}, chunk=4, progress=False, recording=False)"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((out / "manifest.json").read_text())
    assert len(m["devices"]) == 4 and m["chunk_size"] == 4
    # Same worlds, same keys: equal up to float32 rounding (XLA partitions the program
    # differently over 4 devices, so the last bits may differ); everything discrete exactly.
    # Peaks of fast signals (tilt, thrust, hover response) amplify those last bits: a peak is one
    # sample of a 50 Hz signal that the rounding shifts; settling is counted in 0.02 s control ticks.
    peaks = {"tilt_max_deg", "thrust_peak_n", "rotor_thrust_peak_n", "overshoot_max_m", "overshoot_mean_m"}
    settles = {"settle_max_s", "settle_mean_s"}
    other = results.read_table(out)
    assert list(other.columns) == list(table.columns)
    for c in table.columns:
        a, b = table[c].to_numpy(), other[c].to_numpy()
        if c in peaks:
            np.testing.assert_allclose(b, a, rtol=2e-3, atol=1e-3, err_msg=c)
        elif c in settles:
            np.testing.assert_allclose(b, a, atol=0.1, err_msg=c)
        elif a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4, err_msg=c)
        else:
            np.testing.assert_array_equal(b, a, err_msg=c)


def test_two_processes_split_the_chunks_and_give_the_same_table(tmp_path):
    """Multi-host runs (``--distributed``): two processes on this machine, coordinated through
    ``jax.distributed``, fly alternate chunks into one directory; process 0 assembles the table, which
    equals the one-process table. The missions are stand-ins (tests/fake_mission.py). Process 1
    finishes 35 s after process 0, longer than a gloo collective waits (30 s): the barrier holds."""
    import socket

    import fake_mission

    f = tmp_path / "tiny.toml"
    f.write_text(TINY_SWEEP)
    kw = dict(chunk=1, progress=False, fn=fake_mission.run_batch, recording=False, make_plots=False)
    ref = runner.run_sweep(f, tmp_path / "one", **kw)
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    out = tmp_path / "two"
    code = (
        f"import sys, time; sys.path.insert(0, {str(ROOT / 'tests')!r}); import fake_mission;"
        "from uavjax.experiments import runner;"
        f"runner.init_distributed('localhost:{port},2,' + sys.argv[1]);"
        f"runner.run_sweep({str(f)!r}, {str(out)!r}, chunk=1, progress=False, fn=fake_mission.run_batch,"
        " recording=False, make_plots=False,"
        " on_chunk=lambda k: time.sleep(35.0) if k == 3 else None)"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(i)], env=env, stderr=subprocess.PIPE, text=True)
        for i in (0, 1)
    ]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs[0][-2000:] + errs[1][-2000:]
    m = runner.read_manifest(out)
    assert m["process_count"] == 2 and m["status"] == "done" and m["n_chunks"] == 4
    t = m["timings"]
    # Process 0 gathers every process's chunk rows; the rate is over the wall time of the flights.
    assert [(c["chunk"], c["process"]) for c in t["chunks"]] == [(0, 0), (1, 1), (2, 0), (3, 1)]
    assert t["worlds_per_s"] == pytest.approx(4 / t["flown_s"])
    assert t["flown_s"] > 35.0  # process 0 waited at the barrier for process 1
    pd.testing.assert_frame_equal(results.read_table(out), ref)
    assert ref["recall"].nunique() == 4  # the stand-in tells the worlds apart
    with pytest.raises(ConfigError, match="--distributed"):
        runner.init_distributed("localhost:1,2")


def test_report_remakes_summary_and_plots(tiny):
    _, out, _ = tiny
    before = pd.read_csv(out / "summary.csv")
    (out / "summary.csv").unlink()
    (out / "plots" / "rates.png").unlink()
    written = report.report(out)
    assert out / "summary.csv" in written and (out / "plots" / "rates.png").exists()
    pd.testing.assert_frame_equal(pd.read_csv(out / "summary.csv"), before)


def test_local_shards_split_the_chunks_and_give_the_same_table(tmp_path):
    """``--workers`` runs (``run_sweep(shard=(i, n))``): process 0 clears, writes the manifest and starts
    its peer in ``on_start``; the peer, an independent process, flies the odd chunks; process 0 waits for
    it in ``wait_peers``, gathers both processes' chunk timings and writes the one-process table."""
    import fake_mission

    f = tmp_path / "tiny.toml"
    f.write_text(TINY_SWEEP)
    kw = dict(progress=False, fn=fake_mission.run_batch, recording=False, make_plots=False)
    ref = runner.run_sweep(f, tmp_path / "one", chunk=1, **kw)
    out = tmp_path / "two"
    peer = []

    def start(chunk):
        code = (
            f"import sys; sys.path.insert(0, {str(ROOT / 'tests')!r}); import fake_mission;"
            "from uavjax.experiments import runner;"
            f"runner.run_sweep({str(f)!r}, {str(out)!r}, chunk={chunk}, progress=False,"
            " fn=fake_mission.run_batch, recording=False, make_plots=False, shard=(1, 2))"
        )
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        peer.append(subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE, text=True))

    def wait():
        err = peer[0].communicate(timeout=300)[1]
        assert peer[0].returncode == 0, err[-2000:]

    table = runner.run_sweep(f, out, chunk=1, shard=(0, 2), on_start=start, wait_peers=wait, **kw)
    pd.testing.assert_frame_equal(table, ref)
    t = runner.read_manifest(out)["timings"]
    assert [(c["chunk"], c["process"]) for c in t["chunks"]] == [(0, 0), (1, 1), (2, 0), (3, 1)]
    assert t["worlds_per_s"] == pytest.approx(4 / t["flown_s"])


def test_workers_start_peers_of_the_same_command(tmp_path, monkeypatch):
    """``uavjax sweep --workers 3`` is process 0 of 3 and starts processes 1 and 2 as ``--shard`` peers of
    the same sweep (same file, the resolved chunk size, the --set overrides, no recording); a failing
    peer fails the command."""
    from uavjax.cli import main as cli_main
    from uavjax.cli import sweep as cli_sweep

    started, calls = [], []

    class FakeProc:
        def __init__(self, cmd, stdout=None, stderr=None):
            started.append(cmd)
            self.returncode = 0 if len(started) == 1 else 3

        def poll(self):
            return self.returncode

        def wait(self):
            return self.returncode

        def kill(self):
            pass

    def fake_run_sweep(*a, shard=None, on_start=None, wait_peers=None, **k):
        calls.append(shard)
        on_start(8)
        wait_peers()

    monkeypatch.setattr(cli_sweep.subprocess, "Popen", FakeProc)
    monkeypatch.setattr(cli_sweep, "run_sweep", fake_run_sweep)
    out = tmp_path / "out"
    argv = ["sweep", "my.toml", "--out", str(out), "--workers", "3", "--set", "sweep.buildings=4"]
    with pytest.raises(RuntimeError, match=r"worker\(s\) \[2\] failed"):
        cli_main.main(argv)
    assert calls == [(0, 3)] and len(started) == 2 and (out / "workers" / "worker_2.log").exists()
    for i, cmd in enumerate(started, start=1):
        assert cmd[:3] == [sys.executable, "-m", "uavjax.cli.main"]
        peer = cli_main.build_parser().parse_args(cmd[3:])
        assert (peer.file, peer.out, peer.chunk, peer.set) == ("my.toml", str(out), 8, ["sweep.buildings=4"])
        assert cli_sweep._parse_shard(peer.shard) == (i, 3) and peer.workers == 1 and peer.no_recording
    assert cli_main.main(["sweep", "--workers", "2", "--distributed", "localhost:1,2,0"]) == 2
