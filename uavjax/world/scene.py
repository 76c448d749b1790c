"""Per-world scenes: buildings (rect / L / T / U footprints), obstacles, cracks.

A building is the union of up to ``MAX_BOXES`` axis-aligned boxes standing on
the ground, all of one height. Its outer wall is the footprint polygon
(``MAX_VERTS`` vertices, counter-clockwise, padded by repeating the last valid
vertex, with a mask). Wall ``e`` runs from vertex ``e`` to vertex ``e+1``; its
outward normal is the edge direction rotated by -90 deg; wall coordinates are
``u`` (m along the edge from its first vertex) and ``v`` (m above ground).

Sampling is a pure JAX function of a key, so a batch of worlds is a ``vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core.config import ConfigError, param
from uavjax.core.geometry import wall_frames

MAX_BOXES = 3
MAX_VERTS = 8
SHAPES = ("rect", "L", "T", "U")


@struct.dataclass
class SceneConfig:
    """Ranges the scene sampler draws from (static: used once, host side)."""

    length_m: tuple = param((8.0, 40.0), lo=0.0, static=True, doc="footprint x extent range, m")
    width_m: tuple = param((8.0, 40.0), lo=0.0, static=True, doc="footprint y extent range, m")
    height_m: tuple = param((6.0, 30.0), lo=0.0, static=True, doc="building height range, m")
    arm_frac: tuple = param(
        (0.3, 0.5), lo=0.05, hi=0.95, static=True, doc="L/T/U arm thickness as a fraction of the extent"
    )
    shape_probs: tuple = param((0.4, 0.2, 0.2, 0.2), lo=0.0, static=True, doc="probabilities of rect, L, T, U")
    offset_m: float = param(5.0, lo=0.0, static=True, doc="max random offset of the building centre from the origin, m")
    n_cracks: int = param(3, lo=0, hi=64, static=True, doc="cracks per world (max; padded)")
    crack_len_m: tuple = param((0.2, 3.0), lo=0.0, static=True, doc="crack length range, m")
    crack_width_mm: tuple = param((1.0, 30.0), lo=0.0, static=True, doc="crack width range, mm")
    crack_margin_m: float = param(0.5, lo=0.0, static=True, doc="min distance of a crack centre from a wall edge, m")
    n_obstacle_boxes: int = param(0, lo=0, hi=32, static=True, doc="static obstacle boxes per world")
    n_obstacle_cyls: int = param(0, lo=0, hi=32, static=True, doc="static obstacle cylinders per world")

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        for name in ("length_m", "width_m", "height_m", "arm_frac", "crack_len_m", "crack_width_mm"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"{p}{name}: need 0 < min <= max, got {[lo, hi]}")
        if min(self.length_m[0], self.width_m[0]) < 4.0:
            raise ConfigError(f"{p}length_m/width_m: a footprint under 4 m is too small to inspect")
        if sum(self.shape_probs) <= 0:
            raise ConfigError(f"{p}shape_probs: must not all be zero")


@struct.dataclass
class Scene:
    """One world's scene; batched, every array gains a leading ``(W,)`` axis."""

    shape: jax.Array  # () int32, index into SHAPES
    box_center_w: jax.Array  # (K, 3) m, box centres in the world frame
    box_half_m: jax.Array  # (K, 3) m, half sizes
    box_mask: jax.Array  # (K,) bool
    height_m: jax.Array  # () m, building height
    fp_xy_w: jax.Array  # (V, 2) m, footprint polygon, CCW, padded by repeating the last vertex
    fp_mask: jax.Array  # (V,) bool, valid vertices
    obs_box_center_w: jax.Array  # (NB, 3) m
    obs_box_half_m: jax.Array  # (NB, 3) m
    obs_box_mask: jax.Array  # (NB,) bool
    obs_cyl_center_w: jax.Array  # (NC, 3) m (centre of the cylinder)
    obs_cyl_radius_m: jax.Array  # (NC,) m
    obs_cyl_half_h_m: jax.Array  # (NC,) m
    obs_cyl_mask: jax.Array  # (NC,) bool
    crack_wall: jax.Array  # (C,) int32, wall (footprint edge) index
    crack_uv_m: jax.Array  # (C, 2) m, crack centre in wall coordinates
    crack_center_w: jax.Array  # (C, 3) m, crack centre in the world frame
    crack_len_m: jax.Array  # (C,) m, end-to-end length of the main stem
    crack_width_m: jax.Array  # (C,) m, max width (tapers to the tips)
    crack_angle_rad: jax.Array  # (C,) rad, stem direction in the wall plane (0 = along +u)
    crack_seed: jax.Array  # (C,) uint32, seed of the crack's random-walk shape
    crack_mask: jax.Array  # (C,) bool
    home_w: jax.Array  # (3,) m, take-off / landing point on the ground
    texture_seed: jax.Array  # () uint32, seed of the wall texture


