"""Laser scanner: ray casting vs independent ray-box / ray-cylinder maths and MuJoCo's C mj_ray."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from uavjax.core.config import ConfigError, from_dict
from uavjax.sensing import lidar
from uavjax.vehicle import airframe
from uavjax.world.scene import SceneConfig, sample_scene

# ----------------------------------------------------------------------------- references (float64 numpy)


def ray_aabb(o, d, center, half):
    """Slab method: first t >= 0 where the ray o + t d enters the box (inf if it misses)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (center - half - o) / d
        t2 = (center + half - o) / d
    t_near = np.nanmax(np.minimum(t1, t2))
    t_far = np.nanmin(np.maximum(t1, t2))
    if t_far < max(t_near, 0.0):
        return np.inf
    return t_near if t_near >= 0 else t_far


def ray_vertical_cylinder(o, d, center, radius, half_h):
    """Side and caps of a z-axis cylinder by the quadratic (inf if missed)."""
    best = np.inf
    p = o - center
    a = d[0] ** 2 + d[1] ** 2
    if a > 1e-15:
        b = 2 * (p[0] * d[0] + p[1] * d[1])
        c = p[0] ** 2 + p[1] ** 2 - radius**2
        disc = b * b - 4 * a * c
        if disc >= 0:
            for t in ((-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a)):
                if t >= 0 and abs(p[2] + t * d[2]) <= half_h:
                    best = min(best, t)
    if abs(d[2]) > 1e-15:
        for zc in (half_h, -half_h):
            t = (zc - p[2]) / d[2]
            if t >= 0 and (p[0] + t * d[0]) ** 2 + (p[1] + t * d[1]) ** 2 <= radius**2:
                best = min(best, t)
    return best


# ----------------------------------------------------------------------------- helpers


def _world(seed, n_boxes=3, n_cyls=3):
    """A scene with its building plus random obstacle boxes and cylinders, and its single-world model."""
    cfg = SceneConfig(n_obstacle_boxes=n_boxes, n_obstacle_cyls=n_cyls, length_m=(8.0, 14.0), width_m=(8.0, 14.0))
    scene = sample_scene(jax.random.key(seed), cfg)
    rng = np.random.default_rng(seed)
    scene = scene.replace(
        obs_box_center_w=jnp.asarray(rng.uniform([-18, -18, 0.5], [18, 18, 4.0], (n_boxes, 3)), jnp.float32),
        obs_box_half_m=jnp.asarray(rng.uniform([0.1, 0.1, 0.2], [1.5, 1.5, 3.0], (n_boxes, 3)), jnp.float32),
        obs_box_mask=jnp.ones(n_boxes, bool),
        obs_cyl_center_w=jnp.asarray(rng.uniform([-18, -18, 1.0], [18, 18, 4.0], (n_cyls, 3)), jnp.float32),
        obs_cyl_radius_m=jnp.asarray(rng.uniform(0.1, 1.0, n_cyls), jnp.float32),
        obs_cyl_half_h_m=jnp.asarray(rng.uniform(0.5, 4.0, n_cyls), jnp.float32),
        obs_cyl_mask=jnp.ones(n_cyls, bool),
    )
    m, mx = airframe.build_model(n_boxes, n_cyls, 0.002)
    mxb, axes = airframe.world_models(mx, jax.tree_util.tree_map(lambda x: x[None], scene))
    mx1 = jax.tree_util.tree_map(lambda x, a: x[0] if a == 0 else x, mxb, axes)
    return scene, m, mx1


def _geoms_np(scene):
    """(kind, centre, size) of every building box, obstacle box and obstacle cylinder."""
    out = []
    for c, h, ok in zip(
        np.asarray(scene.box_center_w), np.asarray(scene.box_half_m), np.asarray(scene.box_mask), strict=True
    ):
        if ok:
            out.append(("box", c.astype(np.float64), h.astype(np.float64)))
    for c, h in zip(np.asarray(scene.obs_box_center_w), np.asarray(scene.obs_box_half_m), strict=True):
        out.append(("box", c.astype(np.float64), h.astype(np.float64)))
    for c, r, hh in zip(
        np.asarray(scene.obs_cyl_center_w),
        np.asarray(scene.obs_cyl_radius_m),
        np.asarray(scene.obs_cyl_half_h_m),
        strict=True,
    ):
        out.append(("cyl", c.astype(np.float64), (float(r), float(hh))))
    return out


def _inside(p, geoms, margin=0.05):
    for kind, c, s in geoms:
        if kind == "box" and np.all(np.abs(p - c) < s + margin):
            return True
        if kind == "cyl" and np.hypot(*(p[:2] - c[:2])) < s[0] + margin and abs(p[2] - c[2]) < s[1] + margin:
            return True
    return False


def _data_at(mx, pos):
    d = mjx.make_data(mx)
    d = d.replace(qpos=d.qpos.at[0:3].set(jnp.asarray(pos, jnp.float32)))
    return jax.jit(mjx.kinematics)(mx, d)


