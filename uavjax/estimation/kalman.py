"""Linear Kalman filter primitives: prediction, Joseph-form update, NIS and NEES.

Shapes: state ``x (n,)``, covariance ``P (n, n)``, measurement ``z (m,)``, ``H (m, n)``, ``R (m, m)``.
Pure JAX functions; they follow the dtype of their inputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# --------------------------------------------------------------------------- generic Kalman filter


def symmetrize(P: jax.Array) -> jax.Array:
    """``(P + P^T) / 2``."""
    return 0.5 * (P + P.T)


def kf_predict(x, P, F, B, u, Q):
    """Linear Kalman prediction ``x = F x + B u``, ``P = F P F^T + Q`` (symmetrised).

    Shapes: x (n,), P (n, n), F (n, n), B (n, m), u (m,), Q (n, n).
    """
    x = F @ x + B @ u
    P = symmetrize(F @ P @ F.T + Q)
    return x, P


def _solve(S, b):
    """``S^-1 b`` for a small SPD ``S (k, k)``; a division when ``k == 1`` (the scalar aiding sensors)."""
    if S.shape == (1, 1):
        return b / S[0, 0]
    return jnp.linalg.solve(S, b)


def _update(x, P, z, H, R, active):
    y = z - H @ x
    S = symmetrize(H @ P @ H.T + R)
    PHt = P @ H.T
    K = _solve(S, PHt.T).T
    nis = y @ _solve(S, y)
    ikh = jnp.eye(x.shape[0], dtype=P.dtype) - K @ H
    P_new = symmetrize(ikh @ P @ ikh.T + K @ R @ K.T)  # Joseph form
    on = jnp.asarray(active).astype(bool)
    return jnp.where(on, x + K @ y, x), jnp.where(on, P_new, P), nis


def kf_update(x, P, z, H, R, active=True):
    """Kalman measurement update in Joseph form; skipped (no branch) where ``active`` is false.

    Shapes: x (n,), P (n, n), z (k,), H (k, n), R (k, k); active: () bool.
    Returns the updated ``(x, P)`` (``P`` symmetrised), or the inputs where inactive.
    """
    x_new, P_new, _ = _update(x, P, z, H, R, active)
    return x_new, P_new


def nis(x, P, z, H, R) -> jax.Array:
    """Normalised innovation squared ``y^T S^-1 y`` of a prospective update."""
    return _update(x, P, z, H, R, False)[2]


def nees(err: jax.Array, P: jax.Array) -> jax.Array:
    """Normalised estimation error squared ``e^T P^-1 e`` of ``err (n,)`` with covariance ``P (n, n)``."""
    return err @ jnp.linalg.solve(P, err)
