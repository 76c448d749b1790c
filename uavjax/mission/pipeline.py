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

import logging
import os
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core import programs, rotation
from uavjax.guidance import avoid, planning, visits
from uavjax.mission import coverage, sizing
from uavjax.mission.hooks import (
    camera_angles,
    classifier_digest,
    init_estimator,
    load_classifier,
    make_hooks,
    resolve_params,
    tile_centers,
    tile_size,
    to_waypoints,
)
from uavjax.mission.metrics import metrics_table
from uavjax.mission.types import Captures, MissionOutput, empty_captures, with_frames, without_frames
from uavjax.perception import localise
from uavjax.sensing import lidar
from uavjax.sim import loop
from uavjax.sim.types import SimState, Worlds
from uavjax.world import obstacles
from uavjax.world.scene import Scene

log = logging.getLogger(__name__)


def _routes(params, scenes: Scene):
    """The batch's inspection routes."""
    _, vfov, pitch = camera_angles(params)
    return jax.vmap(lambda s, p, v, pi: planning.plan_inspection(s, p.route, v, pi))(scenes, params, vfov, pitch)


def _place_obstacles(params, scenes: Scene, keys, routes):
    """The scenes with their poles and ledges placed around the routes."""
    k_obs = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
    return jax.vmap(lambda k, s, r, p: obstacles.place_obstacles(k, s, r, p.obstacles))(k_obs, scenes, routes, params)


def _place_movers(params, scenes: Scene, keys, routes):
    """The movers crossing the routes of the placed scenes."""
    k_mov = jax.vmap(lambda k: jax.random.fold_in(k, 8))(keys)
    return jax.vmap(lambda k, s, r, p: obstacles.place_movers(k, s, r, p.obstacles))(k_mov, scenes, routes, params)


def _plan(cfg, tile_px: int, params, scenes: Scene, keys):
    """Inspection routes, then obstacles placed around them (poles, ledges, movers)."""
    routes = _routes(params, scenes)
    scenes = _place_obstacles(params, scenes, keys, routes)
    return routes, scenes, _place_movers(params, scenes, keys, routes)


def _prepare(cfg, tile_px: int, params, scenes: Scene, keys, routes, movers, mx_single):
    """The rest state at home with its estimator (aligned there), capture buffer and scanner state."""
    _, nt = tile_centers(cfg, tile_px)
    state0 = jax.vmap(lambda h: loop.init_state(mx_single, h, cfg.sim.physics))(scenes.home_w)
    ests = jax.vmap(partial(init_estimator, cfg_align_s=cfg.estimation.align_s))(params, scenes, state0.data, keys)
    caps = jax.vmap(lambda s, r: empty_captures(cfg.mission.max_captures, nt, s, r, False))(scenes, routes)
    state0 = state0.replace(est=ests, aux=caps)
    if cfg.avoid.law != "off":
        n_beams = int(lidar.beam_angles(cfg.lidar).shape[0])
        k_lidar = jax.vmap(lambda k: jax.random.fold_in(k, 9))(keys)
        st = jax.vmap(lambda k, p, mv: avoid.ScanAvoidState.init(k, n_beams, p.lidar.max_range_m, mv))(
            k_lidar, params, movers
        )
        state0 = state0.replace(avoid=st)
    return state0


def _localise(cfg, tile_px: int, params, scenes: Scene, c: Captures):
    """Faults ``(W, F, 3)``, confidence, votes, mask, summed weight and dropped count from the inspection captures."""
    centers, _ = tile_centers(cfg, tile_px)
    nf = cfg.route.max_faults

    def one(p, scene, c):
        pts, w = localise.detection_points(
            p.localise, p.camera, scene, c.probs, c.est_pos_w, c.est_quat, c.mask, centers
        )
        lc = p.localise
        per_capture = c.probs.shape[1]
        return localise.cluster(
            pts, w, lc.cluster_radius_m, nf, lc.min_votes, min_captures=lc.min_captures, points_per_capture=per_capture
        )

    return jax.vmap(one)(params, scenes, c)