# ----------------------------------------------------------------------------- config


def test_default_beams_and_config_errors():
    cfg = lidar.LidarConfig()
    a = np.rad2deg(np.asarray(lidar.beam_angles(cfg)))
    assert cfg.n_beams == 271 and a.shape == (271,)
    np.testing.assert_allclose(a[[0, 135, -1]], [-135.0, 0.0, 135.0], atol=1e-4)
    np.testing.assert_allclose(np.diff(a), 1.0, atol=1e-4)
    with pytest.raises(ConfigError, match="lidar.resolution_deg"):
        from_dict(lidar.LidarConfig, {"resolution_deg": 7.0}, "lidar")
    with pytest.raises(ConfigError, match="lidar.fov_max_deg"):
        from_dict(lidar.LidarConfig, {"fov_min_deg": 10.0, "fov_max_deg": -10.0}, "lidar")
    with pytest.raises(ConfigError, match="lidar.max_range_m"):
        from_dict(lidar.LidarConfig, {"min_range_m": 5.0, "max_range_m": 2.0}, "lidar")
    with pytest.raises(ConfigError, match="lidar.dropout_prob"):
        from_dict(lidar.LidarConfig, {"dropout_prob": 1.5}, "lidar")
    with pytest.raises(ConfigError, match="lidar.rate_hz"):
        lidar.ticks_per_scan(cfg, 25.0)
    assert lidar.ticks_per_scan(cfg, 50.0) == 5


def test_body_exclude_must_be_python_int():
    _, m, mx = _world(0)
    d = _data_at(mx, [30.0, 30.0, 2.0])
    with pytest.raises(ConfigError, match="body_exclude"):
        lidar.cast_rays(mx, d, jnp.zeros(3), jnp.array([[1.0, 0.0, 0.0]]), jnp.array(1))
    with pytest.raises(ConfigError, match="body_exclude"):
        lidar.cast_rays(mx, d, jnp.zeros(3), jnp.array([[1.0, 0.0, 0.0]]), 1.0)


# ----------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("seed", [0, 1])
def test_scan_matches_analytic_ray_box_and_ray_cylinder(seed):
    """Random poses among the building, obstacle boxes and cylinders: every beam's range equals
    the nearest slab-method / quadratic hit computed here in float64 (max range where none)."""
    scene, m, mx = _world(seed)
    geoms = _geoms_np(scene)
    cfg = lidar.LidarConfig(resolution_deg=2.0, max_range_m=30.0)
    body = airframe.quad_body_id(m)
    angles = np.asarray(lidar.beam_angles(cfg), np.float64)
    rng = np.random.default_rng(100 + seed)
    poses = []
    while len(poses) < 24:
        p = np.array([rng.uniform(-22, 22), rng.uniform(-22, 22), rng.uniform(0.5, 5.0)])
        if not _inside(p, geoms):
            poses.append((p, rng.uniform(-np.pi, np.pi)))
    scan = jax.jit(lambda d, p, y: lidar.true_ranges(cfg, mx, d, p, y, body))
    n_cyl_hits = n_box_hits = 0
    first_cyl = airframe.FIRST_BOX_GEOM + 3 + 3
    for p, yaw in poses:
        d = _data_at(mx, p)
        got, gid = scan(d, jnp.asarray(p, jnp.float32), jnp.float32(yaw))
        got, gid = np.asarray(got, np.float64), np.asarray(gid)
        for k, a in enumerate(angles):
            o = p
            v = np.array([np.cos(a + yaw), np.sin(a + yaw), 0.0])
            ts = [ray_aabb(o, v, c, s) if kind == "box" else ray_vertical_cylinder(o, v, c, *s) for kind, c, s in geoms]
            ref = min(min(ts), cfg.max_range_m)
            assert abs(got[k] - ref) < 2e-3, (p, yaw, a, got[k], ref)
            srt = np.sort(ts)
            if ref < cfg.max_range_m and srt[1] - srt[0] > 1e-2:
                n_cyl_hits += gid[k] >= first_cyl
                n_box_hits += airframe.FIRST_BOX_GEOM <= gid[k] < first_cyl
    assert n_cyl_hits > 20 and n_box_hits > 100  # both kinds of geometry were exercised


