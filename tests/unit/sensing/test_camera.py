"""Camera and wall renderer: geometry against analytic references, cracks where they project."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uavjax.core.config import ConfigError, from_dict
from uavjax.core.geometry import wall_frames
from uavjax.sensing import camera
from uavjax.world import facade
from uavjax.world.scene import SceneConfig, sample_scene

W, H = 64, 48
CFG_CLEAN = camera.CameraConfig(
    width_px=W, height_px=H, hfov_deg=70.0, mount_pitch_deg=10.0, read_noise=0.0, shot_noise=0.0, quantize=False
)


_render_window = jax.jit(camera.render_window, static_argnums=(8, 9))


def _render(cfg, s, pos, quat, vel, key):
    """``camera.render`` through one shared jitted window renderer (fewer compiles)."""
    fr = _render_window(cfg, s, pos, quat, vel, key, 0.0, 0.0, cfg.width_px, cfg.height_px)
    return fr.image, fr.crack_mask, fr.hit_w, fr.hit_wall


def _rect_scene(seed=0, n_cracks=1, width_m=0.02, len_m=1.2):
    cfg = SceneConfig(shape_probs=(1.0, 0.0, 0.0, 0.0), n_cracks=n_cracks)
    s = sample_scene(jax.random.PRNGKey(seed), cfg)
    return s.replace(
        crack_width_m=jnp.full((n_cracks,), width_m),
        crack_len_m=jnp.full((n_cracks,), len_m),
    )


def _quat_wxyz(yaw_deg, pitch_deg, roll_deg):
    # scipy reference: intrinsic Z-Y-X (yaw, pitch about body y, roll about body x); scipy quats are xyzw.
    x, y, z, w = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_quat()
    return jnp.array([w, x, y, z], jnp.float32)


@pytest.fixture(scope="module")
def wall0_view():
    """A rect building, a camera 5 m in front of wall 0 (outward normal -y), yawed and pitched."""
    s = _rect_scene(seed=3)
    p0, p1, _, tangent, normal, _ = (np.asarray(a) for a in wall_frames(s.fp_xy_w, s.fp_mask))
    assert np.allclose(tangent[0], [1, 0]) and np.allclose(normal[0], [0, -1])
    mid = 0.5 * (p0[0] + p1[0])
    pos = jnp.array([mid[0] + 0.4, mid[1] - 5.0, 1.5], jnp.float32)
    quat = _quat_wxyz(90.0 + 12.0, 5.0, 3.0)  # looking roughly +y, a bit rotated; 5 deg nose down
    frame = _render_window(CFG_CLEAN, s, pos, quat, jnp.zeros(3), jax.random.PRNGKey(0), 0.0, 0.0, W, H)
    return s, pos, quat, frame, float(p0[0][1]), (float(p0[0][0]), float(p1[0][0]), float(s.height_m))


def test_pixel_hits_equal_analytic_ray_plane_intersection(wall0_view):
    s, pos, quat, fr, y_wall, (x_lo, x_hi, height) = wall0_view
    r = Rotation.from_quat(np.r_[np.asarray(quat)[1:], np.asarray(quat)[0]]).as_matrix()
    p = math.radians(CFG_CLEAN.mount_pitch_deg)
    fwd_b = np.array([math.cos(p), 0.0, -math.sin(p)])
    right_b = np.array([0.0, -1.0, 0.0])
    down_b = np.cross(fwd_b, right_b)  # right-handed camera frame (x right, y down, z forward)
    f = (W / 2) / math.tan(math.radians(CFG_CLEAN.hfov_deg) / 2)
    hit_w = np.asarray(fr.hit_w)
    code = np.asarray(fr.hit_wall)
    n_wall = n_ground = 0
    for j in range(0, H, 5):
        for i in range(0, W, 7):
            d = r @ (fwd_b + (i + 0.5 - W / 2) / f * right_b + (j + 0.5 - H / 2) / f * down_b)
            t_wall = (y_wall - float(pos[1])) / d[1]
            t_gnd = -float(pos[2]) / d[2] if d[2] < 0 else np.inf
            on_wall = np.asarray(pos) + t_wall * d
            if t_wall > 0 and x_lo < on_wall[0] < x_hi and 0 < on_wall[2] < height and t_wall < t_gnd:
                assert code[j, i] == 0, (i, j, code[j, i])
                np.testing.assert_allclose(hit_w[j, i], on_wall, atol=2e-3)
                n_wall += 1
            elif t_gnd < np.inf and (t_wall < 0 or t_gnd < t_wall):
                expect = np.asarray(pos) + t_gnd * d
                assert code[j, i] == camera.GROUND
                np.testing.assert_allclose(hit_w[j, i], expect, atol=2e-3)
                n_ground += 1
    assert n_wall > 20 and n_ground > 3


def test_pixel_ray_and_project_are_inverse(wall0_view):
    _, pos, quat, fr, _, _ = wall0_view
    px = jnp.array([0.5, 10.25, 33.0, 63.5])
    py = jnp.array([0.5, 40.0, 21.7, 47.5])
    d = camera.pixel_ray(CFG_CLEAN, pos, quat, px, py)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    qx, qy, depth = camera.project(CFG_CLEAN, pos, quat, pos + 7.0 * d)
    np.testing.assert_allclose(qx, px, atol=1e-3)
    np.testing.assert_allclose(qy, py, atol=1e-3)
    assert np.all(depth > 0)
    # the rendered hit points project back onto their own pixel centres
    hx, hy, _ = camera.project(CFG_CLEAN, pos, quat, fr.hit_w)
    gx, gy = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    np.testing.assert_allclose(hx, gx, atol=2e-2)
    np.testing.assert_allclose(hy, gy, atol=2e-2)


def test_image_axes_follow_the_body_frame():
    """A point to the body's left (+y) projects left of centre; a point below projects below."""
    cfg = camera.CameraConfig()
    pos = jnp.zeros(3)
    quat = jnp.array([1.0, 0.0, 0.0, 0.0])
    px, py, _ = camera.project(cfg, pos, quat, jnp.array([[5.0, 1.0, 0.0], [5.0, 0.0, -1.0]]))
    assert px[0] < cfg.width_px / 2 and abs(py[0] - cfg.height_px / 2) < 1e-3
    assert py[1] > cfg.height_px / 2 and abs(px[1] - cfg.width_px / 2) < 1e-3
    f_px = 0.5 * cfg.width_px / math.tan(math.radians(0.5 * cfg.hfov_deg))
    np.testing.assert_allclose(camera.gsd_m(cfg, 4.0), 4.0 / f_px, rtol=1e-6)


