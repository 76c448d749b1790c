"""rerun recordings of missions (rerun-sdk 0.41), written to ``.rrd`` files.

Entity layout of one world under ``/<name>`` (``name`` e.g. ``worst_w17``)::

    /<name>/building          Boxes3D     footprint boxes (static)
    /<name>/obstacles         Boxes3D     obstacle boxes (static, if any)
    /<name>/route             LineStrips3D planned inspection route (static)
    /<name>/route_visits      LineStrips3D planned fault-visit route (static)
    /<name>/path/true         LineStrips3D flown path, true pose (static)
    /<name>/path/est          LineStrips3D flown path, estimated pose (static)
    /<name>/drone/true        Points3D    true position over time (``t_s`` timeline)
    /<name>/drone/est         Points3D    estimated position over time
    /<name>/captures          Points3D    inspection capture points, true pose (static)
    /<name>/captures_revisit  Points3D    fault re-imaging capture points (static)
    /<name>/cracks/true       Points3D    true crack centres (static)
    /<name>/cracks/found      Points3D    reported fault positions (static)
    /<name>/cracks/refined    Points3D    faults reported after the revisit: refined, unconfirmed ones left out (static)
    /<name>/faults/matches    LineStrips3D each reported fault to its matched true crack, labelled (m)
    /<name>/series/<metric>   Scalars     position error, speed, height, phase, clearance over time
    /<name>/info              TextDocument the world's metrics and swept values (static)

With a detailed record (``Mission(cfg, detail=True)``: ``Trajectory.detail``) also, at the record
(= lidar) rate::

    /<name>/scan              Points3D    the laser returns from the TRUE pose (red: inside the
                                          avoidance threshold, the sectors the law sees occupied)
    /<name>/estimate/cov      Ellipsoids3D 3-sigma position ellipsoid at the estimate
    /<name>/series/estimate/* Scalars     position NEES, 1-sigma (largest axis), NIS per aiding sensor
    /<name>/series/attitude/* Scalars     roll / pitch / yaw true and estimated, body rates
    /<name>/series/rotors/*   Scalars     rotor thrusts
    /<name>/series/avoid/*    Scalars     avoidance active, sector case, its velocity override
    /<name>/events            TextLog     phase changes, captures with a crack verdict, fault
                                          re-imaging, avoidance engagements, rejected fixes, resets

and with the capture frames (``frames``: :func:`uavjax.experiments.imagelog.capture_rows`), at
each capture's time::

    /<name>/camera/true       Transform3D + Pinhole: the camera at the TRUE pose (its frustum)
    /<name>/camera/true/image EncodedImage (JPEG) what the camera saw
    /<name>/camera/true/tiles Boxes2D     CNN tiles coloured by crack probability (red: over the
                                          threshold), labelled with it
    /<name>/camera/true/crack SegmentationImage the true crack mask
    /<name>/camera/est        Transform3D + Pinhole: the same camera at the BELIEVED pose

Time-varying entities are sent with the batched column API
(``rr.send_columns``), captures row by row; the blueprint opens on each world's 3D view and
camera view with its time series (tabs: flight, estimate, attitude, avoidance), event log and
info beside them (one tab per world). Nothing spawns a viewer.

``traces`` is a :class:`uavjax.mission.types.MissionOutput` on the host (what
``Mission.run_with_traces`` returns second), per-world arrays ``(W, ...)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from uavjax.core.phases import PHASE_NAMES
from uavjax.estimation.inertial import AIDING_SENSORS
from uavjax.experiments.imagelog import to_png_u8
from uavjax.mission.types import MissionOutput
from uavjax.perception.cnn import network
from uavjax.perception.localise import match_pairs
from uavjax.sensing import camera, lidar

APP_ID = "uavjax"
TIMELINE = "t_s"


_TRAJ_FIELDS = ("t_s", "pos_w", "est_pos_w", "quat_wxyz", "vel_w", "phase", "valid")
# array name -> (MissionOutput field, its sub-field or None)
_FIELDS = {
    "route_pos_w": ("routes", "pos_w"),
    "route_mask": ("routes", "mask"),
    "visit_pos_w": ("visits", "pos_w"),
    "visit_mask": ("visits", "mask"),
    "box_center_w": ("scenes", "box_center_w"),
    "box_half_m": ("scenes", "box_half_m"),
    "box_mask": ("scenes", "box_mask"),
    "obs_box_center_w": ("scenes", "obs_box_center_w"),
    "obs_box_half_m": ("scenes", "obs_box_half_m"),
    "obs_box_mask": ("scenes", "obs_box_mask"),
    "crack_center_w": ("scenes", "crack_center_w"),
    "crack_mask": ("scenes", "crack_mask"),
    "capture_pos_w": ("caps1", "true_pos_w"),
    "capture_mask": ("caps1", "mask"),
    "revisit_capture_pos_w": ("caps2", "true_pos_w"),
    "revisit_capture_mask": ("caps2", "mask"),
    "fault_pos_w": ("faults", None),
    "fault_mask": ("fault_mask", None),
    "refined_pos_w": ("faults_refined", None),
    "refined_mask": ("fault_mask_revisit", None),
    "dist_fc": ("dist_fc", None),
    "dist_fc_refined": ("dist_fc_refined", None),
}
_SERIES_GROUPS = ("estimate", "attitude", "rotors", "avoid")
DETAIL = "detail."  # prefix of the detailed record's arrays in trace_arrays


def trace_arrays(out: MissionOutput, w: int) -> dict[str, np.ndarray]:
    """World ``w``'s arrays from a mission's output, by name (fields the mission did not produce are left out).

    The trajectory fields (``t_s (T,)``, ``pos_w (T, 3)``, ``est_pos_w``, ``quat_wxyz``, ``vel_w``,
    ``phase``, ``valid``) are the inspection flight's then the fault visits', concatenated; the rest
    are named in ``_FIELDS`` (routes, building boxes, cracks, capture points, faults).
    """
    arrays: dict[str, np.ndarray] = {}
    flights = [t for t in (out.traj1, out.traj2) if t is not None]
    for f in _TRAJ_FIELDS:
        if flights:
            arrays[f] = np.concatenate([np.asarray(getattr(t, f))[w] for t in flights], axis=0)
    if flights and all(getattr(t, "detail", None) is not None for t in flights):
        for k in flights[0].detail:
            arrays[DETAIL + k] = np.concatenate([np.asarray(t.detail[k])[w] for t in flights], axis=0)
    for name, (field, sub) in _FIELDS.items():
        v = getattr(out, field)
        if v is not None and sub is not None:
            v = getattr(v, sub)
        if v is not None:
            arrays[name] = np.asarray(v)[w]
    return arrays


def _masked(x: np.ndarray | None, mask: np.ndarray | None) -> np.ndarray | None:
    if x is None:
        return None
    x = np.asarray(x, np.float32).reshape(-1, x.shape[-1])
    if mask is not None:
        x = x[np.asarray(mask, bool).reshape(-1)]
    return x[np.all(np.isfinite(x), axis=-1)]


def _blueprint(names: Sequence[str]):
    import rerun.blueprint as rrb

    def tab(n: str):
        series = rrb.Tabs(
            rrb.TimeSeriesView(
                origin=f"/{n}/series",
                name="flight",
                contents=[f"/{n}/series/**"] + [f"- /{n}/series/{g}/**" for g in _SERIES_GROUPS],
            ),
            rrb.TimeSeriesView(origin=f"/{n}/series/estimate", name="estimate"),
            rrb.TimeSeriesView(origin=f"/{n}/series/attitude", name="attitude"),
            rrb.TimeSeriesView(origin=f"/{n}/series/rotors", name="rotors"),
            rrb.TimeSeriesView(origin=f"/{n}/series/avoid", name="avoidance"),
        )
        return rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin=f"/{n}", name=f"{n} 3D", contents=[f"/{n}/**", f"- /{n}/series/**"]),
                rrb.Spatial2DView(origin=f"/{n}/camera/true", name=f"{n} camera"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                series,
                rrb.TextLogView(origin=f"/{n}/events", name=f"{n} events"),
                rrb.TextDocumentView(origin=f"/{n}/info", name=f"{n} info"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
            name=n,
        )

    tabs = [tab(n) for n in names]
    root = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, active_tab=0)
    return rrb.Blueprint(root, rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)


def world_context(cfg, params_w, tile_px: int) -> dict[str, Any]:
    """The camera, tile and scanner layout of one world (its config tree ``params_w``) for the recording."""

    cam = params_w.camera
    fwd, right, down = (np.asarray(v, np.float64) for v in camera.camera_axes_b(cam))
    h, w = cfg.camera.height_px, cfg.camera.width_px
    return dict(
        focal_px=float(camera.focal_px(cam)),
        width_px=w,
        height_px=h,
        cam_from_body=np.stack([right, down, fwd], axis=1),  # columns: the camera's RDF axes in the body
        tile_px=int(tile_px),
        tile_centers_px=network.tile_centers_px(h, w, tile_px).reshape(-1, 2),
        threshold=float(np.asarray(params_w.localise.threshold)),
        beam_angles_rad=np.asarray(lidar.beam_angles(cfg.lidar), np.float64),
        lidar_max_range_m=float(np.asarray(params_w.lidar.max_range_m)),
        avoid_threshold_m=float(np.asarray(params_w.avoid.threshold_m)),
        gate_m=float(np.asarray(params_w.localise.gate_m)),
    )


def _stream(path: str | Path, recording_id: str):
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path))
    return rec


def _info_text(name: str, info: Mapping[str, Any] | None) -> str:
    lines = [f"# {name}", ""]
    for k, v in (info or {}).items():
        if isinstance(v, float | np.floating):
            v = f"{float(v):.4g}"
        elif isinstance(v, list):
            v = ", ".join(f"{float(x):.4g}" for x in v)
        lines.append(f"- **{k}**: {v}")
    return "\n".join(lines)


def log_world(
    rec,
    name: str,
    arrays: Mapping[str, np.ndarray],
    info: Mapping[str, Any] | None = None,
    frames: Sequence[Mapping[str, Any]] | None = None,
    ctx: Mapping[str, Any] | None = None,
) -> dict[str, int]:
    """Log one world's arrays (from :func:`trace_arrays`) under ``/<name>``; returns rows sent per entity.

    ``frames``: its captures' rows with frames (:func:`uavjax.experiments.imagelog.capture_rows`);
    ``ctx``: its camera and scanner layout (:func:`world_context`; needed for frames, scans and
    the fault-to-crack lines).
    """
    import rerun as rr

    rows: dict[str, int] = {}
    root = f"/{name}"

    def static(path: str, archetype) -> None:
        rec.log(f"{root}/{path}", archetype, static=True)
        rows[f"{root}/{path}"] = 1

    boxes_c = _masked(arrays.get("box_center_w"), arrays.get("box_mask"))
    boxes_h = _masked(arrays.get("box_half_m"), arrays.get("box_mask"))
    if boxes_c is not None and len(boxes_c):
        static(
            "building",
            rr.Boxes3D(centers=boxes_c, half_sizes=boxes_h, colors=[170, 170, 190], fill_mode="solid"),
        )
    obs_c = _masked(arrays.get("obs_box_center_w"), arrays.get("obs_box_mask"))
    if obs_c is not None and len(obs_c):
        obs_h = _masked(arrays.get("obs_box_half_m"), arrays.get("obs_box_mask"))
        static("obstacles", rr.Boxes3D(centers=obs_c, half_sizes=obs_h, colors=[200, 120, 60]))
    route = _masked(arrays.get("route_pos_w"), arrays.get("route_mask"))
    if route is not None and len(route) > 1:
        static("route", rr.LineStrips3D([route], colors=[80, 160, 255], radii=0.03))

    visit = _masked(arrays.get("visit_pos_w"), arrays.get("visit_mask"))
    if visit is not None and len(visit) > 1:
        static("route_visits", rr.LineStrips3D([visit], colors=[160, 80, 255], radii=0.03))

    valid = arrays.get("valid")
    t = arrays.get("t_s")
    if t is not None:
        keep = np.isfinite(t) if valid is None else np.asarray(valid, bool) & np.isfinite(t)
        t = np.asarray(t, np.float64)[keep]
    true_p = _masked(arrays.get("pos_w")[keep], None) if t is not None and "pos_w" in arrays else None
    est_p = _masked(arrays.get("est_pos_w")[keep], None) if t is not None and "est_pos_w" in arrays else None
    index = [rr.TimeColumn(TIMELINE, duration=t)] if t is not None else None

    for label, p, color in (("true", true_p, [40, 200, 80]), ("est", est_p, [240, 80, 80])):
        if p is None or len(p) != len(t) or len(p) == 0:
            continue
        static(f"path/{label}", rr.LineStrips3D([p], colors=color, radii=0.02))
        rec.send_columns(f"{root}/drone/{label}", indexes=index, columns=rr.Points3D.columns(positions=p))
        rows[f"{root}/drone/{label}"] = len(p)

    def series(sname: str, values: np.ndarray) -> None:
        v = np.asarray(values, np.float64)
        rec.send_columns(f"{root}/series/{sname}", indexes=index, columns=rr.Scalars.columns(scalars=v))
        rows[f"{root}/series/{sname}"] = len(v)

    if true_p is not None and len(true_p) == len(t) and len(t):
        if est_p is not None and len(est_p) == len(t):
            series("pos_err_m", np.linalg.norm(est_p - true_p, axis=-1))
        series("height_m", true_p[:, 2])
        if len(t) > 1:
            speed = np.linalg.norm(np.gradient(true_p, t, axis=0), axis=-1) if np.all(np.diff(t) > 0) else None
            if speed is not None:
                series("speed_mps", speed)
    if "phase" in arrays and t is not None and len(t):
        series("phase", np.asarray(arrays["phase"])[keep].astype(np.float64))

    caps = _masked(arrays.get("capture_pos_w"), arrays.get("capture_mask"))
    if caps is not None and len(caps):
        static("captures", rr.Points3D(caps, colors=[255, 210, 0], radii=0.08))
    recaps = _masked(arrays.get("revisit_capture_pos_w"), arrays.get("revisit_capture_mask"))
    if recaps is not None and len(recaps):
        static("captures_revisit", rr.Points3D(recaps, colors=[255, 140, 0], radii=0.08))
    cracks = _masked(arrays.get("crack_center_w"), arrays.get("crack_mask"))
    if cracks is not None and len(cracks):
        static("cracks/true", rr.Points3D(cracks, colors=[0, 0, 0], radii=0.15))
    faults = _masked(arrays.get("fault_pos_w"), arrays.get("fault_mask"))
    if faults is not None:
        static("cracks/found", rr.Points3D(faults, colors=[255, 0, 255], radii=0.12))
    refined = _masked(arrays.get("refined_pos_w"), arrays.get("refined_mask"))
    if refined is not None:
        static("cracks/refined", rr.Points3D(refined, colors=[0, 200, 255], radii=0.12))
    _log_matches(rec, root, arrays, ctx, static)
    if t is not None and len(t):
        clear = arrays.get(DETAIL + "clearance_m")
        if clear is not None:
            series("clearance_m", np.asarray(clear)[keep])
        _log_detail(rec, root, arrays, keep, t, ctx, rows, series)
    if frames:
        _log_frames(rec, root, frames, ctx, rows)
    if t is not None and len(t):
        _log_events(rec, root, arrays, keep, t, frames or [], rows)
    static("info", rr.TextDocument(_info_text(name, info), media_type="text/markdown"))
    return rows


def _euler_deg(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (deg, ZYX) of quaternions ``(T, 4)`` wxyz: ``(T, 3)``."""
    w, x, y, z = (q[:, i] for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.rad2deg(np.stack([roll, pitch, yaw], -1))


def _cov_ellipsoids(cov: np.ndarray, n_sigma: float = 3.0):
    """Half sizes ``(T, 3)`` and rotations (xyzw quaternions ``(T, 4)``) of ``n_sigma`` ellipsoids of ``(T, 3, 3)``."""

    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    val, vec = np.linalg.eigh(cov)
    vec = np.where((np.linalg.det(vec) < 0)[:, None, None], vec * np.array([1.0, 1.0, -1.0]), vec)
    half = n_sigma * np.sqrt(np.maximum(val, 0.0))
    return half, Rotation.from_matrix(vec).as_quat()


def _log_detail(rec, root: str, arrays, keep, t, ctx, rows, series) -> None:
    """The detailed record (scan, covariance, attitude, rotors, avoidance) at the record rate."""
    import rerun as rr

    def get(k):
        v = arrays.get(DETAIL + k)
        return None if v is None else np.asarray(v)[keep]

    index = [rr.TimeColumn(TIMELINE, duration=t)]
    pos = np.asarray(arrays["pos_w"])[keep]
    quat = np.asarray(arrays["quat_wxyz"])[keep]
    est_pos = np.asarray(arrays["est_pos_w"])[keep] if "est_pos_w" in arrays else pos
    cov = get("pos_cov_m2")
    if cov is not None:
        half, q_xyzw = _cov_ellipsoids(cov.astype(np.float64))
        rec.send_columns(
            f"{root}/estimate/cov",
            indexes=index,
            columns=rr.Ellipsoids3D.columns(centers=est_pos, half_sizes=half, quaternions=q_xyzw),
        )
        rows[f"{root}/estimate/cov"] = len(t)
        series("estimate/pos_sigma_max_m", half[:, -1] / 3.0)
    nees = get("nees_pos")
    if nees is not None:
        series("estimate/nees_pos", nees)
    nis = get("nis")
    if nis is not None:
        for j, sensor in enumerate(AIDING_SENSORS):
            series(f"estimate/nis/{sensor}", nis[:, j])
    eul = _euler_deg(quat.astype(np.float64))
    est_q = get("est_quat_wxyz")
    eul_est = None if est_q is None else _euler_deg(est_q.astype(np.float64))
    for j, ax in enumerate(("roll", "pitch", "yaw")):
        series(f"attitude/{ax}_deg/true", eul[:, j])
        if eul_est is not None:
            series(f"attitude/{ax}_deg/est", eul_est[:, j])
    rates = get("angvel_b")
    if rates is not None:
        for j, ax in enumerate("pqr"):
            series(f"attitude/rate_{ax}_rad_s", rates[:, j])
    rotor = get("rotor_thrust_n")
    if rotor is not None:
        for j in range(rotor.shape[1]):
            series(f"rotors/rotor{j}_n", rotor[:, j])
    for k in ("avoid_active", "avoid_case"):
        v = get(k)
        if v is not None:
            series(f"avoid/{k[6:]}", v.astype(np.float64))
    over = get("avoid_override_w")
    if over is not None:
        series("avoid/override_mps", np.linalg.norm(over, axis=-1))
    scan = get("scan_m")
    if scan is not None and ctx is not None:
        yaw = np.deg2rad(eul[:, 2])
        th = yaw[:, None] + ctx["beam_angles_rad"][None]
        hit = scan < 0.999 * ctx["lidar_max_range_m"]
        pts = pos[:, None, :] + scan[..., None] * np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], -1)
        near = scan < ctx["avoid_threshold_m"]
        colors = np.where(near[..., None], [255, 40, 40], [120, 200, 255]).astype(np.uint8)
        cols = rr.Points3D.columns(positions=pts[hit], colors=colors[hit], radii=np.full(hit.sum(), 0.04))
        rec.send_columns(f"{root}/scan", indexes=index, columns=cols.partition(hit.sum(axis=1)))
        rows[f"{root}/scan"] = len(t)


