"""Foundation: MJX quadrotor under the paper's PID, batched over worlds."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from uavjax.core.config import ConfigError, broadcast, stack
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.mission import settings
from uavjax.sim import loop
from uavjax.sim.types import Waypoints
from uavjax.vehicle import airframe, control
from uavjax.world.scene import sample_scenes


def _setup(cfg_dict, n_worlds, seed=0):
    cfg = settings.from_mapping(cfg_dict)
    scenes = sample_scenes(jax.random.key(seed), cfg.scene, n_worlds)
    worlds = loop.build_worlds(cfg, scenes)
    return cfg, scenes, worlds


def _hover_wps(home, offset, hover_s=60.0):
    """Take off to ``home + (0,0,2)`` then go to ``home + offset`` and hold there."""
    pts = jnp.stack([home + jnp.array([0.0, 0.0, 2.0]), home + offset])
    return Waypoints.from_list(pts, hover_s=jnp.array([0.0, hover_s]))


# The hover and step-response tests fly one program (same config, one world, two waypoints).
STEP_FLIGHT = {"sim": {"max_time_s": 20.0, "record_hz": 10.0}}


def test_hover_holds_altitude_within_2cm():
    cfg, scenes, worlds = _setup(STEP_FLIGHT, 1)
    home = scenes.home_w
    up = jnp.array([0.0, 0.0, 3.0])
    wps = jax.vmap(lambda h: Waypoints.from_list(jnp.stack([h + up, h + up]), hover_s=jnp.array([4.0, 100.0])))(home)
    st, tr = loop.fly(cfg, broadcast(cfg, 1), worlds, wps, loop.initial_states(worlds, home))
    t, z = np.asarray(tr.t_s[0]), np.asarray(tr.pos_w[0, :, 2] - home[0, 2])
    hold = (t > 7.9) & (t < 18.1) & np.asarray(tr.valid[0])  # after the climb has settled
    assert hold.sum() >= 100  # 10 s at 10 Hz
    assert np.max(np.abs(z[hold] - 3.0)) < 0.02


def test_step_response_paper_gains():
    """5 m step in x, y and z from hover with Kp 1.0, Kd 0.5, Ki 1e-4.

    Bounds, derived from the linearised loop: with the velocity loop a first-order
    lag tau_v = 1/vel_kp (1/3 s), the error obeys tau_v e'' + (1 + Kd) e' + Kp e = 0,
    whose roots (-0.81, -3.69 1/s) are real: no overshoot in the linear regime, so
    overshoot is bounded by what the integrators add (asserted < 0.1 m).  The
    horizontal speed is clamped at max_speed (2 m/s) until Kp e - Kd v < 2, i.e.
    e < 3 m per axis pair (|e_xy| = 5 sqrt 2 -> 4.2 m), ~1.5 s; the climb is clamped
    at 1.5 m/s.  From there the slowest pole (0.81 1/s) brings 4 m to 0.1 m in
    ln(40)/0.81 = 4.6 s; with the integrators' slow tail a settling bound of 10 s.
    """
    cfg, scenes, worlds = _setup(STEP_FLIGHT, 1)
    home = scenes.home_w
    start = jnp.array([0.0, 0.0, 3.0])
    step = jnp.array([5.0, 5.0, 5.0])
    pts = jax.vmap(lambda h: jnp.stack([h + start, h + start + step]))(home)
    wps = jax.vmap(lambda p: Waypoints.from_list(p, hover_s=jnp.array([4.0, 100.0])))(pts)
    st, tr = loop.fly(cfg, broadcast(cfg, 1), worlds, wps, loop.initial_states(worlds, home))
    t = np.asarray(tr.t_s[0])
    pos = np.asarray(tr.pos_w[0] - home[0] - start)
    tgt = np.asarray(tr.target_w[0] - home[0] - start)
    t0 = t[np.argmax(np.linalg.norm(tgt - np.asarray(step), axis=1) < 1e-6)]  # step time
    after = t >= t0
    err = pos[after] - np.asarray(step)
    overshoot = np.max(err, axis=0)  # along +x, +y, +z beyond the target
    assert np.all(overshoot < 0.1), overshoot
    settled = np.all(np.abs(err) < 0.1, axis=1)
    # settling time: first time after which the error stays inside 0.1 m
    last_out = np.max(np.nonzero(~settled)[0]) if (~settled).any() else -1
    t_settle = t[after][last_out + 1] - t0
    assert t_settle < 10.0, t_settle
    assert t_settle > 3.0  # the speed clamp alone needs > 2.5 s for 5 m


def test_mjx_matches_mujoco_c_mj_step():
    m, mx = airframe.build_model(0, 0, 0.002)
    n = 1000  # 2 s
    t = np.arange(n) * 0.002
    base = airframe.MASS_KG * GRAVITY_MPS2 / 4
    cmd = np.stack([base * (1.02 + 0.01 * np.sin(2 * np.pi * t * f)) for f in (1.0, 1.3, 0.7, 1.1)], -1)
    cmd = cmd.astype(np.float32)
    d = mujoco.MjData(m)
    d.qpos[2] = 1.0
    ref = []
    for k in range(n):
        d.ctrl[:] = cmd[k]
        mujoco.mj_step(m, d)
        ref.append(d.qpos.copy())
    ref = np.array(ref)
    dx = mjx.make_data(mx)
    dx = dx.replace(qpos=dx.qpos.at[2].set(1.0))

    def step(d, c):
        d = mjx.step(mx, d.replace(ctrl=c))
        return d, d.qpos

    _, qs = jax.jit(lambda d: jax.lax.scan(step, d, jnp.asarray(cmd)))(dx)
    qs = np.asarray(qs)
    assert np.linalg.norm(ref[-1, :3] - [0, 0, 1.0]) > 0.2  # the commands really moved it
    np.testing.assert_allclose(qs[:, :3], ref[:, :3], atol=1e-4)  # m, float32 vs float64
    np.testing.assert_allclose(qs[:, 3:], ref[:, 3:], atol=1e-4)  # quaternion


def _contact_scenarios(n_steps: int):
    """Initial (x m, z m, vx m/s) and rotor commands (n_steps, 4) N for four contact cases."""
    t = np.arange(n_steps) * 0.002
    hover = airframe.MASS_KG * GRAVITY_MPS2 / 4
    r = airframe.COLLISION_RADIUS_M
    rest = np.zeros((n_steps, 4))
    takeoff = np.repeat(np.clip(t / 1.0, 0.0, 1.15)[:, None] * hover, 4, 1)  # thrust ramp off the floor
    touchdown = np.full((n_steps, 4), 0.7 * hover)  # sinks 0.3 m onto the floor, motors cut half way
    touchdown[n_steps // 2 :] = 0.0
    touchdown[:, 0] *= 1.05  # a yaw and roll torque, so it lands tilted and the contact has friction
    wall = np.full((n_steps, 4), hover)  # hovers into the wall at 1.5 m/s
    inits = np.array([[0.0, r, 0.0], [0.0, r, 0.0], [0.0, r + 0.3, 0.0], [0.3, 2.0, 1.5]])
    return inits, np.stack([rest, takeoff, touchdown, wall]).astype(np.float32)


def test_line_search_iterations_match_the_default_and_mujoco_c_in_contact():
    """The shipped ``ls_iterations`` against MuJoCo's default (50) and C ``mj_step`` in contact.

    Four 2 s cases: resting on the floor with motors off, a thrust ramp off the floor, a tilted
    touchdown, and a hover into a wall (a building box whose face is at x = 1 m; it is compiled in
    place because C's mid-phase keeps the compile-time bounds of static geoms). MJX with the
    shipped value stays within 1e-5 m of MJX at 50 steps (float32 rounding: a touchdown's line
    search needs up to ~40 steps, stopping earlier moved it < 1e-6 m), and no farther from C
    (float64) than MJX at 50 steps is, plus the same 1e-5 m.
    """
    n = 1000
    wall = 'name="bldg0" type="box" pos="1.5 0 2" size="0.5 3 2"'
    xml = airframe.world_xml(0, 0, 0.002).replace('name="bldg0" type="box" pos="0 0 -1000" size="0.01 0.01 0.01"', wall)
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.opt.ls_iterations == airframe.LS_ITERATIONS < 50
    inits, cmds = _contact_scenarios(n)

    def c_flight(init, cmd):
        d = mujoco.MjData(m)
        d.qpos[0], d.qpos[2], d.qvel[0] = init
        out = []
        for c in cmd:
            d.ctrl[:] = c
            mujoco.mj_step(m, d)
            out.append(d.qpos.copy())
        return np.array(out)

    ref = np.stack([c_flight(i, c) for i, c in zip(inits, cmds, strict=True)])  # C at the shipped value
    m.opt.ls_iterations = 50
    ref_default = np.stack([c_flight(i, c) for i, c in zip(inits, cmds, strict=True)])
    m.opt.ls_iterations = airframe.LS_ITERATIONS
    np.testing.assert_allclose(ref, ref_default, atol=1e-6)  # C itself: the same at both settings
    m_default = mujoco.MjModel.from_xml_string(xml)
    m_default.opt.ls_iterations = 50

    def mjx_flights(model):
        mx = mjx.put_model(model)

        def one(init, cmd):
            d = mjx.make_data(mx)
            d = d.replace(qpos=d.qpos.at[0].set(init[0]).at[2].set(init[1]), qvel=d.qvel.at[0].set(init[2]))

            def step(d, c):
                d = mjx.step(mx, d.replace(ctrl=c))
                return d, d.qpos

            return jax.lax.scan(step, d, cmd)[1]

        return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(inits, jnp.float32), jnp.asarray(cmds)))

    shipped, default = mjx_flights(m), mjx_flights(m_default)
    r = airframe.COLLISION_RADIUS_M
    assert np.abs(ref[0, :, 2] - r).max() < 1e-3  # rests on the floor
    assert ref[1, -1, 2] > r + 0.5  # lifted off
    assert abs(ref[2, -1, 2] - r) < 1e-3 and ref[2, :, 2].min() < r  # landed, pressed into the floor
    assert abs(ref[3, :, 0].max() - (1.0 - r)) < 0.02 and ref[3, -1, 0] < 0.5  # stopped by the wall
    np.testing.assert_allclose(shipped, default, atol=1e-5)
    err_shipped = np.abs(shipped - ref).max(axis=(1, 2))
    err_default = np.abs(default - ref).max(axis=(1, 2))
    assert np.all(err_shipped <= err_default + 1e-5), (err_shipped, err_default)
    assert np.all(err_default < 0.02), err_default  # m and quaternion units; the take-off's lift-off time


# The two batched flights below share one config (the scene's sampling ranges are static, part of
# the program's signature), so whichever runs second finds the 4-world rollout in the compile cache.
FLIGHT = {"sim": {"max_time_s": 24.0}, "scene": {"length_m": [8.0, 20.0], "width_m": [8.0, 20.0]}}


def test_batched_worlds_differ_as_expected_and_match_a_batch_of_their_own():
    """64 worlds, each a different building and a different Kp: each flies to 3 m in front of
    its building's first box (-x face); the MJX ray distance to the face and the clearance match
    the geometry analytically, and a higher Kp arrives sooner. Four of the worlds re-run as a batch
    of their own give the same results (a world does not depend on its neighbours)."""
    w = 64
    cfg, scenes, worlds = _setup(FLIGHT, w, seed=1)
    kp = np.linspace(0.6, 2.0, w)
    per_world = [cfg.replace(control=cfg.control.replace(pid=cfg.control.pid.replace(kp=float(k)))) for k in kp]
    params = stack(per_world)
    home = scenes.home_w
    c0, h0 = scenes.box_center_w[:, 0], scenes.box_half_m[:, 0]
    stand = jnp.stack([c0[:, 0] - h0[:, 0] - 3.0, c0[:, 1], jnp.full((w,), 4.0)], -1)
    pts = jnp.stack([home + jnp.array([0.0, 0.0, 2.0]), stand], 1)
    wps = jax.vmap(lambda p: Waypoints.from_list(p, hover_s=jnp.array([0.0, 2.0])))(pts)
    st, tr = loop.fly(cfg, params, worlds, wps, loop.initial_states(worlds, home))
    assert not bool(jnp.any(st.diverged))
    assert bool(jnp.all(st.done))
    pos = st.data.qpos[:, :3]
    face_x = c0[:, 0] - h0[:, 0]
    # Ray straight along +x from the drone: hits the -x face of box 0 at face_x.
    body = worlds.ids[1]

    def ray(mx, d, p):
        return mjx.ray(mx, d, p, jnp.array([1.0, 0.0, 0.0]), bodyexclude=body)[0]

    dist = jax.vmap(ray, in_axes=(worlds.in_axes, 0, 0))(worlds.mx, st.data, pos)
    np.testing.assert_allclose(np.asarray(dist), np.asarray(face_x - pos[:, 0]), atol=1e-3)
    assert float(jnp.std(dist)) < 0.1 and float(jnp.ptp(face_x)) > 10.0  # different buildings, same stand-off
    np.testing.assert_allclose(np.asarray(st.metrics.min_clearance_m), 3.0 - airframe.COLLISION_RADIUS_M, atol=0.15)
    # Higher Kp arrives sooner: the fastest third beats the slowest third.
    done_t = np.asarray(st.metrics.done_time_s)
    assert np.mean(done_t[-(w // 3) :]) < np.mean(done_t[: w // 3]) - 0.5
    # The same worlds in a batch of their own (of four: the program test_absurd_gains... flies too).
    idx = jnp.array([0, 21, 45, w - 1])
    sl = lambda x: x[idx]  # noqa: E731
    four = loop.build_worlds(cfg, jax.tree_util.tree_map(sl, scenes))
    st4, _ = loop.fly(
        cfg,
        jax.tree_util.tree_map(sl, params),
        four,
        jax.tree_util.tree_map(sl, wps),
        loop.initial_states(four, home[idx]),
    )
    np.testing.assert_allclose(np.asarray(st4.data.qpos), np.asarray(st.data.qpos[idx]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(st4.metrics.done_time_s), done_t[np.asarray(idx)], atol=1e-6)


def test_absurd_gains_diverge_without_poisoning_neighbours():
    w = 4
    cfg, scenes, worlds = _setup(FLIGHT, w)
    # A position gain so large that Kp * error overflows float32: the controller's output
    # turns NaN and with it the MJX state. The world must be frozen and flagged.
    bad = cfg.replace(control=cfg.control.replace(pid=cfg.control.pid.replace(kp=3e38)))
    params = stack([cfg, bad, cfg, cfg])
    home = scenes.home_w
    wps = jax.vmap(lambda h: _hover_wps(h, jnp.array([3.0, 0.0, 4.0])))(home)
    st, tr = loop.fly(cfg, params, worlds, wps, loop.initial_states(worlds, home))
    assert np.asarray(st.diverged).tolist() == [False, True, False, False]
    good = np.asarray(st.data.qpos[[0, 2, 3], :3] - home[jnp.array([0, 2, 3])])
    np.testing.assert_allclose(good, [[3.0, 0.0, 4.0]] * 3, atol=0.3)
    assert np.all(np.isfinite(np.asarray(st.data.qpos)))  # the diverged world is frozen finite


@pytest.mark.parametrize(
    "cfg_dict, field",
    [
        ({"scene": {"length_m": [-5.0, 10.0]}}, "scene.length_m"),
        ({"control": {"pid": {"kp": float("nan")}}}, "control.pid.kp"),
        ({"control": {"pid": {"kq": 1.0}}}, "control.pid.kq"),
        ({"control": {"max_speed_mps": -1.0}}, "control.max_speed_mps"),
        ({"sim": {"dt_s": "fast"}}, "sim.dt_s"),
        ({"sim": {"ctrl_hz": 33.0}}, "sim.ctrl_hz"),
        ({"bogus": {}}, "bogus"),
        ({"scene": {"height_m": [20.0, 10.0]}}, "scene.height_m"),
    ],
)
def test_bad_config_names_the_field(cfg_dict, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        settings.from_mapping(cfg_dict)


def test_mixer_inverts_allocation():
    wrench = jnp.array([10.0, 0.05, -0.03, 0.01])
    f = control.mix(wrench)
    np.testing.assert_allclose(np.asarray(airframe.mixer_matrix() @ f), np.asarray(wrench), rtol=1e-5, atol=1e-6)
    # saturation: absurd torque keeps thrusts in range
    f = control.mix(jnp.array([30.0, 5.0, 5.0, 5.0]))
    assert float(f.min()) >= 0.0 and float(f.max()) <= airframe.THRUST_MAX_N + 1e-6
    assert math.isclose(airframe.THRUST_MAX_N, 4.179, rel_tol=1e-3)


def test_finished_worlds_leave_the_batch_and_the_rest_fly_on_as_before(monkeypatch):
    """``sim.shrink_min_worlds``: once at most half of the batch flies, the flying worlds go on as a
    batch of half the size. Cutting the flight at a slow tick and flying on (the worlds reordered)
    gives the whole batch's states and records bit for bit; smaller batches compile to other
    programs, whose float32 rounding differs in the last bits (as a batch of four against 64 above)."""
    w = 4
    flight = {"sim": {"max_time_s": 24.0, "physics": "analytic"}, "scene": FLIGHT["scene"]}
    cfg, scenes, worlds = _setup(flight, w, seed=2)
    home = scenes.home_w
    hover_s = jnp.array([1.0, 7.0, 3.0, 12.0])  # done at different slow ticks
    wps = jax.vmap(lambda h, t: _hover_wps(h, jnp.array([2.0, 1.0, 3.0]), t))(home, hover_s)
    params = broadcast(cfg, w)

    flights = []

    def fly(c):
        flights.append(loop.Flight(c, worlds))
        st, tr = flights[-1](params, worlds, wps, loop.initial_states(worlds, home))
        return jax.device_get((st, tr))

    st0, tr0 = fly(cfg)
    done_t = np.asarray(st0.metrics.done_time_s)
    assert np.all(np.isfinite(done_t)) and len(np.unique(np.round(done_t))) == w
    shrink = cfg.replace(sim=cfg.sim.replace(shrink_min_worlds=1))
    sizes = []

    # Same size: stop once at most half flies, then fly on whole (the flying worlds first).
    first = iter([True])
    monkeypatch.setattr(loop, "_stop_at", lambda n, w_min: n // 2 if next(first, False) else 0)
    monkeypatch.setattr(loop, "shrunk_size", lambda n, n_flying, w_min: sizes.append(n) or n)
    st1, tr1 = fly(shrink)
    assert sizes == [w]
    for a, b in zip(jax.tree_util.tree_leaves((st0, tr0)), jax.tree_util.tree_leaves((st1, tr1)), strict=True):
        np.testing.assert_array_equal(a, b)

    monkeypatch.undo()
    real = loop.shrunk_size
    sizes.clear()
    monkeypatch.setattr(loop, "shrunk_size", lambda *a: sizes.append(real(*a)) or sizes[-1])
    st2, tr2 = fly(shrink)
    assert sizes == [2, 1]  # 4 worlds -> 2 once two are done -> 1 for the last
    (w4, k4), (w2, k2), (w1, k1) = flights[-1].last_segments
    assert (w4, w2, w1) == (4, 2, 1) and k4 == 0 < k2 < k1
    assert sorted(flights[-1].segments_flown) == [(1, True), (2, True), (4, False)]
    np.testing.assert_array_equal(st2.done, st0.done)
    np.testing.assert_allclose(st2.metrics.done_time_s, done_t, atol=1e-6)
    np.testing.assert_allclose(st2.data.qpos, st0.data.qpos, atol=1e-4)
    np.testing.assert_array_equal(tr2.valid, tr0.valid)
    np.testing.assert_allclose(tr2.pos_w, tr0.pos_w, atol=1e-4)
