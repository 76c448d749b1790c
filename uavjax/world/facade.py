"""Procedural wall appearance and cracks, as pure functions of wall coordinates.

Wall coordinates follow :mod:`uavjax.scene`: wall ``e`` is footprint edge ``e``,
``u`` is metres along the edge from its first vertex, ``v`` metres above the
ground. Everything here is a deterministic function of the scene's seeds
(``Scene.texture_seed`` for the building's look, ``Scene.crack_seed`` for each
crack's shape), so a camera at any pose sees the same wall.

Anti-aliasing: every lookup takes ``sigma_m``, the standard deviation (m, on
the wall) of the Gaussian pixel footprint. Noise octaves are attenuated by the
Gaussian's transfer function ``exp(-2 pi^2 sigma^2 f^2)``; lines, cracks and
disks use their exact (lines) or approximate (disks) Gaussian-blurred
coverage. A 5 mm crack seen with a 2 cm footprint therefore darkens its pixels
by a fraction of its contrast only, as a real camera would.

Crack geometry: a main stem of ``STEM_PTS`` points (an AR(1) random walk of the
heading, rescaled so its end-to-end vector has the scene's length and angle and
its mid-point sits at ``crack_uv_m``) and up to ``N_BRANCHES`` branches of
``BRANCH_PTS`` points leaving the stem at random points. The polylines are
packed into ``N_PTS`` points per crack; a point-validity mask separates them:
a segment joins points ``i`` and ``i+1`` exactly when both are valid. Widths
taper to zero at the tips; ``crack_width_m`` is the maximum. On brick walls a crack
follows the mortar joints instead (with the look's ``step_p``): a stair-stepped or toothed
polyline through the head and bed joints, using all ``N_PTS`` points.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core.geometry import wall_frames
from uavjax.world.scene import Scene

STEM_PTS = 17
N_BRANCHES = 3
BRANCH_PTS = 7
N_PTS = STEM_PTS + N_BRANCHES * (BRANCH_PTS + 1)  # one invalid separator before each branch
# Draws of `wall_look`, `_one_crack` and `_stepped_crack` (their `_Rng` blocks; a draw past a
# block is hashed on its own, so a new field changes nothing else).
_LOOK_DRAWS = 69
_WALK_CRACK_DRAWS = 140
_STEPPED_CRACK_DRAWS = 43

KINDS = ("board_concrete", "panel_concrete", "plaster", "brick")

_TWO_PI2 = 2.0 * math.pi**2


# ----------------------------------------------------------------------------- hashing and noise


def _hash(ix: jax.Array, iy: jax.Array, seed: jax.Array) -> jax.Array:
    """uint32 hash of two int32 lattice coordinates and a uint32 seed."""
    h = ix.astype(jnp.uint32) * jnp.uint32(0x8DA6B343)
    h = h ^ (iy.astype(jnp.uint32) * jnp.uint32(0xD8163841))
    h = h ^ (jnp.asarray(seed, jnp.uint32) * jnp.uint32(0xCB1AB31F))
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x7FEB352D)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x846CA68B)
    return h ^ (h >> 16)


def _u01(h: jax.Array) -> jax.Array:
    return (h >> 8).astype(jnp.float32) * (1.0 / 16777216.0)


def hash01(ix: jax.Array, iy: jax.Array, seed: jax.Array) -> jax.Array:
    """Uniform [0, 1) value per integer lattice cell ``(ix, iy)``."""
    return _u01(_hash(ix, iy, seed))


class _Rng:
    """Counter-based uniform / normal draws from a uint32 seed (cheap to compile, unlike threefry).

    ``block``: the first ``block`` counters are hashed at once and draws slice them (the same
    values): a caller of many small draws then traces one hash, not one per draw.
    """

    def __init__(self, seed: jax.Array, stream: int = 0, block: int = 0):
        self.seed = jnp.asarray(seed, jnp.uint32)
        self.stream = stream
        self.i = 0
        self._block = hash01(jnp.arange(block, dtype=jnp.int32), jnp.int32(stream), self.seed) if block else None

    def uniform(self, shape=(), lo=0.0, hi=1.0) -> jax.Array:
        n = math.prod(shape)
        if self._block is not None and self.i + n <= self._block.shape[0]:
            u = self._block[self.i : self.i + n].reshape(shape)
        else:
            idx = jnp.arange(self.i, self.i + n, dtype=jnp.int32).reshape(shape)
            u = hash01(idx, jnp.int32(self.stream), self.seed)
        self.i += n
        return lo + (hi - lo) * u

    def normal(self, shape=()) -> jax.Array:
        u1 = self.uniform(shape)
        u2 = self.uniform(shape)
        return jnp.sqrt(-2.0 * jnp.log(1.0 - u1)) * jnp.cos(2.0 * math.pi * u2)


def gnoise(x: jax.Array, y: jax.Array, seed: jax.Array) -> jax.Array:
    """2-D gradient noise, zero mean, roughly in [-1, 1], unit lattice."""
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    fx = x - x0
    fy = y - y0
    ix = x0.astype(jnp.int32)
    iy = y0.astype(jnp.int32)

    def corner(ox, oy):
        h = _hash(ix + ox, iy + oy, seed)
        gx = _u01(h) * 2.0 - 1.0
        gy = _u01(h * jnp.uint32(0x2C1B3C6D) + jnp.uint32(0x297A2D39)) * 2.0 - 1.0
        return gx * (fx - ox) + gy * (fy - oy)

    sx = fx * fx * fx * (fx * (fx * 6.0 - 15.0) + 10.0)
    sy = fy * fy * fy * (fy * (fy * 6.0 - 15.0) + 10.0)
    c00, c01 = corner(0, 0), corner(0, 1)
    n0 = c00 + sx * (corner(1, 0) - c00)
    n1 = c01 + sx * (corner(1, 1) - c01)
    return 2.0 * (n0 + sy * (n1 - n0))


def aa_gain(freq: jax.Array, sigma_m: jax.Array) -> jax.Array:
    """Gaussian-footprint attenuation of a component of spatial frequency ``freq`` (1/m)."""
    return jnp.exp(-_TWO_PI2 * (sigma_m * freq) ** 2)


def fbm(x, y, seed, sigma_m, f0: float | jax.Array, n_oct: int, hurst, lacunarity: float = 2.0):
    """Anti-aliased fractal noise: ``sum_k f_k^-hurst noise(f_k x)``, normalised to ~unit amplitude.

    The octave loop is a ``fori_loop`` (one copy of the noise code: keeps compile times short).
    """
    hurst = jnp.asarray(hurst, jnp.float32)
    lac = jnp.float32(lacunarity)

    def body(k, acc):
        total, norm = acc
        kf = k.astype(jnp.float32)
        f = f0 * lac**kf
        amp = lac ** (-hurst * kf)
        a = 0.6 * kf + 0.3
        c, s = jnp.cos(a), jnp.sin(a)
        xr = (c * x - s * y) * f + 17.31 * kf
        yr = (s * x + c * y) * f - 9.71 * kf
        n = gnoise(xr, yr, seed + (jnp.uint32(101) * k.astype(jnp.uint32) + jnp.uint32(7)))
        return total + amp * aa_gain(f, sigma_m) * n, norm + amp

    total, norm = jax.lax.fori_loop(0, n_oct, body, (jnp.zeros_like(x), jnp.zeros_like(hurst)))
    return total / norm


def ndtr(x: jax.Array) -> jax.Array:
    """Standard normal CDF (via ``lax.erf``: cheaper to compile than ``jax.scipy.special.ndtr``)."""
    return 0.5 + 0.5 * jax.lax.erf(x * (1.0 / math.sqrt(2.0)))


def smoothstep(e0, e1, x):
    t = jnp.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def line_coverage(d: jax.Array, width: jax.Array, sigma: jax.Array) -> jax.Array:
    """Fraction of a Gaussian footprint (std ``sigma``) at distance ``d`` from a line of ``width``."""
    s = jnp.maximum(sigma, 1e-7)
    return ndtr((0.5 * width - d) / s) - ndtr((-0.5 * width - d) / s)


def disk_coverage(d: jax.Array, r: jax.Array, sigma: jax.Array) -> jax.Array:
    """Approximate Gaussian-blurred coverage of a disk of radius ``r`` at distance ``d`` from its centre."""
    s = jnp.maximum(sigma, 1e-7)
    edge = ndtr((r - d) / s)
    var = s * s + 0.25 * r * r
    small = (r * r) / (2.0 * var) * jnp.exp(-0.5 * d * d / var)
    return jnp.minimum(edge, small)


def _periodic_dist(x: jax.Array, period: jax.Array, offset=0.0) -> jax.Array:
    """Distance from ``x`` to the nearest of the lines ``offset + k * period``."""
    y = x - offset
    return jnp.abs(y - jnp.round(y / period) * period)


# ----------------------------------------------------------------------------- per-building look


@struct.dataclass
class WallLook:
    """A building's procedural appearance (drawn from ``Scene.texture_seed``)."""

    seed: jax.Array  # () uint32
    kind: jax.Array  # () int32, index into KINDS
    base: jax.Array  # () mean albedo of the wall material
    tone_amp: jax.Array  # () relative low-frequency tone variation (0.25..2 cycles/m)
    grain_amp: jax.Array  # () relative fine-grain variation (4..512 cycles/m)
    hurst: jax.Array  # () spectral decay of the grain
    pore_amp: jax.Array  # () darkening of air voids / pores
    pore_freq: jax.Array  # () 1/m, pore noise frequency
    speckle_amp: jax.Array  # () relative aggregate speckle (exposed aggregate / weathered surfaces)
    speckle_freq: jax.Array  # () 1/m
    board_w_m: jax.Array  # () formwork plank width, m
    board_line_w_m: jax.Array  # () width of plank joints, m
    board_line_c: jax.Array  # () relative darkening of plank joints (negative: lighter)
    board_tone_amp: jax.Array  # () per-plank tone variation
    panel_u_m: jax.Array  # () formwork panel width, m
    panel_v_m: jax.Array  # () formwork panel height, m
    joint_w_m: jax.Array  # () panel joint width, m
    joint_c: jax.Array  # () relative darkening of panel joints (negative: lighter)
    tie_r_m: jax.Array  # () tie hole radius, m
    tie_c: jax.Array  # () tie hole darkening
    brick_l_m: jax.Array  # () brick length, m
    brick_h_m: jax.Array  # () brick height, m
    mortar_m: jax.Array  # () mortar joint width, m
    mortar_rel: jax.Array  # () mortar albedo relative to brick
    joint_shadow: jax.Array  # () fraction of the bed joint height shaded by the brick above
    brick_tone_amp: jax.Array  # () per-brick tone variation
    stain_amp: jax.Array  # () darkening of blotchy stains
    stain_freq: jax.Array  # () 1/m
    streak_amp: jax.Array  # () darkening of vertical run-off streaks
    spall_p: jax.Array  # () probability of a spall in each 0.6 m cell
    win_on: jax.Array  # () bool, building has windows
    win_dx_m: jax.Array  # () horizontal window spacing, m
    win_dz_m: jax.Array  # () storey height, m
    win_w_m: jax.Array  # () window width, m
    win_h_m: jax.Array  # () window height, m
    win_sill_m: jax.Array  # () sill height above the storey floor, m
    frame_w_m: jax.Array  # () frame width, m
    frame_alb: jax.Array  # () frame albedo
    glass_alb: jax.Array  # () glass albedo
    shadow_amp: jax.Array  # () depth of procedural (tree / balcony) shadows on the sun term
    shadow_freq: jax.Array  # () 1/m
    sun_az_rad: jax.Array  # () sun azimuth (from +x, CCW)
    sun_el_rad: jax.Array  # () sun elevation
    sun_ratio: jax.Array  # () direct sun irradiance / sky irradiance (0: overcast)
    ground_base: jax.Array  # () ground albedo
    ground_amp: jax.Array  # () ground texture amplitude
    chip_m: jax.Array  # () m, depth of the chipping of brick edges (irregular arrises)
    chip_freq: jax.Array  # () 1/m, frequency of the chipping along an edge
    chip_shade: jax.Array  # () albedo of a chipped (recessed, fractured) edge relative to the brick face
    arris_c: jax.Array  # () relief shading of the brick arrises: top edges lighter, bottom edges darker
    arris_w_m: jax.Array  # () m, width of a shaded arris
    arris_lr: jax.Array  # () in [-1, 1], the same for the left / right edges (side light)
    mottle_amp: jax.Array  # () relative mottling of brick faces (15..120 cycles/m)
    step_p: jax.Array  # () probability that a crack follows the mortar joints (brick only, else 0)
    recess_m: jax.Array  # () m, depth of the mortar joints behind the brick face (relief shading)
    stucco_m: jax.Array  # () m, amplitude of the plaster's lumpy relief (relief shading; plaster only)
    stucco_freq: jax.Array  # () 1/m, lowest frequency of that relief


