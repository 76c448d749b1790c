"""The mission's hooks into the flight loop: the estimator (nav) and the camera + CNN (slow).

The camera renders at the TRUE pose; each capture is stored with the pose the drone BELIEVED
(the estimator's output, or the truth under ``mission.nav_source = "truth"``).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from uavjax.core import programs
from uavjax.estimation import estimator
from uavjax.estimation.inertial import IDX_POS
from uavjax.guidance import avoid, planning
from uavjax.mission.types import Captures, EstBundle, MissionConfig
from uavjax.perception import localise
from uavjax.perception.cnn import network
from uavjax.sensing import camera, sensors
from uavjax.sim import loop
from uavjax.sim.types import Hooks, Nav, SimState, Waypoints
from uavjax.vehicle import airframe
from uavjax.world.scene import Scene


def to_waypoints(route: planning.Route) -> Waypoints:
    return Waypoints(
        pos_w=route.pos_w,
        yaw_rad=route.yaw_rad,
        hover_s=route.hover_s,
        phase=route.phase,
        mask=route.mask,
        avoid_scale=route.avoid_scale,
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


def init_estimator(params, scene: Scene, d, key, cfg_align_s: float = 0.0) -> EstBundle:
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
    est = estimator.estimator_init(params.sensors, params.estimation, readings, d.qpos[0:3], gyro_bias_b=gyro_bias)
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
        nees_in_3sigma=z,
        att_err_max_rad=z,
        n=z,
    )


_SEEN_BY = ("camera", "mission")  # the config fields a detector reads (make_detector)


def make_detector(cfg, model: network.CrackCNN | None):
    """The capture's camera and classifier: ``see(params, scene, pos_w, quat_wxyz, vel_w, key)``.

    One world (``params`` its config tree, of which the camera and mission settings are read; the
    TRUE pose ``pos_w (3,)``, ``quat_wxyz (4,)``, ``vel_w (3,)``; ``key`` the sensor noise) ->
    ``(image (H, W), crack_cov (H, W), probs (T,))``: the rendered frame, its true crack coverage and
    the tile crack probabilities (the CNN's, or for ``mission.classifier = "truth_mask"`` 0/1 from
    the mask). The flight keeps ``probs``; a recording re-renders the frame with the same arguments.
    """
    mc: MissionConfig = cfg.mission
    tile_px = tile_size(cfg, model)
    gdef, state = network.split_model(model) if mc.classifier == "cnn" else (None, None)

    def see(params, scene, pos_w, quat, vel_w, key):
        image, crack_cov, _, _ = camera.render(params.camera, scene, pos_w, quat, vel_w, key)
        if mc.classifier == "cnn":
            return image, crack_cov, network.classify_tiles((gdef, state), image, tile_px).reshape(-1)
        tiles = network.cut_tiles(crack_cov, tile_px)
        frac = jnp.mean(tiles, axis=(-1, -2)).reshape(-1)
        return image, crack_cov, (frac > params.mission.mask_tile_frac).astype(jnp.float32)

    return see


def believed_pos_w(s: SimState) -> jax.Array:
    """The position (3,) m the drone believes it is at: the one its controller flies on (the
    estimate; the truth under the truth switch)."""
    return s.est.nav_pos_w if s.est is not None else s.data.qpos[0:3]


def make_hooks(cfg, model: network.CrackCNN | None, frames: bool = False) -> Hooks:
    """Loop hooks: estimator (nav) and camera captures (slow), along the laps or at fault viewpoints.

    ``model`` is the CNN for ``mission.classifier = "cnn"`` (None for ``"truth_mask"``). Whether a
    rollout is the inspection or the revisit is a runtime flag of the capture buffer
    (``Captures.revisit``), so both phases share one compiled loop. ``frames``: each capture's frame
    and true crack pixels go into the buffer's frame slots too (:func:`uavjax.mission.types.with_frames`).
    """
    mc: MissionConfig = cfg.mission
    dt_c = 1.0 / cfg.sim.ctrl_hz

    def nav(params, b: EstBundle, d, tick, acc_mean):
        key, k = jax.random.split(b.key)
        truth = _true_state(d, acc_mean)
        sstate, readings = sensors.sensors_step(k, params.sensors, b.sens, truth, b.geom, tick, dt_c, lazy=True)
        est = estimator.estimator_step(params.sensors, params.estimation, b.est, readings, b.geom, dt_c)
        err = estimator.position_error_m(est.pos_w, truth.pos_w)
        x_true = estimator.true_ins_vector(params.sensors, b.sens, truth.pos_w, truth.vel_w)
        nees = estimator.ins_nees(est.ins, x_true, "pos")
        att = estimator.attitude_error_rad(est.quat_wxyz, truth.quat_wxyz)
        if mc.nav_source == "estimate":
            nv = Nav(pos_w=est.pos_w, vel_w=est.vel_w, quat_wxyz=est.quat_wxyz, angvel_b=truth.angvel_b)
        else:
            nv = loop.truth_nav(d)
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
            nees_in_3sigma=b.nees_in_3sigma + (nees <= estimator.NEES_POS_3SIGMA).astype(b.n.dtype),
            att_err_max_rad=jnp.maximum(b.att_err_max_rad, att),
            n=b.n + 1,
        )
        return nv, b

    see = make_detector(cfg, model)

    def detect(params, scene, pos_w, quat, vel_w, key):
        image, crack_cov, probs = see(params, scene, pos_w, quat, vel_w, key)
        if not frames:
            return probs
        return probs, camera.to_u8(image), crack_cov > 0, jnp.mean(crack_cov)

    def due_now(params, s: SimState, wps: Waypoints):
        """Whether one world captures at this slow tick, the fault it re-images (-1: none), its noise key."""
        c: Captures = s.aux
        i = jnp.minimum(s.wp_idx, jnp.sum(wps.mask) - 1)
        # A drone can only decide on what it believes, and the follower holds viewpoints on that
        # position: testing the truth would miss every viewpoint the estimate is off from by more
        # than the revisit radius.
        pos = believed_pos_w(s)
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
        return due, fault, key

    def store(s: SimState, due, fault, seen, key):
        """One world's capture buffer with this tick's capture (where ``due`` and a slot is free);
        ``seen``: what ``detect`` returned (the tile probabilities, and the frame when kept)."""
        c: Captures = s.aux
        probs, image_u8, crack_px, crack_frac = seen if frames else (seen, None, None, None)
        d = s.data
        pos = d.qpos[0:3]
        # The pose the drone believes (the estimate; the truth under the truth switch).
        est_pos = believed_pos_w(s)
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
            true_vel_w=put(c.true_vel_w, d.qvel[0:3]),
            render_key=put(c.render_key, jax.random.key_data(key)),
            est_pos_w=put(c.est_pos_w, est_pos),
            est_quat=put(c.est_quat, est_q),
            probs=put(c.probs, probs),
            mask=put(c.mask, True),
            fault=put(c.fault, fault),
            last_t_s=jnp.where(due, s.t_s, c.last_t_s),
            last_pos_w=jnp.where(due, est_pos, c.last_pos_w),
        )
        if frames:
            c = c.replace(image_u8=put(c.image_u8, image_u8), crack_px=put(c.crack_px, crack_px))
            c = c.replace(crack_frac=put(c.crack_frac, crack_frac))
        return s.replace(aux=c)

    def slow(params, mx, s: SimState, wps: Waypoints, mx_axes=None):
        """Capture tick of the batch (every argument ``(W, ...)``): render and classify the due worlds only."""
        due, fault, key = jax.vmap(due_now)(params, s, wps)
        d = s.data
        # The detector reads the camera and mission settings only: the config's other ~170 leaves
        # would be gathered into every bucket for nothing.
        seen_by = params.replace(**{f.name: None for f in dataclasses.fields(params) if f.name not in _SEEN_BY})
        args = (seen_by, s.aux.scene, d.qpos[:, 0:3], d.qpos[:, 3:7], d.qvel[:, 0:3], key)
        seen = detect_due(detect, args, due, mc.render_bucket)
        return jax.vmap(store)(s, due, fault, seen, key)

    def probe(params, s: SimState) -> dict:
        """What a detailed record keeps of the estimator and the scanner at a record tick (one world)."""
        b: EstBundle = s.est
        ins = b.est.ins
        d = s.data
        x_true = estimator.true_ins_vector(params.sensors, b.sens, d.qpos[0:3], d.qvel[0:3])
        rec = dict(
            est_quat_wxyz=b.est.quat_wxyz,
            est_vel_w=b.est.vel_w,
            nav_pos_w=b.nav_pos_w,
            pos_cov_m2=ins.P[IDX_POS, IDX_POS],
            nees_pos=estimator.ins_nees(ins, x_true, "pos"),
            nis=ins.nis,
            n_accepted=ins.n_accepted,
            n_rejected=ins.n_rejected,
            n_resets=ins.n_resets,
            n_captures=s.aux.n,
        )
        if s.avoid is not None:
            st: avoid.ScanAvoidState = s.avoid
            rec.update(
                scan_m=st.ranges_m,
                avoid_active=st.avoid.active,
                avoid_case=st.avoid.case,
                avoid_side=st.avoid.side,
                avoid_override_w=st.override_w,
                avoid_engagements=st.avoid.engagements,
            )
        return rec

    if cfg.avoid.law == "off":
        return Hooks(nav=nav, slow=slow, probe=probe)
    m_single, _ = airframe.build_model(0, 0, cfg.sim.dt_s)
    mid, avoid_fn = avoid.make_hooks(cfg.lidar, airframe.quad_body_id(m_single))
    return Hooks(nav=nav, slow=slow, mid=mid, avoid=avoid_fn, probe=probe)


def bucket_size(n_worlds: int, bucket: int = 0) -> int:
    """Worlds per render bucket: ``bucket`` if set, else 1 on a CPU (a frame's pixels fill it) or up to 64."""
    if bucket > 0:
        return min(bucket, n_worlds)
    return 1 if jax.default_backend() == "cpu" else min(64, n_worlds)


def detect_due(detect, args, due, bucket: int = 0):
    """``detect(*world_args)`` batched ``(W, ...)`` (e.g. tile probabilities ``(W, T)``) for the worlds
    where ``due`` (W,).

    The due worlds are gathered into buckets of :func:`bucket_size` worlds and only as many buckets
    run as there are due worlds (the rows of the others are zeros or left-overs: never read). A
    bucket of one world runs unbatched, so the branches inside ``detect`` are real branches.
    """
    # One trace of ``detect`` (a camera frame and the CNN: ~5,000 equations) for the output shapes
    # below and the bucket loop both: ``eval_shape`` of a plain function traces it again.
    detect = jax.jit(detect)
    w = due.shape[0]
    b = bucket_size(w, bucket)
    n_pad = -(-w // b) * b
    order = jnp.argsort(~due, stable=True).astype(jnp.int32)  # due worlds first
    order = jnp.concatenate([order, jnp.full(n_pad - w, w, jnp.int32)])  # padding: dropped on write

    def one_bucket(j, outs):
        idx = jax.lax.dynamic_slice_in_dim(order, j * b, b)
        sub = jax.tree_util.tree_map(lambda a: a[jnp.minimum(idx, w - 1)], args)
        if b == 1:
            got = jax.tree_util.tree_map(lambda x: x[None], detect(*jax.tree_util.tree_map(lambda a: a[0], sub)))
        else:
            got = jax.vmap(detect)(*sub)
        return jax.tree_util.tree_map(lambda o, g: o.at[idx].set(g, mode="drop"), outs, got)

    one = jax.eval_shape(detect, *jax.tree_util.tree_map(lambda a: a[0], args))
    outs0 = jax.tree_util.tree_map(lambda x: jnp.zeros((w,) + x.shape, x.dtype), one)
    n_buckets = (jnp.sum(due.astype(jnp.int32)) + b - 1) // b
    return jax.lax.fori_loop(0, n_buckets, one_bucket, outs0)


def load_classifier(cfg) -> network.CrackCNN | None:
    """The CNN ``cfg.mission`` asks for (None for the ``truth_mask`` classifier), shared by the callers
    of one process (the mission, the recording's renderer, the manifest): read-only, loaded once per file
    version (building the model costs ~1 s on a 2-core CPU)."""
    mc = cfg.mission
    if mc.classifier != "cnn":
        return None
    path = Path(mc.weights) if mc.weights else network.DEFAULT_WEIGHTS
    st = path.stat() if path.exists() else None
    return _load_model(str(path.resolve()), st and (st.st_mtime_ns, st.st_size))


@functools.lru_cache(maxsize=4)
def _load_model(path: str, version) -> network.CrackCNN:
    return network.load_model(path)


def classifier_digest(model: network.CrackCNN | None) -> str:
    """The weights' digest, for the key of a program that closes over them ("none" without a CNN)."""
    return "none" if model is None else programs.array_digest(network.split_model(model)[1])


def detection_rule(model: network.CrackCNN | None) -> tuple[float, float, float]:
    """The weights' ``(threshold, min_votes, min_captures)`` (their metadata ``mission_rule``, else the fallback).

    The ``truth_mask`` classifier (``model`` None) gets the fallback too."""
    rule = network.model_meta(model).get("mission_rule", {}) if model is not None else {}
    return tuple(float(rule.get(k, fb)) for k, fb in zip(localise.RULE_FIELDS, localise.FALLBACK_RULE, strict=True))


def resolve_params(params, model: network.CrackCNN | None):
    """``params`` (a config tree, per-world or not) with the localise sentinels set from the weights' rule."""
    return params.replace(localise=localise.resolve_rule(params.localise, detection_rule(model)))


def tile_size(cfg, model: network.CrackCNN | None) -> int:
    """Tile size (px) of the configured detector."""
    return model.tile_px if cfg.mission.classifier == "cnn" else network.TILE_PX


def n_tiles(cfg, tile_px: int) -> int:
    """Tiles per image at ``tile_px``."""
    nh, nw, _, _ = network.tile_grid(cfg.camera.height_px, cfg.camera.width_px, tile_px)
    return nh * nw


def vfov_rad(cam_cfg):
    """Vertical field of view (rad) of a pinhole camera config."""
    f = camera.focal_px(cam_cfg)
    return 2.0 * jnp.arctan(0.5 * cam_cfg.height_px / f)


def tile_centers(cfg, tile_px: int):
    """Tile centres ``(T, 2)`` px and the tile count ``T``."""
    centers = network.tile_centers_px(cfg.camera.height_px, cfg.camera.width_px, tile_px).reshape(-1, 2)
    return jnp.asarray(centers), n_tiles(cfg, tile_px)


def camera_angles(params):
    """``(hfov, vfov, mount pitch)`` rad, each ``(W,)``, of a batched per-world config."""
    pitch = jax.vmap(lambda p: jnp.deg2rad(p.camera.mount_pitch_deg))(params)
    vfov = jax.vmap(lambda p: vfov_rad(p.camera))(params)
    hfov = jax.vmap(lambda p: jnp.deg2rad(p.camera.hfov_deg))(params)
    return hfov, vfov, pitch
