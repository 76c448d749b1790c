"""Time the mission's plan stage and its three parts over growing batches, compile apart from run.

    python tools/profile_plan.py [SWEEP] [N,N,...] [--backend cpu|gpu] [--evaluate | --only-evaluate]

SWEEP (``-``: the default) is ``sweeps/default_512_wall_projection.toml`` by default, its
``sweep.buildings`` set to the largest N. Prints one JSON line per (part, N): compile and run seconds. The parts are
``Mission._plan``'s: the inspection routes (``pipeline._routes``), the obstacles placed around them
(``pipeline._place_obstacles``) and the movers (``pipeline._place_movers``); with
``--evaluate`` also the evaluation stage (``pipeline._evaluate``: coverage, fault-to-crack distances)
on empty capture buffers (``--only-evaluate``: that stage alone, the routes planned on the host).
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.experiments import sweepfile
from uavjax.mission import pipeline
from uavjax.mission.hooks import tile_centers
from uavjax.mission.types import empty_captures


def _timed(fn, *args):
    """(compile s, run s) of ``jax.jit(fn)(*args)``: the best of 3 runs, or the one run if it took > 2 s."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
        if best > 2.0:
            break
    return t_compile, best


def main(argv):
    only_evaluate = "--only-evaluate" in argv
    evaluate = only_evaluate or "--evaluate" in argv
    argv = [a for a in argv if a not in ("--evaluate", "--only-evaluate")]
    backend = "cpu" if "--backend" in argv and argv[argv.index("--backend") + 1] == "cpu" else None
    argv = [a for i, a in enumerate(argv) if a != "--backend" and (i == 0 or argv[i - 1] != "--backend")]
    path = argv[0] if argv and argv[0] != "-" else "sweeps/default_512_wall_projection.toml"
    sizes = [int(n) for n in (argv[1] if len(argv) > 1 else "512,1024,2048,4096").split(",")]
    plan = sweepfile.load_sweep(path, [("sweep.buildings", max(sizes))])
    mission = pipeline.Mission(plan.cfg)
    device = jax.devices(backend)[0] if backend else jax.devices()[0]
    print(json.dumps({"device": str(device), "sweep": path}), flush=True)
    for n in sizes:
        params, scenes, keys = sweepfile.world_inputs(plan, np.arange(n))
        params, scenes, keys = jax.device_put((mission.resolve(params), scenes, keys), device)
        rows = {}
        if only_evaluate:  # the routes from the host, as the mission plans them on an accelerator
            routes, placed, _ = pipeline._on_host(mission._plan, params, scenes, keys)
        else:
            rows["routes"] = _timed(pipeline._routes, params, scenes)
            routes = jax.jit(pipeline._routes)(params, scenes)
            rows["obstacles"] = _timed(pipeline._place_obstacles, params, scenes, keys, routes)
            placed = jax.jit(pipeline._place_obstacles)(params, scenes, keys, routes)
            rows["movers"] = _timed(pipeline._place_movers, params, placed, keys, routes)
            rows["plan"] = _timed(lambda *a: pipeline._plan(plan.cfg, mission.tile_px, *a), params, scenes, keys)
        if evaluate:
            # The evaluation stage on empty capture buffers and zero faults: its compile is the
            # question (the run then covers nothing, so its time is a lower bound).
            cfg = plan.cfg
            _, nt = tile_centers(cfg, mission.tile_px)
            caps = jax.vmap(lambda s, r: empty_captures(cfg.mission.max_captures, nt, s, r, False))(placed, routes)
            faults = jnp.zeros((n, cfg.route.max_faults, 3))
            ev = lambda *a: pipeline._evaluate(cfg, mission.tile_px, *a)  # noqa: E731
            rows["evaluate"] = _timed(ev, params, placed, caps, faults, faults)
        for part, (tc, tr) in rows.items():
            print(json.dumps({"part": part, "worlds": n, "compile_s": round(tc, 3), "run_s": round(tr, 4)}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