def wall_look(texture_seed: jax.Array) -> WallLook:
    """Draw a building's look from its texture seed. ``vmap``-able."""
    rng = _Rng(texture_seed, 1, block=_LOOK_DRAWS)
    U = lambda lo, hi: rng.uniform((), lo, hi)  # noqa: N806
    P = lambda: rng.uniform()  # noqa: N806
    kind = jnp.searchsorted(jnp.array([0.3, 0.55, 0.75]), P(), side="right").astype(jnp.int32)
    is_brick = kind == 3
    return WallLook(
        seed=jnp.asarray(texture_seed, jnp.uint32),
        kind=kind,
        base=jnp.where(is_brick, U(0.2, 0.55), U(0.3, 0.8)),
        tone_amp=U(0.02, 0.18),
        grain_amp=U(0.04, 0.35),
        hurst=U(0.35, 0.95),
        pore_amp=U(0.0, 0.5),
        speckle_amp=U(0.0, 0.6) * (P() < 0.7),
        speckle_freq=U(40.0, 400.0),
        pore_freq=U(120.0, 400.0),
        board_w_m=U(0.08, 0.3),
        board_line_w_m=U(0.002, 0.012),
        board_line_c=U(-0.25, 0.4),
        board_tone_amp=U(0.0, 0.1),
        panel_u_m=U(1.0, 3.0),
        panel_v_m=U(0.5, 2.5),
        joint_w_m=U(0.003, 0.02),
        joint_c=U(-0.3, 0.5),
        tie_r_m=U(0.005, 0.02),
        tie_c=U(0.2, 0.7),
        brick_l_m=U(0.18, 0.3),
        brick_h_m=U(0.05, 0.09),
        mortar_m=U(0.006, 0.016),
        mortar_rel=jnp.where(P() < 0.75, U(1.1, 2.2), U(0.4, 0.85)),
        brick_tone_amp=U(0.03, 0.25),
        joint_shadow=U(0.0, 0.6) * (P() < 0.6),
        stain_amp=U(0.0, 0.35) * (P() < 0.7),
        stain_freq=U(0.3, 2.5),
        streak_amp=U(0.0, 0.3) * (P() < 0.5),
        spall_p=U(0.0, 0.25) * (P() < 0.6),
        win_on=P() < 0.6,
        win_dx_m=U(2.5, 5.0),
        win_dz_m=U(2.8, 3.8),
        win_w_m=U(0.8, 1.8),
        win_h_m=U(1.0, 1.8),
        win_sill_m=U(0.7, 1.1),
        frame_w_m=U(0.04, 0.12),
        frame_alb=U(0.05, 0.9),
        glass_alb=U(0.03, 0.3),
        shadow_amp=U(0.0, 0.8) * (P() < 0.5),
        shadow_freq=U(0.3, 2.0),
        sun_az_rad=U(-math.pi, math.pi),
        sun_el_rad=U(0.15, 1.2),
        sun_ratio=jnp.where(P() < 0.3, 0.0, U(0.5, 4.0)),
        ground_base=U(0.08, 0.35),
        ground_amp=U(0.1, 0.4),
        # Drawn after the fields above (in this order), so adding a field never changes the looks
        # that the earlier fields give a seed.
        chip_m=U(0.0, 0.012) * (P() < 0.8),
        chip_freq=U(40.0, 160.0),
        chip_shade=U(0.45, 1.1),
        arris_c=U(0.0, 0.5) * (P() < 0.8),
        arris_w_m=U(0.002, 0.01),
        arris_lr=U(-1.0, 1.0),
        mottle_amp=U(0.0, 0.25),
        step_p=jnp.where(is_brick, 0.65, 0.0),
        recess_m=U(0.002, 0.012) * (P() < 0.85),
        stucco_m=U(0.001, 0.005) * (P() < 0.8),
        stucco_freq=U(6.0, 25.0),
    )


