"""The two-phase inspection mission for a batch of worlds, and ``uavjax mission``.

    route (planning.plan_inspection)                          per world
    phase 1: take off -> inspection laps -> home -> land        sim rollout with
             sensors -> CF + KF -> PID on the estimate          Hooks.nav
             camera ticks: render at the TRUE pose, CNN tiles,  Hooks.slow
             stored with the ESTIMATED pose
    detections -> points -> faults (localise)
    phase 2: fault visits (planning.plan_fault_visits) -> home -> land,
             re-imaging each fault at its stand-off viewpoint -> refined faults
    metrics: coverage, matching to true cracks, estimation errors, flight stats

Everything up to the matching is one jitted function of batched inputs
(``(W, ...)`` arrays); matching runs on the host (SciPy assignment).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax import avoid, camera, cnn, estimation, lidar, localise, obstacles, planning, quad, sensors, sim
from uavjax.config import param
from uavjax.scene import Scene, sample_scenes

NAV_SOURCES = ("estimate", "truth")
CLASSIFIERS = ("cnn", "truth_mask")


@struct.dataclass
class MissionConfig:
    nav_source: str = param("estimate", choices=NAV_SOURCES, static=True, doc="what the controller flies on")
    classifier: str = param("cnn", choices=CLASSIFIERS, static=True, doc="crack detector: the CNN or the true mask")
    visit_faults: bool = param(True, static=True, doc="fly the second (fault-visit) phase")
    max_captures: int = param(256, lo=1, hi=1 << 16, static=True, doc="capture buffer slots per world")
    mask_tile_frac: float = param(0.002, lo=0.0, hi=1.0, doc="truth_mask detector: crack pixel fraction of a tile")
    revisit_radius_m: float = param(
        0.6, lo=0.0, lo_open=True, doc="distance to a viewpoint that triggers re-imaging, m"
    )
    coverage_max_gsd_m: float = param(0.025, lo=0.0, lo_open=True, doc="sharpest GSD that counts as covered, m/px")
    coverage_grid_m: float = param(0.5, lo=0.05, doc="wall grid cell for coverage, m")
    weights: str = param("", static=True, doc="CNN weights file ('' = models/crack_cnn.npz)")


@struct.dataclass
class EstBundle:
    """Sensor + estimator state of one world, with running error statistics."""

    sens: sensors.SensorState
    est: estimation.EstimatorState
    geom: sensors.BuildingGeom
    key: jax.Array
    est_pos_w: jax.Array  # (3,) estimated position at the last tick
    nav_pos_w: jax.Array  # (3,) position the controller used (the estimate, or the truth when flying on truth)
    nav_quat: jax.Array  # (4,) attitude the controller used
    err_sq_sum: jax.Array  # () sum of squared position errors, m^2
    err_max_m: jax.Array  # ()
    nees_sum: jax.Array  # () position NEES summed over ticks
    att_err_max_rad: jax.Array  # ()
    n: jax.Array  # () ticks


@struct.dataclass
class Captures:
    """Capture buffer of one world (padded; ``n`` used, ``overflow`` dropped)."""

    n: jax.Array  # () int32
    overflow: jax.Array  # () int32 captures that did not fit
    t_s: jax.Array  # (M,)
    true_pos_w: jax.Array  # (M, 3)
    true_quat: jax.Array  # (M, 4)
    est_pos_w: jax.Array  # (M, 3)
    est_quat: jax.Array  # (M, 4)
    probs: jax.Array  # (M, T) tile crack probabilities
    mask: jax.Array  # (M,) bool
    fault: jax.Array  # (M,) int32 fault re-imaged (-1: inspection capture)
    last_t_s: jax.Array  # () time of the last capture
    last_pos_w: jax.Array  # (3,) true position at the last capture
    scene: Scene
    wp_capture: jax.Array  # (N,) bool, capture waypoints of the route
    wp_fault: jax.Array  # (N,) int32, fault index of viewpoint waypoints
    revisit: jax.Array  # () bool: fault-visit phase (slot = fault index) instead of inspection


def _empty_captures(m: int, n_tiles: int, scene: Scene, route: planning.Route, revisit: bool) -> Captures:
    return Captures(
        n=jnp.array(0, jnp.int32),
        overflow=jnp.array(0, jnp.int32),
        t_s=jnp.zeros(m),
        true_pos_w=jnp.zeros((m, 3)),
        true_quat=jnp.zeros((m, 4)).at[:, 0].set(1.0),
        est_pos_w=jnp.zeros((m, 3)),
        est_quat=jnp.zeros((m, 4)).at[:, 0].set(1.0),
        probs=jnp.zeros((m, n_tiles)),
        mask=jnp.zeros(m, bool),
        fault=jnp.full(m, -1, jnp.int32),
        last_t_s=jnp.array(-1e9),
        last_pos_w=jnp.full(3, 1e9),
        scene=scene,
        wp_capture=route.capture,
        wp_fault=route.fault_index,
        revisit=jnp.array(revisit),
    )


def to_waypoints(route: planning.Route) -> sim.Waypoints:
    return sim.Waypoints(
        pos_w=route.pos_w, yaw_rad=route.yaw_rad, hover_s=route.hover_s, phase=route.phase, mask=route.mask
    )


def _true_state(d, acc_mean) -> sensors.TrueState:
    """Truth for the sensors; accelerations are the means over the last tick (IMU delta-velocity)."""
    return sensors.TrueState(
        pos_w=d.qpos[0:3],
        vel_w=d.qvel[0:3],
        quat_wxyz=d.qpos[3:7],
        angvel_b=d.qvel[3:6],
        acc_w=acc_mean[0:3],
        angacc_b=acc_mean[3:6],
    )


def _init_estimator(params, scene: Scene, d, key, cfg_align_s: float = 0.0) -> EstBundle:
    """Sensor and estimator state at the start; ``cfg_align_s`` (static) of at-rest alignment first."""
    k_bias, k_meas, k_run = jax.random.split(key, 3)
    geom = sensors.building_geom(scene)
    sstate = sensors.init_sensor_state(k_bias, params.sensors)
    truth = _true_state(d, jnp.zeros(6))
    dt_c = 1.0 / params.sim.ctrl_hz
    n_align = max(1, round(cfg_align_s * params.sim.ctrl_hz))

    def tick(ss, k):  # the drone at rest on the ground before the mission clock starts
        return sensors.sensors_step(jax.random.fold_in(k_meas, k), params.sensors, ss, truth, geom, k, dt_c)

    sstate, rds = jax.lax.scan(tick, sstate, jnp.arange(n_align))
    readings = jax.tree_util.tree_map(lambda a: jnp.mean(a.astype(jnp.float32), axis=0), rds)
    gyro_bias = None
    if n_align > 1:  # at rest the true rate is zero: the mean fused gyro is its bias
        gyro_bias, _ = sensors.fuse_imus(params.sensors, readings.gyro_b, readings.accel_b)
    est = estimation.estimator_init(
        params.sensors, params.estimation, readings, d.qpos[0:3], gyro_bias_b=gyro_bias
    )
    z = jnp.zeros(())
    return EstBundle(
        sens=sstate,
        est=est,
        geom=geom,
        key=k_run,
        est_pos_w=d.qpos[0:3],
        nav_pos_w=d.qpos[0:3],
        nav_quat=d.qpos[3:7],
        err_sq_sum=z,
        err_max_m=z,
        nees_sum=z,
        att_err_max_rad=z,
        n=z,
    )


def make_hooks(cfg) -> sim.Hooks:
    """Loop hooks: estimator (nav) and camera captures (slow), along the laps or at fault viewpoints.

    Whether a rollout is the inspection or the revisit is a runtime flag of the
    capture buffer (``Captures.revisit``), so both phases share one compiled loop.
    """
    mc: MissionConfig = cfg.mission
    dt_c = 1.0 / cfg.sim.ctrl_hz
    if mc.classifier == "cnn":
        model = _model(mc.weights)
        gdef, state = cnn.split_model(model)
        tile_px = model.tile_px
    else:
        gdef = state = None
        tile_px = cnn.TILE_PX

    def nav(params, b: EstBundle, d, tick, acc_mean):
        key, k = jax.random.split(b.key)
        truth = _true_state(d, acc_mean)
        sstate, readings = sensors.sensors_step(k, params.sensors, b.sens, truth, b.geom, tick, dt_c)
        est = estimation.estimator_step(params.sensors, params.estimation, b.est, readings, b.geom, dt_c)
        err = estimation.position_error_m(est.pos_w, truth.pos_w)
        x_true = estimation.true_ins_vector(params.sensors, b.sens, truth.pos_w, truth.vel_w)
        nees = estimation.ins_nees(est.ins, x_true, "pos")
        att = estimation.attitude_error_rad(est.quat_wxyz, truth.quat_wxyz)
        if mc.nav_source == "estimate":
            nv = sim.Nav(pos_w=est.pos_w, vel_w=est.vel_w, quat_wxyz=est.quat_wxyz, angvel_b=truth.angvel_b)
        else:
            nv = sim.truth_nav(d)
        b = b.replace(
            sens=sstate,
            est=est,
            key=key,
            est_pos_w=est.pos_w,
            nav_pos_w=nv.pos_w,
            nav_quat=nv.quat_wxyz,
            err_sq_sum=b.err_sq_sum + err**2,
            err_max_m=jnp.maximum(b.err_max_m, err),
            nees_sum=b.nees_sum + nees,
            att_err_max_rad=jnp.maximum(b.att_err_max_rad, att),
            n=b.n + 1,
        )
        return nv, b

    def detect(params, scene, pos_w, quat, vel_w, key):
        image, crack_cov, _, _ = camera.render(params.camera, scene, pos_w, quat, vel_w, key)
        if mc.classifier == "cnn":
            return cnn.classify_tiles((gdef, state), image, tile_px).reshape(-1)
        tiles = cnn.cut_tiles(crack_cov, tile_px)
        frac = jnp.mean(tiles, axis=(-1, -2)).reshape(-1)
        return (frac > params.mission.mask_tile_frac).astype(jnp.float32)

    def slow(params, mx, s: sim.SimState, wps: sim.Waypoints, axis=None):
        c: Captures = s.aux
        d = s.data
        i = jnp.minimum(s.wp_idx, jnp.sum(wps.mask) - 1)
        pos = d.qpos[0:3]
        rc = params.route
        if rc.capture_mode == "time":
            due_lap = s.t_s - c.last_t_s >= rc.capture_interval_s - 1e-3
        else:
            due_lap = jnp.linalg.norm(pos - c.last_pos_w) >= rc.capture_spacing_m
        due_lap = due_lap & c.wp_capture[i]
        vp = c.wp_fault[i]
        due_vp = (vp >= 0) & (jnp.linalg.norm(pos - wps.pos_w[i]) < params.mission.revisit_radius_m)
        due = jnp.where(c.revisit, due_vp, due_lap)
        fault = jnp.where(c.revisit, vp, -1).astype(jnp.int32)
        due = due & ~s.done & ~s.diverged
        key = jax.random.fold_in(s.est.key if s.est is not None else jax.random.key(0), s.tick)
        # Render and classify only at ticks where some world captures: batched, every world renders
        # then (vmap), but the fault-visit transits and the ticks after all are done cost nothing.
        any_due = due if axis is None else jax.lax.psum(due.astype(jnp.int32), axis) > 0
        probs = jax.lax.cond(
            any_due,
            lambda: detect(params, c.scene, pos, d.qpos[3:7], d.qvel[0:3], key),
            lambda: jnp.zeros_like(c.probs[0]),
        )
        # The pose the drone believes (the estimate; the truth under the truth switch).
        est_pos = s.est.nav_pos_w if s.est is not None else pos
        est_q = s.est.nav_quat if s.est is not None else d.qpos[3:7]
        m = c.mask.shape[0]
        slot = jnp.where(c.revisit, jnp.maximum(fault, 0), c.n)
        fits = slot < m
        w = due & fits
        put = lambda buf, v: buf.at[jnp.minimum(slot, m - 1)].set(jnp.where(w, v, buf[jnp.minimum(slot, m - 1)]))  # noqa: E731
        c = c.replace(
            n=c.n + (w & ~c.revisit).astype(jnp.int32),
            overflow=c.overflow + (due & ~fits).astype(jnp.int32),
            t_s=put(c.t_s, s.t_s),
            true_pos_w=put(c.true_pos_w, pos),
            true_quat=put(c.true_quat, d.qpos[3:7]),
            est_pos_w=put(c.est_pos_w, est_pos),
            est_quat=put(c.est_quat, est_q),
            probs=put(c.probs, probs),
            mask=put(c.mask, True),
            fault=put(c.fault, fault),
            last_t_s=jnp.where(due, s.t_s, c.last_t_s),
            last_pos_w=jnp.where(due, pos, c.last_pos_w),
        )
        return s.replace(aux=c)

    if cfg.avoid.law == "off":
        return sim.Hooks(nav=nav, slow=slow)
    m_single, _ = quad.build_model(0, 0, cfg.sim.dt_s)
    mid, avoid_fn = avoid.make_hooks(cfg.lidar, quad.quad_body_id(m_single))
    return sim.Hooks(nav=nav, slow=slow, mid=mid, avoid=avoid_fn)


_HOOKS: dict = {}


def _hooks(cfg):
    key = jax.tree_util.tree_structure(cfg)
    if key not in _HOOKS:
        _HOOKS[key] = make_hooks(cfg)
    return _HOOKS[key]


@lru_cache(maxsize=8)
def _model(weights: str):
    """The CNN of ``weights`` ('' = default), loaded once per process.

    Loaded eagerly even when first asked for inside a jit trace, so the cached arrays are concrete.
    """
    with jax.ensure_compile_time_eval():
        return cnn.load_model(weights or None)


def n_tiles(cfg) -> tuple[int, int]:
    """Tiles per image and the tile size (px) of the configured detector."""
    tile = _model(cfg.mission.weights).tile_px if cfg.mission.classifier == "cnn" else cnn.TILE_PX
    nh, nw, _, _ = cnn.tile_grid(cfg.camera.height_px, cfg.camera.width_px, tile)
    return nh * nw, tile


def _vfov_rad(cam_cfg):
    f = camera.focal_px(cam_cfg)
    return 2.0 * jnp.arctan(0.5 * cam_cfg.height_px / f)


def _centers(cfg):
    nt, tile = n_tiles(cfg)
    return jnp.asarray(cnn.tile_centers_px(cfg.camera.height_px, cfg.camera.width_px, tile).reshape(-1, 2)), nt


def _camera_angles(params):
    pitch = jax.vmap(lambda p: jnp.deg2rad(p.camera.mount_pitch_deg))(params)
    vfov = jax.vmap(lambda p: _vfov_rad(p.camera))(params)
    hfov = jax.vmap(lambda p: jnp.deg2rad(p.camera.hfov_deg))(params)
    return hfov, vfov, pitch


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
    state0 = jax.vmap(sim.init_state, in_axes=(None, 0))(mx_single, scenes.home_w)
    ests = jax.vmap(partial(_init_estimator, cfg_align_s=cfg.estimation.align_s))(
        params, scenes, state0.data, keys
    )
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


def _plan_visits(cfg, params, scenes, faults, fmask, s1: sim.SimState):
    """Fault-visit routes and the state to fly them from (landed at home, fresh buffer)."""
    _, nt = _centers(cfg)
    _, _, pitch = _camera_angles(params)
    visits = jax.vmap(lambda s, p, f, fm, pi: planning.plan_fault_visits(s, p.route, f, fm, s.home_w, pi))(
        scenes, params, faults, fmask, pitch
    )
    caps2 = jax.vmap(lambda s, r: _empty_captures(cfg.mission.max_captures, nt, s, r, True))(scenes, visits)
    s2 = s1.replace(
        wp_idx=jnp.zeros_like(s1.wp_idx),
        hold_s=jnp.zeros_like(s1.hold_s),
        done=jnp.zeros_like(s1.done),
        aux=caps2,
        metrics=s1.metrics.replace(done_time_s=jnp.full_like(s1.metrics.done_time_s, jnp.inf)),
    )
    return visits, s2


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
        yaw = jax.vmap(sim.control.yaw_of)(c.true_quat)
        r = planning.coverage(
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
    worlds = sim.build_worlds(cfg, scenes)
    state0 = _timed("prepare", _stage("prepare", cfg), params, scenes, keys, routes, movers, worlds.mx_single)
    hooks = _hooks(cfg)
    s1, tr1 = _timed("fly inspection", sim.fly, cfg, params, worlds, to_waypoints(routes), state0, hooks)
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
        visits, s2_0 = _stage("plan_visits", cfg)(params, scenes, faults, fmask, s1)
        s2, tr2 = _timed("fly visits", sim.fly, cfg, params, worlds, to_waypoints(visits), s2_0, hooks)
        refined = _stage("refine", cfg)(params, scenes, s2.aux, faults, fmask, fweight)
        out.update(visits=visits, traj2=tr2, state2=s2, caps2=s2.aux, faults_refined=refined)
        final = s2
    out["final"] = final
    cov, unreach, cov_reach, d0, d1 = _timed("evaluate", _stage("evaluate", cfg), params, scenes, c1, faults, refined)
    out.update(coverage=cov, unreachable_frac=unreach, coverage_reachable=cov_reach, dist_fc=d0)
    if cfg.mission.visit_faults:
        out["dist_fc_refined"] = d1
    return out


def _np(x):
    return np.asarray(jax.device_get(x))


def metrics_table(cfg, params, out: dict) -> dict[str, np.ndarray]:
    """Per-world metric columns (W,) from :func:`simulate`'s output (host side)."""
    s1, final = out["state1"], out["final"]
    m = final.metrics
    b: EstBundle = final.est
    scenes = out["scenes"]
    gate = _np(params.localise.gate_m)
    cmask = _np(scenes.crack_mask)
    fmask = _np(out["fault_mask"])
    cols: dict[str, np.ndarray] = {}
    before = localise.match_metrics(_np(out["dist_fc"]), fmask, cmask, gate)
    after = (
        localise.match_metrics(_np(out["dist_fc_refined"]), fmask, cmask, gate) if "dist_fc_refined" in out else before
    )
    for k in (
        "recall",
        "precision",
        "false_alarms",
        "loc_err_median_m",
        "loc_err_p95_m",
        "loc_err_max_m",
        "n_faults",
        "n_matched",
    ):
        cols[k] = before[k]
        cols[f"{k}_revisit"] = after[k]
    method, other = cfg.localise.method, localise.other_method(cfg.localise.method)
    gate_o = _np(params.localise.other_gate_m)
    by_other = localise.match_metrics(_np(out["dist_fc_other"]), _np(out["fault_mask_other"]), cmask, gate_o)
    for k in ("recall", "precision", "false_alarms", "loc_err_median_m", "loc_err_p95_m"):
        cols[f"{k}_{method}"] = before[k]
        cols[f"{k}_{other}"] = by_other[k]
    cols["coverage"] = _np(out["coverage"])
    cols["unreachable_frac"] = _np(out["unreachable_frac"])
    cols["coverage_reachable"] = _np(out["coverage_reachable"])
    cols["collisions"] = _np(m.collisions)
    cols["min_clearance_m"] = _np(m.min_clearance_m)
    av = final.avoid
    if av is not None:
        cols["collisions"] = cols["collisions"] + _np(av.mover_contacts)
        cols["mover_collisions"] = _np(av.mover_contacts)
        cols["min_clearance_m"] = np.minimum(cols["min_clearance_m"], _np(av.mover_clearance_m))
        cols["time_avoiding_s"] = _np(av.avoid.time_avoiding_s)
        cols["avoid_engagements"] = _np(av.avoid.engagements)
    tr = out["traj1"]
    r = out["routes"]
    dev_max, dev_mean = avoid.deviation_summary_batch(tr.pos_w, tr.valid, r.pos_w, r.mask)
    cols["route_dev_max_m"] = _np(dev_max)
    cols["route_dev_mean_m"] = _np(dev_mean)
    t1 = _np(s1.metrics.done_time_s)
    # The fault-visit flight's clock goes on from the inspection flight's end (which ran idle up to one
    # slow tick after its done time): its flown time is its done time minus that start.
    t2 = _np(m.done_time_s) - _np(s1.t_s) if "state2" in out else np.zeros_like(t1)
    cols["inspection_time_s"] = t1
    cols["mission_time_s"] = t1 + t2
    cols["finished"] = np.isfinite(t1 + t2)
    cols["path_length_m"] = _np(m.path_length_m)
    cols["energy_j"] = _np(m.energy_j)
    n = np.maximum(_np(b.n), 1)
    cols["est_pos_rmse_m"] = np.sqrt(_np(b.err_sq_sum) / n)
    cols["est_pos_max_m"] = _np(b.err_max_m)
    cols["nees_mean"] = _np(b.nees_sum) / n
    cols["att_err_max_deg"] = np.rad2deg(_np(b.att_err_max_rad))
    cols["est_resets"] = _np(b.est.ins.n_resets)
    s1_err = np.linalg.norm(_np(s1.est.est.pos_w) - _np(s1.data.qpos[:, :3]), axis=-1)
    cols["est_pos_err_end_inspection_m"] = s1_err
    cols["diverged"] = _np(final.diverged)
    home = _np(scenes.home_w)
    cols["home_error_m"] = np.linalg.norm(_np(final.data.qpos[:, :2]) - home[:, :2], axis=-1)
    for k, name in enumerate(planning.PHASE_NAMES):
        cols[f"time_{name}_s"] = _np(m.phase_time_s[:, k])
    cols["n_captures"] = _np(out["caps1"].n)
    cols["capture_overflow"] = _np(out["caps1"].overflow)
    cols["route_overflow"] = _np(out["routes"].overflow)
    cols["n_laps"] = _np(out["routes"].n_laps)
    return cols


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


