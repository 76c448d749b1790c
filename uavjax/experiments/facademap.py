"""Facade maps: one world's walls unrolled, coloured by the sharpest GSD any inspection capture got.

The picture: the footprint walls laid side by side, wall 0 (from footprint vertex 0) first and the
others in the footprint's counter-clockwise order; x is metres along the walls (cumulative), y the
height above ground, m. Each cell of the coverage grid (:func:`uavjax.mission.coverage.wall_grid`)
is coloured by the smallest ground sampling distance, mm/px, that any inspection capture achieved on
it (:func:`uavjax.mission.coverage.best_gsd`, from the TRUE capture poses): one colour ramp up to the
coverage limit ``max_gsd_m`` (the cells the coverage metric counts), a red ramp past it (seen, but too
coarse), grey where no capture saw the cell. The true cracks are drawn as their polylines (black,
with a dot at the centre); the faults the mission localised are magenta crosses at their nearest wall
point. The title gives the covered fraction of the wall area (cells with GSD <= ``max_gsd_m``).

:func:`facade_map` computes the data of one world from host arrays, :func:`write_facade_map` draws
it (matplotlib, Agg), :func:`facade_map_for_world` does both for one world of a mission's output.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core import programs, rotation
from uavjax.core.geometry import closest_on_polygon, wall_frames
from uavjax.experiments.imagelog import world_of
from uavjax.experiments.plots import _plt
from uavjax.experiments.results import _atomic
from uavjax.mission import coverage, hooks
from uavjax.world import facade
from uavjax.world.scene import Scene

# Stored programs (not plain jits): a recording's facade maps otherwise trace and lower these anew in
# every process, ~1.5 s of a warm built-in default run.
_crack_polylines = programs.Program(facade.crack_polyline_uv, "", "facademap_crack_polylines")
_closest_on_walls = programs.Program(closest_on_polygon, "", "facademap_closest_on_walls")
_wall_frames = programs.Program(wall_frames, "", "facademap_wall_frames")
_grid_counts = programs.Program(coverage.grid_counts, "", "facademap_grid_counts")


@functools.cache
def _best_gsd(max_points: int, max_columns: int) -> programs.Program:
    """:func:`coverage.best_gsd` for one static grid size."""
    fn = functools.partial(coverage.best_gsd, max_points=max_points, max_columns=max_columns)
    return programs.Program(fn, repr((max_points, max_columns)), "facademap_best_gsd")


def _pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 1).bit_length()


def _grid_sizes(scene_w: Scene, grid_m: float) -> tuple[int, int]:
    """Static ``(max_points, max_columns)`` that hold the scene's wall grid (:func:`coverage.grid_counts`),
    rounded up to a power of two so that worlds of similar size share a compiled :func:`best_gsd`."""
    nu, nv = jax.device_get(_grid_counts(scene_w, np.float32(grid_m)))
    n_cols = int(np.sum(nu))
    return _pow2(n_cols * int(nv)), _pow2(n_cols)


def facade_map(
    scene_w: Scene,
    cap_pos_w,
    cap_yaw_rad,
    cap_mask,
    hfov_rad: float,
    vfov_rad: float,
    mount_pitch_rad: float,
    width_px: float,
    grid_m: float,
    max_gsd_m: float,
    faults_w=None,
    fault_mask=None,
    *,
    max_points: int | None = None,
    max_columns: int | None = None,
) -> dict:
    """Data of one world's facade map (host arrays in, numpy out).

    Args:
      scene_w: ONE world's scene (no batch axis).
      cap_pos_w (T, 3) m, cap_yaw_rad (T,) rad, cap_mask (T,) bool: inspection capture TRUE poses.
      hfov_rad, vfov_rad, mount_pitch_rad, width_px, grid_m: as :func:`uavjax.mission.coverage.coverage`.
      max_gsd_m: the coverage limit, m/px.
      faults_w (F, 3) m, fault_mask (F,) bool: localised faults (None: none).
      max_points, max_columns: static grid sizes (None: sized from the scene, so the grid never overflows).

    Returns:
      dict of numpy arrays, cells in grid order (column-major: cell ``g`` is row ``g % n_rows`` of
      column ``g // n_rows``), only the grid's valid cells: ``cell_u_m (N,)`` centre, m along the
      unrolled facade; ``cell_z_m (N,)`` centre height, m; ``cell_width_m (N,)``, ``cell_height_m`` (),
      ``cell_area_m2 (N,)``; ``cell_gsd_m (N,)`` m/px (inf: unseen); ``cell_wall (N,)`` footprint edge;
      ``n_cols``, ``n_rows``; ``wall_start_m (V,)``, ``wall_length_m (V,)`` (0 for padding edges),
      ``wall_mask (V,)``; ``height_m``; ``crack_uz_m (C, P, 2)`` true crack polylines on the unrolled
      facade (NaN: no point, or off the crack's wall), ``crack_center_uz_m (C, 2)``, ``crack_wall (C,)``
      (valid cracks only); ``fault_uz_m (F', 2)`` the valid faults' nearest wall points, ``fault_wall
      (F',)``, ``fault_offset_m (F',)`` (distance of the fault from that point); ``coverage`` ()
      (wall-area fraction with GSD <= ``max_gsd_m``), ``max_gsd_m``, ``n_captures``.
    """
    if max_points is None or max_columns is None:
        auto_points, auto_columns = _grid_sizes(scene_w, grid_m)
        max_points = auto_points if max_points is None else max_points
        max_columns = auto_columns if max_columns is None else max_columns
    cap_pos_w = np.asarray(cap_pos_w, np.float32).reshape(-1, 3)
    cap_mask = np.asarray(cap_mask, bool).reshape(-1)
    r = jax.device_get(
        _best_gsd(max_points, max_columns)(
            scene_w,
            cap_pos_w,
            np.asarray(cap_yaw_rad, np.float32).reshape(-1),
            cap_mask,
            np.float32(hfov_rad),
            np.float32(vfov_rad),
            np.float32(mount_pitch_rad),
            np.float32(width_px),
            np.float32(grid_m),
        )
    )
    grid = r["grid"]
    if bool(grid["overflow"]):
        raise ValueError(f"wall grid larger than max_points={max_points} / max_columns={max_columns}")

    cells = np.asarray(grid["mask"], bool)
    n_cols = int(np.sum(grid["col_mask"]))
    n_cells = int(np.sum(cells))
    n_rows = n_cells // max(n_cols, 1)
    column = np.asarray(grid["column"])[cells]
    col_width = np.asarray(grid["col_width_m"], np.float64)[:n_cols]
    col_left = np.cumsum(col_width) - col_width  # columns run wall after wall, so this is the unrolled u
    height = float(scene_w.height_m)
    dh = height / max(n_rows, 1)

    _, _, length, _, _, wmask = jax.device_get(_wall_frames(scene_w.fp_xy_w, scene_w.fp_mask))
    wall_length = np.where(wmask, np.asarray(length, np.float64), 0.0)
    wall_start = np.cumsum(wall_length) - wall_length

    gsd = np.asarray(r["gsd_m"], np.float64)[cells]
    area = np.asarray(grid["area_m2"], np.float64)[cells]
    covered = np.sum(np.where(gsd <= max_gsd_m, area, 0.0)) / max(np.sum(area), 1e-9)

    # True cracks: their polylines in wall coordinates, shifted to the wall's place on the facade.
    uv, valid = jax.device_get(_crack_polylines(scene_w))
    cmask = np.asarray(scene_w.crack_mask, bool)
    cwall = np.asarray(scene_w.crack_wall)[cmask]
    uv = np.asarray(uv, np.float64)[cmask]
    u_loc, z = uv[..., 0], uv[..., 1]
    # Off the crack's own wall the renderer draws nothing of it (that is another wall's surface).
    on = np.asarray(valid, bool)[cmask]
    on &= (u_loc >= 0) & (u_loc <= wall_length[cwall][:, None]) & (z >= 0) & (z <= height)
    crack_uz = np.where(on[..., None], np.stack([wall_start[cwall][:, None] + u_loc, z], axis=-1), np.nan)
    c_uv = np.asarray(scene_w.crack_uv_m, np.float64)[cmask]
    crack_center = np.stack([wall_start[cwall] + c_uv[:, 0], c_uv[:, 1]], axis=-1).reshape(-1, 2)

    if faults_w is None:
        faults_w = np.zeros((0, 3))
    faults_w = np.asarray(faults_w, np.float64).reshape(-1, 3)
    fmask = np.ones(len(faults_w), bool) if fault_mask is None else np.asarray(fault_mask, bool).reshape(-1)
    faults_w = faults_w[fmask]
    if len(faults_w):
        point, fwall, dist_xy = jax.device_get(
            _closest_on_walls(jnp.asarray(faults_w[:, :2], jnp.float32), scene_w.fp_xy_w, scene_w.fp_mask)
        )
        fwall = np.asarray(fwall)
        p0 = np.asarray(scene_w.fp_xy_w, np.float64)[fwall]
        f_u = wall_start[fwall] + np.clip(np.linalg.norm(np.asarray(point) - p0, axis=-1), 0.0, wall_length[fwall])
        f_z = np.clip(faults_w[:, 2], 0.0, height)
        fault_uz = np.stack([f_u, f_z], axis=-1)
        fault_offset = np.hypot(np.asarray(dist_xy, np.float64), faults_w[:, 2] - f_z)
    else:
        fwall = np.zeros(0, np.int32)
        fault_uz = np.zeros((0, 2))
        fault_offset = np.zeros(0)

    return dict(
        cell_u_m=col_left[column] + 0.5 * col_width[column],
        cell_z_m=np.asarray(grid["point_w"], np.float64)[cells, 2],
        cell_width_m=col_width[column],
        cell_height_m=dh,
        cell_area_m2=area,
        cell_gsd_m=gsd,
        cell_wall=np.asarray(grid["col_wall"])[column],
        n_cols=n_cols,
        n_rows=n_rows,
        wall_start_m=wall_start,
        wall_length_m=wall_length,
        wall_mask=np.asarray(wmask, bool),
        height_m=height,
        crack_uz_m=crack_uz,
        crack_center_uz_m=crack_center,
        crack_wall=cwall,
        fault_uz_m=fault_uz,
        fault_wall=fwall,
        fault_offset_m=fault_offset,
        coverage=float(covered),
        max_gsd_m=float(max_gsd_m),
        n_captures=int(np.sum(cap_mask)),
    )


def _gsd_colormap(plt, max_gsd_mm: float, lo_mm: float, hi_mm: float):
    """A ramp for the covered GSDs (viridis, lo..max) and a red one past the limit (max..hi), one norm."""
    from matplotlib.colors import ListedColormap, TwoSlopeNorm

    ok = plt.get_cmap("viridis")(np.linspace(0.0, 1.0, 128))
    coarse = plt.get_cmap("Reds")(np.linspace(0.35, 0.95, 128))
    cmap = ListedColormap(np.concatenate([ok, coarse]), name="gsd_split").with_extremes(bad="0.72")
    return cmap, TwoSlopeNorm(vcenter=max_gsd_mm, vmin=lo_mm, vmax=hi_mm)


def write_facade_map(path: str | Path, fmap: dict, title: str | None = None) -> Path:
    """Draw :func:`facade_map`'s data as a PNG at ``path`` (matplotlib, Agg); returns the path."""
    plt = _plt()
    from matplotlib import patheffects
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    path = Path(path)
    n_cols, n_rows, height = fmap["n_cols"], fmap["n_rows"], fmap["height_m"]
    gsd_mm = np.asarray(fmap["cell_gsd_m"]) * 1e3
    max_mm = fmap["max_gsd_m"] * 1e3
    seen = np.isfinite(gsd_mm)
    lo = min(float(gsd_mm[seen].min()) if seen.any() else 0.5 * max_mm, max_mm) * 0.98
    worst = float(gsd_mm[seen].max()) if seen.any() else max_mm
    # Grazing views reach huge GSDs: cap the red ramp so the near-limit shades stay apart.
    hi = min(max(worst, 1.5 * max_mm), 4.0 * max_mm)
    cmap, norm = _gsd_colormap(plt, max_mm, lo, hi)

    total_m = max(float(np.sum(fmap["wall_length_m"])), 1e-9)
    # Laid out in inches: a long, low facade gets its height stretched (said on the axis) to stay legible.
    width_in = float(np.clip(0.12 * total_m, 9.0, 22.0))
    axes_h_in = float(np.clip(width_in * height / total_m, 1.6, 7.0))
    stretch = axes_h_in / (width_in * height / total_m)
    left_in, bottom_in, right_in, top_in = 0.8, 1.15, 1.9, 0.75
    fig_w, fig_h = left_in + width_in + right_in, bottom_in + axes_h_in + top_in
    fig = plt.figure(figsize=(fig_w, fig_h))
    ax = fig.add_axes((left_in / fig_w, bottom_in / fig_h, width_in / fig_w, axes_h_in / fig_h))

    if n_cols and n_rows:
        width = np.asarray(fmap["cell_width_m"]).reshape(n_cols, n_rows)[:, 0]
        u_edges = np.concatenate([[0.0], np.cumsum(width)])
        z_edges = np.arange(n_rows + 1) * fmap["cell_height_m"]
        grid = np.ma.masked_invalid(gsd_mm.reshape(n_cols, n_rows).T)
        mesh = ax.pcolormesh(u_edges, z_edges, grid, cmap=cmap, norm=norm, shading="flat", rasterized=True)
        cax = fig.add_axes(((left_in + 0.2 * width_in) / fig_w, 0.22 / fig_h, 0.6 * width_in / fig_w, 0.14 / fig_h))
        cbar = fig.colorbar(mesh, cax=cax, orientation="horizontal", extend="max" if worst > hi else "neither")
        cbar.ax.axvline(max_mm, color="k", lw=1.5)
        cbar.set_label(
            f"best GSD, mm/px (covered: <= {max_mm:.1f} mm/px; red: seen, too coarse; grey: unseen)", fontsize=9
        )

    starts, lengths = fmap["wall_start_m"], fmap["wall_length_m"]
    for e in np.flatnonzero(fmap["wall_mask"]):
        if starts[e] > 0:
            ax.axvline(starts[e], color="k", lw=1.0)
        ax.text(starts[e] + 0.5 * lengths[e], height, f"wall {e}", ha="center", va="bottom", fontsize=8, clip_on=False)

    halo = [patheffects.withStroke(linewidth=3.0, foreground="white")]
    for line in fmap["crack_uz_m"]:
        ax.plot(line[:, 0], line[:, 1], color="k", lw=1.3, path_effects=halo, solid_capstyle="round")
    c = fmap["crack_center_uz_m"]
    ax.plot(c[:, 0], c[:, 1], "o", color="k", ms=3.5, path_effects=halo)
    f = fmap["fault_uz_m"]
    ax.plot(f[:, 0], f[:, 1], "x", color="magenta", ms=9, mew=2.2, path_effects=halo)

    ax.set_xlim(0.0, total_m)
    ax.set_ylim(0.0, height)
    ax.set_aspect(stretch)
    ax.set_xlabel("along the walls, m (from footprint vertex 0, counter-clockwise)")
    ax.set_ylabel("height, m" + (f" (stretched x{stretch:.1f})" if stretch > 1.05 else ""))
    ax.set_title(
        title or f"coverage {fmap['coverage']:.1%} of the wall area (GSD <= {max_mm:.1f} mm/px)", pad=16, fontsize=10
    )
    handles = [
        Line2D([], [], color="k", lw=1.3, marker="o", ms=3.5, label=f"true crack ({len(c)})"),
        Line2D([], [], color="magenta", ls="none", marker="x", ms=8, mew=2.2, label=f"found fault ({len(f)})"),
        Patch(facecolor="0.72", label="unseen"),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False)
    _atomic(path, lambda t: fig.savefig(t, dpi=110, format="png", bbox_inches="tight"))
    plt.close(fig)
    return path


def facade_map_for_world(
    path: str | Path, cfg, params, out, w: int, title: str | None = None, params_at: int | None = None
) -> Path:
    """Facade map of world ``w`` of a mission's output, written as a PNG at ``path``; returns the path.

    Args:
      cfg: the mission's root config (static fields: the camera's ``width_px``).
      params: the batched per-world config (``uavjax.core.config.broadcast(cfg, W)`` or a sweep's).
      out: the batched :class:`uavjax.mission.types.MissionOutput` on the host (``Mission.run_with_traces``).
      w: the world's index into ``out``.
      title: the plot title (default: world, coverage, captures, faults).
      params_at: the world's index into ``params`` where it differs from ``w``.
    """
    p = w if params_at is None else params_at
    scene_w = world_of(out.scenes, w)
    caps = out.caps1
    yaw = np.asarray(jax.vmap(rotation.yaw_of)(jnp.asarray(np.asarray(caps.true_quat[w]))))
    hfov, vfov, pitch = (float(np.asarray(a)[p]) for a in hooks.camera_angles(params))
    refined = out.faults_refined is not None
    faults = out.faults_refined if refined else out.faults
    fmap = facade_map(
        scene_w,
        np.asarray(caps.true_pos_w[w]),
        yaw,
        np.asarray(caps.mask[w]),
        hfov,
        vfov,
        pitch,
        cfg.camera.width_px,
        float(np.asarray(params.mission.coverage_grid_m)[p]),
        float(np.asarray(params.mission.coverage_max_gsd_m)[p]),
        np.asarray(faults[w]),
        np.asarray((out.fault_mask_revisit if refined else out.fault_mask)[w]),
    )
    if title is None:
        title = (
            f"world {w}: coverage {fmap['coverage']:.1%} (GSD <= {fmap['max_gsd_m'] * 1e3:.1f} mm/px), "
            f"{fmap['n_captures']} inspection captures, {len(fmap['fault_uz_m'])} "
            f"{'refined ' if refined else ''}faults, {len(fmap['crack_center_uz_m'])} cracks"
        )
    return write_facade_map(path, fmap, title)