def brick_pitch_m(look: WallLook) -> tuple[jax.Array, jax.Array]:
    """Brick course pitch ``pv`` (height + bed joint) and bond pitch ``pu`` (length + head joint), m."""
    return look.brick_h_m + look.mortar_m, look.brick_l_m + look.mortar_m


def sun_dir_w(look: WallLook) -> jax.Array:
    """Unit vector towards the sun, world frame, (3,)."""
    ce = jnp.cos(look.sun_el_rad)
    return jnp.stack([ce * jnp.cos(look.sun_az_rad), ce * jnp.sin(look.sun_az_rad), jnp.sin(look.sun_el_rad)])


def _wall_seed(look: WallLook, wall_idx) -> jax.Array:
    e = jnp.asarray(wall_idx, jnp.int32)
    return look.seed ^ (e.astype(jnp.uint32) * jnp.uint32(0x9E3779B9))


def _brick_joints(look: WallLook, seed, x, y, sg):
    """Running-bond geometry at wall points ``(x, y) (...)`` m: joints centred on ``v = k pv`` and, in
    row r, on ``u = m pu - (r odd) pu / 2``.

    Returns row, col (...) int32; yy, xx (...) m signed offsets from the nearest bed / head joint's
    centre line; chip (...) m, the local chipping width of the brick edge; mcov, ccov (...) coverage of
    the mortar joint and of the chipped band beside it.
    """
    pv, pu = brick_pitch_m(look)
    row = jnp.floor(y / pv).astype(jnp.int32)
    xs = x + jnp.where(row % 2 == 1, 0.5 * pu, 0.0)
    col = jnp.floor(xs / pu).astype(jnp.int32)
    yy = y - jnp.round(y / pv) * pv
    xx = xs - jnp.round(xs / pu) * pu
    chip = look.chip_m * aa_gain(look.chip_freq, sg)
    chip = chip * jnp.maximum(gnoise(x * look.chip_freq, y * look.chip_freq, seed + jnp.uint32(10)) + 0.2, 0.0)
    mcov = jnp.maximum(line_coverage(jnp.abs(yy), look.mortar_m, sg), line_coverage(jnp.abs(xx), look.mortar_m, sg))
    w_chip = look.mortar_m + 2.0 * chip
    ccov = jnp.maximum(line_coverage(jnp.abs(yy), w_chip, sg), line_coverage(jnp.abs(xx), w_chip, sg))
    return row, col, yy, xx, chip, mcov, jnp.maximum(ccov - mcov, 0.0)


# ----------------------------------------------------------------------------- wall albedo


