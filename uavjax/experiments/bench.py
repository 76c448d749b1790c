"""``uavjax bench``: throughput of the batched closed loop, one JSON object per line.

Stages:
  ``mjx_step``     bare ``mjx.step`` of the quadrotor world, constant rotor commands
  ``closed_loop``  the full flight loop of ``sim.fly`` (PID cascade, mixer, drag,
                   contacts, metrics, divergence checks), flying a long leg from 2 m up
  ``closed_loop_nocontact`` / ``_analytic`` / ``_landed``   the same without contacts, on the
                   analytic body (``sim.physics = "analytic"``), with 1/8 of the worlds landed
  ``crazyflow``    crazyflow's own batched attitude-control sim on the same device, in
                   its own environment (``make crazyflow-env``: it pins another jax), with
                   its ratios to ``closed_loop`` / ``closed_loop_analytic`` of the same run
  ``sweep``        whole missions of a sweep file (``--sweep``, default: the built-in
                   default sweep), its first ``n_worlds`` worlds in the sweep's own
                   chunks, exactly as ``uavjax sweep`` flies them (columns to ``--save``)
  ``vision``       camera frames/s (``camera.render`` at the default camera) and CNN
                   tiles/s (``cnn.classify_tiles`` on every tile), ``--worlds`` frames
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core.config import broadcast
from uavjax.core.constants import GRAVITY_MPS2
from uavjax.experiments import runner, sweepfile
from uavjax.mission import hooks, pipeline, settings
from uavjax.perception.cnn import dataset, network
from uavjax.sensing import camera
from uavjax.sim import loop
from uavjax.sim.types import Waypoints
from uavjax.vehicle import airframe
from uavjax.world.scene import sample_scene, sample_scenes


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def _timed(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    return compile_s, time.perf_counter() - t0


def _steps_row(stage: str, n_worlds: int, n_steps: int, compile_s: float, run_s: float) -> dict:
    """One JSON row of a world-steps bench."""
    return dict(
        stage=stage,
        n_worlds=n_worlds,
        n_steps=n_steps,
        world_steps_per_s=n_worlds * n_steps / run_s,
        compile_s=compile_s,
        run_s=run_s,
        device=_device(),
    )


def bench_closed_loop(
    n_worlds: int, n_steps: int, contacts: bool = True, physics: str = "mjx", n_landed: int = 0, stage=None
) -> dict:
    """World-steps/s of the closed loop over ``n_steps`` physics steps, every world starting 2 m up.

    ``n_landed`` of the worlds start done (landed): they should cost the batch nothing.
    """
    base = settings.from_mapping({})
    dt = base.sim.dt_s
    per_slow = base.sim.n_sub * base.sim.n_ctrl_per_slow
    n_steps = max(per_slow, (n_steps // per_slow) * per_slow)
    cfg = settings.from_mapping({"sim": {"max_time_s": n_steps * dt, "contacts": contacts, "physics": physics}})
    scenes = sample_scenes(jax.random.key(0), cfg.scene, n_worlds)
    worlds = loop.build_worlds(cfg, scenes)
    home = scenes.home_w
    far = jnp.array([300.0, 300.0, 20.0])  # never reached: every world flies all steps
    wps = jax.vmap(lambda h: Waypoints.from_list(jnp.stack([h + jnp.array([0.0, 0.0, 2.0]), h + far])))(home)
    state = loop.initial_states(worlds, home)
    # Airborne at the first waypoint: no take-off contact in the timed steps.
    state = state.replace(data=state.data.replace(qpos=state.data.qpos.at[:, 2].add(2.0)))
    state = state.replace(done=jnp.arange(n_worlds) < n_landed)
    params = broadcast(cfg, n_worlds)
    rollout = loop.make_rollout(cfg, *worlds.ids, mx_axes=worlds.in_axes)
    compile_s, run_s = _timed(rollout, worlds.mx, params, wps, state)
    if stage is None:
        stage = "closed_loop" if contacts else "closed_loop_nocontact"
    row = _steps_row(stage, n_worlds, n_steps, compile_s, run_s)
    return dict(row, physics=physics, contacts=contacts, n_landed=n_landed)


def bench_sweep(n_worlds: int, path=None, chunk: int | None = None, save: str | None = None) -> dict:
    """Worlds/s of the first ``n_worlds`` worlds of sweep ``path``, flown chunk by chunk as the sweep runner does.

    ``compile_s`` is the extra time of the first chunk (it compiles); ``worlds_per_s`` counts every
    chunk, ``worlds_per_s_steady`` only the chunks after the first (None with one chunk);
    ``finished_frac`` is over all ``n_worlds``.
    With ``save``, the chunks' result columns go to that ``.npz`` file (the sweep's chunk format).
    """

    plan, _ = runner.size_plan(sweepfile.load_sweep(path))  # buffers sized as the sweep runner does
    if not 1 <= n_worlds <= plan.n_worlds:
        raise ValueError(f"--worlds {n_worlds}: the sweep {plan.source} has {plan.n_worlds} worlds")
    devices = runner._local_devices()
    size = chunk or runner.auto_chunk_size(plan.cfg, n_worlds, devices)
    size = -(-size // len(devices)) * len(devices)
    sp = sweepfile._setting_params(plan)
    mission = pipeline.Mission(plan.cfg)  # compiled on the first chunk, reused by the rest
    walls, parts = [], []
    for start in range(0, n_worlds, size):
        worlds = np.arange(start, min(start + size, n_worlds))
        t0 = time.perf_counter()
        cols = runner.run_chunk(plan, worlds, size, devices, sp, mission.run)
        walls.append((len(worlds), time.perf_counter() - t0))
        parts.append(cols)
    cols = {k: np.concatenate([c[k] for c in parts]) for k in parts[0]}
    if save:
        np.savez(save, **cols)
    sc = plan.cfg.sim
    steady = walls[1:]
    total_s = sum(w for _, w in walls)
    steady_rate = sum(n for n, _ in steady) / sum(w for _, w in steady) if steady else None
    return dict(
        stage="sweep",
        sweep=str(plan.source),
        n_worlds=n_worlds,
        chunk=size,
        n_chunks=len(walls),
        n_devices=len(devices),
        physics_steps_per_world=sc.n_slow * sc.n_sub * sc.n_ctrl_per_slow,
        worlds_per_s=n_worlds / total_s,
        worlds_per_s_steady=steady_rate,
        first_chunk_s=walls[0][1],
        compile_s=walls[0][1] - walls[0][0] / steady_rate if steady else None,
        run_s=total_s,
        finished_frac=float(np.mean(np.isfinite(cols["mission_time_s"]))),
        device=_device(),
    )


def vision_poses(cam: camera.CameraConfig, n_frames: int):
    """``(scenes, pos_w, quat_wxyz, keys)`` of ``n_frames`` training-scene worlds, one camera pose each
    2-6 m off a wall (80 % facing a crack, as ``uavjax cnn eval`` renders them), batched on axis 0."""

    def pose(k):
        ks = jax.random.split(k, 3)
        scene = sample_scene(ks[0], dataset.TRAIN_SCENE)
        pos, quat, _, _ = dataset._view(ks[1], cam, scene, network.TILE_PX, 0.8, (2.0, 6.0), frame=True)
        return scene, pos, quat, ks[2]

    return jax.jit(jax.vmap(pose))(jax.random.split(jax.random.key(0), n_frames))


def bench_vision(n_frames: int) -> list[dict]:
    """Rendered frames/s of the mission camera and classified tiles/s of the shipped CNN.

    ``n_frames`` worlds, one frame each at the default camera, posed 2-6 m off a wall (as
    ``uavjax cnn eval`` renders them); the rendering is ``camera.render`` exactly as a capture
    calls it (noise, shading, crack coverage), the classification ``cnn.classify_tiles`` on
    every tile of each frame, both timed after compiling. The frames go in buckets of
    ``hooks.bucket_size`` worlds, as a mission's captures do: one at a time on a CPU (so the
    renderer's branches are real branches), vmapped in buckets of up to 64 on a GPU.
    """

    cam = camera.CameraConfig()
    scenes, pos, quat, keys = vision_poses(cam, n_frames)
    bucket = hooks.bucket_size(n_frames)

    def in_buckets(fn):
        """``fn`` over the leading axis, ``bucket`` frames vmapped at a time (``lax.map``'s batch size)."""
        return lambda *a: jax.lax.map(lambda x: fn(*x), a, batch_size=bucket if bucket > 1 else None)

    render = in_buckets(lambda sc, p, q, k: camera.render(cam, sc, p, q, jnp.zeros(3), k)[0])
    c_render, t_render = _timed(render, scenes, pos, quat, keys)
    images = jax.jit(render)(scenes, pos, quat, keys)
    gs = network.split_model(network.load_model())
    classify = in_buckets(lambda im: network.classify_tiles(gs, im))
    c_cnn, t_cnn = _timed(classify, images)
    n_tiles = int(np.prod(jax.eval_shape(classify, images).shape[1:]))
    common = dict(
        n_frames=n_frames, frames_per_bucket=bucket, width_px=cam.width_px, height_px=cam.height_px, device=_device()
    )
    return [
        dict(stage="camera", **common, images_per_s=n_frames / t_render, compile_s=c_render, run_s=t_render),
        dict(
            stage="cnn",
            **common,
            tiles_per_frame=n_tiles,
            patches_per_s=n_frames * n_tiles / t_cnn,
            compile_s=c_cnn,
            run_s=t_cnn,
        ),
    ]


def bench_mjx_step(n_worlds: int, n_steps: int) -> dict:
    """World-steps/s of bare ``mjx.step`` (hover thrust, no control)."""
    m, mx = airframe.build_model(0, 0, 0.002)
    scenes = sample_scenes(jax.random.key(0), settings.from_mapping({}).scene, n_worlds)
    mxb, axes = airframe.world_models(mx, scenes)
    d0 = jax.vmap(loop.init_state, in_axes=(None, 0))(mx, scenes.home_w).data
    hover = jnp.full((4,), airframe.MASS_KG * GRAVITY_MPS2 / 4 * 1.01)

    def run(mxb, d0):
        def one(mxw, d):
            def body(d, _):
                return loop.mjx.step(mxw, d.replace(ctrl=hover)), None

            return jax.lax.scan(body, d, None, n_steps)[0]

        return jax.vmap(one, in_axes=(axes, 0))(mxb, d0)

    compile_s, run_s = _timed(run, mxb, d0)
    return _steps_row("mjx_step", n_worlds, n_steps, compile_s, run_s)


_CRAZYFLOW_CHILD = """
import json, sys, time
import jax, jax.numpy as jnp
from crazyflow.sim import Sim
w, n = int(sys.argv[1]), int(sys.argv[2])
s = Sim(n_worlds=w, control="attitude", freq=500, device=jax.devices()[0].platform)
cmd = jnp.zeros((w, s.n_drones, 4)).at[..., 3].set(0.3)
s.reset()
s.attitude_control(cmd)
t0 = time.perf_counter()
for _ in range(2):  # crazyflow's step compiles on its first two calls
    s.step(n)
    jax.block_until_ready(s.data.states.pos)
compile_s = time.perf_counter() - t0
t0 = time.perf_counter()
s.step(n)
jax.block_until_ready(s.data.states.pos)
print(json.dumps(dict(compile_s=compile_s, run_s=time.perf_counter() - t0, jax=jax.__version__)))
"""


CRAZYFLOW_VENV = ".venv-crazyflow"  # where `make crazyflow-env` puts crazyflow and the jax it pins


def crazyflow_python() -> str | None:
    """The interpreter that has crazyflow: ``$UAVJAX_CRAZYFLOW_PYTHON``, this one, or ``./.venv-crazyflow``'s.

    crazyflow pins a jax release other than uavjax's, so it usually lives in its own environment
    (``make crazyflow-env``). None when there is none.
    """
    if os.environ.get("UAVJAX_CRAZYFLOW_PYTHON"):
        return os.environ["UAVJAX_CRAZYFLOW_PYTHON"]
    if importlib.util.find_spec("crazyflow") is not None:
        return sys.executable
    own = os.path.join(os.getcwd(), CRAZYFLOW_VENV, "bin", "python")
    return own if os.path.exists(own) else None


def bench_crazyflow(n_worlds: int, n_steps: int) -> dict | None:
    """crazyflow's batched sim (attitude control, 500 Hz) on the same device, or None if not installed.

    Runs in a child process of :func:`crazyflow_python`'s interpreter (and so its jax), with
    ``SCIPY_ARRAY_API=1``, which crazyflow needs set before SciPy is first imported.
    """
    python = crazyflow_python()
    if python is None:
        return None
    env = dict(os.environ, SCIPY_ARRAY_API="1")
    res = subprocess.run(
        [python, "-c", _CRAZYFLOW_CHILD, str(n_worlds), str(n_steps)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    t = json.loads(res.stdout.strip().splitlines()[-1])
    return dict(
        stage="crazyflow",
        n_worlds=n_worlds,
        n_steps=n_steps,
        world_steps_per_s=n_worlds * n_steps / t["run_s"],
        compile_s=t["compile_s"],
        run_s=t["run_s"],
        device=_device(),
        python=python,
        jax=t["jax"],
    )


def run(
    world_counts,
    n_steps: int,
    stages=("mjx_step", "closed_loop", "crazyflow"),
    out=print,
    sweep_file=None,
    chunk: int | None = None,
    save: str | None = None,
) -> list[dict]:
    rows = []
    for w in world_counts:
        closed = analytic = None
        for stage in stages:
            if stage == "vision":
                for row in bench_vision(w):
                    rows.append(row)
                    out(json.dumps(row))
                continue
            if stage == "sweep":
                row = bench_sweep(w, sweep_file, chunk, save)
            elif stage == "mjx_step":
                row = bench_mjx_step(w, n_steps)
            elif stage == "closed_loop":
                row = closed = bench_closed_loop(w, n_steps)
            elif stage == "closed_loop_nocontact":
                row = bench_closed_loop(w, n_steps, contacts=False)
            elif stage == "closed_loop_analytic":
                row = analytic = bench_closed_loop(w, n_steps, physics="analytic", stage=stage)
            elif stage == "closed_loop_landed":
                row = bench_closed_loop(w, n_steps, n_landed=max(1, w // 8), stage=stage)
            elif stage == "crazyflow":
                row = bench_crazyflow(w, n_steps)
                if row is None:
                    out(json.dumps(dict(stage="crazyflow", n_worlds=w, skipped="crazyflow not installed")))
                    continue
                if closed is not None:
                    row["ratio_uavjax_over_crazyflow"] = closed["world_steps_per_s"] / row["world_steps_per_s"]
                if analytic is not None:
                    row["ratio_analytic_over_crazyflow"] = analytic["world_steps_per_s"] / row["world_steps_per_s"]
            else:
                raise ValueError(f"unknown bench stage {stage!r}")
            rows.append(row)
            out(json.dumps(row))
    return rows
