"""Plane and solid geometry shared by the world, the sensors, guidance and the metrics.

Pure JAX functions of one item (``jax.vmap`` them over worlds, rays or points); lengths in m.
Polygons are padded ``(P, 2)`` vertex arrays with a ``(P,)`` mask, counter-clockwise.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


@partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """``jnp.linalg.norm(x, axis=axis, keepdims=keepdims)`` with a finite derivative (0) at ``x = 0``.

    The plain norm's derivative there is 0/0; inside a differentiated loop its zero cotangent times
    that NaN poisons every gradient (a drone at rest has a zero velocity error). The value is the
    plain norm's own computation, so results are bit for bit those of ``jnp.linalg.norm``.
    """
    return jnp.linalg.norm(x, axis=axis, keepdims=keepdims)


@safe_norm.defjvp
def _safe_norm_jvp(axis, keepdims, primals, tangents):
    # The plain norm's own derivative where it is finite: the flights take derivatives of distances
    # (contact normals, range-sensor Jacobians), and a rewritten formula would round differently.
    (x,), (dx,) = primals, tangents
    n = safe_norm(x, axis, keepdims)
    pos = n > 0
    x_safe = jnp.where(pos if keepdims else jnp.expand_dims(pos, axis), x, 1.0)
    _, dn = jax.jvp(lambda v: jnp.linalg.norm(v, axis=axis, keepdims=keepdims), (x_safe,), (dx,))
    return n, jnp.where(pos, dn, 0.0)


@jax.custom_jvp
def safe_sqrt(x: jax.Array) -> jax.Array:
    """``jnp.sqrt(x)`` for ``x >= 0`` with a finite derivative (0) at 0 (``sqrt``'s is infinite there:
    ``sqrt(max(x, 0))`` has a 0 * inf derivative wherever ``x <= 0``). Bit for bit ``jnp.sqrt``."""
    return jnp.sqrt(x)


@safe_sqrt.defjvp
def _safe_sqrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    pos = x > 0
    _, dy = jax.jvp(jnp.sqrt, (jnp.where(pos, x, 1.0),), (dx,))
    return safe_sqrt(x), jnp.where(pos, dy, 0.0)


def wall_frames(fp_xy_w: jax.Array, fp_mask: jax.Array):
    """Wall segments of a footprint polygon.

    Returns:
      p0 (V,2), p1 (V,2) m: edge end points; length (V,) m; tangent (V,2);
      normal (V,2) outward; mask (V,) bool (zero-length padding edges are False).
    """
    n = jnp.sum(fp_mask)
    idx = jnp.arange(fp_xy_w.shape[0])
    nxt = jnp.where(idx + 1 < n, idx + 1, 0)
    p0, p1 = fp_xy_w, fp_xy_w[nxt]
    d = p1 - p0
    length = jnp.linalg.norm(d, axis=-1)
    tangent = d / jnp.maximum(length, 1e-9)[:, None]
    normal = jnp.stack([tangent[:, 1], -tangent[:, 0]], axis=-1)
    mask = fp_mask & (length > 1e-6)
    return p0, p1, length, tangent, normal, mask


def cross2(a, b):
    """z component of the cross product of 2-D vectors ``(..., 2)``."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def dot2(a, b):
    """Dot product over the last axis, ``(..., D) -> (...)``."""
    return jnp.sum(a * b, axis=-1)


def dot_short(a, b):
    """Dot product over a short last axis (2 or 3), ``(..., D) -> (...)``, written out term by term.

    The terms of :func:`dot2`, summed left to right. XLA:CPU runs a reduce over so few elements as a
    slow library fusion, the written-out sum as plain element-wise code (per-pixel work in the
    camera). Where XLA then fuses the producers differently the last bits can change: check.
    """
    acc = a[..., 0] * b[..., 0]
    for i in range(1, max(a.shape[-1], b.shape[-1])):
        acc = acc + a[..., i] * b[..., i]
    return acc


def norm_short(a):
    """Euclidean norm over a short last axis, ``(..., D) -> (...)`` (see :func:`dot_short`)."""
    return jnp.sqrt(dot_short(a, a))


