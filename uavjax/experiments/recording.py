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
    /<name>/cracks/refined    Points3D    faults refined by the revisit (static)
    /<name>/series/<metric>   Scalars     position error, speed, height, phase over time
    /<name>/info              TextDocument the world's metrics and swept values (static)

Time-varying entities are sent with the batched column API
(``rr.send_columns``); the blueprint opens on each world's 3D view with its
time series beside it (one tab per world). Nothing spawns a viewer.

``traces`` is a :class:`uavjax.mission.types.MissionOutput` on the host (what
``Mission.run_with_traces`` returns second), per-world arrays ``(W, ...)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uavjax.mission.types import MissionOutput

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
}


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

    tabs = [
        rrb.Horizontal(
            rrb.Spatial3DView(origin=f"/{n}", name=f"{n} 3D", contents=[f"/{n}/**", f"- /{n}/series/**"]),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{n}/series", name=f"{n} time series"),
                rrb.TextDocumentView(origin=f"/{n}/info", name=f"{n} info"),
                row_shares=[3, 1],
            ),
            column_shares=[3, 2],
            name=n,
        )
        for n in names
    ]
    root = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, active_tab=0)
    return rrb.Blueprint(root, rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)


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
    rec, name: str, arrays: Mapping[str, np.ndarray], info: Mapping[str, Any] | None = None
) -> dict[str, int]:
    """Log one world's arrays (from :func:`trace_arrays`) under ``/<name>``; returns rows sent per entity."""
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
    refined = _masked(arrays.get("refined_pos_w"), arrays.get("fault_mask"))
    if refined is not None:
        static("cracks/refined", rr.Points3D(refined, colors=[0, 200, 255], radii=0.12))
    static("info", rr.TextDocument(_info_text(name, info), media_type="text/markdown"))
    return rows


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
) -> dict[str, int]:
    """One ``.rrd`` with several worlds of a sweep.

    Args:
      path: output ``.rrd`` file.
      traces: mission output of ``len(names)`` worlds.
      names: entity root of each world (e.g. ``best_w3``).
      rows: the results-table rows of these worlds (``DataFrame``, same order), shown as info.
      rank_by: the metric the worlds were picked by (shown first).
      metrics: the re-flown worlds' metrics (shown beside the table's).

    Returns:
      Rows sent per entity path.
    """
    rec = _stream(path, recording_id=f"sweep-{Path(path).parent.name}")
    rec.send_blueprint(_blueprint(list(names)))
    sent: dict[str, int] = {}
    for i, name in enumerate(names):
        info: dict[str, Any] = {}
        if rows is not None:
            r = _row_info(rows.iloc[i])
            if rank_by in r:
                info[rank_by] = r[rank_by]
            info.update(r)
        if metrics is not None and rank_by in metrics:
            info[f"{rank_by} (re-flown)"] = float(np.asarray(metrics[rank_by])[i])
        sent.update(log_world(rec, name, trace_arrays(traces, i), info))
    rec.flush()
    rec.disconnect()
    return sent


def record_mission(
    path: str | Path,
    traces: Any,
    world: int = 0,
    metrics: Mapping[str, Any] | None = None,
    name: str | None = None,
) -> dict[str, int]:
    """A recording of one world (index ``world`` of ``traces``), for ``uavjax mission --rerun FILE``.

    Args:
      path: output ``.rrd`` file.
      traces: mission output (batched).
      world: index into the traces' world axis.
      metrics: that call's metrics (world ``world`` shown as info).
      name: entity root (default ``world_<world>``).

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
    sent = log_world(rec, name, trace_arrays(traces, world), info)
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
    "record_sweep",
    "record_mission",
    "log_world",
    "trace_arrays",
    "read_recording",
    "has_blueprint",
]