def test_look_at_quat_points_the_optical_axis():
    cfg = camera.CameraConfig(mount_pitch_deg=20.0)
    d = jnp.array([0.3, -0.8, -0.2])
    q = camera.look_at_quat(cfg, d)
    ray = camera.pixel_ray(cfg, jnp.zeros(3), q, cfg.width_px / 2, cfg.height_px / 2)
    np.testing.assert_allclose(ray, d / jnp.linalg.norm(d), atol=1e-5)


def test_crack_mask_lands_where_the_polyline_projects():
    s = _rect_scene(seed=5, width_m=0.025)
    cfg = CFG_CLEAN  # 64 x 48 px, 70 deg: f = 45.7 px
    _, _, _, _, normal, _ = wall_frames(s.fp_xy_w, s.fp_mask)
    e = int(s.crack_wall[0])
    n3 = jnp.array([normal[e][0], normal[e][1], 0.0])
    pos = s.crack_center_w[0] + 0.75 * n3
    quat = camera.look_at_quat(cfg, -n3 + jnp.array([0.0, 0.0, 0.05]))
    img, mask, _, code = _render(cfg, s, pos, quat, jnp.zeros(3), jax.random.PRNGKey(1))
    img, mask, code = np.asarray(img), np.asarray(mask), np.asarray(code)
    pts, valid = facade.crack_polyline_w(s)
    stem = np.asarray(pts[0][: facade.STEM_PTS])[2:-2]  # interior stem points (width > 0)
    px, py, depth = (np.asarray(a) for a in camera.project(cfg, pos, quat, jnp.asarray(stem)))
    inside = (px > 1) & (px < W - 1) & (py > 1) & (py < H - 1) & (depth > 0)
    assert inside.sum() >= 5
    cols, rows = np.floor(px[inside]).astype(int), np.floor(py[inside]).astype(int)
    assert np.all(code[rows, cols] == e)
    # 25 mm (max) crack at 16 mm/px: the pixels under the centre line are largely covered
    assert np.median(mask[rows, cols]) > 0.4
    # ... and darker than the wall a few pixels away
    assert np.median(img[rows, cols]) < np.median(img[code == e]) - 0.03
    # far from every projected segment (dense samples of all valid segments) there is no coverage
    dense = []
    pv, vv = np.asarray(pts[0]), np.asarray(valid[0])
    for a, b, ok in zip(pv[:-1], pv[1:], vv[:-1] & vv[1:], strict=True):
        if ok:
            dense.append(a + np.linspace(0, 1, 20)[:, None] * (b - a))
    qx, qy, _ = (np.asarray(a) for a in camera.project(cfg, pos, quat, jnp.asarray(np.concatenate(dense))))
    gx, gy = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dmin = np.min(np.hypot(gx[..., None] - qx, gy[..., None] - qy), axis=-1)
    assert mask[dmin > 5].max() < 0.01
    assert mask[dmin < 0.5].mean() > 0.3