def test_cylinders_match_mujoco_mj_ray_in_3d():
    """Tilted cylinders (and a box, a sphere) hit by random 3-D rays: ``cast_rays`` (mjx.ray +
    analytic cylinders) against MuJoCo's C ``mj_ray``, which handles cylinders natively."""
    xml = """<mujoco><asset><material name="m" rgba="1 1 1 1"/></asset><worldbody>
      <geom type="plane" size="0 0 1" material="m"/>
      <geom type="cylinder" pos="2 0 1.5" size="0.4 1.0" euler="30 40 0" material="m"/>
      <geom type="cylinder" pos="-2 1 2" size="0.7 0.3" euler="90 0 20" material="m"/>
      <geom type="cylinder" pos="0 -2.5 1" size="0.2 0.8" material="m"/>
      <geom type="box" pos="0 3 1" size="0.5 0.4 0.9" euler="0 0 35" material="m"/>
      <geom type="sphere" pos="-1 -1 2.5" size="0.5" material="m"/>
      <body name="probe" pos="0 0 1.5"><freejoint/><geom type="sphere" size="0.05" material="m"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    mx = mjx.put_model(m)
    d = mjx.kinematics(mx, mjx.make_data(mx))
    dc = mujoco.MjData(m)
    mujoco.mj_forward(m, dc)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "probe")
    rng = np.random.default_rng(7)
    cast = jax.jit(lambda p, v: lidar.cast_rays(mx, d, p, v, body))
    gid = np.zeros(1, np.int32)
    n_cyl = 0
    for _ in range(12):
        p = np.array([0.0, 0.0, 1.5]) + rng.normal(0, 0.3, 3)
        dirs = rng.normal(size=(64, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        got, g = cast(jnp.asarray(p, jnp.float32), jnp.asarray(dirs, jnp.float32))
        for k in range(64):
            ref = mujoco.mj_ray(m, dc, p, dirs[k], None, 1, body, gid)
            ref = np.inf if ref < 0 else ref
            if np.isinf(ref):
                assert np.isinf(got[k])
            else:
                assert abs(float(got[k]) - ref) < 1e-3 * max(1.0, ref), (p, dirs[k], float(got[k]), ref)  # f32
                assert int(g[k]) == int(gid[0])
                n_cyl += m.geom_type[gid[0]] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert n_cyl > 30


def test_body_exclude_hides_the_drone_itself():
    _, m, mx = _world(0)
    d = _data_at(mx, [30.0, 30.0, 2.0])  # far from everything
    cfg = lidar.LidarConfig()
    pos = jnp.array([30.0, 30.0, 2.0])
    own, g_own = jax.jit(lambda d: lidar.true_ranges(cfg, mx, d, pos, 0.0, -1))(d)
    excl, _ = jax.jit(lambda d: lidar.true_ranges(cfg, mx, d, pos, 0.0, airframe.quad_body_id(m)))(d)
    assert np.all(np.asarray(excl) == cfg.max_range_m)
    assert np.all(np.asarray(own) <= airframe.COLLISION_RADIUS_M + 1e-4)  # its own geoms, from inside
    assert np.all(m.geom_bodyid[np.asarray(g_own)] == airframe.quad_body_id(m))


# ----------------------------------------------------------------------------- range model


def test_noise_dropout_and_clamping():
    scene, m, mx = _world(3, n_boxes=1, n_cyls=1)
    body = airframe.quad_body_id(m)
    # A pose 3 m in front of a big obstacle box (moved here), everything else far away.
    scene_box = np.array([40.0, 40.0, 2.0])
    mx = mx.tree_replace(
        {
            "geom_pos": mx.geom_pos.at[airframe.FIRST_BOX_GEOM + 3].set(jnp.asarray(scene_box, jnp.float32)),
            "geom_size": mx.geom_size.at[airframe.FIRST_BOX_GEOM + 3].set(jnp.array([1.0, 20.0, 5.0])),
        }
    )
    pos = jnp.array([36.0, 40.0, 2.0])
    d = _data_at(mx, pos)
    sigma, p_drop = 0.05, 0.3
    cfg = lidar.LidarConfig(range_sigma_m=sigma, dropout_prob=p_drop, max_range_m=25.0)
    clean, geom = jax.jit(lambda d: lidar.true_ranges(cfg, mx, d, pos, 0.0, body))(d)
    hit = np.asarray(geom) >= 0
    assert hit.sum() > 100
    keys = jax.random.split(jax.random.key(0), 20)
    noisy = np.asarray(jax.jit(jax.vmap(lambda k: lidar.scan(cfg, mx, d, pos, 0.0, k, body)))(keys))
    dropped = noisy[:, hit] == cfg.max_range_m
    n = dropped.size
    assert abs(dropped.mean() - p_drop) < 4 * np.sqrt(p_drop * (1 - p_drop) / n)
    err = (noisy - np.asarray(clean)[None])[:, hit][~dropped]
    assert abs(err.mean()) < 4 * sigma / np.sqrt(err.size)
    assert abs(err.std() / sigma - 1) < 0.06
    assert np.all(noisy[:, ~hit] == cfg.max_range_m)  # no return reads max range
    # Returns nearer than min_range_m clamp to it.
    cfg_near = lidar.LidarConfig(min_range_m=3.5, range_sigma_m=0.0)
    near = jax.jit(lambda k: lidar.scan(cfg_near, mx, d, pos, 0.0, k, body))(keys[0])
    front = np.abs(np.asarray(lidar.beam_angles(cfg))) < 0.2
    np.testing.assert_allclose(np.asarray(near)[front], 3.5)
