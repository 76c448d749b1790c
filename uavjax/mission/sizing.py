"""Buffer sizes from the planned mission: every padded buffer fits the worlds it will carry.

The mission's arrays have static shapes, so each variable-length result lives in a padded
buffer whose size is a static setting:

    route.max_laps              inspection laps                     exact, from the lap spacing
    route.max_waypoints         inspection and fault-visit routes   exact (inspection); a bound
                                (one flight program flies both)     for ``route.max_faults`` faults
    mission.max_captures        capture buffers of both flights     a bound: one capture per
                                                                    interval over the horizon
                                                                    (mode "time"), or 1.25x the
                                                                    planned capture path + 8
                                                                    (mode "distance")
    mission.coverage_max_cells  the coverage grid                   exact, from the walls and
    mission.coverage_max_columns                                    ``coverage_grid_m``

:func:`world_needs` computes what each world needs before anything flies (planning only,
no physics); :func:`fit` raises the settings that are too small (rounded up, so similar
sweeps share compiled programs) or, with ``mission.auto_size`` off, refuses the run with a
message naming the setting and the value it needs. The horizon ``sim.max_time_s`` is checked
against the planned inspection flight (a warning: a short horizon is a legitimate choice for
a quick look; the worlds it cuts show ``finished = False``).

The fault slots cannot be sized from the plan: how many clusters qualify depends on what
the classifier says. They are sized after the inspection, before the visit flight
(:func:`fault_slots`, :func:`visit_waypoints`; ``Mission.simulate`` applies them with
``mission.auto_size`` on): ``route.max_faults`` grows until every qualifying cluster has a
slot (up to its limit, 256), and the visit route's waypoint buffer grows to what the planned
visit needs. What stays possible (more clusters than the limit; captures beyond the bound in
mode "distance") is a per-world counter in the results (``fault_overflow``,
``capture_overflow``, ...).
"""

from __future__ import annotations

import functools
import logging
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core import programs
from uavjax.core.config import ConfigError
from uavjax.core.geometry import wall_frames
from uavjax.guidance import planning
from uavjax.mission import coverage
from uavjax.mission.hooks import camera_angles
from uavjax.world.scene import Scene

log = logging.getLogger(__name__)

#: (setting, rounding quantum) of every buffer :func:`fit` sizes.
SIZED = (
    ("route.max_laps", 1),
    ("route.max_waypoints", 256),
    ("mission.max_captures", 32),
    ("mission.coverage_max_cells", 1024),
    ("mission.coverage_max_columns", 128),
)
_PLAN_LAPS = 256  # laps the sizing pass plans with (route.max_laps' upper limit)
_TIME_MARGIN = 1.25  # planned flight time x this (+ take-off and landing) vs the horizon
_TAKEOFF_LAND_S = 30.0
_DIST_MARGIN = 1.25  # capture path x this (+ 8) bounds mode "distance" captures


@struct.dataclass
class Needs:
    """What each world's mission needs, ``(W,)`` each (from the plan; nothing flown)."""

    laps: jax.Array  # int32 inspection laps
    waypoints: jax.Array  # int32 inspection route waypoints
    visit_waypoints: jax.Array  # int32 bound on a fault-visit route's waypoints (max_faults faults)
    captures: jax.Array  # int32 bound on one flight's captures
    grid_cells: jax.Array  # int32 coverage grid cells
    grid_columns: jax.Array  # int32 coverage grid columns
    inspection_s: jax.Array  # s, planned inspection flight time at the speed limits
    route_m: jax.Array  # m, planned inspection route length


def get_path(cfg, path: str):
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


def set_path(cfg, path: str, value):
    head, _, rest = path.partition(".")
    if not rest:
        return cfg.replace(**{head: value})
    return cfg.replace(**{head: set_path(getattr(cfg, head), rest, value)})


