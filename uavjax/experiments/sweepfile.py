"""Sweep files: a TOML mission config plus a ``[sweep]`` table, expanded into per-world inputs.

A sweep file holds a mission config (any section of :class:`uavjax.mission.settings.Config`
by its own name, e.g. ``[control.pid] kp = 1.0``) and a ``[sweep]`` table::

    [sweep]
    seed = 0                 # every key below derives from it
    buildings = 4            # building draws (footprint, size)
    crack_placements = 2     # crack draws on each building
    noise_seeds = 2          # sensor / process noise draws
    mode = "grid"            # "grid" | "random"
    samples = 16             # settings drawn in random mode
    rank_by = "loc_err_median_m"   # picks the best / median / worst worlds to record
    record = [0, 5]          # more worlds to record (indices)
    reference = 0            # setting the paired differences are taken to (or {"control.pid.kp" = 1.0})
    allow_inert = []         # axes allowed although they can change only the covariance (see below)

    [sweep.axes]             # dotted paths of per-world fields
    "control.pid.kp" = [0.5, 1.0, 2.0]            # grid (or random choice) values
    "control.pid.kd" = {uniform = [0.1, 1.0]}     # random mode only
    "control.pid.ki" = {log_uniform = [1e-5, 1e-2]}

Worlds are settings x buildings x crack placements x noise seeds, in that
order (world ``i`` = ``((s * B + b) * C + c) * N + n``). Each world has its own
validated :class:`Config`, a building key ``fold_in(k_b, b)``, a crack key
``fold_in(fold_in(k_c, b), c)`` and a noise key ``fold_in(fold_in(fold_in(k_n, b), c), n)``
where ``k_b, k_c, k_n`` derive from ``seed``. So noise draws are shared across
settings (paired comparisons), and no world's randomness depends on its
chunk or device: every world gets the same inputs for any chunk size and
device count. The results are then bit-identical for the same chunk size and
device count (so ``--resume`` reproduces an uninterrupted run exactly) and
equal up to float32 rounding otherwise (XLA compiles a different program per
batch shape and partitioning; measured on CPU: <= 1e-5 relative over a 6 s
flight, chaotic flights may amplify it).

Everything is validated before anything runs; errors are
:class:`uavjax.core.config.ConfigError` naming the dotted path. That includes an axis that
cannot change the mission in any setting (:func:`inert_reason`: a Kalman-filter noise or gate
whose updates are all switched off), unless ``allow_inert`` names it.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.metadata
import itertools
import json
import math
import platform
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core import config as cfgmod
from uavjax.core.config import ConfigError
from uavjax.experiments.schema import METRICS
from uavjax.mission.settings import Config
from uavjax.world.scene import Scene, SceneConfig, place_cracks, sample_scene

SWEEP_KEYS = (
    "seed",
    "buildings",
    "crack_placements",
    "noise_seeds",
    "mode",
    "samples",
    "axes",
    "rank_by",
    "record",
    "reference",
    "allow_inert",
)
MODES = ("grid", "random")
BUILTIN = Path(__file__).with_name("default_sweep.toml")


@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept field.

    ``kind`` is ``grid`` / ``choice`` (``values`` are the values) or
    ``uniform`` / ``log_uniform`` (``values`` is ``(lo, hi)``).
    """

    path: str
    kind: str
    values: tuple
    is_int: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"path": self.path, "kind": self.kind, "values": list(self.values)}


