"""Estimation: Kalman filter vs filterpy, NEES consistency, complementary filter bounds, metrics, config."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from uavjax.core import config as C
from uavjax.core import constants, rotation
from uavjax.core.config import ConfigError
from uavjax.core.geometry import wall_frames
from uavjax.estimation import complementary, estimator, inertial, kalman
from uavjax.sensing import sensors

G = constants.GRAVITY_MPS2


def box_geom(x0=0.0, x1=20.0, y0=0.0, y1=30.0, h=20.0) -> sensors.BuildingGeom:
    poly = jnp.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]] + [[x0, y1]] * 4)
    p0, _, length, tangent, normal, wmask = wall_frames(poly, jnp.arange(8) < 4)
    return sensors.BuildingGeom(
        wall_p0_xy=p0,
        wall_tangent_xy=tangent,
        wall_normal_xy=normal,
        wall_len_m=length,
        wall_mask=wmask,
        height_m=jnp.asarray(h),
        box_center_w=jnp.array([[(x0 + x1) / 2, (y0 + y1) / 2, h / 2], [0, 0, -1000], [0, 0, -1000]]),
        box_half_m=jnp.array([[(x1 - x0) / 2, (y1 - y0) / 2, h / 2], [0.01] * 3, [0.01] * 3]),
        box_mask=jnp.array([True, False, False]),
        pad_w=jnp.array([x0 - 8.0, y0 - 8.0, 0.0]),
    )


def ddt(fn, t):
    """``(fn(t), d fn / dt)`` by forward-mode autodiff."""
    t = jnp.asarray(t, jnp.result_type(float))
    return jax.jvp(fn, (t,), (jnp.ones_like(t),))


def body_rates(quat_fn, t):
    """Angular velocity and acceleration (body frame) of an attitude trajectory ``quat_fn(t)``."""

    def angvel(tt):
        q, qd = ddt(quat_fn, tt)
        return 2.0 * rotation.quat_mul(rotation.quat_conj(q), qd)[1:]

    return ddt(angvel, t)


# --------------------------------------------------------------------------- generic KF vs filterpy


def test_kf_predict_update_match_filterpy_float64():
    rng = np.random.default_rng(0)
    n, m, k = 4, 2, 2
    F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    A = rng.normal(size=(n, n))
    Q = 0.05 * A @ A.T
    H = rng.normal(size=(k, n))
    Ar = rng.normal(size=(k, k))
    R = 0.5 * Ar @ Ar.T + 0.1 * np.eye(k)
    x0 = rng.normal(size=n)
    P0 = np.diag(rng.uniform(0.5, 2.0, size=n))

    ref = KalmanFilter(dim_x=n, dim_z=k, dim_u=m)
    ref.x, ref.P, ref.F, ref.B, ref.Q, ref.H, ref.R = x0.reshape(n, 1), P0.copy(), F, B, Q, H, R
    with jax.enable_x64(True):
        predict = jax.jit(kalman.kf_predict)
        update = jax.jit(kalman.kf_update)
        x, P = jnp.asarray(x0), jnp.asarray(P0)
        assert x.dtype == jnp.float64
        for step in range(40):
            u = rng.normal(size=m)
            z = rng.normal(size=k) * 3
            active = step % 3 != 2
            ref.predict(u=u.reshape(m, 1))
            x, P = predict(x, P, jnp.asarray(F), jnp.asarray(B), jnp.asarray(u), jnp.asarray(Q))
            np.testing.assert_allclose(x, ref.x.ravel(), rtol=1e-5, atol=1e-8)
            np.testing.assert_allclose(P, ref.P, rtol=1e-5, atol=1e-8)
            if active:
                ref.update(z.reshape(k, 1))
            x, P = update(x, P, jnp.asarray(z), jnp.asarray(H), jnp.asarray(R), active)
            np.testing.assert_allclose(x, ref.x.ravel(), rtol=1e-5, atol=1e-8)
            np.testing.assert_allclose(P, ref.P, rtol=1e-5, atol=1e-8)
            np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(np.asarray(P)).min() > 0


# --------------------------------------------------------------------------- NEES consistency

DT = 0.02
N_STEPS = 250
N_SEEDS = 1000
CHECK_STEPS = [N_STEPS // 2, N_STEPS - 1]


def consistency_setup():
    sens = sensors.SensorsConfig(gps=sensors.GpsConfig(multipath_bias_m=0.0, multipath_noise_m=0.0))
    base = inertial.EstimationConfig(p0_pos_m=0.5, p0_vel_mps=0.2, att_sigma_rad=0.0, range_pointing_sigma_rad=0.0)
    est = inertial.matched_estimation_config(sens, base)
    return sens, est


def simulate_ins(key, sens, est, geom):
    """One world: a smooth random trajectory in front of the wall x = 0, the sensor models and
    the Kalman filter fed with the true attitude. Returns per-step full and position NEES."""
    kt, ks, ki, kl = jax.random.split(key, 4)
    kt = jax.random.split(kt, 6)
    amp = jnp.array([[0.2], [0.2], [0.1]]) * jax.random.normal(kt[0], (3, 3))
    freq = 2 * jnp.pi * jax.random.uniform(kt[1], (3, 3), minval=0.1, maxval=1.0)
    phase = jax.random.uniform(kt[2], (3, 3), maxval=2 * jnp.pi)
    att_ph = jax.random.uniform(kt[3], (3,), maxval=2 * jnp.pi)
    p = jnp.array([-8.0, 15.0, 8.0]) + jax.random.uniform(kt[4], (3,), minval=-2.0, maxval=2.0)
    v = 0.2 * jax.random.normal(kt[5], (3,))

    def quat_fn(t):
        return rotation.quat_from_euler(
            0.05 * jnp.sin(1.3 * t + att_ph[0]), 0.05 * jnp.sin(0.9 * t + att_ph[1]), 0.1 * jnp.sin(0.5 * t + att_ph[2])
        )

    sstate = sensors.init_sensor_state(ks, sens)
    ins0 = inertial.ins_init(est, p, v)
    e0 = jnp.sqrt(jnp.diag(ins0.P)[:6]) * jax.random.normal(ki, (6,))
    ins = inertial.ins_init(est, p + e0[:3], v + e0[3:])

    def body(carry, inp):
        p, v, sstate, ins = carry
        k, key = inp
        t = k * DT
        acc = jnp.sum(amp * jnp.sin(freq * t + phase), axis=-1)
        q = quat_fn(t)
        w, wd = body_rates(quat_fn, t)
        truth = sensors.TrueState(pos_w=p, vel_w=v, quat_wxyz=q, angvel_b=w, acc_w=acc, angacc_b=wd)
        s_next, rd = sensors.sensors_step(key, sens, sstate, truth, geom, k, DT)
        ins = inertial.ins_update(est, ins, rd, q, geom)
        x_true = estimator.true_ins_vector(sens, sstate, p, v)
        out = (estimator.ins_nees(ins, x_true, "full"), estimator.ins_nees(ins, x_true, "pos"), ins.n_rejected, p)
        _, f = sensors.fuse_imus(sens, rd.gyro_b, rd.accel_b)
        ins = inertial.ins_predict(est, ins, f, q, DT)
        p, v = p + v * DT + 0.5 * acc * DT**2, v + acc * DT
        return (p, v, s_next, ins), out

    steps = jnp.arange(N_STEPS)
    _, out = jax.lax.scan(body, (p, v, sstate, ins), (steps, jax.random.split(kl, N_STEPS)))
    return out


def run_consistency(est_list, n_seeds, seed=0):
    sens, _ = consistency_setup()
    geom = box_geom()
    batched = C.stack(est_list)
    n_cfg = len(est_list)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_seeds)
    run = jax.vmap(jax.vmap(simulate_ins, in_axes=(0, None, None, None)), in_axes=(None, None, 0, None))
    batched = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.result_type(float)), batched)
    full, pos, rej, p_true = jax.jit(run)(keys, sens, batched, geom)  # (n_cfg, n_seeds, T)
    assert full.shape == (n_cfg, n_seeds, N_STEPS)
    # the trajectories stay in front of the wall x = 0 (0 < y < 30), well above the ground
    p_true = np.asarray(p_true)
    assert p_true[..., 0].max() < -1 and 2 < p_true[..., 1].min() and p_true[..., 1].max() < 28
    assert p_true[..., 2].min() > 1
    return np.asarray(full), np.asarray(pos), np.asarray(rej)


def chi2_bounds(dof, n):
    lo, hi = chi2.ppf([0.025, 0.975], dof * n) / n
    return lo, hi


def test_kalman_filter_is_nees_consistent_and_detects_overconfidence():
    sens, est = consistency_setup()
    suites = ["all", "baro_range"]
    good = [inertial.with_suite(est, s) for s in suites]
    scale = lambda c: c.replace(
        q_accel_mps2_rthz=c.q_accel_mps2_rthz / 10,
        q_bias_mps3_rthz=c.q_bias_mps3_rthz / 10,
        q_baro_bias_m_rthz=c.q_baro_bias_m_rthz / 10,
        r_baro_m=c.r_baro_m / 10,
        r_range_m=c.r_range_m / 10,
        gps_cov_m2=tuple(v / 100 for v in c.gps_cov_m2),
    )
    bad = [scale(good[0])]
    with jax.enable_x64(True):
        full, pos, rej = run_consistency(good + bad, N_SEEDS)
    lo10, hi10 = chi2_bounds(10, N_SEEDS)
    lo3, hi3 = chi2_bounds(3, N_SEEDS)
    for i, name in enumerate(suites):
        m_full, m_pos = full[i].mean(0), pos[i].mean(0)  # average over seeds, per step
        frac_full = np.mean((m_full >= lo10) & (m_full <= hi10))
        frac_pos = np.mean((m_pos >= lo3) & (m_pos <= hi3))
        print(
            f"{name}: avg NEES full {m_full[CHECK_STEPS]} in [{lo10:.2f}, {hi10:.2f}] (time mean {m_full.mean():.3f},"
            f" {frac_full:.0%} of steps in bounds); pos {m_pos[CHECK_STEPS]} in [{lo3:.2f}, {hi3:.2f}]"
            f" (time mean {m_pos.mean():.3f}, {frac_pos:.0%} of steps)"
        )
        # The per-step average over seeds is chi2(N n) / N when consistent. Errors are strongly
        # correlated in time, so the test is made at two steps, not as a fraction of all steps.
        assert np.all((m_full[CHECK_STEPS] >= lo10) & (m_full[CHECK_STEPS] <= hi10)), name
        assert np.all((m_pos[CHECK_STEPS] >= lo3) & (m_pos[CHECK_STEPS] <= hi3)), name
        assert abs(m_full.mean() / 10 - 1) < 0.05 and abs(m_pos.mean() / 3 - 1) < 0.05
        assert rej[i, :, -1].mean() < 0.01  # the NIS gate practically never fires when consistent
    m_bad = full[-1].mean(0)
    frac_bad = np.mean((m_bad >= lo10) & (m_bad <= hi10))
    print(f"10x too small noise: avg NEES full {m_bad[CHECK_STEPS]}, {frac_bad:.0%} of steps in bounds")
    assert frac_bad < 0.05
    assert np.median(m_bad) > 3 * hi10


# --------------------------------------------------------------------------- complementary filter

CF_DT = 0.01
CF_STEPS = 3000


def inspection_attitude(t, ph):
    """Slow yaw turns of +90 deg (4 s each, at 5, 15, 25 s) and small roll/pitch oscillations."""
    s = lambda x: jnp.where(x <= 0, 0.0, jnp.where(x >= 1, 1.0, x * x * (3 - 2 * x)))
    yaw = ph[2] + 0.5 * jnp.pi * sum(s((t - t0) / 4.0) for t0 in (5.0, 15.0, 25.0))
    roll = 0.1 * jnp.sin(2 * jnp.pi * t / 7.0 + ph[0])
    pitch = 0.1 * jnp.sin(2 * jnp.pi * t / 9.0 + ph[1])
    return rotation.quat_from_euler(roll, pitch, yaw)


def inspection_accel(t, ph):
    return jnp.stack(
        [
            0.1 * jnp.sin(2 * jnp.pi * t / 6.0 + ph[0]),
            0.1 * jnp.cos(2 * jnp.pi * t / 8.0 + ph[1]),
            0.05 * jnp.sin(2 * jnp.pi * t / 5.0 + ph[2]),
        ]
    )


def run_cf(key, sens, cfcfg):
    kp, ks, kl = jax.random.split(key, 3)
    ph = jax.random.uniform(kp, (3,), maxval=2 * jnp.pi)
    sstate = sensors.init_sensor_state(ks, sens)
    geom = box_geom()

    def truth_at(k):
        t = k * CF_DT
        qf = lambda tt: inspection_attitude(tt, ph)
        w, wd = body_rates(qf, t)
        return sensors.TrueState(
            pos_w=jnp.array([-8.0, 15.0, 5.0]),
            vel_w=jnp.zeros(3),
            quat_wxyz=qf(t),
            angvel_b=w,
            acc_w=inspection_accel(t, ph),
            angacc_b=wd,
        )

    keys = jax.random.split(kl, CF_STEPS)
    s1, rd = sensors.sensors_step(keys[0], sens, sstate, truth_at(0.0), geom, 0, CF_DT)
    g0, a0 = sensors.fuse_imus(sens, rd.gyro_b, rd.accel_b)
    cf = complementary.cf_init(cfcfg, a0, rd.mag_b, g0)

    def body(carry, inp):
        cf, ss = carry
        k, key = inp
        truth = truth_at(k * 1.0)
        ss, rd = sensors.sensors_step(key, sens, ss, truth, geom, k, CF_DT)
        g, a = sensors.fuse_imus(sens, rd.gyro_b, rd.accel_b)
        cf = complementary.cf_update(cfcfg, cf, g, a, rd.mag_b, CF_DT, rd.mag_due)
        true_e = rotation.euler_from_quat(truth.quat_wxyz)
        err = rotation.wrap_angle(cf.euler_rad - true_e)
        raw_roll, raw_pitch = complementary.tilt_from_accel(a)
        raw_err = rotation.wrap_angle(jnp.stack([raw_roll, raw_pitch]) - true_e[:2])
        return (cf, ss), (err, estimator.attitude_error_rad(cf.quat_wxyz, truth.quat_wxyz), raw_err)

    _, (err, att, raw) = jax.lax.scan(body, (cf, s1), (jnp.arange(1, CF_STEPS), keys[1:]))
    return err, att, raw, sstate


run_cf_batch = jax.jit(jax.vmap(run_cf, in_axes=(0, None, None)))


def cf_bounds(sens, cfcfg, sstate, t):
    """Per-world error bounds (rad) of roll/pitch and yaw from the noise settings and drawn biases."""
    fz = sensors.fused_imu_noise(sens)
    wa, wg = sensors.imu_weights(sens)
    b_g = np.linalg.norm(np.asarray(wg @ sstate.gyro_bias_b), axis=-1)  # (W,)
    b_a = np.linalg.norm(np.asarray(wa @ sstate.accel_bias_b), axis=-1)
    dt = CF_DT

    def filt_noise(sig_meas, tau):
        k = dt / (tau + dt)
        gyro = float(fz["gyro_noise_rps_rthz"]) * np.sqrt(dt) / np.sqrt(2 * k)  # gyro angle random walk
        return np.sqrt(sig_meas**2 * k / (2 - k) + gyro**2)

    sig_tilt = float(fz["accel_noise_mps2_rthz"]) / np.sqrt(dt) / G  # tilt noise of one accel sample
    a_h, a_z = 0.1 * np.sqrt(2), 0.05  # max horizontal / vertical acceleration of the manoeuvre
    tau_t, tau_y = cfcfg.tau_tilt_s, cfcfg.tau_yaw_s
    init_t = np.arctan(a_h / (G - a_z)) + b_a[:, None] / G + 5 * sig_tilt
    tilt = (
        np.arctan(a_h / (G - a_z))
        + tau_t * b_g[:, None]
        + b_a[:, None] / G
        + 5 * filt_noise(sig_tilt, tau_t)
        + init_t * np.exp(-t / tau_t)
        + 1e-3
    )
    mag = sens.mag
    b_h = mag.field_uT * np.cos(mag.inclination_rad)
    hard = np.linalg.norm(np.asarray(sstate.mag_hard_iron_b_uT), axis=-1)[:, None] / b_h
    sig_yaw = mag.noise_uT / b_h
    coupling = np.tan(mag.inclination_rad) * tilt
    init_y = hard + 5 * sig_yaw + np.tan(mag.inclination_rad) * init_t
    yaw = tau_y * b_g[:, None] + hard + coupling + 5 * filt_noise(sig_yaw, tau_y) + init_y * np.exp(-t / tau_y) + 1e-3
    return tilt, yaw


def test_complementary_filter_error_bounded_on_inspection_manoeuvre():
    sens = sensors.SensorsConfig()
    cfcfg = complementary.CFConfig()
    n_w = 32
    err, att, raw, sstate = run_cf_batch(jax.random.split(jax.random.PRNGKey(7), n_w), sens, cfcfg)
    err, att = np.asarray(err), np.asarray(att)  # (W, T, 3), (W, T)
    t = CF_DT * np.arange(1, CF_STEPS)[None, :]
    tilt_b, yaw_b = cf_bounds(sens, cfcfg, sstate, t)
    print(
        f"CF: max |roll| {np.abs(err[..., 0]).max():.4f}, |pitch| {np.abs(err[..., 1]).max():.4f} rad "
        f"(bound median {np.median(tilt_b[:, -1]):.4f}); max |yaw| {np.abs(err[..., 2]).max():.4f} "
        f"(bound median {np.median(yaw_b[:, -1]):.4f})"
    )
    assert np.all(np.abs(err[..., 0]) <= tilt_b)
    assert np.all(np.abs(err[..., 1]) <= tilt_b)
    assert np.all(np.abs(err[..., 2]) <= yaw_b)
    # the bound is not vacuous: well below the manoeuvre's own tilt (0.1 rad) and turns (pi/2)
    assert np.median(tilt_b[:, -1]) < 0.05 and np.median(yaw_b[:, -1]) < 0.2
    # the quaternion output is the same attitude: its error angle is at most the sum of the Euler errors
    np.testing.assert_array_less(att, np.abs(err).sum(-1) + 1e-4)


def test_complementary_filter_beats_accelerometer_tilt_under_vibration():
    imu = sensors.ImuConfig(accel_noise_mps2_rthz=0.05)
    sens = sensors.SensorsConfig(imu1=imu, imu2=imu.replace(lever_arm_b_m=(-0.06, -0.03, -0.01)))
    err, _, raw, _ = run_cf_batch(jax.random.split(jax.random.PRNGKey(8), 32), sens, complementary.CFConfig())
    rms_cf = np.sqrt(np.mean(np.asarray(err[:, 500:, :2]) ** 2))
    rms_raw = np.sqrt(np.mean(np.asarray(raw[:, 500:]) ** 2))
    print(f"tilt RMS: CF {rms_cf:.4f} rad, raw accelerometer {rms_raw:.4f} rad")
    assert rms_cf < 0.25 * rms_raw


@pytest.mark.parametrize("dt", [0.01, 0.004])
def test_complementary_filter_time_constants_are_rate_independent(dt):
    cfcfg = complementary.CFConfig(tau_tilt_s=1.0, tau_yaw_s=3.0, mag_declination_rad=0.3)
    mag = sensors.MagConfig(noise_uT=0.0, declination_rad=0.3)
    q_true = rotation.quat_from_euler(0.05, -0.03, 0.8)
    accel = sensors.specific_force_b(
        sensors.TrueState(jnp.zeros(3), jnp.zeros(3), q_true, jnp.zeros(3), jnp.zeros(3), jnp.zeros(3)), jnp.zeros(3)
    )
    mag_b = sensors.mag_measure(jax.random.PRNGKey(0), mag, jnp.zeros(3), q_true)
    # static alignment from one noise-free sample is exact
    np.testing.assert_allclose(complementary.cf_init(cfcfg, accel, mag_b).euler_rad, [0.05, -0.03, 0.8], atol=1e-5)
    truth = np.array([0.05, -0.03, 0.8])
    step = jax.jit(lambda c: complementary.cf_update(cfcfg, c, jnp.zeros(3), accel, mag_b, dt))

    def run(e0, tau):
        e = truth + e0
        z = jnp.zeros(3)
        cf = complementary.CFState(
            euler_rad=jnp.asarray(e), quat_wxyz=rotation.quat_from_euler(*e), gyro_prev_b=z, gyro_bias_b=z
        )
        for _ in range(int(round(tau / dt))):
            cf = step(cf)
        return np.asarray(cf.euler_rad) - truth

    # after one time constant an initial error has decayed to exp(-1) of itself (any rate)
    tilt_err = run(np.array([0.04, -0.03, 0.0]), cfcfg.tau_tilt_s)
    np.testing.assert_allclose(tilt_err[:2], np.array([0.04, -0.03]) * np.exp(-1), rtol=0.03)
    yaw_err = run(np.array([0.0, 0.0, 0.1]), cfcfg.tau_yaw_s)
    np.testing.assert_allclose(yaw_err, [0.0, 0.0, 0.1 * np.exp(-1)], rtol=0.03, atol=1e-6)


# --------------------------------------------------------------------------- full estimator, suites


def test_estimator_step_sweeps_suites_in_one_vmap():
    dt, n_steps, per = 0.01, 1500, 2
    sens = sensors.SensorsConfig()
    est = inertial.matched_estimation_config(sens)
    names = list(inertial.SUITES)
    cfgs = C.stack([inertial.with_suite(est, s) for s in names for _ in range(per)])
    n = len(names) * per
    geom = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), box_geom())

    def world(key, cfg, geom):
        kp, ks, kl = jax.random.split(key, 3)
        ph = jax.random.uniform(kp, (3,), maxval=2 * jnp.pi)
        quat_fn = lambda t: rotation.quat_from_euler(
            0.03 * jnp.sin(t + ph[0]), 0.03 * jnp.sin(0.7 * t + ph[1]), 0.1 * jnp.sin(0.3 * t)
        )
        pos_fn = lambda t: (
            jnp.array([-8.0, 15.0, 5.0])
            + jnp.stack([0.5 * jnp.sin(0.4 * t + ph[2]), 2.0 * jnp.sin(0.2 * t), 0.5 * jnp.sin(0.3 * t)])
        )

        def truth_at(t):
            p, v = ddt(pos_fn, t)
            acc = ddt(lambda tt: ddt(pos_fn, tt)[1], t)[1]
            w, wd = body_rates(quat_fn, t)
            return sensors.TrueState(pos_w=p, vel_w=v, quat_wxyz=quat_fn(t), angvel_b=w, acc_w=acc, angacc_b=wd)

        ss = sensors.init_sensor_state(ks, sens)
        keys = jax.random.split(kl, n_steps)
        ss, rd = sensors.sensors_step(keys[0], sens, ss, truth_at(0.0), geom, 0, dt)
        st = estimator.estimator_init(sens, cfg, rd, *ddt(pos_fn, 0.0))

        def body(carry, inp):
            st, ss = carry
            k, key = inp
            truth = truth_at(k * dt)
            ss, rd = sensors.sensors_step(key, sens, ss, truth, geom, k, dt)
            st = estimator.estimator_step(sens, cfg, st, rd, geom, dt)
            P = st.ins.P
            return (st, ss), (estimator.position_error_m(st.pos_w, truth.pos_w), P)

        (st, _), (perr, Ps) = jax.lax.scan(body, (st, ss), (jnp.arange(n_steps), keys))
        return st, perr, Ps

    st, perr, Ps = jax.jit(jax.vmap(world))(jax.random.split(jax.random.PRNGKey(0), n), cfgs, geom)
    assert st.ins.x.dtype == jnp.float32 and Ps.dtype == jnp.float32
    # the float32 covariance stays exactly symmetric and positive definite at every step, in every suite
    Ps = np.asarray(Ps, np.float64)
    np.testing.assert_array_equal(Ps, np.swapaxes(Ps, -1, -2))
    eig = np.linalg.eigvalsh(Ps)
    print("min eig / max eig by suite", (eig[..., 0] / eig[..., -1]).reshape(len(names), -1).min(1))
    assert eig[..., 0].min() > 0
    final = np.asarray(perr[:, -1]).reshape(len(names), per)
    acc = np.asarray(st.ins.n_accepted).reshape(len(names), per, len(inertial.AIDING_SENSORS))
    P = np.asarray(st.ins.P)
    assert np.all(np.isfinite(P)) and np.linalg.eigvalsh(P).min() > 0
    table = {s: float(final[i].mean()) for i, s in enumerate(names)}
    print("final position error by suite (m):", {k: round(v, 3) for k, v in table.items()})
    for i, s in enumerate(names):
        for j, sensor in enumerate(inertial.AIDING_SENSORS):
            if sensor in inertial.SUITES[s]:
                assert acc[i, :, j].min() > 0.9 * n_steps * dt * getattr(sens, sensor).rate_hz * (
                    0.9 if sensor == "range" else 1
                )
            else:
                assert acc[i, :, j].max() == 0
    assert table["all"] < 1.5 and table["baro_range"] < table["imu_only"]
    assert table["imu_only"] > 3 * table["all"]


# --------------------------------------------------------------------------- metrics, config


def test_metrics_against_scipy_and_hand_values():
    rots = Rotation.random(10, random_state=3)
    for a, b in zip(rots[:5], rots[5:], strict=True):
        qa, qb = jnp.asarray(np.roll(a.as_quat(), 1)), jnp.asarray(np.roll(b.as_quat(), 1))
        np.testing.assert_allclose(estimator.attitude_error_rad(qa, qb), (a.inv() * b).magnitude(), atol=1e-5)
        np.testing.assert_allclose(estimator.attitude_error_rad(qa, -qa), 0.0, atol=1e-3)
    P = jnp.diag(jnp.array([4.0, 1.0, 0.25]))
    np.testing.assert_allclose(kalman.nees(jnp.array([2.0, 1.0, 0.5]), P), 3.0, rtol=1e-6)
    np.testing.assert_allclose(estimator.position_error_m(jnp.array([3.0, 4.0, 0.0]), jnp.zeros(3)), 5.0)
    ins = inertial.ins_init(inertial.EstimationConfig(p0_pos_m=2.0), jnp.zeros(3))
    np.testing.assert_allclose(estimator.ins_nees(ins, jnp.zeros(10).at[0].set(2.0), "pos"), 1.0, rtol=1e-6)
    with pytest.raises(ConfigError, match="block"):
        estimator.ins_nees(ins, jnp.zeros(10), "attitude")


def test_matched_defaults_and_suites():
    off = {"use_pad": 0.0, "use_scan": 0.0}
    assert inertial.suite_flags("imu_only") == {"use_baro": 0.0, "use_range": 0.0, "use_gps": 0.0, **off}
    assert inertial.suite_flags("baro_range") == {"use_baro": 1.0, "use_range": 1.0, "use_gps": 0.0, **off}
    assert set(inertial.SUITES) == {"imu_only", "baro", "range", "gps", "baro_range", "all"}
    d = inertial.EstimationConfig()
    assert d.use_baro == d.use_range == d.use_gps == 0.0  # the paper's IMU-only baseline
    m = inertial.matched_estimation_config(sensors.SensorsConfig(), d)
    for f in (
        "q_accel_mps2_rthz",
        "q_bias_mps3_rthz",
        "q_baro_bias_m_rthz",
        "r_baro_m",
        "r_range_m",
        "p0_accel_bias_mps2",
        "p0_baro_bias_m",
    ):
        np.testing.assert_allclose(float(getattr(m, f)), getattr(d, f), rtol=1e-5, err_msg=f)


def test_bad_estimation_config_raises_naming_the_field():
    with pytest.raises(ConfigError, match="r_baro_m"):
        C.from_dict(inertial.EstimationConfig, {"r_baro_m": -0.1})
    with pytest.raises(ConfigError, match="q_accel_mps2_rthz"):
        C.from_dict(inertial.EstimationConfig, {"q_accel_mps2_rthz": -1.0})
    with pytest.raises(ConfigError, match="gps_cov_m2"):
        C.from_dict(inertial.EstimationConfig, {"gps_cov_m2": [1.0, 2.0, 0.0, 1.0, 0.0, 1.0]})  # |corr| > 1
    with pytest.raises(ConfigError, match="gps_cov_m2"):
        C.from_dict(inertial.EstimationConfig, {"gps_cov_m2": [1.0, 0.0, 0.0, -1.0, 0.0, 1.0]})
    with pytest.raises(ConfigError, match="cf.tau_tilt_s"):
        C.from_dict(inertial.EstimationConfig, {"cf": {"tau_tilt_s": -1.0}})
    with pytest.raises(ConfigError, match="use_gps"):
        C.from_dict(inertial.EstimationConfig, {"use_gps": 2.0})
    with pytest.raises(ConfigError, match="scan_assoc_m"):
        C.from_dict(inertial.EstimationConfig, {"scan_assoc_m": [3.0, 3.0, 2.0, 1.0, -1.0]})
    with pytest.raises(ConfigError, match="scan_assoc_m"):
        C.from_dict(inertial.EstimationConfig, {"scan_assoc_m": []})
    with pytest.raises(ConfigError, match="p0_pos_m"):
        inertial.EstimationConfig(p0_pos_m=-1.0).check()
    with pytest.raises(ConfigError, match="suite"):
        inertial.suite_flags("lidar_only")
    with pytest.raises(ConfigError, match="sonar"):
        inertial.sensor_flags(["baro", "sonar"])
    with pytest.raises(ConfigError, match="gps_cov_m2"):
        inertial.check_covariance("gps_cov_m2", np.array([[1.0, 0.5], [0.4, 1.0]]))
    batched = C.stack(
        [inertial.EstimationConfig(), inertial.EstimationConfig(gps_cov_m2=(1.0, 1.5, 0.0, 1.0, 0.0, 4.0))]
    )
    with pytest.raises(ConfigError, match="gps_cov_m2"):  # one bad world in a per-world batch
        batched.check()
    ok = C.from_dict(inertial.EstimationConfig, {"gps_cov_m2": [1.0, 0.5, 0.0, 1.0, 0.0, 4.0], "use_baro": 1.0})
    assert ok.use_baro == 1.0


# --------------------------------------------------------------------------- safeguards of the in-flight filter


def test_gps_reset_recovers_a_filter_that_lost_the_drone():
    """A filter 50 m off with a small covariance gates every fix out; after ``gps_reset_after`` of them
    the position is reset to the fix (and never without the reset)."""
    cfg = inertial.EstimationConfig(use_gps=1.0, gps_multipath_m=0.0)
    truth = jnp.array([-8.0, 15.0, 5.0])
    ins0 = inertial.ins_init(cfg, truth + jnp.array([50.0, 0.0, 0.0]))
    keys = jax.random.split(jax.random.PRNGKey(0), 15)

    def run(c):
        ins = before = ins0
        for i, k in enumerate(keys):
            ins = inertial.ins_update_gps(c, ins, truth + jax.random.normal(k, (3,)) * jnp.array([1.0, 1.0, 2.0]))
            if i == int(c.gps_reset_after) - 2:
                before = ins
        return before, ins

    before, after = run(cfg)
    assert int(before.n_resets) == 0 and int(before.n_rejected[2]) == cfg.gps_reset_after - 1
    assert int(after.n_resets) == 1
    assert float(jnp.linalg.norm(after.pos_w - truth)) < 5.0
    np.testing.assert_allclose(np.diag(np.asarray(after.P))[3:6], cfg.reset_vel_sigma_mps**2, rtol=0.5)
    _, never = run(cfg.replace(gps_reset_after=0.0))
    assert int(never.n_resets) == 0 and int(never.n_rejected[2]) == len(keys)
    assert float(jnp.linalg.norm(never.pos_w - truth)) > 45.0


def test_baro_reset_recovers_a_filter_that_lost_the_altitude():
    """A filter 6 m low with a small covariance gates every baro sample out; after
    ``baro_reset_after`` of them the altitude is reset to baro minus the bias estimate, the
    covariance stays symmetric positive definite, and the filter then accepts samples again."""
    cfg = inertial.EstimationConfig(use_baro=1.0)
    z_true, bias = 7.0, 0.3
    ins0 = inertial.ins_init(cfg, jnp.array([0.0, 0.0, z_true - 6.0]))
    ins0 = ins0.replace(x=ins0.x.at[inertial.IDX_BARO_BIAS].set(bias), P=ins0.P.at[2, 2].set(0.01).at[9, 9].set(0.01))
    keys = jax.random.split(jax.random.PRNGKey(1), 30)

    def run(c):
        ins = ins0
        for k in keys:
            ins = inertial.ins_update_baro(c, ins, z_true + bias + 0.1 * jax.random.normal(k, ()))
        return ins

    after = run(cfg)
    assert int(after.n_resets) == 1
    assert int(after.n_rejected[0]) == cfg.baro_reset_after
    assert int(after.n_accepted[0]) == len(keys) - cfg.baro_reset_after  # every sample after the reset
    assert abs(float(after.pos_w[2]) - z_true) < 0.2
    P = np.asarray(after.P)
    np.testing.assert_allclose(P, P.T, atol=1e-7)
    assert np.linalg.eigvalsh(P).min() > 0
    never = run(cfg.replace(baro_reset_after=0.0))
    assert int(never.n_resets) == 0 and int(never.n_rejected[0]) == len(keys)
    assert abs(float(never.pos_w[2]) - z_true) > 5.0


def test_gps_covariance_grows_near_the_building_and_matches_the_sensor():
    sens = sensors.SensorsConfig()
    cfg = inertial.matched_estimation_config(sens)
    assert cfg.gps_multipath_m == pytest.approx(np.hypot(sens.gps.multipath_bias_m, sens.gps.multipath_noise_m))
    base = np.asarray(inertial.gps_cov_matrix(cfg.gps_cov_m2))
    at_wall = np.asarray(inertial.gps_cov_near(cfg, 0.0))
    np.testing.assert_allclose(at_wall - base, cfg.gps_multipath_m**2 * np.eye(3), rtol=1e-5)
    d = 7.0
    np.testing.assert_allclose(
        np.asarray(inertial.gps_cov_near(cfg, d)) - base,
        (cfg.gps_multipath_m * np.exp(-d / cfg.gps_multipath_scale_m)) ** 2 * np.eye(3),
        rtol=1e-5,
    )
    np.testing.assert_allclose(np.asarray(inertial.gps_cov_near(cfg, 1e6)), base, atol=1e-6)
    clean = inertial.matched_estimation_config(
        sensors.SensorsConfig(gps=sensors.GpsConfig(multipath_bias_m=0.0, multipath_noise_m=0.0))
    )
    assert clean.gps_multipath_m == 0.0


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 60.0])
def test_range_variance_carries_the_beam_pointing_error(yaw_deg):
    """The innovation variance of a range update is P-part + r^2 + (sigma * range * tan(incidence))^2."""
    with jax.enable_x64(True):
        geom = box_geom()
        cfg = inertial.EstimationConfig(use_range=1.0, range_pointing_sigma_rad=0.03)
        ins = inertial.ins_init(cfg, jnp.array([-5.0, 15.0, 5.0], jnp.float64))
        q = rotation.quat_from_euler(0.0, 0.0, np.deg2rad(yaw_deg))  # beam along body +x towards the wall x = 0
        rng = 5.0 / np.cos(np.deg2rad(yaw_deg))
        out = inertial.ins_update_range(cfg, ins, rng + 0.5, True, q, geom)  # 0.5 m innovation
        h = np.array([-1.0 / np.cos(np.deg2rad(yaw_deg)), 0.0, 0.0])  # d range / d pos on the wall x = 0
        s_pos = h @ np.asarray(ins.P)[:3, :3] @ h
        var = s_pos + cfg.r_range_m**2 + (0.03 * rng * np.tan(np.deg2rad(yaw_deg))) ** 2
        assert float(out.nis[1]) == pytest.approx(0.5**2 / var, rel=1e-6)


def test_at_rest_alignment_estimates_the_gyro_bias():
    from uavjax.mission import hooks, settings
    from uavjax.sim import loop
    from uavjax.vehicle import airframe
    from uavjax.world.scene import sample_scene

    cfg = settings.from_mapping({})
    scene = sample_scene(jax.random.key(1), cfg.scene)
    _, mx = airframe.build_model(0, 0, cfg.sim.dt_s)
    d = loop.init_state(mx, scene.home_w).data
    _, wg = sensors.imu_weights(cfg.sensors)
    errs, biases = [], []
    for seed in range(8):
        b = hooks.init_estimator(cfg, scene, d, jax.random.key(seed), cfg_align_s=cfg.estimation.align_s)
        true_bias = np.asarray(wg @ b.sens.gyro_bias_b)
        errs.append(np.linalg.norm(np.asarray(b.est.cf.gyro_bias_b) - true_bias))
        biases.append(np.linalg.norm(true_bias))
    n = round(cfg.estimation.align_s * cfg.sim.ctrl_hz)
    sigma_mean = cfg.sensors.imu1.gyro_noise_rps_rthz * np.sqrt(cfg.sim.ctrl_hz) / np.sqrt(2 * n)  # 2 IMUs fused
    assert max(errs) < 6 * sigma_mean * np.sqrt(3) + 1e-5
    assert np.median(biases) > 10 * max(errs)  # the bias it removes is far larger than what it leaves
    b0 = hooks.init_estimator(cfg, scene, d, jax.random.key(0), cfg_align_s=0.0)
    assert float(jnp.abs(b0.est.cf.gyro_bias_b).max()) == 0.0


def test_pad_marker_is_seen_only_inside_the_downward_cone_and_fixes_the_position():
    """The landing-pad marker: seen below the drone, not 3 m off at 2 m height (56 deg > the 34 deg
    half FOV) nor when the drone is tilted 60 deg; its update pulls a 1 m off estimate to
    within a few centimetres, with the variance the sensor's noise (matched config) predicts."""
    sens = sensors.SensorsConfig()
    pad = jnp.array([-8.0, -8.0, 0.0])
    level = jnp.array([1.0, 0.0, 0.0, 0.0])
    tilted = rotation.quat_from_euler(0.0, 1.05, 0.0)
    key = jax.random.PRNGKey(3)
    rel, seen = sensors._pad(jax.random.normal(key, (3,)), sens.pad, pad, pad + jnp.array([0.2, -0.1, 2.0]), level)
    assert bool(seen)
    np.testing.assert_allclose(rel, [-0.2, 0.1, -2.0], atol=6 * sensors.pad_sigma_m(sens.pad, 2.0))
    assert not bool(sensors._pad(jnp.zeros(3), sens.pad, pad, pad + jnp.array([3.0, 0.0, 2.0]), level)[1])
    assert not bool(sensors._pad(jnp.zeros(3), sens.pad, pad, pad + jnp.array([0.0, 0.0, 2.0]), tilted)[1])
    assert not bool(sensors._pad(jnp.zeros(3), sens.pad, pad, pad + jnp.array([0.0, 0.0, 9.0]), level)[1])

    cfg = inertial.matched_estimation_config(sens).replace(use_pad=1.0)
    truth = pad + jnp.array([0.3, 0.2, 1.5])
    ins = inertial.ins_init(cfg.replace(p0_pos_m=1.0), truth + jnp.array([1.0, -1.0, 0.5]))
    errs = []
    for k in jax.random.split(key, 20):
        r, s = sensors._pad(jax.random.normal(k, (3,)), sens.pad, pad, truth, level)
        ins = inertial.ins_update_pad(cfg, ins, r, level, pad, s)
        errs.append(float(jnp.linalg.norm(ins.pos_w - truth)))
    assert int(ins.n_accepted[3]) == 20 and errs[-1] < 0.03
    sigma = float(sensors.pad_sigma_m(sens.pad, float(jnp.linalg.norm(truth - pad))))
    var = sigma**2 + (cfg.att_sigma_rad * float(jnp.linalg.norm(truth - pad))) ** 2
    np.testing.assert_allclose(np.diag(np.asarray(ins.P))[:3], var / 20, rtol=0.2)
    off = inertial.ins_update_pad(cfg.replace(use_pad=0.0), inertial.ins_init(cfg, truth + 1.0), r, level, pad, True)
    assert int(off.n_accepted[3]) == 0