def _rect_scene_of_kind(brick: bool, seed=7, **kw):
    """The first ``_rect_scene`` from ``seed`` on whose look is (or is not) brick."""
    while (int(facade.wall_look(_rect_scene(seed, **kw).texture_seed).kind) == 3) != brick:
        seed += 1
    return _rect_scene(seed, **kw)


def test_crack_polyline_matches_scene_parameters():
    s = _rect_scene_of_kind(False, n_cracks=3, len_m=1.5)  # random-walk cracks (brick ones may follow joints)
    assert not np.any(np.asarray(facade.crack_geometry(s).stepped))
    uv, valid = facade.crack_polyline_uv(s)
    stem = np.asarray(uv[:, : facade.STEM_PTS])
    ends = stem[:, -1] - stem[:, 0]
    np.testing.assert_allclose(np.linalg.norm(ends, axis=-1), 1.5, rtol=1e-4)
    np.testing.assert_allclose(0.5 * (stem[:, 0] + stem[:, -1]), np.asarray(s.crack_uv_m), atol=1e-4)
    ang = np.arctan2(ends[:, 1], ends[:, 0])
    np.testing.assert_allclose(np.cos(ang - np.asarray(s.crack_angle_rad)), 1.0, atol=1e-5)
    g = facade.crack_geometry(s)
    assert np.all(np.asarray(g.width_m) <= np.asarray(s.crack_width_m)[:, None] + 1e-9)
    np.testing.assert_allclose(
        np.asarray(g.width_m)[:, : facade.STEM_PTS].max(-1), np.asarray(s.crack_width_m), rtol=1e-5
    )
    # world points lie on their wall's plane; distance_to_cracks is zero on the polyline
    pts, _ = facade.crack_polyline_w(s)
    p0, _, _, tangent, normal, _ = wall_frames(s.fp_xy_w, s.fp_mask)
    for c in range(3):
        e = int(s.crack_wall[c])
        off = np.asarray(pts[c, :, :2] - p0[e]) @ np.asarray(normal[e])
        np.testing.assert_allclose(off[np.asarray(valid[c])], 0.0, atol=1e-4)
        d = facade.distance_to_cracks(s, pts[c, 5])
        assert float(d[c]) < 1e-5
        d_off = facade.distance_to_cracks(s, pts[c, 5] + jnp.concatenate([normal[e], jnp.zeros(1)]) * 0.3)
        np.testing.assert_allclose(float(d_off[c]), 0.3, atol=1e-4)
    # deterministic from the seed
    uv2, _ = facade.crack_polyline_uv(s)
    np.testing.assert_array_equal(np.asarray(uv), np.asarray(uv2))
    s3 = s.replace(crack_mask=jnp.array([True, False, True]))
    _, v3 = facade.crack_polyline_w(s3)
    assert not np.any(np.asarray(v3[1]))
    assert np.isinf(float(facade.distance_to_cracks(s3, pts[1, 3])[1]))