@dataclasses.dataclass
class Plan:
    """An expanded, validated sweep."""

    source: str  # file the sweep came from
    text_sha256: str
    raw: dict[str, Any]  # parsed TOML
    cfg: Config  # validated base config (its static fields hold for every world)
    seed: int
    n_buildings: int
    n_cracks: int
    n_noise: int
    mode: str
    samples: int | None
    rank_by: str
    record: tuple[int, ...]
    axes: list[Axis]
    settings: list[dict[str, float]]  # swept values of each setting
    setting_cfgs: list[Config]
    reference: int = 0  # the setting paired differences are taken against
    warnings: list[str] = dataclasses.field(default_factory=list)  # axes that can change only a few columns

    @property
    def worlds_per_setting(self) -> int:
        return self.n_buildings * self.n_cracks * self.n_noise

    @property
    def n_worlds(self) -> int:
        return len(self.settings) * self.worlds_per_setting

    def world_index(self, worlds: np.ndarray) -> dict[str, np.ndarray]:
        """Setting, building, crack placement and noise seed of each world index ``(n,)``."""
        w = np.asarray(worlds, np.int64)
        n = w % self.n_noise
        c = (w // self.n_noise) % self.n_cracks
        b = (w // (self.n_noise * self.n_cracks)) % self.n_buildings
        s = w // self.worlds_per_setting
        return {"world": w, "setting": s, "building": b, "crack_placement": c, "noise_seed": n}

    def world_config(self, world: int) -> Config:
        """The full validated config of one world."""
        return self.setting_cfgs[int(self.world_index(np.array([world]))["setting"][0])]

    def fingerprint(self) -> str:
        """Hash of everything that decides the worlds and their results."""
        blob = json.dumps(
            {"raw": self.raw, "n_worlds": self.n_worlds, "uavjax": package_version("uavjax")},
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(blob.encode()).hexdigest()

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "buildings": self.n_buildings,
            "crack_placements": self.n_cracks,
            "noise_seeds": self.n_noise,
            "mode": self.mode,
            "samples": self.samples,
            "rank_by": self.rank_by,
            "record": list(self.record),
            "reference": self.reference,
            "n_settings": len(self.settings),
            "n_worlds": self.n_worlds,
        }


# --------------------------------------------------------------------------------------------------
# Parsing and expansion


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int_key(sweep: Mapping, name: str, default: int, lo: int) -> int:
    v = sweep.get(name, default)
    if not isinstance(v, int) or isinstance(v, bool):
        raise ConfigError(f"sweep.{name}: expected an integer, got {v!r}")
    if v < lo:
        raise ConfigError(f"sweep.{name}: must be >= {lo}, got {v!r}")
    return v


def _set_path(d: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    for p in parts[:-1]:
        sub = d.get(p)
        if not isinstance(sub, dict):
            sub = {}
            d[p] = sub
        d = sub
    d[parts[-1]] = value


def _with_values(base: Mapping, values: Mapping[str, Any]) -> dict:
    d = copy.deepcopy(dict(base))
    for path, v in values.items():
        _set_path(d, path, v)
    return d


def _validated(base: Mapping, values: Mapping[str, Any], what: str) -> Config:
    try:
        return cfgmod.from_dict(Config, _with_values(base, values))
    except ConfigError as e:
        raise ConfigError(f"{what}: {e}") from None


def _parse_axis(path: Any, spec: Any, mode: str) -> Axis:
    where = f"sweep.axes.{path}"
    if not isinstance(path, str) or not path or any(not p for p in path.split(".")):
        raise ConfigError(f"{where}: not a dotted field path")
    try:
        f = cfgmod.field_at(Config, path)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    if f.metadata.get("nested"):
        raise ConfigError(f"{where}: is a table, not a value")
    if f.metadata.get("static"):
        section = path.rsplit(".", 1)[0]
        msg = f"static (shape-changing) field, cannot vary per world; set it in [{section}]"
        raise ConfigError(f"{where}: {msg}")
    default = f.default
    if isinstance(default, bool) or not isinstance(default, (int, float)):
        raise ConfigError(f"{where}: only numeric fields can be swept (default is {default!r})")
    is_int = isinstance(default, int)

    if isinstance(spec, list):
        if not spec:
            raise ConfigError(f"{where}: empty list of values")
        for i, v in enumerate(spec):
            if not _is_number(v):
                raise ConfigError(f"{where}[{i}]: expected a number, got {v!r}")
            if not math.isfinite(v):
                raise ConfigError(f"{where}[{i}]: must be finite, got {v!r}")
        return Axis(path, "grid" if mode == "grid" else "choice", tuple(spec), is_int)
    if isinstance(spec, Mapping):
        if mode == "grid":
            raise ConfigError(f'{where}: a range table needs mode = "random" (grid axes are lists of values)')
        kinds = [k for k in spec if k in ("uniform", "log_uniform")]
        extra = [k for k in spec if k not in ("uniform", "log_uniform")]
        if extra:
            raise ConfigError(f"{where}.{extra[0]}: unknown key (known: log_uniform, uniform)")
        if len(kinds) != 1:
            raise ConfigError(f"{where}: give exactly one of uniform = [lo, hi] or log_uniform = [lo, hi]")
        kind = kinds[0]
        rng = spec[kind]
        if not isinstance(rng, list) or len(rng) != 2 or not all(_is_number(v) for v in rng):
            raise ConfigError(f"{where}.{kind}: expected [lo, hi] (two numbers), got {rng!r}")
        lo, hi = rng
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ConfigError(f"{where}.{kind}: bounds must be finite, got {rng!r}")
        if lo > hi:
            raise ConfigError(f"{where}.{kind}: need lo <= hi, got {rng!r}")
        if kind == "log_uniform" and lo <= 0:
            raise ConfigError(f"{where}.log_uniform: bounds must be > 0, got {rng!r}")
        return Axis(path, kind, (lo, hi), is_int)
    raise ConfigError(f"{where}: expected a list of values or a table {{uniform = [lo, hi]}}, got {spec!r}")


def _cast(axis: Axis, v: float) -> float | int:
    return int(round(v)) if axis.is_int else float(v)


def _expand_settings(axes: list[Axis], mode: str, samples: int | None, seed: int) -> list[dict[str, Any]]:
    if not axes:
        return [{}] * (samples if mode == "random" else 1)
    if mode == "grid":
        return [
            {a.path: _cast(a, v) for a, v in zip(axes, combo, strict=True)}
            for combo in itertools.product(*(a.values for a in axes))
        ]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    cols = []
    for a in axes:
        if a.kind == "uniform":
            col = rng.uniform(a.values[0], a.values[1], samples)
        elif a.kind == "log_uniform":
            col = np.exp(rng.uniform(math.log(a.values[0]), math.log(a.values[1]), samples))
        else:
            col = np.asarray(a.values, np.float64)[rng.integers(0, len(a.values), samples)]
        cols.append(col)
    return [{a.path: _cast(a, col[i]) for a, col in zip(axes, cols, strict=True)} for i in range(samples)]


def parse_sweep(raw: Mapping[str, Any], source: str = "<mapping>", text: str | None = None) -> Plan:
    """Validate a parsed sweep file and expand it into a :class:`Plan`.

    Raises:
      ConfigError: naming the dotted path of the first bad key or value.
    """
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{source}: expected a table")
    raw = dict(raw)
    sweep = raw.get("sweep", {})
    if not isinstance(sweep, Mapping):
        raise ConfigError(f"sweep: expected a table, got {sweep!r}")
    for k in sweep:
        if k not in SWEEP_KEYS:
            raise ConfigError(f"sweep.{k}: unknown key (known: {', '.join(sorted(SWEEP_KEYS))})")
    base = {k: v for k, v in raw.items() if k != "sweep"}
    cfg = cfgmod.from_dict(Config, base)

    seed = _int_key(sweep, "seed", 0, 0)
    n_b = _int_key(sweep, "buildings", 1, 1)
    n_c = _int_key(sweep, "crack_placements", 1, 1)
    n_n = _int_key(sweep, "noise_seeds", 1, 1)
    mode = sweep.get("mode", "grid")
    if mode not in MODES:
        raise ConfigError(f"sweep.mode: {mode!r} is not one of {list(MODES)}")
    samples = None
    if mode == "random":
        if "samples" not in sweep:
            raise ConfigError('sweep.samples: required with mode = "random"')
        samples = _int_key(sweep, "samples", 1, 1)
    elif "samples" in sweep:
        raise ConfigError('sweep.samples: only used with mode = "random"')
    rank_by = sweep.get("rank_by", "loc_err_median_m")
    if rank_by not in METRICS:
        raise ConfigError(f"sweep.rank_by: {rank_by!r} is not one of {list(METRICS)}")
    axes_raw = sweep.get("axes", {})
    if not isinstance(axes_raw, Mapping):
        raise ConfigError(f"sweep.axes: expected a table, got {axes_raw!r}")
    axes = [_parse_axis(p, s, mode) for p, s in axes_raw.items()]

    # Each value alone (so the message names the value), then every setting (cross-field checks).
    for a in axes:
        if a.kind in ("grid", "choice"):
            for i, v in enumerate(a.values):
                _validated(base, {a.path: _cast(a, v)}, f"sweep.axes.{a.path}[{i}] = {v!r}")
        else:
            for v in a.values:
                _validated(base, {a.path: _cast(a, v)}, f"sweep.axes.{a.path}.{a.kind} bound {v!r}")
    settings = _expand_settings(axes, mode, samples, seed)
    setting_cfgs = [
        _validated(base, s, f"sweep setting {i} ({', '.join(f'{k}={v!r}' for k, v in s.items())})")
        for i, s in enumerate(settings)
    ]
    plan = Plan(
        source=source,
        text_sha256=hashlib.sha256((text or json.dumps(raw, sort_keys=True, default=str)).encode()).hexdigest(),
        raw=raw,
        cfg=cfg,
        seed=seed,
        n_buildings=n_b,
        n_cracks=n_c,
        n_noise=n_n,
        mode=mode,
        samples=samples,
        rank_by=rank_by,
        record=(),
        axes=axes,
        settings=settings,
        setting_cfgs=setting_cfgs,
    )
    rec = sweep.get("record", [])
    if not isinstance(rec, list) or not all(isinstance(w, int) and not isinstance(w, bool) for w in rec):
        raise ConfigError(f"sweep.record: expected a list of world indices, got {rec!r}")
    plan.record = tuple(_check_worlds(rec, plan.n_worlds, "sweep.record"))
    plan.reference = _reference(sweep.get("reference", 0), settings)
    plan.warnings = _check_inert(axes, setting_cfgs, sweep.get("allow_inert", []))
    return plan


#: Filter settings that act only through one aiding sensor's update (else every update).
_AIDED_BY = {
    "r_baro_m": ("baro",),
    "q_baro_bias_m_rthz": ("baro",),
    "p0_baro_bias_m": ("baro",),
    "baro_reset_after": ("baro",),
    "r_range_m": ("range",),
    "range_pointing_sigma_rad": ("range", "scan"),
    "r_scan_m": ("scan",),
    "scan_min_points": ("scan",),
    "scan_inlier_frac": ("scan",),
    "r_pad_m": ("pad",),
    "r_pad_per_m": ("pad",),
    "gps_cov_m2": ("gps",),
    "gps_multipath_m": ("gps",),
    "gps_multipath_scale_m": ("gps",),
    "gps_reset_after": ("gps",),
    "reset_vel_sigma_mps": ("gps",),
}
_ALL_AIDING = ("baro", "range", "gps", "pad", "scan")


def inert_reason(path: str, cfg: Config) -> tuple[str, str] | None:
    """Why axis ``path`` cannot change the flight in setting ``cfg``: ``(severity, message)`` or None.

    ``"refuse"``: a Kalman-filter noise or gate setting whose updates are all switched off: the
    state estimate (and so the flight, the captures and the localisation) does not depend on it;
    only the covariance does (``nees_mean``, ``est_in_3sigma_frac``). ``"warn"``: under ``mission.nav_source = "truth"``
    the estimator and its sensors change only the estimate's own columns (``est_*``, ``nees_mean``).
    """
    parts = path.split(".")
    if cfg.mission.nav_source == "truth" and parts[0] in ("estimation", "sensors"):
        return "warn", 'mission.nav_source is "truth": it changes only the estimate\'s columns (est_*, nees_mean)'
    if parts[0] != "estimation" or len(parts) != 2 or parts[1].startswith("use_"):
        return None
    needs = _AIDED_BY.get(parts[1], _ALL_AIDING)
    if any(float(np.max(getattr(cfg.estimation, f"use_{s}"))) > 0 for s in needs):
        return None
    on = " / ".join(f"estimation.use_{s}" for s in needs)
    return "refuse", (
        f"only the Kalman filter's covariance depends on it with {on} = 0 (no update uses it): the estimate, the "
        "flight and every metric but the covariance's (nees_mean, est_in_3sigma_frac) are the same in each setting"
    )


def _check_inert(axes: list[Axis], setting_cfgs: list[Config], allow: Any) -> list[str]:
    """Refuse (ConfigError) an axis that cannot act in any setting, unless ``sweep.allow_inert`` names it
    (or is true); return the warnings (allowed inert axes, truth-navigation axes)."""
    if not (isinstance(allow, bool) or (isinstance(allow, list) and all(isinstance(a, str) for a in allow))):
        raise ConfigError(f"sweep.allow_inert: expected true or a list of axis paths, got {allow!r}")
    warnings = []
    for a in axes:
        reasons = [inert_reason(a.path, c) for c in setting_cfgs]
        if any(r is None for r in reasons):
            continue
        severity, msg = reasons[0]
        if severity == "refuse" and not (allow is True or (isinstance(allow, list) and a.path in allow)):
            raise ConfigError(
                f"sweep.axes.{a.path}: cannot change the mission: {msg}. Switch an aiding sensor on, sweep the true "
                f"sensor noise ([sensors]) instead, or add it to sweep.allow_inert for a filter-consistency study"
            )
        warnings.append(f"sweep.axes.{a.path}: {msg}")
    return warnings


def _reference(spec: Any, settings: list[dict[str, Any]]) -> int:
    """``sweep.reference``: a setting index, or a table of swept values naming exactly one setting."""
    if isinstance(spec, int) and not isinstance(spec, bool):
        if not 0 <= spec < len(settings):
            raise ConfigError(f"sweep.reference: setting {spec} is not in 0..{len(settings) - 1}")
        return spec
    if isinstance(spec, Mapping):
        hits = [
            i
            for i, st in enumerate(settings)
            if all(k in st and math.isclose(float(st[k]), float(v), rel_tol=1e-9) for k, v in spec.items())
        ]
        if len(hits) != 1:
            raise ConfigError(f"sweep.reference: {dict(spec)!r} matches {len(hits)} settings, need exactly one")
        return hits[0]
    raise ConfigError(f"sweep.reference: expected a setting index or a table of swept values, got {spec!r}")


def _check_worlds(worlds: Sequence[int], n_worlds: int, what: str) -> list[int]:
    for w in worlds:
        if not 0 <= w < n_worlds:
            raise ConfigError(f"{what}: world {w} is not in 0..{n_worlds - 1}")
    return list(worlds)


def parse_override(text: str) -> tuple[str, Any]:
    """``"dotted.key=VALUE"`` (VALUE in TOML syntax: ``4``, ``0.5``, ``"truth"``, ``[1, 2]``) -> ``(key, value)``."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set: expected dotted.key=VALUE, got {text!r}")
    try:
        return key, tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        # A bare word is a string (so --set mission.nav_source=truth works without quotes).
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-]*", value.strip()):
            return key, value.strip()
        raise ConfigError(f"--set {key}: {value!r} is not a TOML value") from None


def load_sweep(path: str | Path | None = None, overrides: Sequence[tuple[str, Any]] = ()) -> Plan:
    """Read, validate and expand a sweep file (``None``: the built-in default).

    ``overrides``: ``(dotted key, value)`` pairs set in the parsed file before validation (e.g.
    ``("sweep.buildings", 4)``: the same sweep on fewer worlds); they enter the plan's fingerprint.
    """
    path = BUILTIN if path is None else Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    for key, value in overrides:
        _set_path(raw, key, value)
    if overrides:
        text += "\n# --set " + " ".join(f"{k}={v!r}" for k, v in overrides)
    try:
        return parse_sweep(raw, str(path), text)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


# --------------------------------------------------------------------------------------------------
# Per-world inputs


def world_keys(plan: Plan, worlds: np.ndarray) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Building, crack and noise keys ``(n,)`` of world indices ``worlds`` (n,), from the sweep seed."""
    ix = plan.world_index(worlds)
    root = jax.random.key(plan.seed)
    k_b, k_c, k_n = (jax.random.fold_in(root, i) for i in range(3))
    b = jnp.asarray(ix["building"], jnp.uint32)
    c = jnp.asarray(ix["crack_placement"], jnp.uint32)
    n = jnp.asarray(ix["noise_seed"], jnp.uint32)
    fold = jax.vmap(jax.random.fold_in, in_axes=(None, 0))
    fold2 = jax.vmap(jax.random.fold_in)
    kb = fold(k_b, b)
    kc = fold2(fold(k_c, b), c)
    kn = fold2(fold2(fold(k_n, b), c), n)
    return kb, kc, kn


def _world_scene(building_key, crack_key, cfg: SceneConfig) -> Scene:
    return place_cracks(crack_key, cfg, sample_scene(building_key, cfg))


_world_scenes = jax.jit(jax.vmap(_world_scene, in_axes=(0, 0, None)), static_argnums=2)


def world_scenes(cfg: SceneConfig, building_keys: jax.Array, crack_keys: jax.Array) -> Scene:
    """Batched scenes ``(n, ...)``: building from ``building_keys``, cracks from ``crack_keys``."""
    return _world_scenes(building_keys, crack_keys, cfg)


def _setting_params(plan: Plan):
    """Per-world leaves of every setting, numpy ``(S,)``."""
    return jax.tree_util.tree_map(np.asarray, cfgmod.stack(plan.setting_cfgs))


def world_inputs(plan: Plan, worlds: np.ndarray, setting_params=None):
    """``(params, scenes, noise_keys)`` of world indices ``worlds`` (n,), as ``mission.run_batch`` wants."""
    worlds = np.asarray(worlds, np.int64)
    sp = _setting_params(plan) if setting_params is None else setting_params
    s = plan.world_index(worlds)["setting"]
    params = jax.tree_util.tree_map(lambda x: x[s], sp)
    kb, kc, kn = world_keys(plan, worlds)
    return params, world_scenes(plan.cfg.scene, kb, kc), kn


def package_version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    names = ("uavjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "numpy", "rerun-sdk")
    return {"python": platform.python_version(), **{n: package_version(n) for n in names}}
