"""coverage.best_gsd: the sharpest GSD per wall cell vs a hand-computed capture and vs coverage()."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from buildings import fixed_building

from uavjax.mission import coverage
from uavjax.world import scene as sc

SIZES = dict(max_points=2048, max_columns=256)  # the 0.5 m grids of these buildings fit
_best = jax.jit(functools.partial(coverage.best_gsd, **SIZES))
_cov = jax.jit(functools.partial(coverage.coverage, **SIZES, unreachable=False, return_grid=True))
_scene = jax.jit(sc.sample_scene, static_argnums=1)

HFOV, VFOV, WIDTH_PX, GRID_M = math.radians(60.0), math.radians(40.0), 640.0, 0.5
PIX = 2 * math.tan(HFOV / 2) / WIDTH_PX


def _box_scene(shape, lx, ly, h):
    return jax.device_get(_scene(jax.random.PRNGKey(11), fixed_building(shape, lx, ly, h)))


def test_single_head_on_capture_by_hand():
    scn = _box_scene("rect", 12.0, 8.0, 6.0)  # x in [-6, 6], y in [-4, 4]; wall 0 is y = -4 (normal -y)
    dist = 3.0
    cam = np.array([0.25, -4.0 - dist, 2.75])  # straight in front of the cell centred at (0.25, -4, 2.75)
    out = jax.device_get(
        _best(scn, cam[None], np.array([math.pi / 2]), np.ones(1, bool), HFOV, VFOV, 0.0, WIDTH_PX, GRID_M)
    )
    grid, gsd = out["grid"], out["gsd_m"]
    assert not grid["overflow"]
    p = np.asarray(grid["point_w"], np.float64)
    on_front = grid["mask"] & (grid["col_wall"][grid["column"]] == 0)

    ahead = on_front & np.all(np.abs(p - [0.25, -4.0, 2.75]) < 1e-4, axis=1)
    assert ahead.sum() == 1
    np.testing.assert_allclose(gsd[ahead], dist * PIX, rtol=1e-6)

    # Every cell of the front wall: GSD = range * pix / cos(incidence) inside the frustum, else inf.
    # (The frustum's edges, x +- 1.73 m and z +- 1.09 m off the camera axis, fall between cell centres.)
    r = p - cam
    rng = np.linalg.norm(r, axis=1)
    cos_inc = r[:, 1] / rng
    inside = (
        on_front & (np.abs(r[:, 0]) <= r[:, 1] * math.tan(HFOV / 2)) & (np.abs(r[:, 2]) <= r[:, 1] * math.tan(VFOV / 2))
    )
    assert inside.sum() == 7 * 5
    np.testing.assert_allclose(gsd[inside], rng[inside] * PIX / cos_inc[inside], rtol=1e-5)
    corner = inside & np.all(np.abs(p - [1.75, -4.0, 3.75]) < 1e-4, axis=1)  # 1.5 m right, 1 m up
    rng_c = math.sqrt(1.5**2 + dist**2 + 1.0**2)
    np.testing.assert_allclose(gsd[corner], rng_c * PIX / (dist / rng_c), rtol=1e-5)
    # Out of the frustum, on the walls facing away (side walls, the back y = +4) and padding: inf.
    assert np.isinf(gsd[~inside]).all()


def _ring_captures(scn, standoff_m, heights_m, yaw_jitter_rad, seed):
    """Captures every 2.5 m around the footprint at ``standoff_m`` off each wall, facing it (+ jitter)."""
    xy = np.asarray(scn.fp_xy_w)[np.asarray(scn.fp_mask)]
    rng = np.random.default_rng(seed)
    pos, yaw = [], []
    for a, b in zip(xy, np.roll(xy, -1, axis=0), strict=True):
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([t[1], -t[0]])
        for s in np.arange(1.0, np.linalg.norm(b - a), 2.5):
            for z in heights_m:
                pos.append([*(a + s * t + standoff_m * n), z])
                yaw.append(math.atan2(-n[1], -n[0]) + rng.uniform(-yaw_jitter_rad, yaw_jitter_rad))
    return np.asarray(pos, np.float32), np.asarray(yaw, np.float32)


def test_threshold_reproduces_coverage_seen():
    """``best_gsd <= max_gsd`` is coverage()'s ``seen``, occlusion by the L's arm included."""
    scn = _box_scene("L", 16.0, 12.0, 5.0)
    pos, yaw = _ring_captures(scn, 3.0, (1.5, 4.0), 0.5, seed=0)
    mask = np.arange(len(pos)) % 5 != 3  # some slots unused
    pitch = 0.15
    out = jax.device_get(_best(scn, pos, yaw, mask, HFOV, VFOV, pitch, WIDTH_PX, GRID_M))
    gsd, valid = out["gsd_m"], out["grid"]["mask"]
    # The set-up exercises the occlusion test: without the boxes more cells are visible.
    see_through = jax.device_get(
        _best(scn.replace(box_mask=np.zeros_like(scn.box_mask)), pos, yaw, mask, HFOV, VFOV, pitch, WIDTH_PX, GRID_M)
    )["gsd_m"]
    assert (np.isfinite(see_through) & ~np.isfinite(gsd)).sum() > 10
    assert 0 < np.isfinite(gsd).sum() < valid.sum()
    for max_gsd in (0.006, 0.009, 0.012, 1e3):  # 1e3: every visible cell, so the visibility tests agree too
        seen = jax.device_get(_cov(scn, pos, yaw, mask, HFOV, VFOV, pitch, max_gsd, GRID_M, WIDTH_PX))["seen"]
        np.testing.assert_array_equal(gsd <= max_gsd, seen)
        if max_gsd < 1.0:
            assert 0 < seen.sum() < np.isfinite(gsd).sum(), max_gsd  # the limit splits the visible cells
    # vmap over worlds: the same per world.
    both = jax.tree_util.tree_map(lambda *x: jnp.stack(x), scn, scn)
    batched = jax.jit(jax.vmap(functools.partial(coverage.best_gsd, **SIZES), in_axes=(0, 0, 0, 0) + (None,) * 5))
    gsd2 = jax.device_get(
        batched(
            both,
            np.stack([pos, pos]),
            np.stack([yaw, yaw]),
            np.stack([mask, ~mask]),
            HFOV,
            VFOV,
            pitch,
            WIDTH_PX,
            GRID_M,
        )
    )["gsd_m"]
    np.testing.assert_array_equal(gsd2[0], gsd)
    gsd_rest = jax.device_get(_best(scn, pos, yaw, ~mask, HFOV, VFOV, pitch, WIDTH_PX, GRID_M))["gsd_m"]
    np.testing.assert_array_equal(gsd2[1], gsd_rest)