def test_cracks_on_brick_follow_the_mortar_joints():
    s = _rect_scene_of_kind(True, n_cracks=8, len_m=1.3)
    s = s.replace(crack_angle_rad=jnp.linspace(-1.5, 1.5, 8))
    look = facade.wall_look(s.texture_seed)
    pv, pu = (float(a) for a in facade.brick_pitch_m(look))
    g = facade.crack_geometry(s)
    stepped = np.asarray(g.stepped)
    assert 0 < stepped.sum() < 8  # step_p = 0.65 per crack
    for c in np.nonzero(stepped)[0]:
        p = np.asarray(g.uv_m[c])[np.asarray(g.valid[c])]
        d = np.diff(p, axis=0)
        assert np.all(np.min(np.abs(d), axis=1) < 1e-5)  # only horizontal and vertical runs
        # every vertex lies on a bed joint's centre line (v = k pv) ...
        np.testing.assert_allclose(p[:, 1] / pv, np.round(p[:, 1] / pv), atol=1e-4)
        # ... and every vertical run goes up a head joint of its course (u = m pu - (k odd) pu / 2)
        for a, b in zip(p[:-1], p[1:], strict=True):
            if abs(b[1] - a[1]) > 1e-6:
                row = int(round(min(a[1], b[1]) / pv))
                x = (a[0] + 0.5 * pu * (row % 2)) / pu
                assert abs(x - round(x)) < 1e-4
        # it spans the scene's length and angle, centred on the scene's crack centre
        ang, ln = float(s.crack_angle_rad[c]), float(s.crack_len_m[c])
        ext = p.max(0) - p.min(0)
        np.testing.assert_allclose(ext[0], abs(ln * math.cos(ang)), atol=pu)
        np.testing.assert_allclose(ext[1], abs(ln * math.sin(ang)), atol=pv)
        np.testing.assert_allclose(0.5 * (p.min(0) + p.max(0)), np.asarray(s.crack_uv_m[c]), atol=max(pu, pv))
        np.testing.assert_allclose(float(np.max(g.width_m[c])), float(s.crack_width_m[c]), rtol=1e-5)
    # never on other materials
    assert not np.any(np.asarray(facade.crack_geometry(_rect_scene_of_kind(False, n_cracks=8)).stepped))


def test_brick_relief_lights_top_arrises_and_chips_edges():
    look = facade.wall_look(_rect_scene_of_kind(True).texture_seed)
    look = look.replace(win_on=False, stain_amp=0.0, streak_amp=0.0, spall_p=0.0, joint_shadow=0.0, mottle_amp=0.0)
    pv, pu = (float(a) for a in facade.brick_pitch_m(look))
    m, aw = float(look.mortar_m), 0.006
    rng = np.random.default_rng(0)
    k = rng.integers(5, 40, 3000)
    u = rng.uniform(1.0, 9.0, 3000)
    xs = u + 0.5 * pu * (k % 2)  # the course above bed joint k; stay off its head joints
    off_head = np.abs(xs - np.round(xs / pu) * pu) > m + 0.03
    u, k = u[off_head], k[off_head]

    def alb(lk, dv):
        v = jnp.asarray(k * pv + dv, jnp.float32)
        e, uu, sg = jnp.zeros(len(u), jnp.int32), jnp.asarray(u, jnp.float32), jnp.full(len(u), 2e-4)
        return np.asarray(facade.wall_albedo(lk, e, uu, v, sg, 20.0, 10.0)[0])

    flat = look.replace(arris_c=0.0, chip_m=0.0)
    lit = flat.replace(arris_c=0.4, arris_w_m=aw)
    at = 0.5 * m + 0.5 * aw
    # the top arris of the course below a joint is lighter than the bottom arris of the course above
    top, bottom = alb(lit, -at) / alb(flat, -at), alb(lit, at) / alb(flat, at)
    np.testing.assert_allclose(np.median(top), 1.4, atol=0.05)
    np.testing.assert_allclose(np.median(bottom), 0.6, atol=0.05)
    # chipping darkens part of the band beside the joint (chip_shade 0.5), not the brick face beyond it
    chipped = flat.replace(chip_m=0.008, chip_freq=80.0, chip_shade=0.5)
    near = alb(chipped, 0.5 * m + 0.004) / alb(flat, 0.5 * m + 0.004)
    far = alb(chipped, 0.5 * m + 0.03) / alb(flat, 0.5 * m + 0.03)
    assert 0.15 < np.mean(near < 0.75) < 0.85
    np.testing.assert_allclose(far, 1.0, atol=1e-3)