def _true_scan(pos, quat, geom, sens, key):
    return sensors.scan_measure(jax.random.normal(key, (sens.scan.n_beams,)), sens.scan, geom, pos, quat)


@pytest.mark.parametrize(
    "where, err, tol_x, tol_y",
    [
        ("beside the east wall", (0.5, 0.8), 0.05, None),  # one wall: fixes its normal (x) only
        ("off the north-east corner", (0.5, 0.8), 0.05, 0.05),  # two walls: both axes
        ("off the north-east corner", (-2.0, 2.5), 0.1, 0.1),  # metres off: re-association converges
    ],
)
def test_scan_matching_fixes_the_observable_axes(where, err, tol_x, tol_y):
    """Scan matching against the known walls (box x 0..20, y 0..30): beside one wall only its
    normal is observable and the along-wall error is left alone; off a corner both axes are fixed,
    also from metres off (re-association with shrinking radii)."""
    geom = box_geom()
    sens = sensors.SensorsConfig()
    cfg = inertial.matched_estimation_config(sens).replace(use_scan=1.0)
    truth = jnp.array([24.0, 15.0, 5.0]) if where == "beside the east wall" else jnp.array([23.0, 33.0, 5.0])
    q = rotation.quat_from_euler(0.02, -0.01, 2.3)
    ins = inertial.ins_init(cfg.replace(p0_pos_m=3.0), truth + jnp.array([*err, 0.0]))
    for k in jax.random.split(jax.random.PRNGKey(5), 3):
        r, hit = _true_scan(truth, q, geom, sens, k)
        ins = inertial.ins_update_scan(cfg, ins, r, hit, q, geom)
    assert int(ins.n_accepted[4]) == 3
    dx, dy = np.asarray(ins.pos_w - truth)[:2]
    assert abs(dx) < tol_x
    if tol_y is None:
        assert abs(dy - err[1]) < 0.05  # unobservable along the wall: unchanged
        assert float(ins.P[1, 1]) > 8.0 and float(ins.P[0, 0]) < 0.01
    else:
        assert abs(dy) < tol_y
    P = np.asarray(ins.P)
    np.testing.assert_allclose(P, P.T, atol=1e-9)
    assert np.linalg.eigvalsh(P).min() > 0


