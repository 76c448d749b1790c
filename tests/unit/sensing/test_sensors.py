"""Sensor models: quaternion helpers vs scipy, IMU statistics and lever arms, mag, baro, GPS, range."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from scipy.spatial.transform import Rotation

from uavjax.core import config as C
from uavjax.core import constants, rotation
from uavjax.core.config import ConfigError
from uavjax.sensing import sensors
from uavjax.world.scene import SceneConfig, sample_scene

G = constants.GRAVITY_MPS2
beam_range = jax.jit(sensors.beam_range)
sensors_step = jax.jit(sensors.sensors_step)
beam_grad = jax.jit(jax.grad(lambda p, d, geom, rmax: sensors.beam_range(p, d, geom, rmax)[0]))
building_distance = jax.jit(sensors.building_distance)


def truth_at(
    pos=(0.0, 0.0, 5.0), vel=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0), w=(0, 0, 0), acc=(0, 0, 0), wd=(0, 0, 0)
):
    f = lambda v: jnp.asarray(v, jnp.float32)
    return sensors.TrueState(pos_w=f(pos), vel_w=f(vel), quat_wxyz=f(quat), angvel_b=f(w), acc_w=f(acc), angacc_b=f(wd))


def quiet_imu(lever):
    return sensors.ImuConfig(
        accel_noise_mps2_rthz=0.0,
        accel_bias_sigma_mps2=0.0,
        accel_bias_rw_mps3_rthz=0.0,
        gyro_noise_rps_rthz=0.0,
        gyro_bias_sigma_rps=0.0,
        gyro_bias_rw_rps2_rthz=0.0,
        lever_arm_b_m=lever,
    )


def box_geom(x0=0.0, x1=20.0, y0=0.0, y1=30.0, h=20.0) -> sensors.BuildingGeom:
    """One rectangular building as a BuildingGeom (via the scene's wall_frames convention)."""
    from uavjax.core.geometry import wall_frames

    poly = jnp.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]] + [[x0, y1]] * 4, jnp.float32)
    mask = jnp.arange(8) < 4
    p0, _, length, tangent, normal, wmask = wall_frames(poly, mask)
    c = jnp.array([[(x0 + x1) / 2, (y0 + y1) / 2, h / 2], [0, 0, -1000], [0, 0, -1000]], jnp.float32)
    half = jnp.array([[(x1 - x0) / 2, (y1 - y0) / 2, h / 2], [0.01] * 3, [0.01] * 3], jnp.float32)
    return sensors.BuildingGeom(
        wall_p0_xy=p0,
        wall_tangent_xy=tangent,
        wall_normal_xy=normal,
        wall_len_m=length,
        wall_mask=wmask,
        height_m=jnp.float32(h),
        box_center_w=c,
        box_half_m=half,
        box_mask=jnp.array([True, False, False]),
        pad_w=jnp.array([x0 - 8.0, y0 - 8.0, 0.0]),
    )


# --------------------------------------------------------------------------- quaternions


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(0)
    rots = Rotation.random(20, random_state=1)
    for r in rots:
        x, y, z, w = r.as_quat()
        q = jnp.array([w, x, y, z])
        np.testing.assert_allclose(rotation.quat_to_rotmat(q), r.as_matrix(), atol=1e-6)
        yaw, pitch, roll = r.as_euler("ZYX")
        np.testing.assert_allclose(rotation.euler_from_quat(q), [roll, pitch, yaw], atol=1e-5)
        np.testing.assert_allclose(
            rotation.quat_to_rotmat(rotation.quat_from_euler(roll, pitch, yaw)), r.as_matrix(), atol=1e-6
        )
    for _ in range(10):
        v = rng.normal(size=3)
        x, y, z, w = Rotation.from_rotvec(v).as_quat()
        np.testing.assert_allclose(rotation.quat_from_rotvec(jnp.asarray(v, jnp.float32)), [w, x, y, z], atol=1e-6)
        a, b = Rotation.random(2, random_state=int(rng.integers(1000)))
        qa = jnp.array(np.roll(a.as_quat(), 1))
        qb = jnp.array(np.roll(b.as_quat(), 1))
        np.testing.assert_allclose(rotation.quat_to_rotmat(rotation.quat_mul(qa, qb)), (a * b).as_matrix(), atol=1e-6)
    np.testing.assert_allclose(rotation.quat_from_rotvec(jnp.zeros(3)), [1, 0, 0, 0])


# --------------------------------------------------------------------------- IMU