def _plan_visits(cfg, tile_px: int, params, scenes, faults, fmask, s1: SimState):
    """Fault-visit routes and the state to fly them from (landed at home, fresh buffer).

    The route's slots and waypoint buffer are ``cfg``'s (sized after the inspection), not ``params``'."""
    _, nt = tile_centers(cfg, tile_px)
    _, _, pitch = camera_angles(params)
    sizes = dict(max_faults=cfg.route.max_faults, max_waypoints=cfg.route.max_waypoints)
    visit_routes = jax.vmap(
        lambda s, p, f, fm, pi: visits.plan_fault_visits(s, p.route.replace(**sizes), f, fm, s.home_w, pi)
    )(scenes, params, faults, fmask, pitch)
    caps2 = jax.vmap(lambda s, r: empty_captures(cfg.mission.max_captures, nt, s, r, True))(scenes, visit_routes)
    s2 = s1.replace(
        wp_idx=jnp.zeros_like(s1.wp_idx),
        hold_s=jnp.zeros_like(s1.hold_s),
        done=jnp.zeros_like(s1.done),
        aux=caps2,
        metrics=s1.metrics.replace(done_time_s=jnp.full_like(s1.metrics.done_time_s, jnp.inf)),
    )
    return visit_routes, s2


def _refine(cfg, tile_px: int, params, scenes, c2: Captures, faults, fmask, fweight):
    centers, _ = tile_centers(cfg, tile_px)

    def one(p, scene, c, f, fm, fw):
        lc = p.localise
        # Every tile's point once (threshold -1: weight = its probability where it has a point); the
        # refinement and the confirmation then keep the tiles over their own thresholds.
        pts, w_all = localise.detection_points(
            lc.replace(threshold=jnp.asarray(-1.0)), p.camera, scene, c.probs, c.est_pos_w, c.est_quat, c.mask, centers
        )
        over = lambda thr: jnp.where(w_all > thr, w_all, 0.0)  # noqa: E731
        owner = jnp.repeat(jnp.where(c.mask, c.fault, -1), c.probs.shape[1])
        refined = localise.refine(lc, f, fm, fw, pts, over(lc.threshold), owner)
        # Confirmation counts the close-up tiles over its own threshold (default: the detection one).
        thr = jnp.where(lc.confirm_threshold < 0, lc.threshold, lc.confirm_threshold)
        votes = localise.near_votes(f, pts, over(thr), owner, localise.confirm_radius(lc))
        revisited = jnp.any((c.fault[None, :] == jnp.arange(f.shape[0])[:, None]) & c.mask[None, :], axis=1)
        return refined, votes, revisited, localise.confirmed(lc.confirm_votes, fm, revisited, votes)

    return jax.vmap(one)(params, scenes, c2, faults, fmask, fweight)


def _evaluate(cfg, tile_px: int, params, scenes, c1: Captures, faults, refined):
    """Coverage by the inspection captures (TRUE poses) and fault-to-crack distances (W, F, C)."""
    hfov, vfov, pitch = camera_angles(params)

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
            max_points=cfg.mission.coverage_max_cells,
            max_columns=cfg.mission.coverage_max_columns,
        )
        return r["coverage"], r["unreachable_frac"], r["coverage_reachable"], r["overflow"], r["coverage_wall"]

    cov_frac, unreach, cov_reach, cov_over, cov_wall = jax.vmap(cov)(params, scenes, c1, hfov, vfov, pitch)
    d0 = jax.vmap(localise.fault_crack_distances)(scenes, faults)
    d1 = jax.vmap(localise.fault_crack_distances)(scenes, refined)
    return cov_frac, unreach, cov_reach, cov_over, cov_wall, d0, d1


def _distances(cfg, tile_px: int, scenes, faults):
    return jax.vmap(localise.fault_crack_distances)(scenes, faults)


def _timed(name: str, fn, *args):
    """``fn(*args)``; with ``UAVJAX_TIMING=1`` waits for the result and logs its wall time (its
    compile included, the work still queued for its inputs excluded)."""
    if os.environ.get("UAVJAX_TIMING") != "1":
        return fn(*args)
    jax.block_until_ready(args)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    log.info("[uavjax timing] %s: %.1f s", name, time.perf_counter() - t0)
    return out


