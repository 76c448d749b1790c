"""Gradient tuning (`uavjax tune`): the tune file, the objective's geometry, and jax.grad against
central finite differences through a flight segment (analytic body, estimator, avoidance)."""

import math
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.core.config import ConfigError
from uavjax.experiments import sweepfile, tune

# Two worlds, 2-s segments (one camera tick), 4-s horizon; the grid's two points at the tuning's
# budget fly 2 worlds (4 steps x 2 s x 2 worlds over 2 points x 4 s), so every flight of the test
# shares the two compiled programs (value and gradient) of one batch shape.
TUNE = {
    "sim": {"physics": "analytic"},
    "estimation": {"use_baro": 1.0, "use_range": 1.0, "use_gps": 1.0, "use_pad": 1.0, "use_scan": 1.0},
    "sweep": {"seed": 3, "buildings": 2},
    "tune": {
        "objective": "control",
        "segment_s": 2.0,
        "horizon_s": 4.0,
        "steps": 4,
        "params": {"control.pid.kp": [0.2, 4.0], "control.pid.kd": [0.01, 2.0]},
        "grid": {"control.pid.kp": [0.5, 1.0]},
        "heldout": {"seed": 5, "buildings": 2},
    },
}


def _spec(**tune_changes):
    raw = {**TUNE, "tune": {**TUNE["tune"], **tune_changes}}
    return tune.parse_tune(raw, "test")


def test_tune_file_is_checked():
    spec = _spec()
    assert [k.path for k in spec.knobs] == ["control.pid.kp", "control.pid.kd"]
    assert spec.train.n_worlds == 2 and spec.heldout.n_worlds == 2 and spec.heldout.seed == 5
    np.testing.assert_allclose(tune.initial_values(spec), [1.0, 0.5])
    with pytest.raises(ConfigError, match="names no setting"):
        _spec(params={})
    with pytest.raises(ConfigError, match="lo < hi"):
        _spec(params={"control.pid.kp": [2.0, 1.0]})
    with pytest.raises(ConfigError, match="must differ"):
        _spec(heldout={"seed": 3})
    with pytest.raises(ConfigError, match="not a float setting"):
        _spec(params={"route.capture_mode": [0.0, 1.0]})
    with pytest.raises(ConfigError, match="not tuned"):
        _spec(grid={"control.vel_kp": [1.0]})
    with pytest.raises(ConfigError, match="unknown tune.weights"):
        _spec(weights={"speed": 1.0})
    mjx = {**TUNE, "sim": {"physics": "mjx"}}
    with pytest.raises(ConfigError, match="analytic"):
        spec = tune.parse_tune(mjx, "test")
        tune.Segments(spec.train.cfg, spec.knobs, spec.objective, spec.weights, spec.segment_s)


def test_knobs_round_trip_and_grid_and_fragment():
    kp, kd = tune.Knob("control.pid.kp", 0.1, 4.0), tune.Knob("a.b", -1.0, 1.0)
    assert kp.log and not kd.log
    np.testing.assert_allclose(float(kp.from_z(kp.to_z(1.7))), 1.7, rtol=1e-6)
    assert float(kp.from_z(kp.clip_z(jnp.log(10.0)))) == pytest.approx(4.0)
    assert float(kd.clip_z(-3.0)) == -1.0
    spec = _spec(grid={"control.pid.kp": [0.5, 1.0], "control.pid.kd": [0.1, 0.2, 0.3]})
    points = tune.grid_points(spec)
    assert len(points) == 6 and {tuple(p) for p in points} == {(a, b) for a in (0.5, 1.0) for b in (0.1, 0.2, 0.3)}
    frag = tune.toml_fragment(spec.knobs, np.array([1.25, 0.375]), "tuned\nby test")
    back = tomllib.loads(frag)
    assert back["control"]["pid"] == {"kp": 1.25, "kd": 0.375}
    # The fragment is a sweep file's config section: a sweep made of it flies the tuned gains.
    plan = sweepfile.parse_sweep({**back, "sweep": {"buildings": 1}}, "fragment")
    assert (plan.cfg.control.pid.kp, plan.cfg.control.pid.kd) == (1.25, 0.375)


