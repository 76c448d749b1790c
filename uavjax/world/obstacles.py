"""Obstacles on and near the inspection route: poles, wall ledges, moving obstacles.

All placement is a pure single-world function of a key, a scene and its
planned route (``vmap`` over worlds); counts are static, unused slots are
masked off and parked 1 km under the floor (as :mod:`uavjax.scene` does).

Poles (lamp posts, trees, masts)
  Vertical cylinders standing on the ground. Each is placed on a random
  inspection-lap segment (chosen with probability proportional to its length)
  at a lateral offset from the lap line drawn from ``pole_offset_m`` (positive
  = away from the building). A pole closer than ``pole_wall_gap_m`` to the
  building is pushed out to that gap.

Ledges (balconies, signs, cornices)
  Thin axis-aligned boxes attached to a wall (footprint walls are
  axis-aligned), at a height within the laps' altitude range. Their protrusion
  is clipped so that the outer face stays at least ``ledge_route_gap_m`` from
  the lap polyline: a ledge protrudes less than the buffer, but it may come
  within the avoidance threshold of the route.

Movers (other drones, birds, crane loads)
  Cylinders at a lap altitude moving on a straight back-and-forth path across
  the route (within ``mover_cross_angle_deg`` of the route normal) or on a
  circle centred on the route; both keep ``mover_wall_gap_m`` from the
  building. With ``mover_sync_speed_mps > 0`` the phase is chosen so the mover
  is at the crossing point when a drone flying the route at that speed would
  be, plus a uniform jitter of ``+-mover_time_jitter_s``. The simulation
  shows them as mocap bodies whose positions come from :func:`mover_pos`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uavjax.core import geometry
from uavjax.core.config import ConfigError, param
from uavjax.core.geometry import closest_on_polygon, point_in_polygon, wall_frames
from uavjax.core.phases import INSPECT
from uavjax.world.scene import Scene

FAR_W = (0.0, 0.0, -1000.0)
STRAIGHT, CIRCULAR = 0, 1
MOVER_PATHS = ("straight", "circular", "mixed")


def _pair(default, doc):
    return param(default, lo=0.0, doc=doc)


@struct.dataclass
class ObstacleConfig:
    """Obstacle counts (static) and size / speed ranges ``(min, max)`` (per world)."""

    n_poles: int = param(0, lo=0, hi=32, static=True, doc="poles (cylinders) per world")
    pole_radius_m: tuple = _pair((0.1, 0.4), "pole radius range, m")
    pole_height_m: tuple = _pair((4.0, 12.0), "pole height range, m")
    pole_offset_m: tuple = param((-1.0, 1.0), doc="pole offset from the lap line, m (+ away from the building)")
    pole_wall_gap_m: float = param(0.5, lo=0.0, doc="min gap between a pole and the building, m")
    n_ledges: int = param(0, lo=0, hi=32, static=True, doc="wall ledges (boxes) per world")
    ledge_width_m: tuple = _pair((1.0, 4.0), "ledge length along the wall, m")
    ledge_depth_m: tuple = _pair((0.5, 2.0), "ledge protrusion from the wall, m")
    ledge_thickness_m: tuple = _pair((0.2, 1.0), "ledge vertical thickness, m")
    ledge_route_gap_m: float = param(1.0, lo=0.0, doc="min distance of a ledge's outer face from the laps, m")
    n_movers: int = param(0, lo=0, hi=32, static=True, doc="moving obstacles per world")
    mover_path: str = param("mixed", choices=MOVER_PATHS, static=True, doc="straight, circular or either")
    mover_radius_m: tuple = _pair((0.2, 0.5), "mover radius range, m")
    mover_half_h_m: tuple = _pair((0.3, 1.0), "mover half-height range, m")
    mover_speed_mps: tuple = _pair((0.5, 1.5), "mover speed range, m/s")
    mover_extent_m: tuple = _pair((2.0, 5.0), "straight half-length / circle radius range, m")
    mover_cross_angle_deg: float = param(30.0, lo=0.0, hi=80.0, doc="max angle of a straight path to the normal")
    mover_wall_gap_m: float = param(0.5, lo=0.0, doc="min gap between a mover and the building, m")
    mover_sync_speed_mps: float = param(0.0, lo=0.0, doc="route speed to time crossings for (0: random phase)")
    mover_time_jitter_s: float = param(5.0, lo=0.0, doc="crossing-time jitter (synced movers), s")

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        for name in (
            "pole_radius_m",
            "pole_height_m",
            "pole_offset_m",
            "ledge_width_m",
            "ledge_depth_m",
            "ledge_thickness_m",
            "mover_radius_m",
            "mover_half_h_m",
            "mover_speed_mps",
            "mover_extent_m",
        ):
            lo, hi = getattr(self, name)
            if not float(np.max(np.asarray(lo) - np.asarray(hi))) <= 0.0:
                raise ConfigError(f"{p}{name}: need min <= max, got {[lo, hi]}")
        for name in ("pole_radius_m", "ledge_thickness_m", "mover_radius_m", "mover_half_h_m", "mover_extent_m"):
            lo = getattr(self, name)[0]
            if float(np.min(np.asarray(lo))) <= 0.0:
                raise ConfigError(f"{p}{name}: sizes must be > 0, got {list(getattr(self, name))}")


@struct.dataclass
class Movers:
    """Moving obstacles of one world (batched: leading ``(W,)`` axis)."""

    center_w: jax.Array  # (M, 3) m, centre of the path (of the circle / the straight segment)
    axis_w: jax.Array  # (M, 3) unit direction of a straight path (horizontal)
    extent_m: jax.Array  # (M,) m, half-length (straight) or radius (circular)
    radius_m: jax.Array  # (M,) m, cylinder radius
    half_h_m: jax.Array  # (M,) m, cylinder half-height
    kind: jax.Array  # (M,) int32, STRAIGHT or CIRCULAR
    speed_mps: jax.Array  # (M,) m/s, speed along the path
    phase: jax.Array  # (M,) path phase at t = 0, fraction of a period in [0, 1)
    sense: jax.Array  # (M,) +1 counter-clockwise / -1 clockwise (circular)
    mask: jax.Array  # (M,) bool

    @classmethod
    def empty(cls, n: int) -> Movers:
        z = jnp.zeros((n,))
        return cls(
            center_w=jnp.tile(jnp.asarray(FAR_W), (n, 1)),
            axis_w=jnp.tile(jnp.array([1.0, 0.0, 0.0]), (n, 1)),
            extent_m=z + 1.0,
            radius_m=z + 0.1,
            half_h_m=z + 0.1,
            kind=jnp.zeros((n,), jnp.int32),
            speed_mps=z,
            phase=z,
            sense=z + 1.0,
            mask=jnp.zeros((n,), bool),
        )


def _path_length_m(movers: Movers) -> jax.Array:
    """Length (M,) m of one period of the path: ``4 L`` back and forth, ``2 pi R`` around."""
    return jnp.where(movers.kind == STRAIGHT, 4.0 * movers.extent_m, 2 * jnp.pi * movers.extent_m)


def _period_s(movers: Movers) -> jax.Array:
    """Path period (M,) s (huge for a mover at rest)."""
    return _path_length_m(movers) / jnp.maximum(movers.speed_mps, 1e-9)


def mover_pos(movers: Movers, t_s) -> jax.Array:
    """Mover centres ``(M, 3)`` m at time ``t_s`` (); masked movers sit at ``FAR_W``."""
    tau = jnp.mod(movers.phase + t_s * movers.speed_mps / jnp.maximum(_path_length_m(movers), 1e-9), 1.0)
    tri = 1.0 - 4.0 * jnp.abs(tau - 0.5)  # -1 at tau 0, +1 at tau 0.5
    straight = movers.center_w + (movers.extent_m * tri)[:, None] * movers.axis_w
    ang = 2 * jnp.pi * tau * movers.sense
    ring = jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros_like(ang)], -1)
    circular = movers.center_w + movers.extent_m[:, None] * ring
    pos = jnp.where((movers.kind == STRAIGHT)[:, None], straight, circular)
    return jnp.where(movers.mask[:, None], pos, jnp.asarray(FAR_W))


def mover_distance_m(movers: Movers, t_s, pos_w) -> jax.Array:
    """Distance ``()`` m from point ``pos_w`` (3,) to the nearest mover surface (``inf`` if none)."""
    sdf = geometry.cylinder_sdf_m(pos_w, mover_pos(movers, t_s), movers.radius_m, movers.half_h_m)
    return jnp.min(jnp.where(movers.mask, sdf, jnp.inf))


def mover_ray_m(movers: Movers, t_s, pnt_w, dirs_w) -> jax.Array:
    """Distances ``(B,)`` m along rays ``dirs_w (B,3)`` from ``pnt_w`` (3,) to the movers (``inf``: none)."""
    c = mover_pos(movers, t_s)

    def one(vec):
        dist = jax.vmap(lambda cc, r, h: geometry.ray_capped_cylinder_m(r, h, pnt_w - cc, vec))(
            c, movers.radius_m, movers.half_h_m
        )
        return jnp.min(jnp.where(movers.mask, dist, jnp.inf), initial=jnp.inf)

    return jax.vmap(one)(dirs_w)


# ----------------------------------------------------------------------------- route geometry


def lap_segments(route):
    """Inspection-lap segments of a route: ``a (N,3), b (N,3), length_xy (N,), mask (N,)``.

    Segment ``i`` joins waypoints ``i`` and ``i+1`` when both are valid INSPECT
    waypoints at one altitude (climbs between laps are excluded).
    """
    p = route.pos_w
    nxt = jnp.minimum(jnp.arange(p.shape[0]) + 1, p.shape[0] - 1)
    a, b = p, p[nxt]
    ok = route.mask & route.mask[nxt] & (route.phase == INSPECT) & (route.phase[nxt] == INSPECT)
    ok = ok & (jnp.abs(a[:, 2] - b[:, 2]) < 1e-3) & (jnp.arange(p.shape[0]) < p.shape[0] - 1)
    length = jnp.linalg.norm((b - a)[:, :2], axis=-1)
    ok = ok & (length > 1e-6)
    return a, b, length, ok


def points_to_segments_m(pts, a, b, mask) -> jax.Array:
    """Distance ``(P,)`` from points ``(P, D)`` to the nearest of segments ``a -> b`` ``(N, D)`` with ``mask (N,)``."""
    ab = b - a
    t = jnp.sum((pts[:, None] - a[None]) * ab[None], -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12)[None]
    c = a[None] + jnp.clip(t, 0.0, 1.0)[..., None] * ab[None]
    d = jnp.linalg.norm(pts[:, None] - c, axis=-1)
    return jnp.min(jnp.where(mask[None], d, jnp.inf), axis=-1)


def _uniform(key, rng, shape=()):
    return jax.random.uniform(key, shape, minval=rng[0], maxval=rng[1])


def _choose(key, weights, n: int):
    """``n`` indices drawn with probability proportional to ``weights`` (uniform if all zero)."""
    w = jnp.maximum(weights, 0.0)
    w = jnp.where(jnp.sum(w) > 0, w, jnp.ones_like(w))
    return jax.random.choice(key, w.shape[0], (n,), p=w / jnp.sum(w))


def _push_out(xy, clearance, scene: Scene):
    """Move points ``(K,2)`` outside the footprint so their distance to it is at least ``clearance (K,)``."""
    q, _, dist = closest_on_polygon(xy, scene.fp_xy_w, scene.fp_mask)
    inside = point_in_polygon(xy, scene.fp_xy_w, scene.fp_mask)
    away = (xy - q) / jnp.maximum(dist, 1e-9)[:, None]
    away = jnp.where(inside[:, None], -away, away)
    bad = inside | (dist < clearance)
    return jnp.where(bad[:, None], q + away * clearance[:, None], xy)


# ----------------------------------------------------------------------------- placement


def _place_poles(key, scene: Scene, route, cfg: ObstacleConfig, n: int):
    a, b, length, ok = lap_segments(route)
    ks = jax.random.split(key, 5)
    seg = _choose(ks[0], jnp.where(ok, length, 0.0), n)
    s = jax.random.uniform(ks[1], (n,))
    xy = a[seg, :2] + s[:, None] * (b[seg, :2] - a[seg, :2])
    tang = (b[seg, :2] - a[seg, :2]) / jnp.maximum(length[seg], 1e-9)[:, None]
    right = jnp.stack([tang[:, 1], -tang[:, 0]], -1)  # CCW laps: the building is on the left
    xy = xy + right * _uniform(ks[2], cfg.pole_offset_m, (n,))[:, None]
    radius = _uniform(ks[3], cfg.pole_radius_m, (n,))
    height = _uniform(ks[4], cfg.pole_height_m, (n,))
    xy = _push_out(xy, radius + cfg.pole_wall_gap_m, scene)
    center = jnp.concatenate([xy, (height / 2)[:, None]], -1)
    return center, radius, height / 2, jnp.full((n,), jnp.any(ok))


def _ray_to_polygon_m(origin, direction, scene: Scene) -> jax.Array:
    """Distance (...,) along 2-D rays ``origin + t direction`` (..., 2) to the footprint boundary (inf: none)."""
    p0, p1, _, _, _, m = wall_frames(scene.fp_xy_w, scene.fp_mask)
    e = p1 - p0
    o, d = origin[..., None, :], direction[..., None, :]
    den = d[..., 0] * e[:, 1] - d[..., 1] * e[:, 0]
    w = p0 - o
    den_s = jnp.where(jnp.abs(den) < 1e-9, 1e-9, den)
    t = (w[..., 0] * e[:, 1] - w[..., 1] * e[:, 0]) / den_s
    u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den_s
    hit = m & (jnp.abs(den) >= 1e-9) & (t > 0) & (u >= 0) & (u <= 1)
    return jnp.min(jnp.where(hit, t, jnp.inf), axis=-1)


def _place_ledges(key, scene: Scene, route, cfg: ObstacleConfig, n: int):
    p0, _, wlen, tang, nrm, wmask = wall_frames(scene.fp_xy_w, scene.fp_mask)
    ks = jax.random.split(key, 6)
    margin = 0.3
    wall = _choose(ks[0], jnp.where(wmask, jnp.maximum(wlen - 2 * margin, 0.0), 0.0), n)
    width = jnp.minimum(_uniform(ks[1], cfg.ledge_width_m, (n,)), jnp.maximum(wlen[wall] - 2 * margin, 0.1))
    u = margin + width / 2 + jax.random.uniform(ks[2], (n,)) * jnp.maximum(wlen[wall] - 2 * margin - width, 0.0)
    t, nn = tang[wall], nrm[wall]
    q = p0[wall] + t * u[:, None]
    a, b, _, ok = lap_segments(route)
    # Distance from the attached strip of wall to the laps (xy), sampled along the strip.
    f = jnp.linspace(-0.5, 0.5, 9)
    strip = q[:, None] + (width[:, None, None] * f[None, :, None]) * t[:, None]
    d_route = points_to_segments_m(strip.reshape(-1, 2), a[:, :2], b[:, :2], ok).reshape(n, -1).min(-1)
    # Free space in front of the strip (a narrow court's opposite wall), along the normal.
    free = _ray_to_polygon_m(strip + 1e-3 * nn[:, None], jnp.broadcast_to(nn[:, None], strip.shape), scene)
    free = jnp.min(free, axis=-1)
    depth = jnp.minimum(_uniform(ks[3], cfg.ledge_depth_m, (n,)), d_route - cfg.ledge_route_gap_m)
    depth = jnp.minimum(depth, free - 0.3)
    valid = depth > 0.05
    depth = jnp.maximum(depth, 0.05)
    thick = _uniform(ks[4], cfg.ledge_thickness_m, (n,))
    z_lap = jnp.where(ok, a[:, 2], jnp.nan)
    z_lo = jnp.nan_to_num(jnp.nanmin(z_lap), nan=scene.height_m / 2)
    z_hi = jnp.nan_to_num(jnp.nanmax(z_lap), nan=scene.height_m / 2)
    z = z_lo + jax.random.uniform(ks[5], (n,)) * (z_hi - z_lo)
    z = jnp.clip(z, thick / 2, jnp.maximum(scene.height_m - thick / 2, thick / 2))
    center_xy = q + nn * (depth / 2)[:, None]
    along_x = jnp.abs(t[:, 0]) > jnp.abs(t[:, 1])
    half_x = jnp.where(along_x, width / 2, depth / 2)
    half_y = jnp.where(along_x, depth / 2, width / 2)
    center = jnp.concatenate([center_xy, z[:, None]], -1)
    half = jnp.stack([half_x, half_y, thick / 2], -1)
    return center, half, valid & jnp.any(ok) & wmask[wall]


def place_obstacles(key: jax.Array, scene: Scene, route, cfg: ObstacleConfig) -> Scene:
    """Fill the first ``n_poles`` cylinder and ``n_ledges`` box slots of ``scene`` around ``route``.

    Args:
      key: PRNG key.
      scene: one world's scene; its obstacle arrays set the slot counts
        (``SceneConfig.n_obstacle_cyls >= n_poles``, ``n_obstacle_boxes >= n_ledges``).
      route: the planned inspection route (:class:`uavjax.planning.Route` or
        anything with ``pos_w (N,3)``, ``phase (N,)``, ``mask (N,)``).
      cfg: obstacle parameters.

    Returns:
      The scene with those slots filled and masked on; other slots unchanged.
    """
    nc, nb = scene.obs_cyl_mask.shape[-1], scene.obs_box_mask.shape[-1]
    if cfg.n_poles > nc:
        raise ConfigError(
            f"obstacles.n_poles: {cfg.n_poles} poles need scene.n_obstacle_cyls >= {cfg.n_poles}, got {nc}"
        )
    if cfg.n_ledges > nb:
        raise ConfigError(
            f"obstacles.n_ledges: {cfg.n_ledges} ledges need scene.n_obstacle_boxes >= {cfg.n_ledges}, got {nb}"
        )
    k_pole, k_ledge = jax.random.split(key)
    far = jnp.asarray(FAR_W)
    if cfg.n_poles:
        n = cfg.n_poles
        c, r, h, ok = _place_poles(k_pole, scene, route, cfg, n)
        scene = scene.replace(
            obs_cyl_center_w=scene.obs_cyl_center_w.at[:n].set(jnp.where(ok[:, None], c, far)),
            obs_cyl_radius_m=scene.obs_cyl_radius_m.at[:n].set(r),
            obs_cyl_half_h_m=scene.obs_cyl_half_h_m.at[:n].set(h),
            obs_cyl_mask=scene.obs_cyl_mask.at[:n].set(ok),
        )
    if cfg.n_ledges:
        n = cfg.n_ledges
        c, half, ok = _place_ledges(k_ledge, scene, route, cfg, n)
        scene = scene.replace(
            obs_box_center_w=scene.obs_box_center_w.at[:n].set(jnp.where(ok[:, None], c, far)),
            obs_box_half_m=scene.obs_box_half_m.at[:n].set(half),
            obs_box_mask=scene.obs_box_mask.at[:n].set(ok),
        )
    return scene


def route_arrival_s(route, speed_mps) -> jax.Array:
    """Nominal time ``(N,)`` s to reach each waypoint flying the route at ``speed_mps``."""
    p = route.pos_w
    step = jnp.linalg.norm(p[1:] - p[:-1], axis=-1) * (route.mask[1:] & route.mask[:-1])
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(step)]) / jnp.maximum(speed_mps, 1e-6)


def place_movers(key: jax.Array, scene: Scene, route, cfg: ObstacleConfig) -> Movers:
    """``cfg.n_movers`` moving obstacles whose paths cross the inspection laps of ``route``."""
    n = cfg.n_movers
    if n == 0:
        return Movers.empty(0)
    ks = jax.random.split(key, 9)
    a, b, length, ok = lap_segments(route)
    seg = _choose(ks[0], jnp.where(ok, length, 0.0), n)
    s = jax.random.uniform(ks[1], (n,))
    p = a[seg] + s[:, None] * (b[seg] - a[seg])
    tang = (b[seg, :2] - a[seg, :2]) / jnp.maximum(length[seg], 1e-9)[:, None]
    out = jnp.stack([tang[:, 1], -tang[:, 0]], -1)
    radius = _uniform(ks[2], cfg.mover_radius_m, (n,))
    half_h = _uniform(ks[3], cfg.mover_half_h_m, (n,))
    speed = _uniform(ks[4], cfg.mover_speed_mps, (n,))
    extent = _uniform(ks[5], cfg.mover_extent_m, (n,))
    _, _, d_fp = closest_on_polygon(p[:, :2], scene.fp_xy_w, scene.fp_mask)
    room = jnp.maximum(d_fp - radius - cfg.mover_wall_gap_m, 0.1)  # free distance towards the building
    if cfg.mover_path == "straight":
        kind = jnp.full((n,), STRAIGHT, jnp.int32)
    elif cfg.mover_path == "circular":
        kind = jnp.full((n,), CIRCULAR, jnp.int32)
    else:
        kind = jax.random.bernoulli(ks[6], 0.5, (n,)).astype(jnp.int32)
    ang = jnp.deg2rad(cfg.mover_cross_angle_deg) * jax.random.uniform(ks[7], (n,), minval=-1.0, maxval=1.0)
    ca, sa = jnp.cos(ang), jnp.sin(ang)
    axis_xy = jnp.stack([ca * out[:, 0] - sa * out[:, 1], sa * out[:, 0] + ca * out[:, 1]], -1)
    a_in0 = jnp.minimum(extent, room)
    circ_r0 = jnp.minimum(extent, room)
    is_straight = kind == STRAIGHT

    def geometry(scale):
        """Path of each mover with its extent scaled about p: (straight centre, half-length,
        shift of p from the centre, circle centre, circle radius)."""
        a_in, a_out = a_in0 * scale, extent * scale
        half_len = 0.5 * (a_in + a_out)
        shift = 0.5 * (a_out - a_in)  # the segment runs from p - a_in axis to p + a_out axis
        # A circle of radius R centred at p + R tangent passes through p heading along the normal
        # (it crosses the lap line there, and again 2 R further on).
        circ_r = circ_r0 * scale
        return p[:, :2] + axis_xy * shift[:, None], half_len, shift, p[:, :2] + tang * circ_r[:, None], circ_r

    def clearance(scale):
        """Nearest approach (M,) of each path to the building (negative inside), sampled."""
        sc, half_len, _, cc, cr = geometry(scale)
        f = jnp.linspace(-1.0, 1.0, 17)
        line = sc[:, None] + (half_len[:, None, None] * f[None, :, None]) * axis_xy[:, None]
        th = jnp.linspace(0.0, 2 * jnp.pi, 33)[:-1]
        ring = cc[:, None] + cr[:, None, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)[None]
        pts = jnp.where(is_straight[:, None, None], line[:, jnp.arange(32) % 17], ring)
        flat = pts.reshape(-1, 2)
        _, _, dist = closest_on_polygon(flat, scene.fp_xy_w, scene.fp_mask)
        inside = point_in_polygon(flat, scene.fp_xy_w, scene.fp_mask)
        return jnp.where(inside, -dist, dist).reshape(n, -1).min(-1)

    # Shrink a path about p until it keeps its gap from the building (a concave corner or a court
    # can be in its way); a mover that cannot is switched off.
    need = radius + cfg.mover_wall_gap_m - 0.05
    scales = jnp.array([1.0, 0.75, 0.5, 0.35, 0.25, 0.15])
    fits = jnp.stack([clearance(sc_) >= need for sc_ in scales])  # (S, M)
    first = jnp.argmax(fits, axis=0)
    any_fit = jnp.any(fits, axis=0)
    straight_c, half_len, shift, circ_c, circ_r = geometry(scales[first])
    sense = jnp.where(jax.random.bernoulli(ks[8], 0.5, (n,)), 1.0, -1.0)
    movers = Movers(
        center_w=jnp.concatenate([jnp.where(is_straight[:, None], straight_c, circ_c), p[:, 2:3]], -1),
        axis_w=jnp.concatenate([axis_xy, jnp.zeros((n, 1))], -1),
        extent_m=jnp.where(is_straight, half_len, circ_r),
        radius_m=radius,
        half_h_m=half_h,
        kind=kind,
        speed_mps=speed,
        phase=jnp.zeros((n,)),
        sense=sense,
        mask=jnp.any(ok) & any_fit,
    )
    # Phase tau_p at which the mover is at p: straight, on the outbound branch (x = -shift);
    # circular, at angle atan2(-tangent) (mover_pos: angle = 2 pi tau sense).
    tau_straight = 0.25 * (1.0 - shift / jnp.maximum(half_len, 1e-9))
    th_p = jnp.arctan2(-tang[:, 1], -tang[:, 0])
    tau_circ = jnp.mod(th_p / (2 * jnp.pi) * sense, 1.0)
    tau_p = jnp.where(is_straight, tau_straight, tau_circ)
    k_ph, k_j = jax.random.split(jax.random.fold_in(key, 1))
    t_arr = route_arrival_s(route, cfg.mover_sync_speed_mps)
    t_cross = t_arr[seg] + s * (t_arr[jnp.minimum(seg + 1, t_arr.shape[0] - 1)] - t_arr[seg])
    t_cross = t_cross + cfg.mover_time_jitter_s * jax.random.uniform(k_j, (n,), minval=-1.0, maxval=1.0)
    synced = jnp.mod(tau_p - t_cross / _period_s(movers), 1.0)
    phase = jnp.where(cfg.mover_sync_speed_mps > 0, synced, jax.random.uniform(k_ph, (n,)))
    return movers.replace(phase=phase)