def test_stationary_level_imu_mean_is_g_plus_bias_and_noise_scales_with_rate():
    cfg = sensors.SensorsConfig()
    imu = cfg.imu1
    sstate = sensors.init_sensor_state(jax.random.PRNGKey(3), cfg)
    truth = truth_at()
    n, dt = 20000, 0.01
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    acc, gyr = jax.vmap(
        lambda k: sensors.imu_measure(k, imu, sstate.accel_bias_b[0], sstate.gyro_bias_b[0], truth, dt)
    )(keys)
    sig_a = imu.accel_noise_mps2_rthz / np.sqrt(dt)
    sig_g = imu.gyro_noise_rps_rthz / np.sqrt(dt)
    expect = np.array([0.0, 0.0, G]) + np.asarray(sstate.accel_bias_b[0])
    np.testing.assert_allclose(acc.mean(0), expect, atol=5 * sig_a / np.sqrt(n))
    np.testing.assert_allclose(gyr.mean(0), sstate.gyro_bias_b[0], atol=5 * sig_g / np.sqrt(n))
    np.testing.assert_allclose(acc.std(0), sig_a, rtol=0.03)
    np.testing.assert_allclose(gyr.std(0), sig_g, rtol=0.03)
    # the bias is really there (not ~0) at the default sigma
    assert np.abs(np.asarray(sstate.accel_bias_b[0])).max() > 5 * sig_a / np.sqrt(n)


def test_imu_specific_force_hand_computed_rolled_and_accelerating():
    # rolled +90 deg about body x: body +y (left) points up, so the IMU reads (0, g, 0)
    q = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)
    f = sensors.specific_force_b(truth_at(quat=q), jnp.zeros(3))
    np.testing.assert_allclose(f, [0.0, G, 0.0], atol=1e-5)
    # level, accelerating +2 m/s^2 along world x and +1 m/s^2 up
    f = sensors.specific_force_b(truth_at(acc=(2.0, 0.0, 1.0)), jnp.zeros(3))
    np.testing.assert_allclose(f, [2.0, 0.0, G + 1.0], atol=1e-5)


def test_two_imus_differ_by_exactly_the_lever_arm_terms():
    r1, r2 = (0.1, 0.0, 0.0), (0.0, -0.05, 0.0)
    cfg = sensors.SensorsConfig(imu1=quiet_imu(r1), imu2=quiet_imu(r2))
    sstate = sensors.init_sensor_state(jax.random.PRNGKey(0), cfg)
    truth = truth_at(w=(0.0, 0.0, 2.0), wd=(1.0, 0.0, 0.0))
    _, rd = sensors_step(jax.random.PRNGKey(1), cfg, sstate, truth, box_geom(), 0, 0.01)
    # by hand: IMU1 centripetal w x (w x r1) = (-0.4, 0, 0), angacc x r1 = 0;
    #          IMU2 centripetal (0, 0.2, 0), angacc x r2 = (0, 0, -0.05)
    np.testing.assert_allclose(rd.accel_b[0], [-0.4, 0.0, G], atol=1e-5)
    np.testing.assert_allclose(rd.accel_b[1], [0.0, 0.2, G - 0.05], atol=1e-5)
    np.testing.assert_allclose(rd.accel_b[0] - rd.accel_b[1], [-0.4, -0.2, 0.05], atol=1e-5)
    np.testing.assert_allclose(rd.gyro_b[0], rd.gyro_b[1], atol=0)
    # fusion with the true angular acceleration recovers the CoM specific force exactly
    gyro, accel = sensors.fuse_imus(cfg, rd.gyro_b, rd.accel_b, jnp.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(accel, [0.0, 0.0, G], atol=1e-5)
    np.testing.assert_allclose(gyro, [0.0, 0.0, 2.0], atol=1e-6)
    # with symmetric mounts the lever-arm terms cancel without an angular acceleration estimate
    cfg_sym = sensors.SensorsConfig(imu1=quiet_imu(r1), imu2=quiet_imu((-0.1, 0.0, 0.0)))
    _, rd = sensors_step(jax.random.PRNGKey(1), cfg_sym, sstate, truth, box_geom(), 0, 0.01)
    assert np.abs(np.asarray(rd.accel_b[0] - rd.accel_b[1])).max() > 0.3
    np.testing.assert_allclose(sensors.fuse_imus(cfg_sym, rd.gyro_b, rd.accel_b)[1], [0.0, 0.0, G], atol=1e-5)


def test_bias_random_walk_and_turn_on_bias_statistics():
    cfg = sensors.SensorsConfig()
    n_w, n_steps, dt = 4000, 200, 0.01
    s0 = jax.vmap(sensors.init_sensor_state, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), n_w), cfg)
    np.testing.assert_allclose(np.std(s0.accel_bias_b[:, 0]), cfg.imu1.accel_bias_sigma_mps2, rtol=0.05)
    np.testing.assert_allclose(np.std(s0.gyro_bias_b[:, 1]), cfg.imu2.gyro_bias_sigma_rps, rtol=0.05)
    np.testing.assert_allclose(np.std(s0.baro_bias_m), cfg.baro.bias_sigma_m, rtol=0.05)
    np.testing.assert_allclose(np.linalg.norm(s0.gps_mp_dir_w, axis=-1), 1.0, rtol=1e-5)

    def walk(s, k):
        return jax.vmap(sensors.propagate_sensor_state, in_axes=(0, None, 0, None))(
            jax.random.split(k, n_w), cfg, s, dt
        ), None

    s1, _ = jax.lax.scan(walk, s0, jax.random.split(jax.random.PRNGKey(1), n_steps))
    t = n_steps * dt
    d_acc = np.asarray(s1.accel_bias_b - s0.accel_bias_b)
    d_baro = np.asarray(s1.baro_bias_m - s0.baro_bias_m)
    np.testing.assert_allclose(d_acc.std(), cfg.imu1.accel_bias_rw_mps3_rthz * np.sqrt(t), rtol=0.05)
    np.testing.assert_allclose(d_baro.std(), cfg.baro.bias_rw_m_rthz * np.sqrt(t), rtol=0.05)