def _transform(pos_w, quat_wxyz, cam_from_body):
    """The camera's Transform3D: translation (3,), the camera-to-world rotation as a 3x3 matrix."""
    import rerun as rr

    q = np.asarray(quat_wxyz, np.float64)
    r_wb = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    return rr.Transform3D(translation=np.asarray(pos_w, np.float64), mat3x3=r_wb @ cam_from_body)


def _prob_colors(probs: np.ndarray, threshold: float) -> np.ndarray:
    """RGBA per tile: red over the threshold, else yellow fading out with the probability."""
    p = np.clip(np.asarray(probs, np.float64), 0.0, 1.0)
    over = p > threshold
    rgb = np.where(over[:, None], [255, 0, 0], [255, 220, 0])
    alpha = np.where(over, 255, np.rint(40 + 180 * p / max(threshold, 1e-6)))
    return np.concatenate([rgb, alpha[:, None]], axis=1).astype(np.uint8)


def _log_frames(rec, root: str, frames: Sequence[Mapping[str, Any]], ctx, rows) -> None:
    """Every capture's frame at its time: image, CNN tiles, true crack mask, frustums at true and believed pose."""
    import cv2
    import rerun as rr

    cam = f"{root}/camera"
    pinhole = rr.Pinhole(
        focal_length=ctx["focal_px"],
        width=ctx["width_px"],
        height=ctx["height_px"],
        camera_xyz=rr.ViewCoordinates.RDF,
        image_plane_distance=1.0,
    )
    rec.log(f"{cam}/true/crack", rr.AnnotationContext([(1, "crack", (255, 0, 255))]), static=True)
    centers, half = ctx["tile_centers_px"], np.full((len(ctx["tile_centers_px"]), 2), ctx["tile_px"] / 2.0)
    for fr in frames:
        rec.set_time(TIMELINE, duration=float(fr["t_s"]))
        true_p = [float(fr[f"true_{a}"]) for a in "xyz"]
        true_q = [float(fr[f"true_q{a}"]) for a in "wxyz"]
        est_p = [float(fr[f"est_{a}"]) for a in "xyz"]
        est_q = [float(fr[f"est_q{a}"]) for a in "wxyz"]
        rec.log(f"{cam}/true", _transform(true_p, true_q, ctx["cam_from_body"]), pinhole)
        rec.log(f"{cam}/est", _transform(est_p, est_q, ctx["cam_from_body"]), pinhole)
        ok, jpg = cv2.imencode(".jpg", to_png_u8(fr["_image"]), [cv2.IMWRITE_JPEG_QUALITY, 85])
        if not ok:
            raise RuntimeError("recording: could not JPEG-encode a capture frame")
        rec.log(f"{cam}/true/image", rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
        probs = np.asarray(fr["_probs"])
        rec.log(
            f"{cam}/true/tiles",
            rr.Boxes2D(
                centers=centers,
                half_sizes=half,
                colors=_prob_colors(probs, ctx["threshold"]),
                labels=[f"{p:.2f}" for p in probs],
                show_labels=False,
            ),
        )
        rec.log(f"{cam}/true/crack", rr.SegmentationImage((np.asarray(fr["_crack_cov"]) > 0).astype(np.uint8)))
    rec.reset_time()
    for ent in ("true", "est", "true/image", "true/tiles"):
        rows[f"{cam}/{ent}"] = len(frames)
    rows[f"{cam}/true/crack"] = len(frames) + 1


def _log_matches(rec, root: str, arrays, ctx, static) -> None:
    """A line from every reported fault (refined, if the visits flew) to its matched true crack, labelled."""
    import rerun as rr

    refined = "refined_pos_w" in arrays and "dist_fc_refined" in arrays and "refined_mask" in arrays
    faults = arrays.get("refined_pos_w" if refined else "fault_pos_w")
    dist = arrays.get("dist_fc_refined" if refined else "dist_fc")
    mask = arrays.get("refined_mask" if refined else "fault_mask")
    if faults is None or dist is None or mask is None or "crack_center_w" not in arrays or ctx is None:
        return
    f, c, d = match_pairs(dist, mask, arrays["crack_mask"], ctx["gate_m"])
    if len(f) == 0:
        return
    strips = [np.stack([faults[i], arrays["crack_center_w"][j]]).astype(np.float32) for i, j in zip(f, c, strict=True)]
    labels = [f"fault {i} -> crack {j}: {dm:.2f} m" for i, j, dm in zip(f, c, d, strict=True)]
    static("faults/matches", rr.LineStrips3D(strips, colors=[255, 0, 255], radii=0.02, labels=labels))


def _log_events(rec, root: str, arrays, keep, t, frames, rows) -> None:
    """A text log of what happened: phases, captures with cracks, re-imaging, avoidance, estimator events."""
    import rerun as rr

    events: list[tuple[float, str, str]] = []
    phase = np.asarray(arrays["phase"])[keep] if "phase" in arrays else None
    if phase is not None:
        for i in np.nonzero(np.r_[True, phase[1:] != phase[:-1]])[0]:
            name = PHASE_NAMES[int(phase[i])] if 0 <= int(phase[i]) < len(PHASE_NAMES) else str(int(phase[i]))
            events.append((t[i], "INFO", f"phase: {name}"))

    def det(k):
        v = arrays.get(DETAIL + k)
        return None if v is None else np.asarray(v)[keep]

    def onsets(v, text, level="INFO"):
        if v is None:
            return
        v = np.asarray(v)
        steps = np.diff(np.concatenate([v[:1], v]), axis=0)
        if steps.ndim == 1:
            steps = steps[:, None]
        for i, j in zip(*np.nonzero(steps > 0), strict=True):
            events.append((t[i], level, text(int(j), int(steps[i, j]), i)))

    onsets(det("avoid_engagements"), lambda j, n, i: "avoidance engaged", "WARN")
    onsets(det("n_resets"), lambda j, n, i: "estimator reset to a fix", "WARN")
    rej, nis = det("n_rejected"), det("nis")
    if rej is not None:  # one event per run of record ticks with rejections, per sensor
        new_rej = np.diff(np.concatenate([rej[:1], rej]), axis=0) > 0
        for j, sensor in enumerate(AIDING_SENSORS):
            on = new_rej[:, j]
            starts = np.nonzero(on & ~np.r_[False, on[:-1]])[0]
            ends = np.nonzero(on & ~np.r_[on[1:], False])[0]
            for a, b in zip(starts, ends, strict=True):
                n = int(rej[b, j] - rej[max(a - 1, 0), j])
                peak = f", NIS up to {np.max(nis[a : b + 1, j]):.1f}" if nis is not None else ""
                text = f"{sensor}: {n} fix(es) rejected by the NIS gate in {t[b] - t[a]:.1f} s{peak}"
                events.append((t[a], "WARN", text))
    for k, text in (("done", "mission flight complete"), ("diverged", "world DIVERGED: frozen")):
        v = det(k)
        if v is not None and v.any():
            i = int(np.argmax(v))
            events.append((t[i], "ERROR" if k == "diverged" else "INFO", text))
    for fr in frames:
        fault, p = int(fr["fault"]), float(fr["crack_prob"])
        if fault >= 0:
            events.append((float(fr["t_s"]), "INFO", f"re-imaged fault {fault} (max tile p {p:.2f})"))
        elif int(fr["crack_verdict"]):
            events.append((float(fr["t_s"]), "INFO", f"{fr['image']}: crack (p {p:.2f}, {fr['tiles_over']} tiles)"))
    if not events:
        return
    events.sort(key=lambda e: e[0])
    ts, levels, texts = zip(*events, strict=True)
    rec.send_columns(
        f"{root}/events",
        indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(ts, np.float64))],
        columns=rr.TextLog.columns(text=list(texts), level=list(levels)),
    )
    rows[f"{root}/events"] = len(events)


