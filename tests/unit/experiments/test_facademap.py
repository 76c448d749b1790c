"""Facade maps: the data of one small synthetic world, its PNG, and the MissionOutput convenience."""

import math
from types import SimpleNamespace

import jax
import numpy as np
from buildings import fixed_building
from PIL import Image

from uavjax.core.config import broadcast
from uavjax.experiments import facademap
from uavjax.mission import settings
from uavjax.world import scene as sc

HFOV = math.pi / 2
VFOV = 2 * math.atan(math.tan(HFOV / 2) * 480 / 640)
GRID_M, MAX_GSD_M = 0.5, 0.025  # the mission's defaults, so the convenience call reuses the compiled grid


def _world():
    """An L building (16 x 12 x 8 m, 4 cracks); captures 4 m off walls 0-2 only, facing them; faults
    near three cracks and one far off the building."""
    scn = jax.device_get(
        jax.jit(sc.sample_scene, static_argnums=1)(
            jax.random.PRNGKey(5), fixed_building("L", 16.0, 12.0, 8.0, n_cracks=4)
        )
    )
    xy = np.asarray(scn.fp_xy_w)[np.asarray(scn.fp_mask)]
    pos, yaw = [], []
    for a, b in list(zip(xy, np.roll(xy, -1, axis=0), strict=True))[:3]:
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([t[1], -t[0]])
        for s in np.arange(1.0, np.linalg.norm(b - a), 3.0):
            for z in (2.0, 5.5):
                pos.append([*(a + s * t + 4.0 * n), z])
                yaw.append(math.atan2(-n[1], -n[0]))
    faults = np.concatenate([np.asarray(scn.crack_center_w)[:3] + [0.3, -0.2, 0.1], [[30.0, 30.0, 20.0], [0, 0, 0]]])
    fault_mask = np.array([True, True, True, True, False])
    return scn, np.asarray(pos), np.asarray(yaw), faults, fault_mask


def _check_png(path, min_w=600, min_h=200):
    assert path.exists()
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        w, h = im.size
    assert min_w <= w <= 4000 and min_h <= h <= 2000, (w, h)
    assert path.stat().st_size > 10_000


def test_facade_map_data_and_png(tmp_path):
    scn, pos, yaw, faults, fault_mask = _world()
    mask = np.ones(len(pos), bool)
    fm = facademap.facade_map(scn, pos, yaw, mask, HFOV, VFOV, 0.0, 640, GRID_M, MAX_GSD_M, faults, fault_mask)

    # The grid: 56 m of wall x 8 m, every cell once, in the unrolled frame.
    n = fm["n_cols"] * fm["n_rows"]
    assert fm["n_rows"] == 16 and len(fm["cell_gsd_m"]) == n
    start, length, height = fm["wall_start_m"], fm["wall_length_m"], fm["height_m"]
    np.testing.assert_allclose(length.sum(), 2 * (16 + 12), rtol=1e-5)
    np.testing.assert_allclose(fm["cell_area_m2"].sum(), 56 * 8, rtol=1e-5)
    wall = fm["cell_wall"]
    assert (fm["cell_u_m"] > start[wall]).all() and (fm["cell_u_m"] < start[wall] + length[wall]).all()
    # Walls 0-2 imaged, the rest not: finite GSDs only there; some cells covered, some too coarse.
    gsd = fm["cell_gsd_m"]
    assert np.isinf(gsd[wall >= 4]).all() and np.isfinite(gsd[wall == 0]).all()
    assert (gsd <= MAX_GSD_M).any() and (np.isfinite(gsd) & (gsd > MAX_GSD_M)).any()
    area = fm["cell_area_m2"]
    np.testing.assert_allclose(fm["coverage"], area[gsd <= MAX_GSD_M].sum() / area.sum())
    assert 0.2 < fm["coverage"] < 0.7

    # Cracks and faults land on their walls, inside the walls' extents.
    cu, cz = fm["crack_uz_m"][..., 0], fm["crack_uz_m"][..., 1]
    cw = fm["crack_wall"][:, None].repeat(cu.shape[1], axis=1)
    on = np.isfinite(cu)
    assert on.sum() > 20 and np.array_equal(on, np.isfinite(cz))
    assert (cu[on] >= start[cw[on]]).all() and (cu[on] <= start[cw[on]] + length[cw[on]]).all()
    assert (cz[on] >= 0).all() and (cz[on] <= height).all()
    centre = fm["crack_center_uz_m"]
    assert centre.shape == (4, 2)
    cwall = fm["crack_wall"]
    assert (centre[:, 0] > start[cwall]).all() and (centre[:, 0] < start[cwall] + length[cwall]).all()
    fu, fz, fw = fm["fault_uz_m"][:, 0], fm["fault_uz_m"][:, 1], fm["fault_wall"]
    assert len(fu) == 4  # the masked-off fault is left out
    assert (fu >= start[fw]).all() and (fu <= start[fw] + length[fw]).all()
    assert (fz >= 0).all() and (fz <= height).all()
    # A fault next to a crack maps next to it (0.3 / 0.2 m off in x / y, 0.1 m in z).
    np.testing.assert_array_less(np.linalg.norm(fm["fault_uz_m"][:3] - centre[:3], axis=1), 0.45)
    np.testing.assert_array_less(fm["fault_offset_m"][:3], 0.45)
    assert fm["fault_offset_m"][3] > 10 and fz[3] == height

    _check_png(facademap.write_facade_map(tmp_path / "maps" / "world0.png", fm))


