"""The analytic rigid body (sim.physics = "analytic") against MuJoCo's C ``mj_step`` and MJX."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from uavjax.core import geometry
from uavjax.core.config import broadcast
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.mission import settings
from uavjax.sim import loop
from uavjax.sim.types import Waypoints
from uavjax.vehicle import airframe, rigid
from uavjax.world.scene import sample_scenes

DT_S = 0.002


def _c_model(contacts: bool):
    m = mujoco.MjModel.from_xml_string(airframe.world_xml(0, 0, DT_S, contacts))
    return m, mujoco.MjData(m)


def _thrusts(k: int) -> np.ndarray:
    """Unequal, varying rotor commands (N): the body rolls, pitches and yaws."""
    return 2.45 + 0.3 * np.sin(0.01 * k + np.arange(4))


def test_free_flight_matches_mujoco_c_in_float64():
    # Same equations, same integrator: in float64 only rounding separates the two, so 400 steps
    # (0.8 s, a tumble through ~1 rad at 1 rad/s) agree to 1e-6 (measured ~4e-8 m, ~2e-7 m/s).
    drag = 0.1
    m, d = _c_model(contacts=False)
    b = airframe.quad_body_id(m)
    d.qpos[:3] = [0.0, 0.0, 50.0]
    d.qvel[:] = [1.0, -0.5, 0.3, 0.5, -0.8, 1.2]
    with jax.enable_x64(True):
        rb = rigid.body_from_model(m, DT_S)
        s = rigid.RigidState(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel), act=jnp.zeros(4), qacc=jnp.zeros(6))
        step = jax.jit(lambda s, u: rigid.step(rb, s, u, drag, floor=False)[0])
        for k in range(400):
            u = _thrusts(k)
            d.ctrl[:] = u
            d.xfrc_applied[b, :3] = -drag * d.qvel[:3]
            mujoco.mj_step(m, d)
            s = step(s, jnp.asarray(u))
        np.testing.assert_allclose(np.asarray(s.qpos), d.qpos, atol=1e-6)
        np.testing.assert_allclose(np.asarray(s.qvel), d.qvel, atol=1e-6)
        np.testing.assert_allclose(np.asarray(s.act), d.act, atol=1e-6)
        np.testing.assert_allclose(np.asarray(s.qacc), d.qacc, atol=1e-5)


def test_resting_on_the_floor_reads_gravity_like_mujoco():
    # Motors off, dropped from 1 m: both come to rest on the hull sphere; MuJoCo's soft contact
    # sinks by mg/stiffness (a few mm), the hard analytic one not at all.
    m, d = _c_model(contacts=True)
    d.qpos[2] = 1.0
    for _ in range(2000):
        mujoco.mj_step(m, d)
    rb = rigid.body_from_model(m, DT_S)
    s = rigid.rest_state(jnp.array([0.0, 0.0, 1.0]))
    step = jax.jit(lambda s: rigid.step(rb, s, jnp.zeros(4), 0.0)[0])
    for _ in range(2000):
        s = step(s)
    assert abs(float(s.qpos[2]) - airframe.COLLISION_RADIUS_M) < 1e-6
    assert abs(float(s.qpos[2]) - d.qpos[2]) < 5e-3
    np.testing.assert_allclose(np.asarray(s.qvel), 0.0, atol=1e-6)
    # The IMU's input: zero acceleration at rest (specific force +g), as MuJoCo's qacc.
    np.testing.assert_allclose(np.asarray(s.qacc), d.qacc, atol=1e-3)
    assert abs(float(s.qacc[2]) + GRAVITY_MPS2) > 9.0


def test_wall_contact_stops_the_hull_at_the_surface():
    box_c, box_h = jnp.array([3.0, 0.0, 2.0]), jnp.array([0.5, 2.0, 2.0])
    clear = lambda p: rigid_clearance(p, box_c, box_h)  # noqa: E731
    m, _ = _c_model(contacts=True)
    rb = rigid.body_from_model(m, DT_S)
    hover = jnp.full(4, GRAVITY_MPS2 * float(rb.mass_kg) / 4)
    s = rigid.rest_state(jnp.array([0.0, 0.0, 2.0])).replace(act=hover, qvel=jnp.array([2.0, 0.0, 0.0, 0, 0, 0]))
    step = jax.jit(lambda s: rigid.step(rb, s, hover, 0.0, clear))
    touched = False
    for _ in range(1000):
        s, t = step(s)
        touched |= bool(t)
        assert float(clear(s.qpos[0:3])) > -1e-5  # never inside after the step
    assert touched
    assert abs(float(s.qvel[0])) < 1e-4  # the inward speed is gone: inelastic
    assert abs(float(clear(s.qpos[0:3]))) < 1e-3  # resting against the wall (hover thrust keeps it level)


def rigid_clearance(p, c, h):
    return geometry.box_sdf_m(p, c, h) - airframe.COLLISION_RADIUS_M


def test_closed_loop_trajectories_agree_over_20s():
    """The loop flies the same route on MJX and on the analytic body, starting 2 m up.

    Tolerance: in free flight the two integrate the same equations (the float64 test above), so
    they differ only by float32 rounding (~1e-7 relative per step); the closed loop damps it,
    so over 20 s (10,000 steps) positions agree to 1 mm (measured: 1.0e-5 m).
    """
    trajs = {}
    for physics in ("mjx", "analytic"):
        cfg = settings.from_mapping({"sim": {"max_time_s": 20.0, "physics": physics}})
        scenes = sample_scenes(jax.random.key(0), cfg.scene, 1)
        worlds = loop.build_worlds(cfg, scenes)
        home = scenes.home_w
        up = jnp.array([0.0, 0.0, 2.0])
        pts = jnp.stack(
            [home[0] + up, home[0] + up + jnp.array([6.0, 3.0, 1.0]), home[0] + up + jnp.array([0, 8.0, 0])]
        )
        wps = jax.vmap(lambda _: Waypoints.from_list(pts, hover_s=jnp.array([0.0, 0.0, 60.0])))(home)
        st0 = loop.initial_states(worlds, home)
        qpos = st0.data.qpos.at[:, 2].add(2.0)
        st0 = st0.replace(data=st0.data.replace(qpos=qpos))
        st, tr = loop.fly(cfg, broadcast(cfg, 1), worlds, wps, st0)
        assert not bool(st.diverged[0])
        trajs[physics] = tr
    a, b = trajs["mjx"], trajs["analytic"]
    valid = np.asarray(a.valid[0] & b.valid[0])
    assert valid.sum() >= 190  # 10 Hz records over 20 s
    dp = np.abs(np.asarray(a.pos_w[0] - b.pos_w[0]))[valid]
    assert np.linalg.norm(np.asarray(a.pos_w[0, valid][-1] - a.pos_w[0, valid][0])) > 5.0  # it flew
    assert dp.max() < 1e-3, dp.max()