def _row_info(row: Any) -> dict[str, Any]:
    if row is None:
        return {}
    if hasattr(row, "to_dict"):
        row = row.to_dict()
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in dict(row).items()}


def record_sweep(
    path: str | Path,
    traces: Any,
    names: Sequence[str],
    rows: Any = None,
    rank_by: str = "loc_err_median_m",
    metrics: Mapping[str, np.ndarray] | None = None,
    frames: Sequence[Sequence[Mapping[str, Any]]] | None = None,
    contexts: Sequence[Mapping[str, Any]] | None = None,
    progress: bool = False,
    positions: Sequence[int] | None = None,
) -> dict[str, int]:
    """One ``.rrd`` with several worlds of a sweep.

    Args:
      path: output ``.rrd`` file.
      traces: mission output, batched over worlds.
      names: entity root of each world (e.g. ``best_w3``).
      rows: the results-table rows of these worlds (``DataFrame``, same order), shown as info.
      rank_by: the metric the worlds were picked by (shown first).
      metrics: the re-flown worlds' metrics (shown beside the table's).
      frames: per world, its captures with frames (:func:`uavjax.experiments.imagelog.capture_rows`).
      contexts: per world, :func:`world_context`.
      progress: a tqdm bar over the worlds.
      positions: each named world's index into ``traces`` (default: ``0 .. len(names) - 1``).

    Returns:
      Rows sent per entity path.
    """
    from tqdm.auto import tqdm

    rec = _stream(path, recording_id=f"sweep-{Path(path).parent.name}")
    rec.send_blueprint(_blueprint(list(names)))
    sent: dict[str, int] = {}
    for i, name in enumerate(tqdm(names, desc="recording", unit=" worlds", disable=not progress)):
        info: dict[str, Any] = {}
        if rows is not None:
            r = _row_info(rows.iloc[i])
            if rank_by in r:
                info[rank_by] = r[rank_by]
            info.update(r)
        if metrics is not None and rank_by in metrics:
            info[f"{rank_by} (re-flown)"] = float(np.asarray(metrics[rank_by])[i])
        fr = frames[i] if frames is not None else None
        ctx = contexts[i] if contexts is not None else None
        sent.update(log_world(rec, name, trace_arrays(traces, i if positions is None else positions[i]), info, fr, ctx))
    rec.flush()
    rec.disconnect()
    return sent


