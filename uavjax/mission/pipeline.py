"""The two-flight inspection mission for a batch of worlds.

    route (planning.plan_inspection)                          per world
    phase 1: take off -> inspection laps -> home -> land        sim rollout with
             sensors -> CF + KF -> PID on the estimate          Hooks.nav
             camera ticks: render at the TRUE pose, CNN tiles,  Hooks.slow
             stored with the ESTIMATED pose
    detections -> points -> faults (localise)
    phase 2: fault visits (visits.plan_fault_visits) -> home -> land,
             re-imaging each fault at its stand-off viewpoint -> refined faults
    metrics: coverage, matching to true cracks, estimation errors, flight stats

Every stage up to the matching is a jitted function of batched inputs
(``(W, ...)`` arrays); matching runs on the host (SciPy assignment).
"""

from __future__ import annotations

import os
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core import rotation
from uavjax.guidance import avoid, planning, visits
from uavjax.mission.hooks import _camera_angles, _centers, _hooks, _init_estimator, to_waypoints
from uavjax.mission.metrics import metrics_table
from uavjax.mission.types import Captures, _empty_captures
from uavjax.perception import localise
from uavjax.sensing import lidar
from uavjax.sim import loop
from uavjax.world import obstacles
from uavjax.world.scene import Scene


def _plan(cfg, params, scenes: Scene, keys):
    """Inspection routes, then obstacles placed around them (poles, ledges, movers)."""
    _, vfov, pitch = _camera_angles(params)
    routes = jax.vmap(lambda s, p, v, pi: planning.plan_inspection(s, p.route, v, pi))(scenes, params, vfov, pitch)
    k_obs = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
    k_mov = jax.vmap(lambda k: jax.random.fold_in(k, 8))(keys)
    scenes = jax.vmap(lambda k, s, r, p: obstacles.place_obstacles(k, s, r, p.obstacles))(k_obs, scenes, routes, params)
    movers = jax.vmap(lambda k, s, r, p: obstacles.place_movers(k, s, r, p.obstacles))(k_mov, scenes, routes, params)
    return routes, scenes, movers


def _prepare(cfg, params, scenes: Scene, keys, routes, movers, mx_single):
    """The rest state at home with its estimator (aligned there), capture buffer and scanner state."""
    _, nt = _centers(cfg)
    state0 = jax.vmap(loop.init_state, in_axes=(None, 0))(mx_single, scenes.home_w)
    ests = jax.vmap(partial(_init_estimator, cfg_align_s=cfg.estimation.align_s))(params, scenes, state0.data, keys)
    caps = jax.vmap(lambda s, r: _empty_captures(cfg.mission.max_captures, nt, s, r, False))(scenes, routes)
    state0 = state0.replace(est=ests, aux=caps)
    if cfg.avoid.law != "off":
        n_beams = int(lidar.beam_angles(cfg.lidar).shape[0])
        k_lidar = jax.vmap(lambda k: jax.random.fold_in(k, 9))(keys)
        st = jax.vmap(lambda k, p, mv: avoid.ScanAvoidState.init(k, n_beams, p.lidar.max_range_m, mv))(
            k_lidar, params, movers
        )
        state0 = state0.replace(avoid=st)
    return state0


def _localise(cfg, params, scenes: Scene, c: Captures):
    """Faults ``(W, F, 3)``, confidence, votes, mask and summed weight from the inspection captures."""
    centers, _ = _centers(cfg)
    nf = cfg.route.max_faults

    def one(p, scene, c):
        pts, w = localise.detection_points(
            p.localise, p.camera, scene, c.probs, c.est_pos_w, c.est_quat, c.mask, centers
        )
        return localise.cluster(pts, w, p.localise.cluster_radius_m, nf, p.localise.min_votes)

    return jax.vmap(one)(params, scenes, c)


def _plan_visits(cfg, params, scenes, faults, fmask, s1: loop.SimState):
    """Fault-visit routes and the state to fly them from (landed at home, fresh buffer)."""
    _, nt = _centers(cfg)
    _, _, pitch = _camera_angles(params)
    visit_routes = jax.vmap(lambda s, p, f, fm, pi: visits.plan_fault_visits(s, p.route, f, fm, s.home_w, pi))(
        scenes, params, faults, fmask, pitch
    )
    caps2 = jax.vmap(lambda s, r: _empty_captures(cfg.mission.max_captures, nt, s, r, True))(scenes, visit_routes)
    s2 = s1.replace(
        wp_idx=jnp.zeros_like(s1.wp_idx),
        hold_s=jnp.zeros_like(s1.hold_s),
        done=jnp.zeros_like(s1.done),
        aux=caps2,
        metrics=s1.metrics.replace(done_time_s=jnp.full_like(s1.metrics.done_time_s, jnp.inf)),
    )
    return visit_routes, s2


def _refine(cfg, params, scenes, c2: Captures, faults, fmask, fweight):
    centers, _ = _centers(cfg)

    def one(p, scene, c, f, fm, fw):
        pts, w = localise.detection_points(
            p.localise, p.camera, scene, c.probs, c.est_pos_w, c.est_quat, c.mask, centers
        )
        owner = jnp.repeat(jnp.where(c.mask, c.fault, -1), c.probs.shape[1])
        return localise.refine(p.localise, f, fm, fw, pts, w, owner)

    return jax.vmap(one)(params, scenes, c2, faults, fmask, fweight)