# --------------------------------------------------------------------------- magnetometer, baro, GPS


def test_magnetometer_field_hand_computed():
    cfg = sensors.MagConfig(noise_uT=0.0, field_uT=50.0, inclination_rad=np.pi / 3, declination_rad=0.0)
    hi = jnp.array([0.5, -0.2, 0.1])
    level = sensors.mag_measure(jax.random.PRNGKey(0), cfg, hi, jnp.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(level, [25.0 + 0.5, -0.2, -50 * np.sin(np.pi / 3) + 0.1], atol=1e-4)
    # yawed +90 deg: the field (along world +x) appears along body -y
    q90 = jnp.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    yawed = sensors.mag_measure(jax.random.PRNGKey(0), cfg, jnp.zeros(3), q90)
    np.testing.assert_allclose(yawed, [0.0, -25.0, -50 * np.sin(np.pi / 3)], atol=1e-4)
    noisy = jax.vmap(lambda k: sensors.mag_measure(k, sensors.MagConfig(), jnp.zeros(3), q90))(
        jax.random.split(jax.random.PRNGKey(1), 20000)
    )
    np.testing.assert_allclose(noisy.std(0), sensors.MagConfig().noise_uT, rtol=0.03)


def test_baro_bias_and_noise():
    cfg = sensors.BaroConfig()
    z = jax.vmap(lambda k: sensors.baro_measure(k, cfg, 0.7, jnp.array([1.0, 2.0, 12.0])))(
        jax.random.split(jax.random.PRNGKey(0), 20000)
    )
    np.testing.assert_allclose(z.mean(), 12.7, atol=5 * cfg.noise_m / np.sqrt(20000))
    np.testing.assert_allclose(z.std(), cfg.noise_m, rtol=0.03)


def test_gps_error_grows_near_walls():
    cfg = sensors.GpsConfig()
    d = jnp.array([1.0, 50.0])
    mp = jnp.array([0.0, 1.0, 0.0])
    pos = jnp.array([3.0, 4.0, 5.0])
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    fix = jax.vmap(lambda k: jax.vmap(lambda dd: sensors.gps_measure(k, cfg, mp, pos, dd))(d))(keys)  # (N, 2, 3)
    err = np.asarray(fix - pos)
    decay = np.exp(-1.0 / cfg.multipath_scale_m)
    # near: multipath bias along mp, extra noise; far (50 m): open-sky numbers
    np.testing.assert_allclose(err[:, 0].mean(0), [0, cfg.multipath_bias_m * decay, 0], atol=0.1)
    sh_near = np.hypot(cfg.noise_h_m, cfg.multipath_noise_m * decay)
    np.testing.assert_allclose(err[:, 0, 0].std(), sh_near, rtol=0.03)
    np.testing.assert_allclose(err[:, 1].std(0), [cfg.noise_h_m, cfg.noise_h_m, cfg.noise_v_m], rtol=0.03)
    np.testing.assert_allclose(err[:, 1].mean(0), 0.0, atol=0.05)


def test_building_distance_matches_shapely():
    rng = np.random.default_rng(0)
    for i in range(12):
        scene = sample_scene(jax.random.PRNGKey(i), SceneConfig())
        geom = sensors.building_geom(scene)
        n = int(scene.fp_mask.sum())
        poly = shapely.Polygon(np.asarray(scene.fp_xy_w[:n]))
        h = float(scene.height_m)
        c = np.asarray(poly.centroid.coords[0])
        for _ in range(10):
            xy = c + rng.uniform(-40, 40, size=2)
            z = rng.uniform(0, 1.5 * h)
            pt = shapely.Point(xy)
            d_xy = poly.distance(pt)
            if d_xy == 0:  # inside the footprint: above the roof or inside
                if z > h:
                    np.testing.assert_allclose(building_distance(jnp.array([*xy, z]), geom), z - h, atol=1e-3)
                continue
            expect = np.hypot(d_xy, max(z - h, 0.0))
            np.testing.assert_allclose(building_distance(jnp.array([*xy, z]), geom), expect, atol=2e-3)


# --------------------------------------------------------------------------- range


def test_beam_range_matches_shapely_and_gradient_matches_autodiff():
    rng = np.random.default_rng(1)
    n_hit = 0
    for i in range(12):
        scene = sample_scene(jax.random.PRNGKey(100 + i), SceneConfig())
        geom = sensors.building_geom(scene)
        n = int(scene.fp_mask.sum())
        poly = shapely.Polygon(np.asarray(scene.fp_xy_w[:n]))
        h = float(scene.height_m)
        c = np.asarray(poly.centroid.coords[0])
        for _ in range(10):
            xy = c + rng.uniform(-35, 35, size=2)
            if poly.buffer(0.05).contains(shapely.Point(xy)):
                continue
            z = rng.uniform(0.5, h - 0.5)
            to_c = np.arctan2(*(c - xy)[::-1])
            yaw = to_c + rng.uniform(-0.7, 0.7) if rng.uniform() < 0.8 else rng.uniform(-np.pi, np.pi)
            d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            ray = shapely.LineString([xy, xy + 40.0 * d[:2]])
            inter = ray.intersection(poly.exterior)
            pts = shapely.get_coordinates(inter)
            expect = np.min(np.linalg.norm(pts - xy, axis=-1)) if len(pts) else None
            p = jnp.array([*xy, z], jnp.float32)
            r, grad, hit = beam_range(p, jnp.asarray(d, jnp.float32), geom, 40.0)
            if expect is None:
                assert not bool(hit)
                assert float(r) == 40.0
                continue
            n_hit += 1
            assert bool(hit)
            np.testing.assert_allclose(float(r), expect, atol=2e-3)
            auto = beam_grad(p, jnp.asarray(d, jnp.float32), geom, 40.0)
            np.testing.assert_allclose(grad, auto, rtol=1e-4, atol=1e-5)
    assert n_hit > 30


def test_beam_range_ground_roof_and_measurement_noise():
    geom = box_geom()
    # in front of the wall x = 0, facing it: 8 m; yawed 30 deg: 8 / cos 30
    r, grad, hit = beam_range(jnp.array([-8.0, 15.0, 5.0]), jnp.array([1.0, 0.0, 0.0]), geom)
    np.testing.assert_allclose([float(r), *grad], [8.0, -1.0, 0.0, 0.0], atol=1e-5)
    d30 = jnp.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0])
    np.testing.assert_allclose(beam_range(jnp.array([-8.0, 15.0, 5.0]), d30, geom)[0], 8 / np.cos(np.pi / 6), rtol=1e-5)
    # facing away from the building, pitched 30 deg down from 10 m: the ground at 20 m
    q = rotation.quat_from_euler(0.0, np.pi / 6, np.pi)
    r, grad, hit = beam_range(jnp.array([-8.0, 15.0, 10.0]), sensors.beam_dir_w(q), geom)
    np.testing.assert_allclose([float(r), float(grad[2])], [20.0, 2.0], rtol=1e-5)
    # above the roof looking straight down (pitch +90 deg): the roof, 5 m below
    q = rotation.quat_from_euler(0.0, np.pi / 2, 0.0)
    r, _, hit = beam_range(jnp.array([10.0, 15.0, 25.0]), sensors.beam_dir_w(q), geom)
    np.testing.assert_allclose(float(r), 5.0, atol=1e-4)
    # above the roof height looking level: nothing within range
    r, _, hit = beam_range(jnp.array([-8.0, 15.0, 25.0]), jnp.array([1.0, 0.0, 0.0]), geom, 40.0)
    assert not bool(hit) and float(r) == 40.0
    cfg = sensors.RangeConfig()
    rs, hits = jax.jit(
        jax.vmap(lambda k: sensors.range_measure(k, cfg, jnp.array([-8.0, 15.0, 5.0]), jnp.array([1.0, 0, 0, 0]), geom))
    )(jax.random.split(jax.random.PRNGKey(0), 10000))
    assert bool(hits.all())
    np.testing.assert_allclose([rs.mean(), rs.std()], [8.0, cfg.noise_m], rtol=0.03)