def test_scan_matching_ignores_returns_from_no_wall_and_the_off_switch():
    """A scan of ground / far returns (no wall near) does not update; use_scan = 0 never does."""
    geom = box_geom()
    sens = sensors.SensorsConfig()
    cfg = inertial.matched_estimation_config(sens).replace(use_scan=1.0)
    truth = jnp.array([-30.0, -30.0, 5.0])  # 30+ m from the building: no return within range
    q = rotation.quat_from_euler(0.0, 0.0, 0.4)
    r, hit = _true_scan(truth, q, geom, sens, jax.random.PRNGKey(0))
    ins = inertial.ins_update_scan(cfg, inertial.ins_init(cfg, truth), r, hit, q, geom)
    assert int(ins.n_accepted[4]) == 0 and int(ins.n_rejected[4]) == 0
    near = jnp.array([23.0, 33.0, 5.0])
    r, hit = _true_scan(near, q, geom, sens, jax.random.PRNGKey(1))
    off = inertial.ins_update_scan(cfg.replace(use_scan=0.0), inertial.ins_init(cfg, near + 0.5), r, hit, q, geom)
    assert int(off.n_accepted[4]) == 0
    np.testing.assert_allclose(off.pos_w, near + 0.5)


def test_scan_inlier_fraction_drops_a_scan_mostly_off_the_known_walls():
    """``scan_inlier_frac``: a scan whose returns mostly lie off the known walls (here: half of the
    wall returns replaced by returns 1.5 m short, as from an unmapped obstacle) is dropped when the
    associated share falls under the fraction; at the default (0) it still updates."""
    geom = box_geom()
    sens = sensors.SensorsConfig()
    cfg = inertial.matched_estimation_config(sens).replace(use_scan=1.0)
    truth = jnp.array([23.0, 33.0, 5.0])
    q = rotation.quat_from_euler(0.0, 0.0, 0.4)
    r, hit = _true_scan(truth, q, geom, sens, jax.random.PRNGKey(2))
    idx = np.nonzero(np.asarray(hit))[0]
    clutter = idx[::2][: (len(idx) * 2) // 3]
    r = r.at[clutter].add(-1.5)
    assert cfg.scan_inlier_frac == 0.0
    ins0 = inertial.ins_init(cfg, truth)
    assert int(inertial.ins_update_scan(cfg, ins0, r, hit, q, geom).n_accepted[4]) == 1
    strict = cfg.replace(scan_inlier_frac=0.9)
    out = inertial.ins_update_scan(strict, ins0, r, hit, q, geom)
    assert int(out.n_accepted[4]) == 0 and int(out.n_rejected[4]) == 0
    np.testing.assert_allclose(out.pos_w, truth)


def test_due_sensors_as_real_branches_match_the_masked_updates():
    """The loop's control tick is the same in every world, so the slow sensors and their Kalman updates
    run as real branches (``sensors_step(lazy=True)``, ``lax.cond`` in ``ins_update``); given a tick that
    differs per world (batched), the same code runs every update masked. Both give the
    same filter: the branches compile into separate XLA computations, so float32 rounding may differ
    (then by a few ulps; that is the only source of the mission-level differences in CHANGELOG.md)."""
    dt, n_steps, n = 0.02, 400, 4
    sens = sensors.SensorsConfig()
    cfg = inertial.matched_estimation_config(sens).replace(use_baro=1.0, use_range=1.0, use_gps=1.0, use_scan=1.0)
    geom = box_geom()

    def truth_at(t, ph):
        pos_fn = lambda t: (
            jnp.array([-6.0, 15.0, 5.0])
            + jnp.stack(  # noqa: E731
                [0.5 * jnp.sin(0.4 * t + ph), 2.0 * jnp.sin(0.2 * t), 0.5 * jnp.sin(0.3 * t)]
            )
        )
        quat_fn = lambda t: rotation.quat_from_euler(
            0.03 * jnp.sin(t + ph), 0.02 * jnp.sin(0.7 * t), 0.1 * jnp.sin(0.3 * t)
        )  # noqa: E731
        p, v = ddt(pos_fn, t)
        acc = ddt(lambda tt: ddt(pos_fn, tt)[1], t)[1]
        w, wd = body_rates(quat_fn, t)
        return sensors.TrueState(pos_w=p, vel_w=v, quat_wxyz=quat_fn(t), angvel_b=w, acc_w=acc, angacc_b=wd)

    def run(batched_tick: bool):
        def world(key, ph, offset):
            ks, kl = jax.random.split(key)
            ss = sensors.init_sensor_state(ks, sens)
            ss, rd = sensors.sensors_step(kl, sens, ss, truth_at(0.0, ph), geom, 0, dt)
            st = estimator.estimator_init(sens, cfg, rd, truth_at(0.0, ph).pos_w)

            def body(carry, k):
                st, ss = carry
                tick = k + offset if batched_tick else k  # offset: a zero that is batched
                truth = truth_at(k * dt, ph)
                ss, rd = sensors.sensors_step(jax.random.fold_in(kl, k), sens, ss, truth, geom, tick, dt, lazy=True)
                return (estimator.estimator_step(sens, cfg, st, rd, geom, dt), ss), None

            (st, _), _ = jax.lax.scan(body, (st, ss), jnp.arange(1, n_steps))
            return st

        keys = jax.random.split(jax.random.key(3), n)
        return jax.jit(jax.vmap(world))(keys, jnp.linspace(0.0, 2.0, n), jnp.zeros(n, jnp.int32))

    a, b = run(False), run(True)
    np.testing.assert_array_equal(np.asarray(a.ins.n_accepted), np.asarray(b.ins.n_accepted))
    assert np.asarray(a.ins.n_accepted).min(axis=0)[list(inertial.AIDING_SENSORS).index("scan")] > 0
    dx = np.abs(np.asarray(a.ins.x) - np.asarray(b.ins.x)).max()
    print("max state difference, branches vs masked:", dx)
    assert dx < 1e-4