def wall_albedo(look: WallLook, wall_idx, u_m, v_m, sigma_m, wall_len_m, height_m):
    """Albedo of the wall surface (cracks excluded) and the procedural sun-shadow factor.

    Args:
      look: the building's look (unbatched).
      wall_idx: (...) int32 wall index of each sample.
      u_m, v_m: (...) m, wall coordinates.
      sigma_m: (...) m, Gaussian footprint std of each sample on the wall.
      wall_len_m: (...) m, length of the sample's wall (windows stay inside it).
      height_m: () m, building height.

    Returns:
      albedo (...) in [0, 1], sun_factor (...) in [0, 1] (multiplies direct sun only), and
      relief_w (...) in [0, 1]: the part of the footprint that is bare wall (not window, not spall),
      which carries the relief of :func:`wall_relief`.
    """
    e = jnp.asarray(wall_idx, jnp.int32)
    seed = _wall_seed(look, e)
    x, y, sg = u_m, v_m, sigma_m

    a = look.base * (1.0 + look.tone_amp * 2.0 * fbm(x, y, seed, sg, 0.25, 3, 0.5))
    a = a * (1.0 + look.grain_amp * 1.5 * fbm(x, y, seed + jnp.uint32(1000), sg, 4.0, 7, look.hurst))
    pore = smoothstep(0.35, 0.6, gnoise(x * look.pore_freq, y * look.pore_freq, seed + jnp.uint32(77)))
    a = a * (1.0 - look.pore_amp * pore * aa_gain(look.pore_freq, sg))
    sp = gnoise(x * look.speckle_freq, y * look.speckle_freq, seed + jnp.uint32(88))
    a = a * (1.0 + look.speckle_amp * aa_gain(look.speckle_freq, sg) * jnp.tanh(2.5 * sp))

    # One material per building: ``lax.switch`` evaluates only its branch where the look is the same
    # for every sample (one world rendered at a time); under ``vmap`` over worlds it selects among all.
    def board(a):  # board-formed concrete: horizontal plank joints, per-plank tone, stretched wood grain
        k = jnp.floor(y / look.board_w_m).astype(jnp.int32)
        plank = 1.0 + look.board_tone_amp * (2.0 * hash01(k, e, look.seed) - 1.0)
        grain = 0.06 * aa_gain(30.0, sg) * gnoise(x * 1.5, y * 30.0, seed + jnp.uint32(31))
        cov = line_coverage(_periodic_dist(y, look.board_w_m), look.board_line_w_m, sg)
        return a * plank * (1.0 + grain) * (1.0 - look.board_line_c * cov)

    def panel(a):  # panel-formed concrete: joint grid and tie holes
        du = _periodic_dist(x, look.panel_u_m)
        dv = _periodic_dist(y, look.panel_v_m)
        jcov = jnp.maximum(line_coverage(du, look.joint_w_m, sg), line_coverage(dv, look.joint_w_m, sg))
        tu = _periodic_dist(x, 0.5 * look.panel_u_m, 0.25 * look.panel_u_m)
        tv = _periodic_dist(y, 0.5 * look.panel_v_m, 0.25 * look.panel_v_m)
        tcov = disk_coverage(jnp.hypot(tu, tv), look.tie_r_m, sg)
        return a * (1.0 - look.joint_c * jcov) * (1.0 - look.tie_c * tcov)

    def plaster(a):  # plaster / render: a stronger mid-frequency stucco relief
        stucco = fbm(x, y, seed + jnp.uint32(555), sg, 20.0, 3, 0.6)
        return a * (1.0 + 0.12 * stucco)

    def brick(a):
        # running bond, with relief: chipped, irregular brick edges and arrises lit from above (sky)
        # and one side (the camera adds the recessed joints' shading, :func:`wall_relief`)
        row, col, yy, xx, chip, mcov, ccov = _brick_joints(look, seed, x, y, sg)
        brick_tone = 1.0 + look.brick_tone_amp * (2.0 * hash01(col, row, seed + jnp.uint32(9)) - 1.0)
        face = a * brick_tone * (1.0 + look.mottle_amp * fbm(x, y, seed + jnp.uint32(11), sg, 15.0, 4, 0.4))
        edge = 0.5 * look.mortar_m + chip + 0.5 * look.arris_w_m
        ah = line_coverage(jnp.abs(jnp.abs(yy) - edge), look.arris_w_m, sg) * -jnp.sign(yy)
        av = line_coverage(jnp.abs(jnp.abs(xx) - edge), look.arris_w_m, sg) * jnp.sign(xx) * look.arris_lr
        face = face * (1.0 + look.arris_c * (ah + av))
        mortar = look.base * look.mortar_rel * (1.0 + 0.3 * fbm(x, y, seed + jnp.uint32(3), sg, 60.0, 2, 0.5))
        a_brick = face * (1.0 - mcov - ccov) + face * look.chip_shade * ccov + mortar * mcov
        # recessed joints: the brick above shades the top of each bed joint
        shade_w = look.mortar_m * look.joint_shadow
        dtop = _periodic_dist(y, brick_pitch_m(look)[0], 0.5 * look.mortar_m - 0.5 * shade_w)
        return a_brick * (1.0 - 0.6 * line_coverage(dtop, shade_w, sg))

    a = jax.lax.switch(jnp.clip(look.kind, 0, 3), (board, panel, plaster, brick), a)

    # stains and run-off streaks
    st = smoothstep(0.05, 0.5, fbm(x, y, seed + jnp.uint32(2000), sg, look.stain_freq, 3, 0.5))
    a = a * (1.0 - look.stain_amp * st)
    streak = smoothstep(0.1, 0.7, gnoise(x * 6.0, y * 0.35, seed + jnp.uint32(3000)) * aa_gain(6.0, sg))
    a = a * (1.0 - look.streak_amp * streak * smoothstep(-0.5, 0.5, gnoise(x * 0.7, y * 0.7, seed)))

    # spalling: at most one irregular hole per 0.6 m cell
    cell = 0.6
    ci = jnp.floor(x / cell).astype(jnp.int32)
    cj = jnp.floor(y / cell).astype(jnp.int32)
    sseed = seed + jnp.uint32(4000)
    has = hash01(ci, cj, sseed) < look.spall_p
    r0 = 0.01 + 0.05 * hash01(ci, cj, sseed + jnp.uint32(1))
    cx = (ci.astype(jnp.float32) + 0.15 + 0.7 * hash01(ci, cj, sseed + jnp.uint32(2))) * cell
    cy = (cj.astype(jnp.float32) + 0.15 + 0.7 * hash01(ci, cj, sseed + jnp.uint32(3))) * cell
    th = jnp.arctan2(y - cy, x - cx)
    ph = 6.2832 * hash01(ci, cj, sseed + jnp.uint32(4))
    r = r0 * (1.0 + 0.15 * jnp.sin(2.0 * th + ph) + 0.12 * jnp.sin(3.0 * th + 2.0 * ph) + 0.08 * jnp.sin(5.0 * th - ph))
    scov = jnp.where(has, disk_coverage(jnp.hypot(x - cx, y - cy), r, sg), 0.0)
    spall_alb = 0.55 * a * (1.0 + 0.5 * gnoise(x * 150.0, y * 150.0, sseed) * aa_gain(150.0, sg))
    a = a * (1.0 - scov) + spall_alb * scov

    # windows: a grid per storey, kept inside the wall and below the roof
    ncol = jnp.round((x - 0.5 * look.win_dx_m) / look.win_dx_m)
    uc = 0.5 * look.win_dx_m + ncol * look.win_dx_m
    storey = jnp.floor(y / look.win_dz_m)
    vb = storey * look.win_dz_m + look.win_sill_m
    vc = vb + 0.5 * look.win_h_m
    inside_wall = (uc - 0.5 * look.win_w_m > 0.6) & (uc + 0.5 * look.win_w_m < wall_len_m - 0.6)
    inside_wall = inside_wall & (vb > 0.5) & (vb + look.win_h_m < height_m - 0.4) & look.win_on
    dxw = jnp.abs(x - uc)
    dyw = jnp.abs(y - vc)
    box = lambda hw, hh: ndtr((hw - dxw) / jnp.maximum(sg, 1e-7)) * ndtr((hh - dyw) / jnp.maximum(sg, 1e-7))
    outer = box(0.5 * look.win_w_m, 0.5 * look.win_h_m) * inside_wall
    inner = box(0.5 * look.win_w_m - look.frame_w_m, 0.5 * look.win_h_m - look.frame_w_m) * inside_wall
    glass = look.glass_alb * (1.0 + 0.6 * (y - vc) / look.win_h_m)
    a = a * (1.0 - outer) + look.frame_alb * (outer - inner) + glass * inner

    sh = fbm(x, y, seed + jnp.uint32(5000), sg, look.shadow_freq, 2, 0.6)
    soft = 0.02 + 2.0 * sg * look.shadow_freq
    sun_factor = 1.0 - look.shadow_amp * smoothstep(-soft, soft, sh)
    return jnp.clip(a, 0.0, 1.0), sun_factor, (1.0 - scov) * (1.0 - outer)