# --------------------------------------------------------------------------- rates, batching, config


def test_due_flags_follow_rates():
    dt = 0.01
    steps = jnp.arange(20)
    np.testing.assert_array_equal(np.nonzero(np.asarray(sensors.is_due(steps, 20.0, dt)))[0], [0, 5, 10, 15])
    np.testing.assert_array_equal(np.nonzero(np.asarray(sensors.is_due(steps, 5.0, dt)))[0], [0])
    assert bool(sensors.is_due(steps, 1000.0, dt).all())  # faster than the tick: every tick


def test_sensors_step_vmaps_over_a_noise_sweep():
    cfgs = [sensors.SensorsConfig(baro=sensors.BaroConfig(noise_m=s)) for s in (0.05, 0.5)]
    n_per = 3000
    batched = jax.tree_util.tree_map(lambda x: jnp.repeat(x, n_per), C.stack(cfgs))
    n = 2 * n_per
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    sstate = jax.vmap(sensors.init_sensor_state)(keys, batched)
    sstate = sstate.replace(baro_bias_m=jnp.zeros(n))
    truth = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), truth_at())
    geom = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), box_geom())
    step = jax.jit(jax.vmap(sensors.sensors_step, in_axes=(0, 0, 0, 0, 0, None, None)))
    new_state, rd = step(jax.random.split(jax.random.PRNGKey(1), n), batched, sstate, truth, geom, 5, 0.01)
    assert rd.accel_b.shape == (n, 2, 3) and rd.range_m.shape == (n,) and rd.baro_due.shape == (n,)
    assert rd.accel_b.dtype == jnp.float32
    assert bool(rd.baro_due.all()) and not bool(rd.gps_due.any())
    err = np.asarray(rd.baro_alt_m - 5.0)
    np.testing.assert_allclose([err[:n_per].std(), err[n_per:].std()], [0.05, 0.5], rtol=0.05)
    assert not np.allclose(new_state.baro_bias_m, 0.0)  # random walk advanced