def _one_world(p, scene: Scene, vfov, pitch, *, max_time_s: float, n_slow: int, capture_mode: str, n_faults: int):
    rc = p.route.replace(max_laps=_PLAN_LAPS)
    kp = planning.inspection_keypoints(scene, rc, vfov, pitch)
    nk = kp["pos_w"].shape[0]
    order, nsub = planning.leg_pieces(
        kp["pos_w"], kp["valid"], kp["phase"], kp["hover_s"], jnp.full(nk, -1), rc.spacing_m
    )
    pos, cap = kp["pos_w"][order], kp["capture"][order]
    nv = jnp.sum(kp["valid"])
    leg = jnp.arange(nk - 1) < nv - 1
    d = pos[1:] - pos[:-1]
    horiz = jnp.linalg.norm(d[:, :2], axis=-1)
    vert = jnp.abs(d[:, 2])
    leg_s = jnp.maximum(horiz / p.control.max_speed_mps, vert / p.control.max_climb_mps)
    hover = jnp.sum(jnp.where(kp["valid"], kp["hover_s"], 0.0))
    inspection_s = jnp.sum(jnp.where(leg, leg_s, 0.0)) + hover + _TAKEOFF_LAND_S
    length = jnp.where(leg, jnp.linalg.norm(d, axis=-1), 0.0)
    route_m = jnp.sum(length)
    cap_m = jnp.sum(jnp.where(leg & cap[:-1] & cap[1:], length, 0.0))
    if capture_mode == "time":
        captures = jnp.floor(max_time_s / jnp.maximum(p.route.capture_interval_s - 1e-3, 1e-6)) + 1
    else:
        captures = jnp.ceil(_DIST_MARGIN * cap_m / p.route.capture_spacing_m) + 8
    captures = jnp.minimum(captures, n_slow)

    # A fault-visit route: max_faults legs + the way home, each a shortest path on the route
    # polygon's visibility graph (no longer than half its perimeter plus the ways on and off
    # it and the height), through at most every graph node.
    poly, pmask = planning.buffer_footprint(
        scene.fp_xy_w, scene.fp_mask, p.route.buffer_m, rc.corner_style, rc.corner_points
    )
    _, _, plen, _, _, pm = wall_frames(poly, pmask)
    perimeter = jnp.sum(jnp.where(pm, plen, 0.0))
    standoff = jnp.where(p.route.fault_standoff_m > 0, p.route.fault_standoff_m, p.route.buffer_m)
    leg_m = 0.5 * perimeter + 2.0 * (p.route.buffer_m + standoff) + scene.height_m
    per_leg = jnp.ceil(leg_m / p.route.spacing_m) + n_faults + jnp.sum(pmask) + 2
    visit = (n_faults + 1) * per_leg + 2

    nu, rows = coverage.grid_counts(scene, p.mission.coverage_grid_m)
    cols = jnp.sum(nu)
    i32 = lambda x: jnp.asarray(x).astype(jnp.int32)  # noqa: E731
    return Needs(
        laps=i32(planning.laps_needed(scene.height_m, p.route, vfov, pitch)),
        waypoints=i32(jnp.sum(nsub)),
        visit_waypoints=i32(visit),
        captures=i32(captures),
        grid_cells=i32(cols * rows),
        grid_columns=i32(cols),
        inspection_s=inspection_s,
        route_m=route_m,
    )


@functools.cache
def _needs(max_time_s: float, n_slow: int, capture_mode: str, n_faults: int) -> programs.Program:
    """The batched sizing program of these static settings: ``(params, scenes) -> Needs``."""

    def needs(params, scenes):
        _, vfov, pitch = camera_angles(params)
        one = partial(_one_world, max_time_s=max_time_s, n_slow=n_slow, capture_mode=capture_mode, n_faults=n_faults)
        return jax.vmap(one)(params, scenes, vfov, pitch)

    return programs.Program(needs, repr((max_time_s, n_slow, capture_mode, n_faults)), "needs")