MAX_RELIEF_SLOPE = 3.0  # |grad h| cap of the filtered brick relief (a joint's side wall, ~72 deg)


def brick_height_m(look: WallLook, wall_idx, u_m, v_m, sigma_m) -> jax.Array:
    """Footprint-filtered relief of a brick wall (...) m along the wall's outward normal: the mortar
    joints ``recess_m`` behind the brick face, the chipped edges beside them ``0.7 chip`` behind it."""
    return _brick_height_and_offsets(look, _wall_seed(look, wall_idx), u_m, v_m, sigma_m)[0]


def _brick_height_and_offsets(look: WallLook, seed, x, y, sg):
    _, _, yy, xx, chip, mcov, ccov = _brick_joints(look, seed, x, y, sg)
    return -look.recess_m * mcov - 0.7 * chip * ccov, (yy, xx)


def stucco_height_m(look: WallLook, wall_idx, u_m, v_m, sigma_m) -> jax.Array:
    """Footprint-filtered lumpy relief of a plaster wall (...) m along the outward normal: 3 octaves of
    fractal noise from ``stucco_freq`` up, folded into ridges creased where the noise crosses zero;
    heights from about -1.8 to +0.6 times ``stucco_m`` (the crests)."""
    return _stucco_height(look, _wall_seed(look, wall_idx), u_m, v_m, sigma_m)


def _stucco_height(look: WallLook, seed, x, y, sg):
    n = fbm(x, y, seed + jnp.uint32(556), sg, look.stucco_freq, 3, 0.8)
    return look.stucco_m * (0.5 * n + 0.6 - 2.0 * jnp.sqrt(n * n + 1e-4))  # lumps with creased ridges


def wall_relief(look: WallLook, wall_idx, u_m, v_m, sigma_m, sun_uvn):
    """Shading terms of the wall's relief at wall points (...), for the camera's shading.

    Brick walls: the recessed joints of :func:`brick_height_m`; plaster: the lumps of
    :func:`stucco_height_m`; the other materials are flat.

    Args:
      look, wall_idx, u_m, v_m, sigma_m: as :func:`wall_albedo`.
      sun_uvn: (..., 3) unit vector towards the sun in the wall's (u, v, outward normal) frame.

    Returns:
      dh_du, dh_dv (...) slopes of the height (magnitude capped at ``MAX_RELIEF_SLOPE``),
      sun_factor (...) in [0, 1]: the brick joints' cast shadow (the arris above a bed joint and the
      sun-side arris of a head joint shade the recessed mortar by ``recess_m * tan`` of the sun's angle
      there); 1 on the other materials. Zero slopes on flat materials.
    """
    seed = _wall_seed(look, wall_idx)
    is_brick = look.kind == 3

    def slopes(height):
        """Slopes of ``height(x, y) -> (h, offsets)`` and its offsets."""
        _, d_h, offsets = jax.linearize(height, u_m, v_m, has_aux=True)
        one, zero = jnp.ones_like(u_m), jnp.zeros_like(u_m)
        return d_h(one, zero), d_h(zero, one), offsets

    def brick(_):
        return slopes(lambda x, y: _brick_height_and_offsets(look, seed, x, y, sigma_m))

    def plaster(_):
        gu, gv, _ = slopes(lambda x, y: (_stucco_height(look, seed, x, y, sigma_m), None))
        return gu, gv, (jnp.zeros_like(u_m), jnp.zeros_like(u_m))

    def flat(_):
        return jnp.zeros_like(u_m), jnp.zeros_like(u_m), (jnp.zeros_like(u_m), jnp.zeros_like(u_m))

    # Only the building's material where the look is the same for every sample (see wall_albedo).
    branch = jnp.where(is_brick, 0, jnp.where(look.kind == 2, 1, 2))
    gu, gv, (yy, xx) = jax.lax.switch(branch, (brick, plaster, flat), None)
    scale = jnp.minimum(1.0, MAX_RELIEF_SLOPE / jnp.maximum(jnp.hypot(gu, gv), 1e-9))
    m = look.mortar_m
    sn = jnp.maximum(sun_uvn[..., 2], 1e-3)
    lv = jnp.minimum(look.recess_m * jnp.maximum(sun_uvn[..., 1], 0.0) / sn, m)  # below the bed joint's top
    lu = jnp.minimum(look.recess_m * jnp.abs(sun_uvn[..., 0]) / sn, m)  # beside the sun-side edge
    cu = jnp.sign(sun_uvn[..., 0]) * (0.5 * m - 0.5 * lu)
    cast = jnp.maximum(
        line_coverage(jnp.abs(yy - (0.5 * m - 0.5 * lv)), lv, sigma_m),
        line_coverage(jnp.abs(xx - cu), lu, sigma_m) * (jnp.abs(yy) > 0.5 * m),
    )
    return gu * scale, gv * scale, jnp.where(is_brick, 1.0 - cast, 1.0)  # height() is 0 on flat materials


def ground_albedo(look: WallLook, x_m, y_m, sigma_m, is_ground=True):
    """Albedo of the ground (asphalt / gravel-like noise) or, with ``is_ground`` False, of roofs and
    obstacles (...)."""
    seed = look.seed + jnp.where(is_ground, jnp.uint32(77777), jnp.uint32(99991))
    base = jnp.where(is_ground, look.ground_base, 0.5 * look.base)
    amp = jnp.where(is_ground, look.ground_amp, 0.15)
    g = base * (1.0 + amp * 2.0 * fbm(x_m, y_m, seed, sigma_m, 0.3, 7, 0.45))
    return jnp.clip(g, 0.0, 1.0)


# ----------------------------------------------------------------------------- cracks