def test_bad_sensor_config_raises_naming_the_field():
    with pytest.raises(ConfigError, match=r"imu1\.accel_noise_mps2_rthz"):
        C.from_dict(sensors.SensorsConfig, {"imu1": {"accel_noise_mps2_rthz": -0.1}})
    with pytest.raises(ConfigError, match=r"lidar2"):
        C.from_dict(sensors.SensorsConfig, {"lidar2": {"noise_m": 0.1}})
    with pytest.raises(ConfigError, match=r"mag\.inclination_rad"):
        C.from_dict(sensors.SensorsConfig, {"mag": {"inclination_rad": 2.0}})
    with pytest.raises(ConfigError, match=r"gps\.rate_hz"):
        C.from_dict(sensors.SensorsConfig, {"gps": {"rate_hz": 0.0}})
    with pytest.raises(ConfigError, match=r"baro\.noise_m"):
        sensors.SensorsConfig(baro=sensors.BaroConfig(noise_m=-1.0)).check()
    with pytest.raises(ConfigError, match=r"imu2\.gyro_bias_sigma_rps"):
        sensors.SensorsConfig(imu2=dataclasses.replace(sensors.ImuConfig(), gyro_bias_sigma_rps=-1e-3)).check()
    ok = C.from_dict(sensors.SensorsConfig, {"range": {"noise_m": 0.05}, "imu2": {"lever_arm_b_m": [0.0, 0.1, 0.0]}})
    assert ok.range.noise_m == 0.05 and ok.imu2.lever_arm_b_m == (0.0, 0.1, 0.0)
