"""XLA's own cost estimate (FLOPs, bytes accessed) and wall time per unit of each mission stage.

    python tools/cost_model.py [n_worlds]      # JSON lines; the numbers of docs/PERFORMANCE.md

One unit: a physics step of one world (MJX with contacts, MJX without, the analytic body), a
control tick of the navigation hook (sensors + estimator), one camera frame, the CNN on one
frame's tiles. Each is jitted over ``n_worlds`` worlds (frames: one at a time, as a CPU sweep
renders them) and timed after compiling; the ratio of time to the ceiling of the device gives
the stage's distance from its floor.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.mission import settings
from uavjax.perception.cnn import dataset, network
from uavjax.sensing import camera, sensors
from uavjax.sim import loop
from uavjax.vehicle import airframe, rigid
from uavjax.world.scene import sample_scene, sample_scenes


def measure(name, fn, *args, per=1, reps=5):
    compiled = jax.jit(fn).lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(compiled(*args))
    dt = (time.perf_counter() - t0) / reps / per
    row = dict(
        unit=name,
        flops=float(cost.get("flops", np.nan)) / per,
        bytes=float(cost.get("bytes accessed", np.nan)) / per,
        seconds=dt,
        device=jax.devices()[0].device_kind,
    )
    print(json.dumps(row), flush=True)
    return row


def main(n: int = 64) -> None:
    cfg = settings.from_mapping({})
    scenes = sample_scenes(jax.random.key(0), cfg.scene, n)
    home = scenes.home_w
    up = jnp.array([0.0, 0.0, 2.0])
    for contacts in (True, False):
        c = settings.from_mapping({"sim": {"contacts": contacts}})
        w = loop.build_worlds(c, scenes)
        d = loop.initial_states(w, home + up).data
        f = jnp.full((n, 4), 2.45)

        def mjx_step(mxb, d, f):
            return jax.vmap(lambda m, dd, ff: loop.physics_step(m, dd, ff, 0.1, w.ids[1]), in_axes=(w.in_axes, 0, 0))(
                mxb, d, f
            )

        measure(f"mjx.step, contacts {'on' if contacts else 'off'}", mjx_step, w.mx, d, f, per=n)
    m, _ = airframe.build_model(0, 0, cfg.sim.dt_s)
    rb = rigid.body_from_model(m, cfg.sim.dt_s)
    worlds = loop.build_worlds(cfg, scenes)
    nb, nc = 3 + cfg.scene.n_obstacle_boxes, cfg.scene.n_obstacle_cyls
    s = jax.vmap(rigid.rest_state)(home + up)

    def rigid_step(mxb, s, f):
        def one(mxw, st, ff):
            return rigid.step(rb, st, ff, 0.1, lambda p: loop.clearance_m(mxw, p, nb, nc))

        return jax.vmap(one, in_axes=(worlds.in_axes, 0, 0))(mxb, s, f)

    measure("analytic step, contacts on", rigid_step, worlds.mx, s, jnp.full((n, 4), 2.45), per=n)

    sens = cfg.sensors
    geom = jax.vmap(sensors.building_geom)(scenes)
    truth = sensors.TrueState(
        pos_w=home + jnp.array([-3.0, 0.0, 3.0]),
        vel_w=jnp.zeros((n, 3)),
        quat_wxyz=jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)),
        angvel_b=jnp.zeros((n, 3)),
        acc_w=jnp.zeros((n, 3)),
        angacc_b=jnp.zeros((n, 3)),
    )
    ss = jax.vmap(lambda k: sensors.init_sensor_state(k, sens))(jax.random.split(jax.random.key(1), n))
    for tick, label in ((0, "every sensor due"), (1, "IMU + mag only")):

        def nav(ss, truth, geom, tick=tick):
            return jax.vmap(
                lambda s1, t1, g1: sensors.sensors_step(jax.random.key(0), sens, s1, t1, g1, tick, 0.02, lazy=True)
            )(ss, truth, geom)

        measure(f"sensors, one control tick ({label})", nav, ss, truth, geom, per=n)

    cam = camera.CameraConfig()
    ks = jax.random.split(jax.random.key(2), 3)
    scene = sample_scene(ks[0], dataset.TRAIN_SCENE)
    pos, quat, _, _ = dataset._view(ks[1], cam, scene, network.TILE_PX, 0.8, (2.0, 6.0), frame=True)
    render_fn = lambda p, q: camera.render(cam, scene, p, q, jnp.zeros(3), ks[2])[0]  # noqa: E731
    measure("camera frame (384 x 288)", render_fn, pos, quat)
    img = jax.jit(render_fn)(pos, quat)
    gs = network.split_model(network.load_model())
    measure("CNN, one frame's tiles", lambda im: network.classify_tiles(gs, im), img)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 64)