def _evaluate(cfg, params, scenes, c1: Captures, faults, refined):
    """Coverage by the inspection captures (TRUE poses) and fault-to-crack distances (W, F, C)."""
    hfov, vfov, pitch = _camera_angles(params)

    def cov(p, scene, c, h, v, pi):
        yaw = jax.vmap(rotation.yaw_of)(c.true_quat)
        r = coverage.coverage(
            scene,
            c.true_pos_w,
            yaw,
            c.mask,
            h,
            v,
            pi,
            p.mission.coverage_max_gsd_m,
            p.mission.coverage_grid_m,
            cfg.camera.width_px,
            route_cfg=p.route,
        )
        return r["coverage"], r["unreachable_frac"], r["coverage_reachable"]

    coverage, unreach, cov_reach = jax.vmap(cov)(params, scenes, c1, hfov, vfov, pitch)
    d0 = jax.vmap(localise.fault_crack_distances)(scenes, faults)
    d1 = jax.vmap(localise.fault_crack_distances)(scenes, refined)
    return coverage, unreach, cov_reach, d0, d1


_STAGES: dict = {}
_STAGE_FNS = {
    "plan": _plan,
    "prepare": _prepare,
    "localise": _localise,
    "plan_visits": _plan_visits,
    "refine": _refine,
    "evaluate": _evaluate,
    "distances": lambda cfg, scenes, faults: jax.vmap(localise.fault_crack_distances)(scenes, faults),
}


def _timed(name: str, fn, *args):
    """``fn(*args)``; with ``UAVJAX_TIMING=1`` waits for the result and prints its wall time to stderr."""
    if os.environ.get("UAVJAX_TIMING") != "1":
        return fn(*args)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    print(f"[uavjax timing] {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return out


def _stage(name, cfg):
    """Stage ``name`` jitted once per static config."""
    key = (name, jax.tree_util.tree_structure(cfg))
    if key not in _STAGES:
        _STAGES[key] = jax.jit(partial(_STAGE_FNS[name], cfg))
    return _STAGES[key]


def simulate(cfg, params, scenes: Scene, keys: jax.Array) -> dict:
    """The batched mission up to the matching: every stage jitted, one flight loop for both flights.

    Returns a dict of batched arrays: routes, traj1/state1/caps1 (inspection), faults, fault_conf,
    fault_votes, fault_mask, visits/traj2/state2/caps2/faults_refined (fault visits), final state,
    coverage, unreachable_frac, dist_fc / dist_fc_refined (W, F, C), scenes, and the other
    localisation method's faults scored from the same captures (fault_mask_other, dist_fc_other).
    """
    routes, scenes, movers = _timed("plan", _stage("plan", cfg), params, scenes, keys)
    worlds = loop.build_worlds(cfg, scenes)
    state0 = _timed("prepare", _stage("prepare", cfg), params, scenes, keys, routes, movers, worlds.mx_single)
    hooks = _hooks(cfg)
    s1, tr1 = _timed("fly inspection", loop.fly, cfg, params, worlds, to_waypoints(routes), state0, hooks)
    c1: Captures = s1.aux
    faults, conf, votes, fmask, fweight = _timed("localise", _stage("localise", cfg), params, scenes, c1)
    other = localise.other_method(cfg.localise.method)
    cfg_o = cfg.replace(localise=cfg.localise.replace(method=other))
    params_o = params.replace(localise=params.localise.replace(method=other))
    faults_o, _, _, fmask_o, _ = _stage("localise", cfg_o)(params_o, scenes, c1)
    out = dict(
        routes=routes,
        traj1=tr1,
        state1=s1,
        caps1=c1,
        faults=faults,
        fault_conf=conf,
        fault_votes=votes,
        fault_mask=fmask,
        scenes=scenes,
        fault_mask_other=fmask_o,
        dist_fc_other=_stage("distances", cfg)(scenes, faults_o),
    )
    refined, final = faults, s1
    if cfg.mission.visit_faults:
        visit_routes, s2_0 = _stage("plan_visits", cfg)(params, scenes, faults, fmask, s1)
        s2, tr2 = _timed("fly visits", loop.fly, cfg, params, worlds, to_waypoints(visit_routes), s2_0, hooks)
        refined = _stage("refine", cfg)(params, scenes, s2.aux, faults, fmask, fweight)
        out.update(visits=visit_routes, traj2=tr2, state2=s2, caps2=s2.aux, faults_refined=refined)
        final = s2
    out["final"] = final
    cov, unreach, cov_reach, d0, d1 = _timed("evaluate", _stage("evaluate", cfg), params, scenes, c1, faults, refined)
    out.update(coverage=cov, unreachable_frac=unreach, coverage_reachable=cov_reach, dist_fc=d0)
    if cfg.mission.visit_faults:
        out["dist_fc_refined"] = d1
    return out


def run_batch_with_traces(cfg, params, scenes: Scene, key: jax.Array):
    """Fly a batch; returns ``(metrics, traces)`` (traces: the raw :func:`simulate` output, on host)."""
    w = scenes.home_w.shape[0]
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    single = key.ndim == (0 if typed else 1)
    keys = jax.random.split(key, w) if single else key
    out = simulate(cfg, params, scenes, keys)
    planning.assert_fits(out["routes"], "route.max_waypoints")
    out = jax.device_get(out)
    return _timed("metrics", metrics_table, cfg, params, out), out


def run_batch(cfg, params, scenes: Scene, key: jax.Array) -> dict[str, np.ndarray]:
    """Fly a batch of worlds through the whole mission; per-world metric columns (W,)."""
    return run_batch_with_traces(cfg, params, scenes, key)[0]
