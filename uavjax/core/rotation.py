"""Rotations: quaternion algebra, Euler angles, yaw and angle wrapping.

Quaternions are MuJoCo's ``(w, x, y, z)``, body-to-world, so ``v_w = R(q) @ v_b``; world ``w`` is
z-up, body ``b`` is x forward, y left, z up. Pure JAX functions of one item (``vmap`` them).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# --------------------------------------------------------------------------- quaternion helpers


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions ``(w, x, y, z)``."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate (inverse of a unit quaternion), ``(..., 4)``."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: jax.Array) -> jax.Array:
    """Unit quaternion with non-negative ``w`` (one of the two equivalent signs)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_rotmat(q: jax.Array) -> jax.Array:
    """Rotation matrix ``(3, 3)`` of a quaternion ``(4,)`` (normalised first)."""
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@jax.custom_jvp
def _half_sinc(angle):
    """``sin(angle / 2) / angle``, with a derivative that stays finite as ``angle -> 0``."""
    return 0.5 * jnp.sinc(angle / (2 * jnp.pi))


@_half_sinc.defjvp
def _half_sinc_jvp(primals, tangents):
    # jnp.sinc's own derivative is 0/0 at the tiny angles of a body at rest (its x^2 underflows).
    (a,), (da,) = primals, tangents
    small = jnp.abs(a) < 1e-2
    a_safe = jnp.where(small, 1.0, a)
    exact = (0.5 * a_safe * jnp.cos(0.5 * a_safe) - jnp.sin(0.5 * a_safe)) / a_safe**2
    return _half_sinc(a), jnp.where(small, -a / 24.0, exact) * da


def quat_from_rotvec(v: jax.Array) -> jax.Array:
    """Quaternion of the rotation by angle ``|v|`` about ``v`` (rad), ``(3,) -> (4,)``."""
    angle = jnp.sqrt(jnp.sum(v * v) + jnp.finfo(v.dtype).tiny)
    half_sinc = _half_sinc(angle)  # sin(angle/2) / angle
    return jnp.concatenate([jnp.cos(0.5 * angle)[None], half_sinc * v])


def quat_from_euler(roll: jax.Array, pitch: jax.Array, yaw: jax.Array) -> jax.Array:
    """Quaternion of intrinsic z-y'-x'' (yaw, pitch, roll) Euler angles in rad: ``Rz Ry Rx``."""
    cr, sr = jnp.cos(0.5 * roll), jnp.sin(0.5 * roll)
    cp, sp = jnp.cos(0.5 * pitch), jnp.sin(0.5 * pitch)
    cy, sy = jnp.cos(0.5 * yaw), jnp.sin(0.5 * yaw)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def euler_from_quat(q: jax.Array) -> jax.Array:
    """``(roll, pitch, yaw)`` rad, ``(3,)``, of a quaternion (inverse of :func:`quat_from_euler`)."""
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle (rad) wrapped to ``[-pi, pi)``."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def yaw_of(q: jax.Array) -> jax.Array:
    """Yaw (rad, about world z) of a wxyz quaternion ``(4,)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