def test_route_distance_against_dense_sampling():
    rng = np.random.default_rng(0)
    route = np.cumsum(rng.normal(size=(7, 3)), 0)
    mask = np.array([1, 1, 1, 1, 1, 0, 0], bool)  # the padded tail is no part of the route
    pts = rng.normal(size=(20, 3)) * 2 + route[2]
    t = np.linspace(0, 1, 4001)[:, None]
    dense = np.concatenate([route[i] + t * (route[i + 1] - route[i]) for i in range(4)])
    ref = np.min(np.linalg.norm(pts[:, None] - dense[None], axis=-1), 1) ** 2
    got = np.asarray(tune.route_distance_sq(jnp.asarray(pts), jnp.asarray(route), jnp.asarray(mask)))
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=1e-5)


@pytest.fixture(scope="module")
def flown():
    spec = _spec()
    seg = tune.Segments(spec.train.cfg, spec.knobs, spec.objective, spec.weights, spec.segment_s)
    params, scenes, keys = tune._batch(spec.train)
    worlds, wps, s0, params = seg.start(params, scenes, keys)
    z = jnp.array([k.to_z(v) for k, v in zip(spec.knobs, tune.initial_values(spec), strict=True)])
    z_w = jnp.broadcast_to(z, (2, 2))
    parts0, g0, s1 = seg.loss_and_grad(z_w, worlds, params, wps, s0)  # take-off, from rest on the ground
    parts1, g1, _ = seg.loss_and_grad(z_w, worlds, params, wps, s1)  # airborne
    return dict(spec=spec, seg=seg, worlds=worlds, wps=wps, params=params, s1=s1, z_w=z_w, g0=g0, g1=g1, parts1=parts1)


def test_gradient_matches_central_differences(flown):
    """jax.grad of the airborne segment against central differences in the optimiser's coordinates,
    on the worlds whose two probes flew to the same waypoints (see ``tune.gradient_check``)."""
    assert np.all(np.isfinite(np.asarray(flown["g0"]))), "take-off from rest must not give NaN gradients"
    rows = tune.gradient_check(flown["spec"], flown["seg"], warmup=1, h=1e-3)
    assert len(rows) == 4
    ok = [r for r in rows if r["comparable"]]
    assert len(ok) >= 2
    for r in ok:
        assert r["grad"] == pytest.approx(r["fd"], rel=0.05, abs=2e-3), r
    # The segment's gradient is the fixture's from nearly the same state (gradient_check warms up
    # with the value program, which rounds a little differently from the gradient program's forward).
    g1 = np.asarray(flown["g1"])
    for r in rows:
        assert r["grad"] == pytest.approx(g1[r["world"], 0 if r["knob"].endswith("kp") else 1], rel=0.02, abs=1e-4)


def test_run_writes_the_comparison(flown, tmp_path):
    spec = flown["spec"]
    report = tune.run(spec, tmp_path, seg=flown["seg"], log=lambda *_: None)
    for name in ("tuned.toml", "history.csv", "curve.png", "grid.csv", "heldout.csv", "report.json", "report.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    tuned = tomllib.loads((tmp_path / "tuned.toml").read_text())["control"]["pid"]
    assert tuned["kp"] == pytest.approx(report["values"]["tuned"]["control.pid.kp"])
    assert report["tune"]["budget_world_s"] == 4 * 2.0 * 2
    assert report["grid"]["points"] == 2 and report["grid"]["budget_world_s"] == report["tune"]["budget_world_s"]
    table = {r["values"]: r for r in report["heldout"]["table"]}
    assert set(table) == {"tuned", "file", "best_grid"}
    row = table["file"]
    assert row["loss_diff"] == pytest.approx(table["tuned"]["loss"] - row["loss"], rel=1e-9, abs=1e-12)
    assert row["loss_diff_lo"] <= row["loss_diff"] <= row["loss_diff_hi"]
    # The optimiser moved the gains (the gradient at the paper's gains is not zero) within the bounds.
    for k in spec.knobs:
        v = report["values"]["tuned"][k.path]
        assert k.lo <= v <= k.hi
    assert not math.isclose(report["values"]["tuned"]["control.pid.kp"], 1.0)
