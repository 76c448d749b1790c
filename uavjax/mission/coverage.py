"""Wall coverage of a mission's captures: which wall cells were seen sharply enough.

Fraction of the wall area (footprint walls x height, on a grid) seen by at
least one capture: inside the pinhole frustum, facing the camera, not
occluded by the building's boxes, and with a ground sampling distance
``GSD = range * pixel_angle / cos(incidence)`` at most ``max_gsd_m``, where
``pixel_angle = 2 tan(hfov / 2) / width_px`` (= 1 / focal length in px, so
a head-on GSD equals ``uavjax.sensing.camera.gsd_m``). :func:`best_gsd` gives the
sharpest GSD each cell got instead (the same visibility tests, no limit; for facade maps).

Capture interval default: 2 s (the paper flies 10 s), i.e. a capture every
4 m of lap at 2 m/s. With a GSD limit of 1.5x the head-on GSD at the stand-off
(18.75 mm/px for 640 px / 90 deg at 4 m, head-on 12.5 mm/px; 27 mm/px for
256 px / 60 deg, head-on 18 mm/px) each capture images a wall disc of radius
~2.8 m sharply; captures 4 m apart and laps 2.4-4.2 m apart (overlap 0.3)
then cover the walls of a 20 x 12 x 10 m block to 0.96 / 0.95, against 0.40 /
0.35 at 10 s (tests/test_planning.py). A max GSD of 5 mm/px is out of reach
at a 4 m stand-off with these cameras (640 px / 90 deg needs <= 1.6 m).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from uavjax.core.geometry import closest_on_polygon, cross2, dot2, wall_frames
from uavjax.guidance.planning import RouteConfig, buffer_footprint, court, facing_yaw
from uavjax.world.scene import Scene

_COURT_SAMPLES = 16  # points along a court pass's centreline for unreachable_frac


def grid_counts(scene: Scene, grid_m):
    """Columns per footprint edge ``(V,)`` int32 (0 for padding) and rows ``()`` of the wall grid."""
    _, _, length, _, _, wm = wall_frames(scene.fp_xy_w, scene.fp_mask)
    nu = jnp.where(wm, jnp.maximum(jnp.ceil(length / grid_m - 1e-5), 1), 0).astype(jnp.int32)
    nv = jnp.maximum(jnp.ceil(scene.height_m / grid_m - 1e-5), 1).astype(jnp.int32)
    return nu, nv


def wall_grid(scene: Scene, grid_m, max_points: int = 8192, max_columns: int = 1024):
    """Cells of the footprint walls (every wall split into ``ceil(len / grid)`` columns x ``ceil(H / grid)`` rows).

    Returns a dict: ``point_w (G,3)`` cell centres, ``normal_w (G,3)``, ``area_m2 (G,)``,
    ``column (G,)`` int32, ``mask (G,)``; ``col_xy (C,2)``, ``col_normal (C,2)``,
    ``col_width_m (C,)``, ``col_mask (C,)``, ``col_wall (C,)`` (footprint edge of the column);
    ``overflow`` () bool (grid larger than the static sizes).
    """
    p0, _, length, tang, nrm, _ = wall_frames(scene.fp_xy_w, scene.fp_mask)
    nu, nv = grid_counts(scene, grid_m)
    cum = jnp.cumsum(nu)
    ncol = cum[-1]
    col = jnp.arange(max_columns)
    e = jnp.clip(jnp.searchsorted(cum, col, side="right", method="compare_all"), 0, p0.shape[0] - 1)
    width = length[e] / jnp.maximum(nu[e], 1)
    u = (col - (cum[e] - nu[e]) + 0.5) * width
    col_xy = p0[e] + u[:, None] * tang[e]
    col_mask = col < ncol
    g = jnp.arange(max_points)
    gc = jnp.minimum(g // nv, max_columns - 1)
    dh = scene.height_m / nv
    z = (g % nv + 0.5) * dh
    point = jnp.concatenate([col_xy[gc], z[:, None]], axis=-1)
    normal = jnp.concatenate([nrm[e][gc], jnp.zeros((max_points, 1))], axis=-1)
    mask = (g < ncol * nv) & col_mask[gc]
    return dict(
        point_w=point,
        normal_w=normal,
        area_m2=jnp.where(mask, width[gc] * dh, 0.0),
        column=gc.astype(jnp.int32),
        mask=mask,
        col_xy=col_xy,
        col_normal=nrm[e],
        col_width_m=jnp.where(col_mask, width, 0.0),
        col_mask=col_mask,
        col_wall=e.astype(jnp.int32),
        overflow=(ncol > max_columns) | (ncol * nv > max_points),
    )


def _view(cam, yaw, grid, boxes, hfov, vfov, pitch):
    """Geometry of grid points (G,) seen from one capture at ``cam (3,)`` with body yaw ``yaw``.

    Returns ``rng (G,)`` m, ``cos_inc (G,)`` (cosine of the incidence angle) and ``visible (G,)``
    bool: a valid cell inside the pinhole frustum, facing the camera, not occluded by the boxes.
    """
    cy, sy, cp, sp = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch)
    fwd = jnp.stack([cy * cp, sy * cp, -sp])
    left = jnp.stack([-sy, cy, 0.0 * cy])
    up = jnp.stack([cy * sp, sy * sp, cp])
    r = grid["point_w"] - cam
    x, y, z = r @ fwd, r @ left, r @ up
    frustum = (x > 1e-3) & (jnp.abs(y) <= x * jnp.tan(0.5 * hfov)) & (jnp.abs(z) <= x * jnp.tan(0.5 * vfov))
    rng = jnp.linalg.norm(r, axis=-1)
    cos_inc = -dot2(r, grid["normal_w"]) / jnp.maximum(rng, 1e-9)
    center, half, bmask = boxes
    rs = jnp.where(jnp.abs(r) < 1e-12, 1e-12, r)[:, None, :]
    t1 = (center - half - cam)[None] / rs
    t2 = (center + half - cam)[None] / rs
    tin = jnp.max(jnp.minimum(t1, t2), axis=-1)
    tout = jnp.min(jnp.maximum(t1, t2), axis=-1)
    t_end = (1.0 - 0.01 / jnp.maximum(rng, 1e-3))[:, None]
    occluded = jnp.any(bmask & (tout > jnp.maximum(tin, 0.0)) & (tin < t_end), axis=-1)
    return rng, cos_inc, grid["mask"] & frustum & (cos_inc > 1e-6) & ~occluded


def _seen_by(cam, yaw, grid, boxes, hfov, vfov, pitch, pix, max_gsd):
    """Grid points (G,) seen by one capture at ``cam (3,)`` with body yaw ``yaw``."""
    rng, cos_inc, visible = _view(cam, yaw, grid, boxes, hfov, vfov, pitch)
    return visible & (rng * pix <= max_gsd * cos_inc)


def _capture_chunks(cap_pos_w, cap_yaw_rad, cap_mask, chunk: int):
    """Captures padded (masked off) to a multiple of ``chunk``: ``(n, chunk, 3)``, ``(n, chunk)``, ``(n, chunk)``."""
    cap_pos_w = jnp.asarray(cap_pos_w, jnp.float32)
    ncap = cap_pos_w.shape[0]
    pad = (-ncap) % chunk
    cpos = jnp.concatenate([cap_pos_w, jnp.zeros((pad, 3))]).reshape(-1, chunk, 3)
    cyaw = jnp.concatenate([jnp.asarray(cap_yaw_rad, jnp.float32), jnp.zeros(pad)]).reshape(-1, chunk)
    cmask = jnp.concatenate([jnp.asarray(cap_mask, bool), jnp.zeros(pad, bool)]).reshape(-1, chunk)
    return cpos, cyaw, cmask


def best_gsd(
    scene: Scene,
    cap_pos_w,
    cap_yaw_rad,
    cap_mask,
    hfov_rad,
    vfov_rad,
    mount_pitch_rad,
    width_px,
    grid_m,
    *,
    max_points: int = 8192,
    max_columns: int = 1024,
    chunk: int = 4,
) -> dict:
    """Sharpest ground sampling distance any capture achieved on each wall cell.

    A capture sees a cell as in :func:`coverage` (in the frustum, facing, not occluded) but with no
    GSD limit; ``gsd_m <= max_gsd_m`` is then :func:`coverage`'s ``seen`` (up to rounding on the
    limit: it tests ``range * pix <= max_gsd * cos(incidence)``).

    Args:
      scene: one world's scene.
      cap_pos_w (T, 3) m, cap_yaw_rad (T,) rad, cap_mask (T,) bool: capture poses (TRUE poses).
      hfov_rad, vfov_rad: camera fields of view; mount_pitch_rad: camera pitch (positive down).
      width_px: image width, px (pixel angle ``2 tan(hfov/2) / width_px``). grid_m: wall grid cell size, m.
      max_points, max_columns: static grid sizes (the grid's ``overflow`` says if they were too small).
      chunk: captures per scan step.

    Returns:
      dict: ``grid`` (see :func:`wall_grid`) and ``gsd_m (G,)`` m/px, the smallest
      ``range * pix / cos(incidence)`` over the captures that see the cell (+inf where none does,
      and for padding cells).
    """
    grid = wall_grid(scene, grid_m, max_points, max_columns)
    pix = 2.0 * jnp.tan(0.5 * hfov_rad) / width_px
    boxes = (scene.box_center_w, scene.box_half_m, scene.box_mask)

    def one(cam, yaw):
        rng, cos_inc, visible = _view(cam, yaw, grid, boxes, hfov_rad, vfov_rad, mount_pitch_rad)
        return jnp.where(visible, rng * pix / jnp.where(visible, cos_inc, 1.0), jnp.inf)

    def body(best, xs):
        pos, yaw, ok = xs
        gsd = jnp.where(ok[:, None], jax.vmap(one)(pos, yaw), jnp.inf)
        return jnp.minimum(best, jnp.min(gsd, axis=0)), None

    gsd, _ = jax.lax.scan(body, jnp.full(max_points, jnp.inf), _capture_chunks(cap_pos_w, cap_yaw_rad, cap_mask, chunk))
    return dict(grid=grid, gsd_m=gsd)


def _reachable_columns(scene, grid, route_cfg, hfov, vfov, pitch, pix, max_gsd, n_samples: int, chunk: int):
    """Wall columns (C,) visible from some point of the buffered lap polygon (horizontal view, planned yaw)."""
    poly, pmask = buffer_footprint(
        scene.fp_xy_w, scene.fp_mask, route_cfg.buffer_m, route_cfg.corner_style, route_cfg.corner_points
    )
    a, _, length, tang, _, em = wall_frames(poly, pmask)
    ln = jnp.where(em, length, 0.0)
    cum = jnp.cumsum(ln)
    s = (jnp.arange(n_samples) + 0.5) / n_samples * cum[-1]
    e = jnp.clip(jnp.searchsorted(cum, s, side="right", method="compare_all"), 0, poly.shape[0] - 1)
    samples = jnp.concatenate([a[e] + (s - (cum[e] - ln[e]))[:, None] * tang[e], poly])
    yaw = facing_yaw(samples, scene.fp_xy_w, scene.fp_mask)
    if route_cfg.court_pass:
        # The court pass (planning.court): its centreline facing either side wall, its end the base.
        c = court(scene.fp_xy_w, scene.fp_mask, route_cfg.buffer_m, route_cfg.court_min_standoff_m)
        pm, _, _ = closest_on_polygon(c["mouth_xy"], poly, pmask)
        t = jnp.linspace(0.0, 1.0, _COURT_SAMPLES)[:, None]
        line = pm + t * (c["end_xy"] - pm)
        c_xy = jnp.concatenate([line, line, c["end_xy"][None]])
        c_yaw = jnp.concatenate(
            [jnp.full(_COURT_SAMPLES, c["yaw_in"]), jnp.full(_COURT_SAMPLES, c["yaw_out"]), c["yaw_base"][None]]
        )
        samples = jnp.concatenate([samples, jnp.where(c["ok"], c_xy, samples[:1])])
        yaw = jnp.concatenate([yaw, jnp.where(c["ok"], c_yaw, yaw[:1])])
    look = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], axis=-1)
    elev = jnp.maximum(jnp.abs(pitch) - 0.5 * vfov, 0.0)
    col, cn = grid["col_xy"], grid["col_normal"]
    q0, q1, _, _, _, qm = wall_frames(scene.fp_xy_w, scene.fp_mask)
    total = samples.shape[0]
    pad = (-total) % chunk
    samples = jnp.concatenate([samples, jnp.repeat(samples[-1:], pad, axis=0)]).reshape(-1, chunk, 2)
    look = jnp.concatenate([look, jnp.repeat(look[-1:], pad, axis=0)]).reshape(-1, chunk, 2)

    def body(seen, xs):
        sp, lk = xs
        rel = col[None] - sp[:, None]  # (c, C, 2)
        rng = jnp.linalg.norm(rel, axis=-1)
        cos_inc = -dot2(rel, cn[None]) / jnp.maximum(rng, 1e-9) * jnp.cos(elev)
        in_fov = dot2(rel, lk[:, None]) >= rng * jnp.cos(0.5 * hfov)
        sharp = (cos_inc > 1e-6) & (rng / jnp.cos(elev) * pix <= max_gsd * cos_inc)
        a_, b_ = sp[:, None, None, :], col[None, :, None, :]
        ab = b_ - a_
        o1, o2 = cross2(ab, q0 - a_), cross2(ab, q1 - a_)
        o3, o4 = cross2(q1 - q0, a_ - q0), cross2(q1 - q0, b_ - q0)
        blocked = jnp.any((o1 * o2 < 0) & (o3 * o4 < 0) & qm, axis=-1)
        return seen | jnp.any(in_fov & sharp & ~blocked, axis=0), None

    seen, _ = jax.lax.scan(body, jnp.zeros(col.shape[0], bool), (samples, look))
    return seen & grid["col_mask"]


def coverage(
    scene: Scene,
    cap_pos_w,
    cap_yaw_rad,
    cap_mask,
    hfov_rad,
    vfov_rad,
    mount_pitch_rad,
    max_gsd_m,
    grid_m,
    width_px,
    *,
    route_cfg: RouteConfig | None = None,
    max_points: int = 8192,
    max_columns: int = 1024,
    chunk: int = 4,
    n_route_samples: int = 512,
    unreachable: bool = True,
    return_grid: bool = False,
) -> dict:
    """Fraction of the building's wall area seen sharply by at least one capture.

    Args:
      scene: one world's scene.
      cap_pos_w (T, 3) m, cap_yaw_rad (T,) rad, cap_mask (T,) bool: capture poses (TRUE poses).
      hfov_rad, vfov_rad: camera fields of view; mount_pitch_rad: camera pitch (positive down).
      max_gsd_m: max ground sampling distance, m/px (``range * pixel_angle / cos(incidence)``).
      grid_m: wall grid cell size, m. width_px: image width, px (pixel angle ``2 tan(hfov/2) / width_px``).
      route_cfg: the route's config, for ``unreachable_frac`` (default ``RouteConfig()``).
      max_points, max_columns: static grid sizes (``overflow`` says if they were too small).
      chunk: captures (and route samples) per scan step (memory ~ chunk x max_points per world).
      n_route_samples: points sampled along the buffered lap polygon for ``unreachable_frac``.
      unreachable: compute ``unreachable_frac`` (else it is NaN).
      return_grid: also return the grid and the per-cell ``seen`` mask.

    Returns:
      dict: ``coverage`` (), ``seen_area_m2`` (), ``wall_area_m2`` (), ``unreachable_frac`` ()
      (fraction of the wall area that no point of the buffered lap polygon sees sharply,
      horizontally, within the planned yaw's hfov: a bound the captures cannot beat),
      ``coverage_reachable`` () (the seen fraction of the wall area the lap polygon can see),
      ``coverage_wall`` (V,) (the same per footprint edge, NaN for padding), ``overflow`` ();
      with ``return_grid`` also ``seen`` (G,) and ``grid`` (see :func:`wall_grid`).
    """
    route_cfg = RouteConfig() if route_cfg is None else route_cfg
    grid = wall_grid(scene, grid_m, max_points, max_columns)
    pix = 2.0 * jnp.tan(0.5 * hfov_rad) / width_px
    boxes = (scene.box_center_w, scene.box_half_m, scene.box_mask)

    def body(seen, xs):
        pos, yaw, ok = xs
        vis = jax.vmap(lambda c, y: _seen_by(c, y, grid, boxes, hfov_rad, vfov_rad, mount_pitch_rad, pix, max_gsd_m))(
            pos, yaw
        )
        return seen | jnp.any(vis & ok[:, None], axis=0), None

    seen, _ = jax.lax.scan(body, jnp.zeros(max_points, bool), _capture_chunks(cap_pos_w, cap_yaw_rad, cap_mask, chunk))
    area = grid["area_m2"]
    wall_area = jnp.sum(area)
    seen_area = jnp.sum(jnp.where(seen, area, 0.0))
    if unreachable:
        reach = _reachable_columns(
            scene, grid, route_cfg, hfov_rad, vfov_rad, mount_pitch_rad, pix, max_gsd_m, n_route_samples, chunk
        )
        reach_cell = grid["mask"] & reach[grid["column"]]
        unreach = jnp.sum(jnp.where(grid["mask"] & ~reach_cell, area, 0.0))
        seen_reach = jnp.sum(jnp.where(seen & reach_cell, area, 0.0))
        cov_reach = seen_reach / jnp.maximum(wall_area - unreach, 1e-9)
    else:
        unreach = cov_reach = jnp.full((), jnp.nan)
    n_walls = scene.fp_xy_w.shape[0]
    wall_of = grid["col_wall"][grid["column"]]
    per_wall = jax.ops.segment_sum(area, wall_of, n_walls)
    seen_wall = jax.ops.segment_sum(jnp.where(seen, area, 0.0), wall_of, n_walls)
    out = dict(
        coverage=seen_area / jnp.maximum(wall_area, 1e-9),
        coverage_wall=jnp.where(per_wall > 0, seen_wall / jnp.maximum(per_wall, 1e-9), jnp.nan),
        seen_area_m2=seen_area,
        wall_area_m2=wall_area,
        unreachable_frac=unreach / jnp.maximum(wall_area, 1e-9),
        coverage_reachable=cov_reach,
        overflow=grid["overflow"],
    )
    if return_grid:
        out["seen"] = seen
        out["grid"] = grid
    return out