def point_in_polygon(xy: jax.Array, poly_xy: jax.Array, poly_mask: jax.Array) -> jax.Array:
    """Crossing-number test of points ``xy (..., 2)`` against a padded polygon ``(P, 2)``; ``(...,)`` bool."""
    a, b, _, _, _, m = wall_frames(poly_xy, poly_mask)
    x, y = xy[..., None, 0], xy[..., None, 1]
    ay, by = a[:, 1], b[:, 1]
    straddle = (ay > y) != (by > y)
    dy = jnp.where(jnp.abs(by - ay) < 1e-12, 1e-12, by - ay)
    x_at = a[:, 0] + (y - ay) * (b[:, 0] - a[:, 0]) / dy
    hits = straddle & (x < x_at) & m
    return (jnp.sum(hits, axis=-1) % 2) == 1


def closest_on_polygon(xy: jax.Array, poly_xy: jax.Array, poly_mask: jax.Array):
    """Nearest boundary point of a padded polygon to ``xy (..., 2)``.

    Returns:
      point (..., 2), edge index (...,) int32, distance (...,) m.
    """
    a, _, length, tangent, _, m = wall_frames(poly_xy, poly_mask)
    rel = xy[..., None, :] - a
    u = jnp.clip(dot2(rel, tangent), 0.0, length)
    c = a + u[..., None] * tangent
    dist = jnp.where(m, jnp.linalg.norm(xy[..., None, :] - c, axis=-1), jnp.inf)
    e = jnp.argmin(dist, axis=-1)
    point = jnp.take_along_axis(c, e[..., None, None], axis=-2)[..., 0, :]
    return point, e.astype(jnp.int32), jnp.min(dist, axis=-1)


def box_sdf_m(p, center, half):
    """Signed distance from points ``p (..., 3)`` to axis-aligned boxes ``center, half (..., 3)``; ``(...)``."""
    q = jnp.abs(p - center) - half
    # Outside a box (where the drone always is) max(q, 0) is not 0: the plain norm's derivative holds.
    return jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def cylinder_sdf_m(p, center, radius_m, half_h_m):
    """Signed distance ``(K,)`` from a point ``p (3,)`` to vertical capped cylinders.

    ``center (K, 3)``, ``radius_m, half_h_m (K,)`` m.
    """
    radial = jnp.linalg.norm(p[:2] - center[:, :2], axis=-1) - radius_m
    axial = jnp.abs(p[2] - center[:, 2]) - half_h_m
    q = jnp.stack([radial, axial], -1)
    return jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, -1), 0.0)


def ray_capped_cylinder_m(radius_m, half_h_m, pnt, vec, with_cap: bool = False):
    """Distance along ``vec`` from ``pnt`` (both in the cylinder's frame, axis z) to a capped cylinder.

    Args:
      radius_m, half_h_m: () m.
      pnt: (3,) m ray origin; vec: (3,) unit direction.
      with_cap: also return whether the first hit is on an end cap.

    Returns:
      () m, first hit at ``t >= 0`` (``inf`` if none); with ``with_cap``, ``(t, via_cap)``.
    """
    inf = jnp.inf
    a = vec[0] ** 2 + vec[1] ** 2
    b = pnt[0] * vec[0] + pnt[1] * vec[1]
    c = pnt[0] ** 2 + pnt[1] ** 2 - radius_m**2
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.where(a > 1e-12, a, 1.0)
    side = []
    for t in ((-b - sq) / a_safe, (-b + sq) / a_safe):
        ok = (a > 1e-12) & (disc >= 0) & (t >= 0) & (jnp.abs(pnt[2] + t * vec[2]) <= half_h_m)
        side.append(jnp.where(ok, t, inf))
    caps = []
    vz_safe = jnp.where(jnp.abs(vec[2]) > 1e-12, vec[2], 1.0)
    for zc in (half_h_m, -half_h_m):
        t = (zc - pnt[2]) / vz_safe
        x, y = pnt[0] + t * vec[0], pnt[1] + t * vec[1]
        ok = (jnp.abs(vec[2]) > 1e-12) & (t >= 0) & (x * x + y * y <= radius_m**2)
        caps.append(jnp.where(ok, t, inf))
    t_side, t_cap = jnp.minimum(*side), jnp.minimum(*caps)
    t = jnp.minimum(t_side, t_cap)
    return (t, t_cap < t_side) if with_cap else t