def record_mission(
    path: str | Path,
    traces: Any,
    world: int = 0,
    metrics: Mapping[str, Any] | None = None,
    name: str | None = None,
    frames: Sequence[Mapping[str, Any]] | None = None,
    ctx: Mapping[str, Any] | None = None,
) -> dict[str, int]:
    """A recording of one world (index ``world`` of ``traces``), for ``uavjax mission --rerun FILE``.

    Args:
      path: output ``.rrd`` file.
      traces: mission output (batched).
      world: index into the traces' world axis.
      metrics: that call's metrics (world ``world`` shown as info).
      name: entity root (default ``world_<world>``).
      frames: that world's captures with frames (:func:`uavjax.experiments.imagelog.capture_rows`).
      ctx: that world's :func:`world_context`.

    Returns:
      Rows sent per entity path.
    """
    name = name or f"world_{world}"
    info = {}
    if metrics is not None:
        # A (W,) column gives a number, a (W, K) one (coverage_wall) a list.
        info = {k: (np.asarray(v)[world].tolist() if np.ndim(v) else v) for k, v in metrics.items()}
    rec = _stream(path, recording_id=f"mission-{world}")
    rec.send_blueprint(_blueprint([name]))
    sent = log_world(rec, name, trace_arrays(traces, world), info, frames, ctx)
    rec.flush()
    rec.disconnect()
    return sent


def read_recording(path: str | Path) -> dict[str, int]:
    """Rows per entity path of a recording, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for ch in RrdReader(str(path)).stream().to_chunks():
        counts[ch.entity_path] = counts.get(ch.entity_path, 0) + ch.num_rows
    return counts


def has_blueprint(path: str | Path) -> bool:
    """Whether the ``.rrd`` file carries a blueprint."""
    from rerun.chunk import RrdReader

    return len(RrdReader(str(path)).blueprints()) > 0


__all__ = [
    "world_context",
    "record_sweep",
    "record_mission",
    "log_world",
    "trace_arrays",
    "read_recording",
    "has_blueprint",
]
