"""Localisation pieces on hand-made points: clustering, the pooled revisit refinement."""

import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.perception import localise


def test_cluster_weighted_mean_and_weight():
    pts = jnp.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    w = jnp.array([1.0, 3.0, 0.5, 0.0])  # the last point is no detection
    f, conf, votes, mask, wsum = localise.cluster(pts, w, 2.0, 3, 1.0)
    np.testing.assert_allclose(f[0], [0.225, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(f[1], [5.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(mask, [True, True, False])
    np.testing.assert_allclose(wsum, [4.0, 0.5, 0.0])
    np.testing.assert_allclose(conf[:2], [3.0, 0.5])
    np.testing.assert_array_equal(votes[:2], [2, 1])


def test_refine_pools_revisit_with_inspection():
    cfg = localise.LocaliseConfig()
    faults = jnp.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    fmask = jnp.array([True, True, False])
    fweight = jnp.array([2.0, 1.0, 0.0])
    # Fault 0 gets one near revisit point (weight 2) and one beyond refine_radius_m; fault 1 gets a
    # point owned by fault 0 only (so it stays); the masked fault never moves.
    pts = jnp.array([[0.6, 0.0, 0.0], [0.0, 3.0, 0.0], [5.5, 0.0, 0.0], [0.1, 0.0, 0.0]])
    w = jnp.array([2.0, 1.0, 1.0, 1.0])
    owner = jnp.array([0, 0, 0, 2])
    out = np.asarray(localise.refine(cfg, faults, fmask, fweight, pts, w, owner))
    np.testing.assert_allclose(out[0], [(2 * 0.0 + 2 * 0.6) / 4, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(out[1], [5.0, 0.0, 0.0])
    np.testing.assert_allclose(out[2], [0.0, 0.0, 0.0])


@pytest.mark.parametrize("m", localise.METHODS)
def test_other_method(m):
    o = localise.other_method(m)
    assert o in localise.METHODS and o != m