def _relief_look(**kw):
    """A brick look stripped of everything but its joints (recessed 8 mm, 12 mm wide) and flat faces."""
    look = facade.wall_look(_rect_scene_of_kind(True).texture_seed)
    flat = dict(win_on=False, stain_amp=0.0, streak_amp=0.0, spall_p=0.0, joint_shadow=0.0, mottle_amp=0.0)
    flat.update(arris_c=0.0, chip_m=0.0, recess_m=0.008, mortar_m=0.012, brick_tone_amp=0.0, grain_amp=0.0)
    flat.update(tone_amp=0.0, pore_amp=0.0, speckle_amp=0.0, shadow_amp=0.0)
    return look.replace(**{**flat, **kw})


def _course_points(look, n, dv=0.0, du=None, seed=0, rows=(5, 40), u_range=(1.0, 9.0)):
    """``n`` wall points (u, v) at offset ``dv`` from bed joints (or ``du`` from head joints, mid-course)."""
    pv, pu = (float(a) for a in facade.brick_pitch_m(look))
    rng = np.random.default_rng(seed)
    k = rng.integers(*rows, n)
    if du is None:
        u = rng.uniform(*u_range, n)
        xs = u + 0.5 * pu * (k % 2)
        keep = np.abs(xs - np.round(xs / pu) * pu) > 0.03  # off the head joints
        return u[keep], k[keep] * pv + dv
    j = rng.integers(int(np.ceil(u_range[0] / pu)) + 1, int(u_range[1] / pu), n)
    return j * pu - 0.5 * pu * (k % 2) + du, (k + 0.5) * pv


def test_brick_relief_slopes_and_joint_shadows():
    look = _relief_look()
    m, rec = 0.012, 0.008

    def relief(u, v, sun, sg=2e-4, lk=look):
        e, sgv = jnp.zeros(len(u), jnp.int32), jnp.full(len(u), sg)
        su = jnp.broadcast_to(jnp.asarray(sun, jnp.float32) / np.linalg.norm(sun), (len(u), 3))
        return [np.asarray(a) for a in facade.wall_relief(lk, e, jnp.asarray(u), jnp.asarray(v), sgv, su)]

    h = lambda u, v, sg: np.asarray(  # noqa: E731
        facade.brick_height_m(look, jnp.zeros(len(u), jnp.int32), jnp.asarray(u), jnp.asarray(v), jnp.full(len(u), sg))
    )
    # the joints lie recess_m behind the brick face
    u, v = _course_points(look, 500)
    np.testing.assert_allclose(h(u, v, 2e-4), -rec, atol=1e-5)
    np.testing.assert_allclose(h(u, v + 0.5 * float(facade.brick_pitch_m(look)[0]), 2e-4), 0.0, atol=1e-6)
    # slopes are the derivatives of the filtered height (central differences, 2 mm footprint, below the cap)
    rng = np.random.default_rng(3)
    u, v = rng.uniform(1.0, 9.0, 2000).astype(np.float32), rng.uniform(1.0, 5.0, 2000).astype(np.float32)
    gu, gv, _ = relief(u, v, [0, 0, 1], sg=2e-3)
    eps = 2e-4
    fd_u = (h(u + eps, v, 2e-3) - h(u - eps, v, 2e-3)) / (2 * eps)
    fd_v = (h(u, v + eps, 2e-3) - h(u, v - eps, 2e-3)) / (2 * eps)
    assert np.abs(fd_v).max() > 1.0  # the points do cross joint edges
    # (all but the few points on a kink: where a bed and a head joint meet, max() of their coverages)
    assert np.mean(np.abs(gu - fd_u) < 0.05) > 0.995 and np.mean(np.abs(gv - fd_v) < 0.05) > 0.995
    assert np.median(np.abs(gv - fd_v)[np.abs(fd_v) > 0.5]) < 0.01
    # a sharp footprint: slopes capped at MAX_RELIEF_SLOPE
    gu, gv, _ = relief(u, v, [0, 0, 1], sg=1e-5)
    assert np.hypot(gu, gv).max() <= facade.MAX_RELIEF_SLOPE + 1e-4
    # sun from above (v) at tan = 0.5 off the normal: the bed joint's top 4 mm lie in the arris' shadow
    sun_up = [0.0, 0.5, 1.0]
    assert relief(*_course_points(look, 300, dv=0.5 * m - 0.002), sun_up)[2].max() < 0.02
    assert relief(*_course_points(look, 300, dv=0.5 * m - 0.006), sun_up)[2].min() > 0.98
    assert relief(*_course_points(look, 300, dv=0.5 * m - 0.002), [0.0, 0.0, 1.0])[2].min() > 0.98
    # sun from +u: the +u side of each head joint is shaded, the -u side lit; from -u the reverse
    for side in (1.0, -1.0):
        sun = [side * 0.5, 0.0, 1.0]
        assert relief(*_course_points(look, 300, du=side * (0.5 * m - 0.002)), sun)[2].max() < 0.02
        assert relief(*_course_points(look, 300, du=-side * (0.5 * m - 0.002)), sun)[2].min() > 0.98
    # concrete: no relief, whatever its recess and stucco fields hold
    for kind in (0, 1):
        other = look.replace(kind=jnp.int32(kind), stucco_m=0.003)
        gu, gv, f = relief(u, v, sun_up, lk=other)
        assert not gu.any() and not gv.any() and np.all(f == 1.0)


