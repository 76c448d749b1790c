"""Localisation pieces on hand-made points: clustering, the pooled revisit refinement."""

import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.perception import localise


def test_cluster_weighted_mean_and_weight():
    pts = jnp.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    w = jnp.array([1.0, 3.0, 0.5, 0.0])  # the last point is no detection
    f, conf, votes, mask, wsum, dropped = localise.cluster(pts, w, 2.0, 3, 1.0)
    assert int(dropped) == 0
    np.testing.assert_allclose(f[0], [0.225, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(f[1], [5.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(mask, [True, True, False])
    np.testing.assert_allclose(wsum, [4.0, 0.5, 0.0])
    np.testing.assert_allclose(conf[:2], [3.0, 0.5])
    np.testing.assert_array_equal(votes[:2], [2, 1])


def test_cluster_keeps_the_best_supported_when_slots_run_out():
    # Five single-tile false alarms (probability 0.99) found before two cracks seen by 3 and 4
    # tiles (0.9 each): with 2 slots the cracks win on summed weight, in discovery order.
    lone = [[10.0 * i, 50.0, 0.0] for i in range(5)]
    crack_a = [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.2, 0.0]]
    crack_b = [[20.0, 0.0, 0.0], [20.2, 0.0, 0.0], [20.0, 0.2, 0.0], [20.1, 0.1, 0.0]]
    pts = jnp.array(lone + crack_a + crack_b)
    w = jnp.array([0.99] * 5 + [0.9] * 7)
    f, conf, votes, mask, wsum, dropped = localise.cluster(pts, w, 1.0, 2, 1.0)
    assert bool(mask.all()) and int(dropped) == 5
    np.testing.assert_array_equal(votes, [3, 4])
    np.testing.assert_allclose(f[:, 0], [0.2 / 3, 20.075], atol=1e-5)
    # With slots for all, every cluster is kept in the order leader clustering found it.
    f7, _, votes7, mask7, _, dropped7 = localise.cluster(pts, w, 1.0, 7, 1.0)
    assert bool(mask7.all()) and int(dropped7) == 0
    np.testing.assert_array_equal(votes7, [1, 1, 1, 1, 1, 3, 4])
    # Clusters short of min_votes take no slot: the two cracks fill 2 of 3, the third is empty.
    _, _, votes3, mask3, _, dropped3 = localise.cluster(pts, w, 1.0, 3, 2.0)
    np.testing.assert_array_equal(mask3, [True, True, False])
    np.testing.assert_array_equal(votes3[:2], [3, 4])
    assert int(dropped3) == 0
    # More qualifying clusters than candidates: the leftover points are counted too.
    _, _, _, _, _, dropped_c = localise.cluster(pts, w, 1.0, 2, 1.0, n_candidates=4)
    assert int(dropped_c) == 2 + 1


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
    # Near revisit detections per fault: the far point, the other fault's points and zero weights do not count.
    votes = localise.near_votes(faults, pts, w.at[3].set(0.0), owner, cfg.refine_radius_m)
    np.testing.assert_array_equal(np.asarray(votes), [1, 0, 0])


def test_confirmed_drops_revisited_faults_without_close_up_detections():
    fmask = np.array([True, True, True, False])
    revisited = np.array([True, True, False, True])
    votes = np.array([2, 0, 0, 5])
    # Off (0 votes needed): the inspection's faults as they were.
    np.testing.assert_array_equal(np.asarray(localise.confirmed(0.0, fmask, revisited, votes)), fmask)
    # One vote needed: the revisited fault without one goes, the one not viewed stays, masked stays masked.
    np.testing.assert_array_equal(
        np.asarray(localise.confirmed(1.0, fmask, revisited, votes)), [True, False, True, False]
    )
    np.testing.assert_array_equal(
        np.asarray(localise.confirmed(3.0, fmask, revisited, votes)), [False, False, True, False]
    )


def test_confirm_radius_defaults_to_the_refine_radius():
    cfg = localise.LocaliseConfig(refine_radius_m=1.0)
    assert float(localise.confirm_radius(cfg)) == 1.0
    assert float(localise.confirm_radius(cfg.replace(confirm_radius_m=50.0))) == 50.0
    # A wider radius counts a revisit tile that the refine radius leaves out.
    faults = jnp.array([[0.0, 0.0, 0.0]])
    pts, w, owner = jnp.array([[3.0, 0.0, 0.0]]), jnp.array([0.99]), jnp.array([0])
    per_world = cfg.replace(confirm_radius_m=jnp.array([-1.0, 5.0]))
    got = [int(localise.near_votes(faults, pts, w, owner, r)[0]) for r in localise.confirm_radius(per_world)]
    assert got == [0, 1]


@pytest.mark.parametrize("m", localise.METHODS)
def test_other_method(m):
    o = localise.other_method(m)
    assert o in localise.METHODS and o != m


def test_rule_sentinels_resolve_to_the_weights_rule_and_explicit_values_stay():
    cfg = localise.LocaliseConfig()
    # The defaults defer to the weights.
    assert float(cfg.threshold) < 0 and float(cfg.min_votes) == 0 and float(cfg.min_captures) == 0
    got = localise.resolve_rule(cfg, (0.97, 3.0, 2.0))
    assert float(got.threshold) == pytest.approx(0.97) and float(got.min_votes) == 3.0
    assert float(got.min_captures) == 2.0
    # Per-world arrays: a swept explicit value is kept where given, the sentinel resolved elsewhere.
    per_world = cfg.replace(threshold=jnp.array([-1.0, 0.5, 0.0]), min_votes=jnp.array([0.0, 2.0, 1.0]))
    got = localise.resolve_rule(per_world, (0.97, 3.0, 2.0))
    np.testing.assert_allclose(got.threshold, [0.97, 0.5, 0.0])
    np.testing.assert_allclose(got.min_votes, [3.0, 2.0, 1.0])


def test_capture_support_counts_distinct_captures():
    # Two captures of 3 points each (rows 0-2 and 3-5). Cluster A at x = 0: rows 0 and 1, both
    # from capture 0. Cluster B at x = 5: row 2 (capture 0) and rows 3, 4 (capture 1). Row 5: none.
    pts = jnp.array([[0.0, 0, 0], [0.1, 0, 0], [5.0, 0.1, 0], [5.05, 0, 0], [5.0, 0, 0], [9.0, 0, 0]])
    w = jnp.array([0.9, 0.9, 0.8, 0.8, 0.95, 0.0])
    args = (pts, w, 1.0, 4)

    def kept(min_votes, min_captures):
        _, _, votes, mask, _, _ = localise.cluster(*args, min_votes, min_captures=min_captures, points_per_capture=3)
        return sorted(np.asarray(votes)[np.asarray(mask)].tolist())

    assert kept(1.0, 1.0) == [2, 3]
    assert kept(1.0, 2.0) == [3]  # A's two tiles come from one capture
    assert kept(3.0, 1.0) == [3]
    assert kept(1.0, 3.0) == []