# ----------------------------------------------------------------------------- CLI


def captures_csv(path: Path, out: dict, world: int = 0) -> None:
    """The paper's capture log: image index, time, estimated pose, true pose, probability."""
    c = jax.tree_util.tree_map(lambda x: np.asarray(x)[world], out["caps1"])
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(
            [
                "image",
                "t_s",
                "est_x",
                "est_y",
                "est_z",
                "est_qw",
                "est_qx",
                "est_qy",
                "est_qz",
                "true_x",
                "true_y",
                "true_z",
                "true_qw",
                "true_qx",
                "true_qy",
                "true_qz",
                "crack_prob",
            ]
        )
        for i in range(int(c.n)):
            wr.writerow(
                [
                    i,
                    f"{c.t_s[i]:.2f}",
                    *np.round(c.est_pos_w[i], 4),
                    *np.round(c.est_quat[i], 5),
                    *np.round(c.true_pos_w[i], 4),
                    *np.round(c.true_quat[i], 5),
                    f"{c.probs[i].max():.4f}",
                ]
            )


def _mission_cmd(args) -> int:
    from uavjax import settings

    data = settings.load(args.config) if args.config else settings.load(settings.DEFAULT_MISSION)
    data = {k: v for k, v in data.items() if k != "sweep"}
    cfg = settings.from_mapping(data)
    from uavjax.config import broadcast

    scenes = sample_scenes(jax.random.key(args.seed), cfg.scene, 1)
    params = broadcast(cfg, 1)
    metrics, out = run_batch_with_traces(cfg, params, scenes, jax.random.key(args.seed + 1))
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    summary = {k: (v[0].item() if np.ndim(v) else v) for k, v in metrics.items()}
    summary = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()}
    summary["seed"] = args.seed
    (outdir / "summary.json").write_text(json.dumps(summary, indent=2))
    captures_csv(outdir / "captures.csv", out)
    if args.rerun:
        from uavjax import viz

        viz.record_mission(args.rerun, out, 0, metrics)
    print(json.dumps(summary))
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser(
        "mission", help="fly one world end to end", formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--config", help="TOML mission config (default: the built-in default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--rerun", help="write a rerun recording to this .rrd file")
    p.set_defaults(func=_mission_cmd)