def test_plaster_relief_slopes_are_the_stucco_height_derivatives():
    """Plaster's lumps: slopes of the filtered stucco height (central differences), no cast shadow,
    flat when stucco_m is 0; the brick joints' fields play no part."""
    look = _relief_look(kind=jnp.int32(2), stucco_m=0.003, stucco_freq=20.0)
    rng = np.random.default_rng(4)
    n, sg = 2000, 1e-3
    u, v = rng.uniform(1.0, 9.0, n).astype(np.float32), rng.uniform(1.0, 5.0, n).astype(np.float32)
    e, sgv = jnp.zeros(n, jnp.int32), jnp.full(n, sg)
    sun = jnp.broadcast_to(jnp.array([0.6, 0.3, 0.74]), (n, 3))

    def relief(lk):
        return [np.asarray(a) for a in facade.wall_relief(lk, e, jnp.asarray(u), jnp.asarray(v), sgv, sun)]

    h = lambda du, dv: np.asarray(facade.stucco_height_m(look, e, jnp.asarray(u + du), jnp.asarray(v + dv), sgv))  # noqa: E731
    gu, gv, f = relief(look)
    eps = 1e-4
    fd_u, fd_v = (h(eps, 0) - h(-eps, 0)) / (2 * eps), (h(0, eps) - h(0, -eps)) / (2 * eps)
    assert 0.05 < np.median(np.hypot(fd_u, fd_v)) < 1.0  # visible lumps, well below the slope cap
    # (all but the points right on a ridge's crease, where the height's curvature is high)
    assert np.mean(np.abs(gu - fd_u) < 2e-3) > 0.99 and np.mean(np.abs(gv - fd_v) < 2e-3) > 0.99
    assert np.median(np.abs(gu - fd_u)) < 5e-4  # float32 differences at u ~ 5 m
    assert np.all(f == 1.0)
    assert -0.003 * 2.0 <= h(0, 0).min() and h(0, 0).max() <= 0.003 * 0.65
    gu0, gv0, _ = relief(look.replace(stucco_m=0.0))
    assert not gu0.any() and not gv0.any()
    gu1, gv1, _ = relief(look.replace(recess_m=0.02, mortar_m=0.03, chip_m=0.01))
    np.testing.assert_array_equal(gu1, gu)