def world_needs(cfg, params, scenes: Scene) -> Needs:
    """What each of a batch of worlds needs (``params``, ``scenes`` batched ``(W, ...)``); host arrays.

    Computed on the host's CPU: route planning compiled for 73 s on a GPU at 4,096 worlds (the
    plan stage's note in :mod:`uavjax.mission.pipeline`), and the answer goes to the host anyway."""
    params, scenes = jax.device_put((params, scenes), jax.local_devices(backend="cpu")[0])
    needs = _needs(float(cfg.sim.max_time_s), int(cfg.sim.n_slow), cfg.route.capture_mode, int(cfg.route.max_faults))
    out = needs(params, scenes)
    return jax.tree_util.tree_map(np.asarray, jax.device_get(out))


def concat(needs: list[Needs]) -> Needs:
    """One :class:`Needs` of several batches' (host arrays)."""
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *needs)


def required(cfg, needs: Needs) -> dict[str, tuple[int, int]]:
    """``{setting: (value needed, world that needs it)}`` over the batch."""
    wp = needs.waypoints
    if cfg.mission.visit_faults:
        wp = np.maximum(wp, needs.visit_waypoints)
    out = {}
    for path, arr in (
        ("route.max_laps", needs.laps),
        ("route.max_waypoints", wp),
        ("mission.max_captures", needs.captures),
        ("mission.coverage_max_cells", needs.grid_cells),
        ("mission.coverage_max_columns", needs.grid_columns),
    ):
        w = int(np.argmax(arr))
        out[path] = (int(arr[w]), w)
    return out


def _hi(cfg, path: str):
    section, _, name = path.rpartition(".")
    obj = get_path(cfg, section)
    f = {f.name: f for f in obj.__dataclass_fields__.values()}[name]
    return f.metadata.get("hi")


def fit(cfg, needs: Needs, world_ids=None) -> tuple[object, dict]:
    """The config with every sized buffer large enough for ``needs`` (raises ConfigError when not allowed).

    ``world_ids (W,)`` names the worlds in messages (default ``0..W-1``). Returns
    ``(cfg, report)``; the report holds, per setting, the value needed, the world needing
    it, the value before and after, and the horizon check.
    """
    world_ids = np.arange(len(needs.laps)) if world_ids is None else np.asarray(world_ids)
    report: dict = {"buffers": {}}
    needed = required(cfg, needs)
    for path, quantum in SIZED:
        need, w = needed[path]
        have = int(get_path(cfg, path))
        new = have
        if need > have:
            if not cfg.mission.auto_size:
                raise ConfigError(
                    f"{path} = {have} is too small: world {int(world_ids[w])} needs {need}; "
                    f"set {path} >= {need} (or mission.auto_size = true)"
                )
            new = int(math.ceil(need / quantum) * quantum)
            hi = _hi(cfg, path)
            if hi is not None and new > hi:
                if need > hi:
                    raise ConfigError(
                        f"{path}: world {int(world_ids[w])} needs {need}, more than the limit {hi}; "
                        "the building is beyond what one mission can plan (split it, or raise the spacing)"
                    )
                new = int(hi)
            cfg = set_path(cfg, path, new)
            log.info("%s: %d -> %d (world %d needs %d)", path, have, new, int(world_ids[w]), need)
        report["buffers"][path] = {"need": need, "world": int(world_ids[w]), "before": have, "after": new}
    t = needs.inspection_s
    w = int(np.argmax(t))
    want = float(_TIME_MARGIN * t[w])
    horizon = float(cfg.sim.max_time_s)
    report["horizon"] = {"planned_inspection_s": float(t[w]), "world": int(world_ids[w]), "max_time_s": horizon}
    if want > horizon:
        n_short = int(np.sum(_TIME_MARGIN * t > horizon))
        msg = (
            f"sim.max_time_s = {horizon:g} s is shorter than {n_short} world(s)' planned inspection "
            f"(world {int(world_ids[w])}: {t[w]:.0f} s at the speed limits, {needs.route_m[w]:.0f} m); "
            f"they will end unfinished: set sim.max_time_s >= {math.ceil(want / 10) * 10}"
        )
        report["horizon"]["warning"] = msg
        log.warning(msg)
    return cfg, report