def test_facade_map_for_world(tmp_path, monkeypatch):
    """From a batched mission output on the host (only the fields the map reads), world 1 of 2."""
    scn, pos, yaw, faults, fault_mask = _world()
    cfg = settings.Config()
    params = broadcast(cfg, 2)
    stack = lambda *x: np.stack(x)  # noqa: E731
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
    caps1 = SimpleNamespace(
        true_pos_w=stack(pos, pos),
        true_quat=stack(quat, quat),
        mask=stack(np.ones(len(pos), bool), np.zeros(len(pos), bool)),
    )
    out = SimpleNamespace(
        scenes=jax.tree_util.tree_map(stack, scn, scn),
        caps1=caps1,
        faults=stack(faults, faults),
        fault_mask=stack(fault_mask, fault_mask),
        faults_refined=stack(faults, faults + [0.0, 0.0, 0.5]),
        # After the revisit world 0 no longer reports its first fault (confirmation dropped it).
        fault_mask_revisit=stack(fault_mask & (np.arange(len(fault_mask)) != 0), fault_mask),
    )
    drawn = []
    draw = facademap.facade_map
    monkeypatch.setattr(facademap, "facade_map", lambda *a: drawn.append(np.asarray(a[-1])) or draw(*a))
    path = facademap.facade_map_for_world(tmp_path / "w1.png", cfg, params, out, 0)
    _check_png(path)
    # The refined faults are drawn with the after-revisit mask.
    np.testing.assert_array_equal(drawn[0], out.fault_mask_revisit[0])
    path = facademap.facade_map_for_world(tmp_path / "w1.png", cfg, params, out, 1)  # no captures: all grey
    _check_png(path, min_h=150)

    # The world's config from another index than its output (the recording's picks): params_at.
    gsd = np.array([0.002, 0.004], np.float32)
    params = params.replace(mission=params.mission.replace(coverage_max_gsd_m=gsd))
    seen = []
    monkeypatch.setattr(facademap, "facade_map", lambda *a: seen.append(a[9]) or draw(*a))
    facademap.facade_map_for_world(tmp_path / "w0.png", cfg, params, out, 0, params_at=1)
    facademap.facade_map_for_world(tmp_path / "w0.png", cfg, params, out, 0)
    assert seen == [float(gsd[1]), float(gsd[0])]