def test_brick_joint_edges_shade_with_the_light():
    """The camera's shading normal: arrises facing the sky or the sun are brighter than those facing away."""
    s = _rect_scene_of_kind(True).replace(crack_mask=jnp.zeros(1, bool))
    _, _, _, tangent, normal, _ = wall_frames(s.fp_xy_w, s.fp_mask)
    e, m, eps = 0, 0.012, 0.001  # eps: one footprint std outside the joint
    t_u = np.array([*np.asarray(tangent[e]), 0.0])
    n_w = np.array([*np.asarray(normal[e]), 0.0])
    geom = facade.crack_geometry(s)
    cfg = CFG_CLEAN.replace(width_px=420, hfov_deg=40.0)  # 1.7 mm/px at 1 m: footprint std ~1 mm
    where = dict(rows=(12, 16), u_range=(1.0, 2.2))

    shade = jax.jit(lambda look, origin, d: camera._shade(cfg, s, look, geom, origin, d))

    def radiance(look, u, v):
        n = 256  # fixed ray count: one compile
        uv = jnp.stack([jnp.asarray(u[:n]), jnp.asarray(v[:n])], -1)
        assert uv.shape[0] == n
        pts = facade.wall_to_world(s, jnp.full(n, e), uv)
        origin = jnp.asarray(np.mean(np.asarray(pts), 0) + 1.0 * n_w, jnp.float32)
        d = pts - origin
        rad, _, hit, _, _ = shade(look, origin, d / jnp.linalg.norm(d, axis=-1)[:, None])
        assert np.all(np.asarray(hit.code) == e)
        return np.asarray(rad)

    def sun_look(sun_uvn, ratio=2.0):
        sw = np.asarray(sun_uvn, float) / np.linalg.norm(sun_uvn)
        sw = sw[0] * t_u + sw[1] * np.array([0.0, 0.0, 1.0]) + sw[2] * n_w
        az, el = float(np.arctan2(sw[1], sw[0])), float(np.arcsin(sw[2]))
        return _relief_look(sun_ratio=ratio, sun_az_rad=az, sun_el_rad=el)

    # overcast: the top arris of the course below a bed joint (facing up) sees more sky than the
    # bottom arris of the course above it (facing down)
    lk = sun_look([0.0, 0.3, 1.0], ratio=0.0)
    up = radiance(lk, *_course_points(lk, 400, dv=-(0.5 * m + eps), seed=1, **where))
    down = radiance(lk, *_course_points(lk, 400, dv=0.5 * m + eps, seed=1, **where))
    assert np.median(up) > 1.1 * np.median(down)
    # sun low from -u: the arris on the +u side of a head joint faces -u and is lit, the other is not
    for side in (-1.0, 1.0):
        lk = sun_look([side * 1.0, 0.0, 0.6])
        toward = radiance(lk, *_course_points(lk, 400, du=-side * (0.5 * m + eps), seed=2, **where))
        away = radiance(lk, *_course_points(lk, 400, du=side * (0.5 * m + eps), seed=2, **where))
        assert np.median(toward) > 1.2 * np.median(away)


def test_line_coverage_conserves_area():
    d = np.linspace(-0.2, 0.2, 40001)
    step = d[1] - d[0]
    for w, sg in [(0.005, 0.02), (0.03, 0.004), (0.001, 0.0001)]:
        area = float(np.sum(facade.line_coverage(jnp.abs(jnp.asarray(d)), w, sg)) * step)
        np.testing.assert_allclose(area, w, rtol=2e-3)
    # a 5 mm crack under a 2 cm footprint is faint: peak coverage ~ w / (sqrt(2 pi) sigma)
    peak = float(facade.line_coverage(0.0, 0.005, 0.02))
    np.testing.assert_allclose(peak, 0.005 / (math.sqrt(2 * math.pi) * 0.02), rtol=0.02)