@struct.dataclass
class CrackGeom:
    """Crack polylines in wall coordinates; one world, ``C`` cracks, ``P = N_PTS`` points."""

    uv_m: jax.Array  # (C, P, 2) m, points in wall coordinates (u, v)
    width_m: jax.Array  # (C, P) m, crack width at each point
    arclen_m: jax.Array  # (C, P) m, arc length along the point's polyline
    valid: jax.Array  # (C, P) bool; segment i joins points i, i+1 iff both valid
    depth: jax.Array  # (C,) darkening of the crack interior (1 = black)
    wiggle_m: jax.Array  # (C,) m, amplitude of the sub-segment jaggedness
    wiggle_freq: jax.Array  # (C,) 1/m
    seed: jax.Array  # (C,) uint32
    stepped: jax.Array  # (C,) bool, the crack follows the mortar joints of a brick wall


def _walk(rng: _Rng, n_seg: int, heading0, turn_sigma):
    """Heading random walk: AR(1) deviations around ``heading0``; returns steps (n_seg, 2)."""
    eps = rng.normal((n_seg,)) * turn_sigma
    # AR(1) deviation h_i = 0.65 h_{i-1} + eps_i, written as a lower-triangular filter
    i = jnp.arange(n_seg)
    lag = i[:, None] - i[None, :]
    filt = jnp.where(lag >= 0, 0.65 ** jnp.maximum(lag, 0).astype(jnp.float32), 0.0)
    head = heading0 + filt @ eps
    length = 1.0 + 0.45 * rng.uniform((n_seg,), -1.0, 1.0)
    return jnp.stack([jnp.cos(head), jnp.sin(head)], axis=-1) * length[:, None]


def _one_crack(seed, center_uv, length, width, angle, present):
    rng = _Rng(seed, 2, block=_WALK_CRACK_DRAWS)
    n = STEM_PTS - 1
    turn = rng.uniform((), 0.12, 0.5)
    steps = _walk(rng, n, 0.0, turn)
    pts = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(steps, axis=0)])
    d = pts[-1] - pts[0]
    rot = angle - jnp.arctan2(d[1], d[0])
    scale = length / jnp.maximum(jnp.linalg.norm(d), 1e-9)
    c, s = jnp.cos(rot), jnp.sin(rot)
    r = jnp.array([[c, -s], [s, c]])
    stem = ((pts - 0.5 * (pts[0] + pts[-1])) * scale) @ r.T + center_uv
    seg = jnp.linalg.norm(stem[1:] - stem[:-1], axis=-1)
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    t = arc / jnp.maximum(arc[-1], 1e-9)
    jitter = 1.0 + 0.35 * rng.uniform((STEM_PTS,), -1.0, 1.0)
    w = jnp.sqrt(jnp.clip(jnp.sin(jnp.pi * t), 0.0, 1.0)) * jitter
    w = w / jnp.max(w) * width
    w = w.at[0].set(0.0).at[-1].set(0.0)

    uv = [stem]
    ws = [w]
    arcs = [arc]
    valid = [jnp.full((STEM_PTS,), present)]
    nb = BRANCH_PTS - 1
    for _ in range(N_BRANCHES):
        on = present & (rng.uniform() < 0.55)
        j = jnp.floor(rng.uniform((), 3.0, STEM_PTS - 3.0)).astype(jnp.int32)
        tang = stem[j + 1] - stem[j - 1]
        side = jnp.where(rng.uniform() < 0.5, -1.0, 1.0)
        u3 = rng.uniform((3,))
        head0 = jnp.arctan2(tang[1], tang[0]) + side * (0.35 + 0.75 * u3[0])
        blen = length * (0.12 + 0.33 * u3[1])
        bsteps = _walk(rng, nb, head0, turn)
        bpts = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(bsteps, axis=0)])
        bpts = bpts * (blen / jnp.maximum(jnp.sum(jnp.linalg.norm(bsteps, axis=-1)), 1e-9)) + stem[j]
        bt = jnp.arange(BRANCH_PTS) / nb
        bw = w[j] * (0.35 + 0.4 * u3[2]) * (1.0 - bt) ** 0.8
        bseg = jnp.linalg.norm(bpts[1:] - bpts[:-1], axis=-1)
        barc = arc[j] + jnp.concatenate([jnp.zeros(1), jnp.cumsum(bseg)])
        uv += [bpts[:1], bpts]
        ws += [jnp.zeros(1), bw]
        arcs += [jnp.zeros(1), barc]
        valid += [jnp.zeros((1,), bool), jnp.full((BRANCH_PTS,), on)]
    depth = jnp.clip(0.5 + 0.25 * rng.uniform() + 8.0 * width, 0.5, 0.95)
    wig = jnp.minimum(0.12 * length / n, 0.8 * width + 0.003) * rng.uniform((), 0.4, 1.2)
    wfreq = 1.0 / jnp.maximum(0.3 * length / n, 1e-3)
    return (
        jnp.concatenate(uv),
        jnp.concatenate(ws),
        jnp.concatenate(arcs),
        jnp.concatenate(valid),
        depth,
        wig,
        wfreq,
    )


def _stepped_crack(seed, center_uv, length, width, angle, present, pv, pu):
    """A crack through the mortar joints of running-bond brick: one polyline of ``N_PTS`` points.

    It climbs course by course: up a head joint, along the bed joint to the head joint of the next
    course nearest the line from ``center_uv - d/2`` to ``center_uv + d/2`` (``d``: the scene's
    length and angle), so steep cracks come out toothed and shallow ones stair-stepped; it starts
    and ends on a bed joint at the line's two ``u`` ends. At most ``(N_PTS - 2) // 2`` vertical
    steps: a crack of more courses steps several at a time (straight up through the bricks between).
    """
    rng = _Rng(seed, 3, block=_STEPPED_CRACK_DRAWS)
    n_max = (N_PTS - 2) // 2
    du = length * jnp.cos(angle) * jnp.where(jnp.sin(angle) < 0, -1.0, 1.0)  # walk upwards
    dv = jnp.abs(length * jnp.sin(angle))
    k = jnp.maximum(1.0, jnp.ceil(dv / pv / n_max))  # courses per vertical step
    n_s = jnp.clip(jnp.round(dv / pv / k), 1, n_max).astype(jnp.int32)
    v0 = jnp.round((center_uv[1] - 0.5 * n_s * k * pv) / pv) * pv
    u_s = center_uv[0] - 0.5 * du
    i = jnp.arange(n_max)
    v_i = v0 + i * k * pv
    off = jnp.where(jnp.round(v_i / pv).astype(jnp.int32) % 2 == 1, 0.5 * pu, 0.0)
    u_t = u_s + (i + 0.5) / n_s * du
    h_i = jnp.round((u_t + off) / pu) * pu - off  # nearest head joint of the course above v_i
    steps = jnp.stack([jnp.stack([h_i, v_i], -1), jnp.stack([h_i, v_i + k * pv], -1)], 1).reshape(-1, 2)
    end = jnp.stack([u_s + du, v0 + n_s * k * pv])
    pts = jnp.concatenate([jnp.stack([u_s, v0])[None], steps, end[None], end[None]])  # (N_PTS, 2)
    j = jnp.arange(N_PTS)
    n_pts = 2 * n_s + 2
    pts = jnp.where((j >= n_pts - 1)[:, None], end, pts)
    valid = (j < n_pts) & present
    seg = jnp.linalg.norm(pts[1:] - pts[:-1], axis=-1)
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    t = arc / jnp.maximum(arc[n_pts - 1], 1e-9)
    jitter = 1.0 + 0.2 * rng.uniform((N_PTS,), -1.0, 1.0)
    w = jnp.sqrt(jnp.clip(3.0 * jnp.sin(jnp.pi * jnp.clip(t, 0.0, 1.0)), 0.0, 1.0)) * jitter
    w = jnp.where((j > 0) & (j < n_pts - 1), w, 0.0)
    w = w / jnp.maximum(jnp.max(w), 1e-9) * width
    depth = jnp.clip(0.7 + 0.2 * rng.uniform() + 6.0 * width, 0.7, 0.97)
    wig = (0.15 * width + 0.0008) * rng.uniform((), 0.5, 1.0)  # straight-edged: small jaggedness ...
    return pts, w, arc, valid, depth, wig, jnp.float32(1.0 / 0.03)  # ... every ~3 cm along the joint