def _shape_geometry(shape: jax.Array, lx, ly, ax, by):
    """Boxes (K,2,2: min/max xy) and polygon (V,2) of each shape, lower-left origin."""
    z = jnp.zeros(())
    far = jnp.array([[0.0, 0.0], [0.0, 0.0]])

    def box(x0, x1, y0, y1):
        return jnp.array([[x0, y0], [x1, y1]])

    cx0, cx1 = (lx - ax) / 2, (lx + ax) / 2
    rect_b = jnp.stack([box(z, lx, z, ly), far, far])
    rect_p = jnp.array([[0, 0], [lx, 0], [lx, ly], [0, ly]] + [[0, ly]] * 4)
    l_b = jnp.stack([box(z, lx, z, by), box(z, ax, by, ly), far])
    l_p = jnp.array([[0, 0], [lx, 0], [lx, by], [ax, by], [ax, ly], [0, ly]] + [[0, ly]] * 2)
    t_b = jnp.stack([box(z, lx, ly - by, ly), box(cx0, cx1, z, ly - by), far])
    t_p = jnp.array(
        [[cx0, 0], [cx1, 0], [cx1, ly - by], [lx, ly - by], [lx, ly], [0, ly], [0, ly - by], [cx0, ly - by]]
    )
    u_b = jnp.stack([box(z, lx, z, by), box(z, ax, by, ly), box(lx - ax, lx, by, ly)])
    u_p = jnp.array([[0, 0], [lx, 0], [lx, ly], [lx - ax, ly], [lx - ax, by], [ax, by], [ax, ly], [0, ly]])
    boxes = jnp.stack([rect_b, l_b, t_b, u_b])[shape]
    poly = jnp.stack([rect_p, l_p, t_p, u_p])[shape]
    n_boxes = jnp.array([1, 2, 2, 3])[shape]
    n_verts = jnp.array([4, 6, 8, 8])[shape]
    return boxes, poly, n_boxes, n_verts


def sample_scene(key: jax.Array, cfg: SceneConfig) -> Scene:
    """Draw one world's scene. ``vmap`` over keys for a batch."""
    ks = jax.random.split(key, 16)
    u = lambda k, r, shape=(): jax.random.uniform(k, shape, minval=r[0], maxval=r[1])  # noqa: E731
    probs = jnp.asarray(cfg.shape_probs, jnp.float32)
    shape = jax.random.choice(ks[0], len(SHAPES), p=probs / probs.sum()).astype(jnp.int32)
    lx, ly, h = u(ks[1], cfg.length_m), u(ks[2], cfg.width_m), u(ks[3], cfg.height_m)
    ax = lx * u(ks[4], cfg.arm_frac)
    by = ly * u(ks[5], cfg.arm_frac)
    boxes, poly, n_boxes, n_verts = _shape_geometry(shape, lx, ly, ax, by)
    offset = jax.random.uniform(ks[6], (2,), minval=-cfg.offset_m, maxval=cfg.offset_m)
    origin = offset - jnp.array([lx, ly]) / 2  # centre the bounding box near the origin
    boxes = boxes + origin
    poly = poly + origin
    box_mask = jnp.arange(MAX_BOXES) < n_boxes
    fp_mask = jnp.arange(MAX_VERTS) < n_verts
    box_c_xy = boxes.mean(axis=1)
    box_h_xy = (boxes[:, 1] - boxes[:, 0]) / 2
    box_center_w = jnp.concatenate([box_c_xy, jnp.full((MAX_BOXES, 1), h / 2)], axis=-1)
    box_half_m = jnp.concatenate([box_h_xy, jnp.full((MAX_BOXES, 1), h / 2)], axis=-1)
    box_half_m = jnp.where(box_mask[:, None], box_half_m, 0.01)
    box_center_w = jnp.where(box_mask[:, None], box_center_w, jnp.array([0.0, 0.0, -1000.0]))

    # Home: on the ground, outside the building's bounding box along -x/-y.
    home_w = jnp.array([origin[0] - 8.0, origin[1] - 8.0, 0.0])

    c, nb, nc = cfg.n_cracks, cfg.n_obstacle_boxes, cfg.n_obstacle_cyls
    building = Scene(
        shape=shape,
        box_center_w=box_center_w,
        box_half_m=box_half_m,
        box_mask=box_mask,
        height_m=h,
        fp_xy_w=poly,
        fp_mask=fp_mask,
        obs_box_center_w=jnp.tile(jnp.array([0.0, 0.0, -1000.0]), (nb, 1)),
        obs_box_half_m=jnp.full((nb, 3), 0.1),
        obs_box_mask=jnp.zeros((nb,), bool),
        obs_cyl_center_w=jnp.tile(jnp.array([0.0, 0.0, -1000.0]), (nc, 1)),
        obs_cyl_radius_m=jnp.full((nc,), 0.1),
        obs_cyl_half_h_m=jnp.full((nc,), 0.1),
        obs_cyl_mask=jnp.zeros((nc,), bool),
        crack_wall=jnp.zeros((c,), jnp.int32),
        crack_uv_m=jnp.zeros((c, 2)),
        crack_center_w=jnp.zeros((c, 3)),
        crack_len_m=jnp.zeros((c,)),
        crack_width_m=jnp.zeros((c,)),
        crack_angle_rad=jnp.zeros((c,)),
        crack_seed=jnp.zeros((c,), jnp.uint32),
        crack_mask=jnp.zeros((c,), bool),
        home_w=home_w,
        texture_seed=jax.random.bits(ks[14], (), dtype=jnp.uint32),
    )
    return _draw_cracks(ks[7:14], cfg, building)