def test_crack_coverage_shades_only_samples_within_reach_and_equals_the_full_kernel():
    """The gathered passes give every sample exactly what the full kernel gives it (zero beyond
    ``crack_reach_m``): samples around both cracks of a scene, footprints 0.1 mm - 5 cm, 2-3 passes."""
    cfg = SceneConfig(n_cracks=2, crack_width_mm=(0.5, 50.0), crack_len_m=(0.3, 2.0))
    for seed in range(3):
        s = sample_scene(jax.random.PRNGKey(seed), cfg)
        g = facade.crack_geometry(s)
        rng = np.random.default_rng(seed)
        n = 2 * facade.CRACK_PASS_SAMPLES + 1000
        c = rng.integers(0, 2, n)  # the crack each sample is drawn around
        pts = np.asarray(g.uv_m)[c, rng.integers(0, g.uv_m.shape[1], n)]
        ok = np.asarray(g.valid)[c, 0]
        off = rng.normal(size=(n, 2)) * np.exp(rng.uniform(np.log(1e-3), np.log(2.0), (n, 1)))
        u, v = (jnp.asarray(pts[:, i] + off[:, i], jnp.float32) for i in (0, 1))
        sigma = jnp.asarray(np.exp(rng.uniform(np.log(1e-4), np.log(0.05), n)), jnp.float32)
        wall = jnp.asarray(np.where(rng.uniform(size=n) < 0.9, np.asarray(s.crack_wall)[c], 7), jnp.int32)
        got = jax.jit(facade.crack_coverage)(g, s.crack_wall, wall, u, v, sigma)
        seg_ok = g.valid[:, :-1] & g.valid[:, 1:]
        on = (s.crack_wall[None, :] == wall[:, None]) & jnp.any(seg_ok, -1)[None, :]
        ref = jax.jit(facade._crack_coverage)(g, on, u, v, sigma, seg_ok)
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        cov = np.asarray(ref[0])
        if ok.any():
            assert (cov > 0.01).sum() > 100  # the samples do see the cracks ...
        reach = np.asarray(facade.crack_reach_m(g, sigma))
        near = (np.asarray(facade._bbox_distance_m(g, u, v)) < reach) & np.asarray(on)
        assert n // 8 < (~near.any(1)).sum()  # ... many are left out of the passes ...
        assert near.any(1).sum() > facade.CRACK_PASS_SAMPLES  # ... and the rest take two passes
        assert np.all(cov[~near.any(1)] == 0.0)


def test_texture_is_seeded_and_antialiased():
    u = jnp.asarray(np.random.default_rng(0).uniform(0, 8, 4000), jnp.float32)
    v = jnp.asarray(np.random.default_rng(1).uniform(0, 6, 4000), jnp.float32)
    e = jnp.zeros(4000, jnp.int32)

    def alb(seed, sigma):
        look = facade.wall_look(jnp.uint32(seed))
        return np.asarray(facade.wall_albedo(look, e, u, v, jnp.full(4000, sigma), 20.0, 10.0)[0])

    a1, a2, b = alb(11, 0.002), alb(11, 0.002), alb(12, 0.002)
    np.testing.assert_array_equal(a1, a2)
    assert np.abs(a1 - b).mean() > 1e-3
    # a wide footprint removes fine detail: neighbouring samples agree better
    du = 0.004
    fine = alb(11, 0.001) - np.asarray(
        facade.wall_albedo(facade.wall_look(jnp.uint32(11)), e, u + du, v, jnp.full(4000, 0.001), 20.0, 10.0)[0]
    )
    coarse = alb(11, 0.05) - np.asarray(
        facade.wall_albedo(facade.wall_look(jnp.uint32(11)), e, u + du, v, jnp.full(4000, 0.05), 20.0, 10.0)[0]
    )
    assert np.std(coarse) < 0.5 * np.std(fine)


def test_noise_motion_blur_and_config_checks(wall0_view):
    s, pos, quat, fr, _, _ = wall0_view
    blur = CFG_CLEAN.replace(motion_blur=True, blur_samples=4, exposure_time_s=0.05)
    fn = _render
    still = fn(blur, s, pos, quat, jnp.zeros(3), jax.random.PRNGKey(0))[0]
    np.testing.assert_allclose(np.asarray(still), np.asarray(fr.image), atol=2e-4)
    moving = fn(blur, s, pos, quat, jnp.array([8.0, 0.0, 0.0]), jax.random.PRNGKey(0))[0]
    sharp = np.abs(np.diff(np.asarray(fr.image), axis=1)).mean()
    smeared = np.abs(np.diff(np.asarray(moving), axis=1)).mean()
    assert smeared < sharp
    noisy = _render(CFG_CLEAN.replace(read_noise=0.05), s, pos, quat, jnp.zeros(3), jax.random.PRNGKey(0))[0]
    np.testing.assert_allclose(np.std(np.asarray(noisy) - np.asarray(fr.image)), 0.05, rtol=0.25)
    with pytest.raises(ConfigError, match="camera.hfov_deg"):
        from_dict(camera.CameraConfig, {"hfov_deg": 200.0}, "camera")
    with pytest.raises(ConfigError, match="camera.width_px"):
        from_dict(camera.CameraConfig, {"width_px": 2}, "camera")
