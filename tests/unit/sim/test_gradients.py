"""Derivatives that stay finite where a flight's values sit on a singular point of the formula.

Inside a differentiated flight loop every intermediate gets a cotangent, zero or not, so a 0/0 or
infinite derivative anywhere turns every gradient into NaN (``uavjax tune``). Each helper must
give the plain formula's value exactly and a finite derivative at the singular point.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.core import geometry, rotation
from uavjax.estimation import inertial
from uavjax.sim import loop


def test_safe_norm_and_sqrt_values_and_derivatives():
    x = jnp.array([[3.0, 4.0], [0.0, 0.0], [1e-3, -2e-3]])
    # The plain norm's own computation (XLA's sqrt is not correctly rounded in every program, so a
    # rewritten formula would move results by an ulp).
    np.testing.assert_array_equal(np.asarray(geometry.safe_norm(x)), np.asarray(jnp.linalg.norm(x, axis=-1)))
    g = jax.grad(lambda v: jnp.sum(geometry.safe_norm(v)))(x)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(np.asarray(g[0]), [0.6, 0.8], rtol=1e-6)
    s = jnp.array([-1.0, 0.0, 4.0])
    np.testing.assert_array_equal(
        np.asarray(geometry.safe_sqrt(jnp.maximum(s, 0.0))), np.sqrt(np.maximum(np.asarray(s), 0.0))
    )
    gs = np.asarray(jax.grad(lambda v: jnp.sum(geometry.safe_sqrt(jnp.maximum(v, 0.0))))(s))
    np.testing.assert_allclose(gs, [0.0, 0.0, 0.25])
    # The plain forms are NaN there: the reason for the helpers.
    assert np.isnan(np.asarray(jax.grad(lambda v: jnp.linalg.norm(v))(jnp.zeros(2)))).all()
    assert not np.isfinite(np.asarray(jax.grad(lambda v: jnp.sqrt(jnp.maximum(v, 0.0)))(0.0)))


def test_rotvec_quaternion_derivative_at_rest():
    for v in (jnp.zeros(3), jnp.array([1e-3, -2e-3, 0.5e-3]), jnp.array([0.3, -0.2, 0.1])):
        jac = np.asarray(jax.jacfwd(rotation.quat_from_rotvec)(v))
        assert np.all(np.isfinite(jac))
        h = 1e-3
        fd = np.stack(
            [
                (
                    np.asarray(rotation.quat_from_rotvec(v.at[i].add(h)))
                    - np.asarray(rotation.quat_from_rotvec(v.at[i].add(-h)))
                )
                / (2 * h)
                for i in range(3)
            ],
            1,
        )
        np.testing.assert_allclose(jac, fd, atol=2e-4)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(rotation.quat_from_rotvec)(jnp.zeros(3)))[1:], 0.5 * np.eye(3))


def test_level_tilt_has_a_derivative():
    for x in (1.0, -1.0, 1.0000001, 0.3):
        assert float(loop._safe_arccos(jnp.float32(x))) == pytest.approx(float(jnp.arccos(jnp.clip(x, -1.0, 1.0))))
        assert np.isfinite(float(jax.grad(loop._safe_arccos)(jnp.float32(x))))


def test_inactive_sensor_with_an_infinite_measurement_has_finite_gradients():
    cfg = inertial.EstimationConfig()
    st = inertial.ins_init(cfg, jnp.array([1.0, 2.0, 3.0]))
    h = jnp.zeros((1, inertial.N_STATES)).at[0, 0].set(1.0)

    def loss(r_m, z, active):
        out = inertial._gated(cfg, st, 1, jnp.array([z]), h, jnp.array([[r_m**2]]), active)
        return jnp.sum(out.x) + jnp.sum(out.P)

    g_off = jax.grad(loss)(0.05, jnp.inf, False)
    assert np.isfinite(float(g_off)) and float(g_off) == 0.0  # skipped: the update does not depend on R
    g_on = jax.grad(loss)(0.05, 1.2, True)
    assert np.isfinite(float(g_on)) and float(g_on) != 0.0
    out = inertial._gated(cfg, st, 1, jnp.array([jnp.inf]), h, jnp.array([[0.05**2]]), False)
    np.testing.assert_array_equal(np.asarray(out.x), np.asarray(st.x))