FAULT_QUANTUM = 16  # fault slots grow in steps of this (few distinct compiled stages)
WAYPOINT_QUANTUM = 256


def fault_slots(cfg, n_faults: int, fault_mask, dropped) -> int:
    """Fault slots for every qualifying cluster of a batch: ``n_faults`` or more (host).

    ``fault_mask (W, F)`` and ``dropped (W,)`` come from :func:`uavjax.perception.localise.cluster`
    at ``F = n_faults`` slots. Returns ``F`` when nothing was dropped (or ``auto_size`` is off),
    else the slots the neediest world wants (kept + dropped; at least ``F + 1``, since a leftover
    point needs more candidate clusters, which grow with the slots), rounded up to
    :data:`FAULT_QUANTUM`, at most the setting's limit.
    """
    have = int(n_faults)
    dropped = np.asarray(dropped)
    hi = int(_hi(cfg, "route.max_faults"))
    if not cfg.mission.auto_size or not np.any(dropped > 0) or have >= hi:
        return have
    need = int(np.max(np.sum(np.asarray(fault_mask), axis=-1) + dropped))
    need = max(need, have + 1)
    return min(hi, int(math.ceil(need / FAULT_QUANTUM) * FAULT_QUANTUM))


def visit_waypoints(cfg, routes: planning.Route) -> int:
    """The waypoint buffer the planned visit routes need: ``route.max_waypoints`` or more (host).

    ``routes`` are the batch's visit routes planned at ``route.max_waypoints``; when one overflowed
    (and ``auto_size`` is on) its ``n_needed``, rounded up to :data:`WAYPOINT_QUANTUM`.
    """
    have = int(cfg.route.max_waypoints)
    need = int(np.max(np.asarray(routes.n_needed)))
    if not cfg.mission.auto_size or need <= have:
        return have
    return min(int(_hi(cfg, "route.max_waypoints")), int(math.ceil(need / WAYPOINT_QUANTUM) * WAYPOINT_QUANTUM))


def check_routes(routes: planning.Route) -> None:
    """Refuse (ConfigError) a batch whose inspection routes did not fit, before it flies."""
    capped = np.asarray(routes.laps_capped)
    if capped.any():
        raise ConfigError(
            f"route.max_laps = {np.asarray(routes.n_laps).max()} is too small for {int(capped.sum())} world(s); "
            "size the config with uavjax.mission.sizing.fit (the CLI does) or raise route.max_laps"
        )
    planning.assert_fits(routes, "route.max_waypoints")


OVERFLOW_COLUMNS = (
    "route_overflow",
    "visit_route_overflow",
    "laps_capped",
    "capture_overflow",
    "visit_capture_overflow",
    "fault_overflow",
    "coverage_overflow",
)


def overflow_counts(columns: dict) -> dict[str, int]:
    """Worlds with a non-zero overflow counter, per counter, and the worlds that did not finish."""
    out = {c: int(np.sum(np.asarray(columns[c]) > 0)) for c in OVERFLOW_COLUMNS if c in columns}
    if "finished" in columns:
        out["unfinished"] = int(np.sum(~np.asarray(columns["finished"], bool)))
    return out


def overflow_warnings(counts: dict[str, int], n_worlds: int) -> list[str]:
    """One line per counter that is non-zero."""
    why = {
        "route_overflow": "inspection route truncated (route.max_waypoints)",
        "visit_route_overflow": "fault-visit route truncated (route.max_waypoints)",
        "laps_capped": "fewer laps than the building needs (route.max_laps)",
        "capture_overflow": "inspection captures dropped (mission.max_captures)",
        "visit_capture_overflow": "fault-visit captures dropped (mission.max_captures)",
        "fault_overflow": "fault clusters left out, the best supported kept (route.max_faults at its limit, "
        "or mission.auto_size off)",
        "coverage_overflow": "coverage grid truncated (mission.coverage_max_cells / coverage_max_columns)",
        "unfinished": "mission not finished within sim.max_time_s",
    }
    return [f"{n} of {n_worlds} world(s): {why[k]}" for k, n in counts.items() if n]