def place_cracks(key: jax.Array, cfg: SceneConfig, scene: Scene) -> Scene:
    """Redraw one world's cracks on its own walls from ``key``, building unchanged (as
    :func:`sample_scene` draws them, from other keys)."""
    return _draw_cracks(jax.random.split(key, 7), cfg, scene)


def _draw_cracks(ks: jax.Array, cfg: SceneConfig, scene: Scene) -> Scene:
    """``cfg.n_cracks`` cracks on ``scene``'s walls from 7 keys ``ks``.

    The wall is chosen with probability proportional to its usable length (``crack_margin_m`` off
    each end), the position uniform along it and in height, length, width, angle and shape seed
    uniform in their ranges.
    """
    c, m = cfg.n_cracks, cfg.crack_margin_m
    p0, _, length, tangent, _, wmask = wall_frames(scene.fp_xy_w, scene.fp_mask)
    usable = jnp.where(wmask, jnp.maximum(length - 2 * m, 0.0), 0.0)
    wall = jax.random.choice(ks[0], usable.shape[0], (c,), p=usable / usable.sum()).astype(jnp.int32)
    u_m = m + jax.random.uniform(ks[1], (c,)) * usable[wall]
    v_m = jax.random.uniform(ks[2], (c,), minval=m, maxval=scene.height_m - m)
    xy = p0[wall] + tangent[wall] * u_m[:, None]
    lo_l, hi_l = cfg.crack_len_m
    lo_w, hi_w = cfg.crack_width_mm
    return scene.replace(
        crack_wall=wall,
        crack_uv_m=jnp.stack([u_m, v_m], axis=-1),
        crack_center_w=jnp.concatenate([xy, v_m[:, None]], axis=-1),
        crack_len_m=jax.random.uniform(ks[3], (c,), minval=lo_l, maxval=hi_l),
        crack_width_m=jax.random.uniform(ks[4], (c,), minval=lo_w, maxval=hi_w) * 1e-3,
        crack_angle_rad=jax.random.uniform(ks[5], (c,), minval=-jnp.pi, maxval=jnp.pi),
        crack_seed=jax.random.bits(ks[6], (c,), dtype=jnp.uint32),
        crack_mask=jnp.ones((c,), bool),
    )


def sample_scenes(key: jax.Array, cfg: SceneConfig, n_worlds: int) -> Scene:
    """A batch of ``n_worlds`` scenes, leaves ``(W, ...)``."""
    return jax.jit(jax.vmap(sample_scene, in_axes=(0, None)), static_argnums=1)(jax.random.split(key, n_worlds), cfg)


def world_slice(scene: Scene, i: int) -> Scene:
    """World ``i`` of a batched scene (leading axis removed)."""
    return jax.tree_util.tree_map(lambda x: x[i], scene)