def crack_geometry(scene: Scene, look: WallLook | None = None) -> CrackGeom:
    """Polylines, widths and appearance of one world's cracks (deterministic from the seeds).

    On brick walls a crack follows the mortar joints (:func:`_stepped_crack`) with the look's
    ``step_p``; otherwise it is a random-walk stem with branches (:func:`_one_crack`). ``look``:
    ``wall_look(scene.texture_seed)`` where the caller has it (drawn here otherwise).
    """
    args = (
        scene.crack_seed,
        scene.crack_uv_m,
        scene.crack_len_m,
        scene.crack_width_m,
        scene.crack_angle_rad,
        scene.crack_mask,
    )
    look = wall_look(scene.texture_seed) if look is None else look
    pv, pu = brick_pitch_m(look)
    walk = jax.vmap(_one_crack)(*args)
    step = jax.vmap(_stepped_crack, in_axes=(0, 0, 0, 0, 0, 0, None, None))(*args, pv, pu)
    stepped = hash01(jnp.asarray(scene.crack_seed, jnp.int32), jnp.int32(4), jnp.uint32(0x5EED)) < look.step_p
    pick = lambda a, b: jnp.where(stepped.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
    uv, w, arc, valid, depth, wig, wfreq = (pick(a, b) for a, b in zip(walk, step, strict=True))
    return CrackGeom(
        uv_m=uv,
        width_m=w,
        arclen_m=arc,
        valid=valid,
        depth=depth,
        wiggle_m=wig,
        wiggle_freq=wfreq,
        seed=jnp.asarray(scene.crack_seed, jnp.uint32),
        stepped=stepped,
    )


def wall_to_world(scene: Scene, wall_idx: jax.Array, uv_m: jax.Array) -> jax.Array:
    """Wall coordinates ``(..., 2)`` on walls ``wall_idx`` ``(...)`` -> world points ``(..., 3)``."""
    p0, _, _, tangent, _, _ = wall_frames(scene.fp_xy_w, scene.fp_mask)
    xy = p0[wall_idx] + tangent[wall_idx] * uv_m[..., :1]
    return jnp.concatenate([xy, uv_m[..., 1:2]], axis=-1)


def crack_polyline_uv(scene: Scene) -> tuple[jax.Array, jax.Array]:
    """Crack polylines in wall coordinates: ``uv_m (C, P, 2)``, ``valid (C, P)`` bool.

    Segment ``i`` of crack ``c`` joins points ``i`` and ``i + 1`` iff both are valid.
    """
    g = crack_geometry(scene)
    return g.uv_m, g.valid


def crack_polyline_w(scene: Scene) -> tuple[jax.Array, jax.Array]:
    """Crack polylines in the world frame: ``pts_w (C, P, 3)``, ``valid (C, P)`` bool.

    Same packing as :func:`crack_polyline_uv`; points lie on the wall surface.
    """
    g = crack_geometry(scene)
    wall = jnp.broadcast_to(scene.crack_wall[:, None], g.valid.shape)
    return wall_to_world(scene, wall, g.uv_m), g.valid


def point_polyline_distance(point: jax.Array, pts: jax.Array, valid: jax.Array) -> jax.Array:
    """Distance (m) from ``point (D,)`` to a packed polyline ``pts (P, D)``, ``valid (P,)``; inf if empty."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = jnp.clip(jnp.sum((point - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    d = jnp.linalg.norm(point - (a + t[:, None] * ab), axis=-1)
    seg_ok = valid[:-1] & valid[1:]
    return jnp.min(jnp.where(seg_ok, d, jnp.inf))


def distance_to_cracks(scene: Scene, point_w: jax.Array) -> jax.Array:
    """Distance (m) from a world point ``(3,)`` to each crack's polyline, ``(C,)`` (inf if masked)."""
    pts, valid = crack_polyline_w(scene)
    return jax.vmap(point_polyline_distance, in_axes=(None, 0, 0))(point_w, pts, valid)


def crack_coverage(geom: CrackGeom, crack_wall, wall_idx, u_m, v_m, sigma_m):
    """Anti-aliased crack coverage and darkening at wall samples.

    Args:
      geom: the world's crack geometry.
      crack_wall: (C,) int32, wall of each crack.
      wall_idx: (N,) int32 wall index of each sample (negative: not a wall).
      u_m, v_m, sigma_m: (N,) wall coordinates and footprint std, m.

    Returns:
      coverage (N,) in [0, 1] (fraction of the footprint covered by a crack),
      darkening (N,) in [0, 1] (multiply the albedo by ``1 - darkening``),
      width_m (N,) local width of the nearest crack (0 where none is near).
    """
    c = geom.uv_m.shape[0]
    if c == 0:
        z = jnp.zeros_like(u_m)
        return z, z, z
    # keep XLA from fusing (and re-computing) the producers of u, v, sigma into the N x C x S loop
    u_m, v_m, sigma_m, wall_idx = jax.lax.optimization_barrier((u_m, v_m, sigma_m, wall_idx))
    seg_ok = geom.valid[:, :-1] & geom.valid[:, 1:]
    on = (crack_wall[None, :] == wall_idx[:, None]) & jnp.any(seg_ok, axis=-1)[None, :]  # (N, C)
    # Only samples within reach of a crack on their wall can see it (crack_reach_m): they are gathered
    # and shaded CRACK_PASS_SAMPLES at a time, the rest stay exactly zero, as the full kernel gives them.
    # A frame that sees no crack runs no pass (a real loop when one world is rendered at a time).
    n = u_m.shape[0]
    near = on & (_bbox_distance_m(geom, u_m, v_m) < crack_reach_m(geom, sigma_m))  # (N, C)
    hit = jnp.any(near, axis=1)
    m = min(CRACK_PASS_SAMPLES, n)
    n_pad = -(-n // m) * m
    slot = jnp.where(hit, jnp.cumsum(hit.astype(jnp.int32)) - 1, n_pad)
    rows = jnp.full((n_pad,), n, jnp.int32).at[slot].set(jnp.arange(n, dtype=jnp.int32), mode="drop")

    def one_pass(j, acc):
        r = jax.lax.dynamic_slice_in_dim(rows, j * m, m)  # padding rows (n) are dropped on write
        g = jnp.minimum(r, n - 1)
        out = _crack_coverage(geom, on[g], u_m[g], v_m[g], sigma_m[g], seg_ok)
        return tuple(a.at[r].set(o, mode="drop") for a, o in zip(acc, out, strict=True))

    z = jnp.zeros_like(u_m)
    n_pass = (jnp.sum(hit.astype(jnp.int32)) + m - 1) // m
    return jax.lax.fori_loop(0, n_pass, one_pass, (z, z, z))


CRACK_PASS_SAMPLES = 4096  # samples per pass of the crack-coverage kernel (a frame has ~110k)


def _bbox_distance_m(geom: CrackGeom, u_m, v_m) -> jax.Array:
    """Distance (m) from wall samples ``(N,)`` to each crack's bounding box of valid points, ``(N, C)``."""
    inf = jnp.float32(jnp.inf)
    u, v = geom.uv_m[..., 0], geom.uv_m[..., 1]
    lo_u, hi_u = jnp.min(jnp.where(geom.valid, u, inf), -1), jnp.max(jnp.where(geom.valid, u, -inf), -1)
    lo_v, hi_v = jnp.min(jnp.where(geom.valid, v, inf), -1), jnp.max(jnp.where(geom.valid, v, -inf), -1)
    du = jnp.maximum(jnp.maximum(lo_u[None] - u_m[:, None], u_m[:, None] - hi_u[None]), 0.0)
    dv = jnp.maximum(jnp.maximum(lo_v[None] - v_m[:, None], v_m[:, None] - hi_v[None]), 0.0)
    return jnp.sqrt(du * du + dv * dv)


def crack_reach_m(geom: CrackGeom, sigma_m) -> jax.Array:
    """Distance (m) from crack ``c`` beyond which a sample of footprint std ``sigma_m (N,)`` gets exactly
    zero coverage, darkening and width from it, ``(N, C)``.

    The widest term is the halo, ``line_coverage(d_eff, 3 w + 2 mm, sqrt(sigma^2 + w^2 / 4))``; a
    ``line_coverage`` is exactly 0 in float32 once both edges are over 5.5 stds away (``ndtr`` rounds
    to 0 there), and ``d_eff`` is at least the distance to the polyline less the wiggle, ``|off| <=
    1.6 * 4 * wiggle_m`` (``|gnoise| <= 4``). With ``w`` the crack's widest point: ``d >= 1.5 w +
    1 mm + 5.5 (sigma + w / 2) + 6.4 wiggle``. The 7 stds and 2 mm here leave a margin."""
    w = jnp.max(geom.width_m, axis=-1)[None]  # (1, C)
    return 5.0 * w + 0.002 + 7.0 * sigma_m[:, None] + 7.0 * geom.wiggle_m[None]


def _crack_coverage(geom: CrackGeom, on, u_m, v_m, sigma_m, seg_ok):
    """:func:`crack_coverage` where some sample is on a cracked wall; ``on`` (N, C): sample on crack's wall."""
    c = geom.uv_m.shape[0]
    p = jnp.stack([u_m, v_m], axis=-1)  # (N, 2)
    a = geom.uv_m[:, :-1]  # (C, S, 2)
    ab = geom.uv_m[:, 1:] - a
    l2 = jnp.maximum(jnp.sum(ab * ab, -1), 1e-18)  # (C, S)
    # pass 1 (fused over N x C x S): squared distance to every segment, argmin per crack
    apx = p[:, None, None, 0] - a[None, ..., 0]
    apy = p[:, None, None, 1] - a[None, ..., 1]
    t_all = jnp.clip((apx * ab[None, ..., 0] + apy * ab[None, ..., 1]) / l2[None], 0.0, 1.0)
    qx = apx - t_all * ab[None, ..., 0]
    qy = apy - t_all * ab[None, ..., 1]
    d2 = jnp.where(seg_ok[None], qx * qx + qy * qy, jnp.inf)
    k = jnp.argmin(d2, axis=-1)  # (N, C)
    # pass 2 (N x C): geometry of the nearest segment
    ci = jnp.arange(c)[None, :]
    a_k = a[ci, k]  # (N, C, 2)
    ab_k = ab[ci, k]
    l2_k = l2[ci, k]
    ap = p[:, None, :] - a_k
    t = jnp.clip(jnp.sum(ap * ab_k, -1) / l2_k, 0.0, 1.0)
    q = ap - t[..., None] * ab_k
    d = jnp.sqrt(jnp.sum(q * q, -1) + 1e-20)
    perp = (ab_k[..., 0] * ap[..., 1] - ab_k[..., 1] * ap[..., 0]) / jnp.sqrt(l2_k)
    wa, wb = geom.width_m[ci, k], geom.width_m[ci, k + 1]
    sa, sb = geom.arclen_m[ci, k], geom.arclen_m[ci, k + 1]
    w = wa + t * (wb - wa)
    s = sa + t * (sb - sa)
    any_ok = jnp.any(seg_ok, axis=-1)[None, :]
    w = jnp.where(any_ok, w, 0.0)
    sig = sigma_m[:, None]
    wf = geom.wiggle_freq[None]
    off = geom.wiggle_m[None] * (
        0.8 * gnoise(s * wf, 0.37, geom.seed[None])
        + 0.5 * gnoise(s * 2.3 * wf, 3.7, geom.seed[None] + jnp.uint32(1))
        + 0.3 * gnoise(s * 5.3 * wf, 1.3, geom.seed[None] + jnp.uint32(2))
    )
    along2 = jnp.maximum(d * d - perp * perp, 0.0)
    d_eff = jnp.sqrt(along2 + (perp - off) ** 2)
    s_tot = jnp.sqrt(sig * sig + (0.15 * w) ** 2)
    cov = line_coverage(d_eff, w, s_tot)
    core = line_coverage(d_eff, 0.5 * w, s_tot)
    halo = line_coverage(d_eff, 3.0 * w + 0.002, jnp.sqrt(sig * sig + (0.5 * w) ** 2))
    cov = jnp.where(on, cov, 0.0)
    dark = jnp.where(on, geom.depth[None] * (0.55 * cov + 0.45 * core) + 0.12 * halo, 0.0)
    wn = jnp.where(on & (d < w + 4 * sig), w, 0.0)
    return (
        jnp.clip(jnp.max(cov, axis=1), 0.0, 1.0),
        jnp.clip(jnp.max(dark, axis=1), 0.0, 1.0),
        jnp.max(wn, axis=1),
    )