def _on_host(fn, *args):
    """``fn(*args)`` on the host's CPU, its outputs put back where ``args``' first batched leaf lies.

    For the plan stage on an accelerator: XLA:GPU's compile of the route planner grows with the batch
    (an H200: 15 s at 512 worlds, 73 s at 4,096, for a run of 2-11 ms), while the host compiles it
    in ~2 s whatever the batch and plans 4,096 worlds in ~1.5 s (docs/PERFORMANCE.md). This
    process's own CPU: under ``jax.distributed``, ``jax.devices()`` lists every process's devices.
    """
    like = next(x for x in jax.tree_util.tree_leaves(args) if getattr(x, "ndim", 0) > 0)
    out = fn(*jax.device_put(args, jax.local_devices(backend="cpu")[0]))
    return jax.device_put(out, getattr(like, "sharding", None))


def frame_bytes(cfg) -> int:
    """Host and device memory one world's kept frames take (``Mission(frames=True)``), bytes: both
    flights' capture buffers, each ``mission.max_captures`` slots of an 8-bit frame and its crack pixels."""
    px = cfg.camera.height_px * cfg.camera.width_px
    return 2 * cfg.mission.max_captures * (2 * px + 4)


class Mission:
    """The mission for one static config, its stages and flight loop compiled once and reused.

    Build one per sweep (or per config) and call :meth:`run` for every batch of worlds: each
    stage is a ``jax.jit`` that compiles on its first batch and is reused for every batch of the
    same shapes. Only the static fields of ``cfg`` (shapes, rates, modes) are read here; the
    per-world values come with each batch's ``params``.
    """

    def __init__(self, cfg, detail: bool = False, frames: bool = False):
        """``detail``: the flights keep a detailed record (``Trajectory.detail``: attitude estimate,
        covariance, NIS, scans, rotor thrusts), ~1.3 kB per record tick and world with the default
        271-beam scan (13 kB per second of ``sim.max_time_s`` at 10 Hz, per flight): for the few
        worlds a recording shows. ``frames``: the capture buffers of the output also hold every
        capture's frame (:func:`uavjax.mission.types.with_frames`; :func:`frame_bytes` per world), so a
        recording need not render them again. Each adds a flight program of its own."""
        self.cfg = cfg
        self.detail = detail
        self.frames = frames
        self.model = load_classifier(cfg)
        self.tile_px = tile_size(cfg, self.model)
        self.hooks = make_hooks(cfg, self.model, frames=frames)
        self.other_method = localise.other_method(cfg.localise.method)
        cfg_other = cfg.replace(localise=cfg.localise.replace(method=self.other_method))
        # What every stage's trace closes over besides its config (see uavjax.core.programs).
        self._closure_key = f"tile_px={self.tile_px}|weights={classifier_digest(self.model)}"
        stage = self._program
        self._plan, self._prepare, self._localise = stage(_plan), stage(_prepare), stage(_localise)
        if jax.default_backend() != "cpu":
            self._plan = partial(_on_host, self._plan)
        self._localise_other = stage(_localise, cfg_other)
        self._plan_visits, self._refine = stage(_plan_visits), stage(_refine)
        self._evaluate, self._distances = stage(_evaluate), stage(_distances)
        self._flight: loop.Flight | None = None
        # Stages of the fault slots and visit waypoints sized after the inspection (sizing.fault_slots):
        # (max_faults, max_waypoints) -> (localise, localise_other, plan_visits), the config's own first.
        r = cfg.route
        self._slot_stages = {(r.max_faults, r.max_waypoints): (self._localise, self._localise_other, self._plan_visits)}

    def _stages(self, n_faults: int, n_waypoints: int):
        """(localise, localise with the other method, plan_visits) at ``n_faults`` slots, ``n_waypoints``."""
        key = (n_faults, n_waypoints)
        if key not in self._slot_stages:
            c = self.cfg.replace(route=self.cfg.route.replace(max_faults=n_faults, max_waypoints=n_waypoints))
            c_other = c.replace(localise=c.localise.replace(method=self.other_method))
            stage = self._program
            self._slot_stages[key] = (stage(_localise, c), stage(_localise, c_other), stage(_plan_visits, c))
        return self._slot_stages[key]

    def _program_key(self, cfg) -> str:
        """A program key (:class:`uavjax.core.programs.Program`): ``cfg`` and what the stages close over."""
        return f"{cfg!r}|{self._closure_key}"

    def _program(self, fn, cfg=None) -> programs.Program:
        """Stage ``fn(cfg, tile_px, ...)`` (``cfg``: the mission's by default) as a jitted program whose
        trace persists between runs."""
        cfg = self.cfg if cfg is None else cfg
        return programs.Program(partial(fn, cfg, self.tile_px), self._program_key(cfg), fn.__name__)

    def _faults(self, params, scenes: Scene, caps: Captures):
        """``(n_faults, localise's outputs)``: the inspection's faults, with slots for every qualifying
        cluster (``route.max_faults`` grown by :func:`uavjax.mission.sizing.fault_slots` while one
        was left out, up to the limit; ``mission.auto_size`` off keeps the setting)."""
        nf, nwp = self.cfg.route.max_faults, self.cfg.route.max_waypoints
        out = _timed("localise", self._stages(nf, nwp)[0], params, scenes, caps)
        while (grown := sizing.fault_slots(self.cfg, nf, out[3], out[5])) > nf:
            log.info("route.max_faults: %d -> %d (qualifying fault clusters left out)", nf, grown)
            nf = grown
            out = _timed("localise", self._stages(nf, nwp)[0], params, scenes, caps)
        return nf, out

    def resolve(self, params):
        """``params`` with the detection rule's sentinels (``localise.threshold`` < 0, ``min_votes`` and
        ``min_captures`` 0) set from the weights' metadata (:func:`uavjax.mission.hooks.detection_rule`)."""
        return resolve_params(params, self.model)

    @property
    def flight(self) -> loop.Flight | None:
        """The compiled flight loop, built on the first batch (None before)."""
        return self._flight

    def _log_segments(self, name: str) -> None:
        """With ``UAVJAX_TIMING=1``, the batch sizes the flight just flew and the slow tick each began at."""
        if os.environ.get("UAVJAX_TIMING") == "1" and len(self._flight.last_segments) > 1:
            sizes = ", ".join(f"{w} from slow tick {k}" for w, k in self._flight.last_segments)
            log.info("[uavjax timing] %s batches: %s", name, sizes)

    def _fly(self, params, worlds: Worlds, route: planning.Route, state: SimState):
        """``(state, trajectory, captures)``: the flight from ``state`` (its capture buffer without
        frames, as the stages make it) and its capture buffer, with the frames where kept; the state
        returned holds the buffer without them."""
        if self._flight is None:
            key = self._program_key(self.cfg) + f"|frames={self.frames}"
            self._flight = loop.Flight(self.cfg, worlds, self.hooks, detail=self.detail, program_key=key)
        if self.frames:
            state = state.replace(aux=with_frames(state.aux, self.cfg.camera.height_px, self.cfg.camera.width_px))
        s, tr = self._flight(params, worlds, to_waypoints(route), state)
        caps = s.aux
        return s.replace(aux=without_frames(caps)), tr, caps

    def flown_scenes(self, params, scenes: Scene, keys: jax.Array) -> Scene:
        """The scenes as the batch flies them (obstacles placed around the planned routes), ``(W, ...)``."""
        return self._plan(params, scenes, keys)[1]

    def simulate(self, params, scenes: Scene, keys: jax.Array) -> MissionOutput:
        """The batched mission up to the matching: planning, both flights, localisation, coverage."""
        cfg = self.cfg
        params = self.resolve(params)
        routes, scenes, movers = _timed("plan", self._plan, params, scenes, keys)
        sizing.check_routes(routes)
        worlds = loop.build_worlds(cfg, scenes)
        state0 = _timed("prepare", self._prepare, params, scenes, keys, routes, movers, worlds.mx_single)
        s1, tr1, c1_frames = _timed("fly inspection", self._fly, params, worlds, routes, state0)
        self._log_segments("fly inspection")
        c1: Captures = s1.aux
        nf, (faults, conf, votes, fmask, fweight, fdropped) = self._faults(params, scenes, c1)
        nwp = cfg.route.max_waypoints
        params_o = params.replace(localise=params.localise.replace(method=self.other_method))
        faults_o, _, _, fmask_o, _, _ = self._stages(nf, nwp)[1](params_o, scenes, c1)
        visit = {}
        refined, final = faults, s1
        if cfg.mission.visit_faults:
            visit_routes, s2_0 = self._stages(nf, nwp)[2](params, scenes, faults, fmask, s1)
            grown = sizing.visit_waypoints(cfg, visit_routes)
            if grown > nwp:
                # A longer buffer only adds padding: the flight program compiles once more for its shape.
                log.info("route.max_waypoints: %d -> %d for the fault visits", nwp, grown)
                visit_routes, s2_0 = self._stages(nf, grown)[2](params, scenes, faults, fmask, s1)
            s2, tr2, c2_frames = _timed("fly visits", self._fly, params, worlds, visit_routes, s2_0)
            self._log_segments("fly visits")
            refined, votes2, revisited, fmask2 = self._refine(params, scenes, s2.aux, faults, fmask, fweight)
            visit = dict(
                visits=visit_routes,
                traj2=tr2,
                state2=s2,
                caps2=c2_frames,
                faults_refined=refined,
                fault_revisit_votes=votes2,
                fault_revisited=revisited,
                fault_mask_revisit=fmask2,
            )
            final = s2
        cov, unreach, cov_reach, cov_over, cov_wall, d0, d1 = _timed(
            "evaluate", self._evaluate, params, scenes, c1, faults, refined
        )
        if cfg.mission.visit_faults:
            visit["dist_fc_refined"] = d1
        return MissionOutput(
            scenes=scenes,
            routes=routes,
            traj1=tr1,
            state1=s1,
            caps1=c1_frames,
            faults=faults,
            fault_conf=conf,
            fault_votes=votes,
            fault_mask=fmask,
            fault_dropped=fdropped,
            fault_mask_other=fmask_o,
            dist_fc_other=self._distances(scenes, faults_o),
            final=final,
            coverage=cov,
            unreachable_frac=unreach,
            coverage_reachable=cov_reach,
            coverage_overflow=cov_over,
            coverage_wall=cov_wall,
            dist_fc=d0,
            **visit,
        )

    def faults_from(self, params, scenes: Scene, caps: Captures):
        """Faults of stored inspection captures under ``params``' localise settings, without flying.

        Returns ``faults_w (W, F, 3)``, ``fault_mask (W, F)`` and ``dist_fc (W, F, C)`` (to the true
        cracks of the flown ``scenes``); ``params`` as :meth:`simulate` takes them."""
        _, (faults, _, _, fmask, _, _) = self._faults(self.resolve(params), scenes, without_frames(caps))
        return faults, fmask, self._distances(scenes, faults)

    def run_with_traces(self, params, scenes: Scene, key: jax.Array) -> tuple[dict[str, np.ndarray], MissionOutput]:
        """Fly a batch; ``(metrics, output)``: per-world metric columns (W,) and the whole output, on host.

        ``key`` is one key (split over the worlds) or ``(W,)`` keys, one per world.
        """
        w = scenes.home_w.shape[0]
        typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
        single = key.ndim == (0 if typed else 1)
        keys = jax.random.split(key, w) if single else key
        params = self.resolve(params)
        out = self.simulate(params, scenes, keys)
        out = jax.device_get(out)
        return _timed("metrics", metrics_table, self.cfg, params, out), out

    def run(self, params, scenes: Scene, key: jax.Array) -> dict[str, np.ndarray]:
        """Fly a batch of worlds through the whole mission; per-world metric columns (W,)."""
        return self.run_with_traces(params, scenes, key)[0]
