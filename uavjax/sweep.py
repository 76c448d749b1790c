"""Sweeps: a TOML file expanded into worlds, run in chunks sharded over devices.

A sweep file holds a mission config (any section of :class:`uavjax.settings.Config`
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
:class:`uavjax.config.ConfigError` naming the dotted path.

Running (:func:`run_sweep`) writes into ``DIR``::

    manifest.json          config, expanded axes, versions, devices, chunk size, timings
    chunks/chunk_00000.npz one per finished chunk (written atomically; --resume skips them)
    results.parquet/.csv   one row per world
    summary.csv            per setting and metric: mean, median, p95, bootstrap 95% CIs
    plots/*.png            see :mod:`uavjax.results`
    recording.rrd          rerun recording of the best, median and worst worlds

Each chunk is padded to the chunk size (a multiple of the local device
count, so one compiled program serves every chunk), its world axis sharded
over a 1-D mesh of the local devices with ``NamedSharding``, and the padding
dropped after.

Multi-host: ``uavjax sweep FILE --out DIR --distributed [HOST:PORT,N,I]`` in
every process (:func:`init_distributed`: ``jax.distributed.initialize()``
with the coordinator address, process count and this process's id given, or
without them from the cluster environment, e.g. SLURM), with ``DIR`` on a
shared file system; from Python, call :func:`init_distributed` before
:func:`run_sweep`. Each
process then runs chunks ``k`` with ``k % process_count == process_index`` on
its own local devices (the chunks are independent; no collective crosses
hosts), a barrier waits for all, and process 0 assembles the results,
summary, plots and recording. ``--resume`` works the same way.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.metadata
import itertools
import json
import math
import os
import platform
import shutil
import sys
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uavjax import config as cfgmod
from uavjax.config import ConfigError
from uavjax.scene import SHAPES, Scene, SceneConfig, sample_scene, wall_frames
from uavjax.settings import Config

#: Columns every ``mission.run_batch`` result has (first in the results table, in this order).
METRICS = (
    "recall",
    "precision",
    "false_alarms",
    "loc_err_median_m",
    "loc_err_p95_m",
    "coverage",
    "coverage_reachable",
    "unreachable_frac",
    "collisions",
    "min_clearance_m",
    "mission_time_s",
    "path_length_m",
    "energy_j",
    "est_pos_rmse_m",
    "nees_mean",
    "diverged",
)
#: Per-world building columns of the results table.
BUILDING_COLUMNS = (
    "building_shape",
    "building_length_m",
    "building_width_m",
    "building_height_m",
    "building_area_m2",
    "building_perimeter_m",
)
#: World index columns of the results table.
INDEX_COLUMNS = ("world", "seed", "setting", "building", "crack_placement", "noise_seed")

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
)
MODES = ("grid", "random")
CPU_CHUNK_CAP = 256  # worlds per chunk on CPU: bounds the work lost on a kill
GPU_CHUNK_CAP_PER_DEVICE = 65536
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
            {"raw": self.raw, "n_worlds": self.n_worlds, "uavjax": _version("uavjax")},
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
    return plan


def _check_worlds(worlds: Sequence[int], n_worlds: int, what: str) -> list[int]:
    for w in worlds:
        if not 0 <= w < n_worlds:
            raise ConfigError(f"{what}: world {w} is not in 0..{n_worlds - 1}")
    return list(worlds)


def load_sweep(path: str | Path | None = None) -> Plan:
    """Read, validate and expand a sweep file (``None``: the built-in default)."""
    path = BUILTIN if path is None else Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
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


def place_cracks(key: jax.Array, cfg: SceneConfig, scene: Scene) -> Scene:
    """Redraw one world's cracks on its own walls from ``key``, building unchanged.

    Same distribution as :func:`uavjax.scene.sample_scene`: wall chosen with
    probability proportional to its usable length (``crack_margin_m`` off each
    end), position uniform along it and in height, length, width, angle and
    shape seed uniform in their ranges.
    """
    c = cfg.n_cracks
    m = cfg.crack_margin_m
    ks = jax.random.split(key, 7)
    p0, _, length, tangent, _, wmask = wall_frames(scene.fp_xy_w, scene.fp_mask)
    usable = jnp.where(wmask, jnp.maximum(length - 2 * m, 0.0), 0.0)
    wall = jax.random.choice(ks[0], usable.shape[0], (c,), p=usable / usable.sum()).astype(jnp.int32)
    u_m = m + jax.random.uniform(ks[1], (c,)) * usable[wall]
    v_m = jax.random.uniform(ks[2], (c,), minval=m, maxval=scene.height_m - m)
    xy = p0[wall] + tangent[wall] * u_m[:, None]
    lo_l, hi_l = cfg.crack_len_m
    lo_w, hi_w = cfg.crack_width_mm
    return scene.replace(
        crack_wall=wall,
        crack_uv_m=jnp.stack([u_m, v_m], axis=-1),
        crack_center_w=jnp.concatenate([xy, v_m[:, None]], axis=-1),
        crack_len_m=jax.random.uniform(ks[3], (c,), minval=lo_l, maxval=hi_l),
        crack_width_m=jax.random.uniform(ks[4], (c,), minval=lo_w, maxval=hi_w) * 1e-3,
        crack_angle_rad=jax.random.uniform(ks[5], (c,), minval=-jnp.pi, maxval=jnp.pi),
        crack_seed=jax.random.bits(ks[6], (c,), dtype=jnp.uint32),
        crack_mask=jnp.ones((c,), bool),
    )


def _world_scene(building_key, crack_key, cfg: SceneConfig) -> Scene:
    return place_cracks(crack_key, cfg, sample_scene(building_key, cfg))


_world_scenes = jax.jit(jax.vmap(_world_scene, in_axes=(0, 0, None)), static_argnums=2)


def world_scenes(cfg: SceneConfig, building_keys: jax.Array, crack_keys: jax.Array) -> Scene:
    """Batched scenes ``(n, ...)``: building from ``building_keys``, cracks from ``crack_keys``."""
    return _world_scenes(building_keys, crack_keys, cfg)


def building_columns(scenes: Scene) -> dict[str, np.ndarray]:
    """Per-world building draw: shape name, bounding length/width, height, footprint area and perimeter."""
    xy = np.asarray(scenes.fp_xy_w, np.float64)  # (W, V, 2)
    mask = np.asarray(scenes.fp_mask)
    big = np.where(mask[..., None], xy, np.nan)
    n = mask.sum(-1)
    nxt = np.where(np.arange(xy.shape[1])[None] + 1 < n[:, None], np.arange(xy.shape[1])[None] + 1, 0)
    x1 = np.take_along_axis(xy, nxt[..., None], axis=1)
    cross = xy[..., 0] * x1[..., 1] - x1[..., 0] * xy[..., 1]
    seg = np.linalg.norm(x1 - xy, axis=-1)
    return {
        "building_shape": np.asarray(SHAPES, dtype=object)[np.asarray(scenes.shape)],
        "building_length_m": np.nanmax(big[..., 0], 1) - np.nanmin(big[..., 0], 1),
        "building_width_m": np.nanmax(big[..., 1], 1) - np.nanmin(big[..., 1], 1),
        "building_height_m": np.asarray(scenes.height_m, np.float64),
        "building_area_m2": 0.5 * np.abs(np.where(mask, cross, 0.0).sum(-1)),
        "building_perimeter_m": np.where(mask, seg, 0.0).sum(-1),
    }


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


# --------------------------------------------------------------------------------------------------
# Chunks


def init_distributed(spec: str = "auto") -> None:
    """``jax.distributed.initialize`` for a multi-process sweep.

    ``spec``: ``"auto"`` (coordinator, process count and id from the cluster
    environment) or ``"HOST:PORT,N,I"`` (coordinator address, N processes,
    this one's id I). CPU processes synchronise through gloo.
    """
    kw = {}
    if spec != "auto":
        parts = spec.split(",")
        try:
            addr, n, i = parts[0], int(parts[1]), int(parts[2])
        except (IndexError, ValueError):
            raise ConfigError(f"--distributed: expected HOST:PORT,N,I, got {spec!r}") from None
        if len(parts) != 3 or ":" not in addr or n < 1 or not 0 <= i < n:
            raise ConfigError(f"--distributed: expected HOST:PORT,N,I with 0 <= I < N, got {spec!r}")
        kw = dict(coordinator_address=addr, num_processes=n, process_id=i)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kw)


def _local_devices() -> list:
    return list(jax.local_devices())


def estimate_world_bytes(cfg: Config) -> int:
    """Rough device memory one world needs during a mission (bytes).

    The trajectory records (``n_slow`` rows of ~64 floats, kept for the
    traces) plus a fixed allowance for the MJX model/data fields, sensor
    and estimator state and the loop's temporaries, times a safety factor 4.
    """
    sim = cfg.sim
    n_slow = int(math.ceil(sim.max_time_s * sim.slow_hz))
    return 4 * (4 * n_slow * 64 + 256 * 1024)


def auto_chunk_size(cfg: Config, n_worlds: int, devices: Sequence | None = None) -> int:
    """Worlds per chunk: fits half the device memory, capped, a multiple of the device count.

    On CPU the cap is ``CPU_CHUNK_CAP`` (compute, not memory, is the limit there).

    The chunks are then made equal so the padding of the last one is small.
    """
    devices = _local_devices() if devices is None else list(devices)
    n_dev = len(devices)
    dev = devices[0]
    per_world = estimate_world_bytes(cfg)
    stats = None
    try:
        stats = dev.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = None
    if stats and stats.get("bytes_limit"):
        per_dev = int(0.5 * stats["bytes_limit"] // per_world)
        cap = n_dev * max(1, min(per_dev, GPU_CHUNK_CAP_PER_DEVICE))
    else:
        try:
            ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            ram = 8 << 30
        cap = max(1, int(0.25 * ram // per_world))
        if dev.platform == "cpu":
            cap = min(cap, CPU_CHUNK_CAP)
    cap = max(n_dev, cap // n_dev * n_dev)
    n_chunks = max(1, math.ceil(n_worlds / cap))
    size = math.ceil(n_worlds / n_chunks)
    return math.ceil(size / n_dev) * n_dev


def chunk_path(out_dir: Path, k: int) -> Path:
    return Path(out_dir) / "chunks" / f"chunk_{k:05d}.npz"


def _atomic_write(path: Path, write: Callable[[Any], None], mode: str = "wb") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, mode) as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _write_json(path: Path, obj: Any) -> None:
    _atomic_write(path, lambda fh: json.dump(obj, fh, indent=2, default=str), mode="w")


def _load_chunk(path: Path, worlds: np.ndarray) -> dict[str, np.ndarray] | None:
    """A finished chunk's columns, or ``None`` if missing or not the expected worlds."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=True) as z:
            cols = {k: z[k] for k in z.files}
    except Exception:  # noqa: BLE001 - a corrupt file is redone
        return None
    if "world" not in cols or not np.array_equal(cols["world"], worlds):
        return None
    return cols


def _shard(tree, sharding):
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def _padded_size(n: int, n_dev: int, size: int | None) -> int:
    size = math.ceil(n / n_dev) * n_dev if size is None else size
    if size % n_dev or size < n:
        raise ValueError(f"batch size {size} must be >= {n} worlds and a multiple of {n_dev} devices")
    return size


def _trim(tree, size: int, n: int):
    """Drop the padding worlds of every ``(size, ...)`` leaf."""
    return jax.tree_util.tree_map(lambda x: x[:n] if np.ndim(x) and np.shape(x)[0] == size else x, tree)


def fly_worlds(
    plan: Plan,
    worlds: Sequence[int],
    size: int | None = None,
    devices=None,
    traces: bool = False,
    fn: Callable | None = None,
    setting_params=None,
):
    """Fly sweep worlds (indices ``worlds`` (n,)) exactly as the sweep does.

    The batch is padded to ``size`` worlds (default: ``n`` rounded up to the
    device count; a size used before reuses its compiled program) by
    repeating the last world, sharded over ``devices`` (default: the local
    devices) along the world axis, and the padding dropped after.

    Returns:
      ``(metrics, scenes)`` or, with ``traces``, ``(metrics, traces, scenes)``:
      ``mission.run_batch`` (or ``run_batch_with_traces``) output of the
      ``n`` worlds and their batched scenes (host arrays).
    """
    if fn is None:
        from uavjax import mission

        fn = mission.run_batch_with_traces if traces else mission.run_batch
    devices = _local_devices() if devices is None else list(devices)
    worlds = np.asarray(worlds, np.int64)
    n = len(worlds)
    size = _padded_size(n, len(devices), size)
    padded = np.concatenate([worlds, np.full(size - n, worlds[-1], np.int64)])
    params, scenes, keys = world_inputs(plan, padded, setting_params)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("world",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("world"))
    out = fn(plan.cfg, *_shard((params, scenes, keys), sharding))
    scenes = _trim(jax.device_get(scenes), size, n)
    if traces:
        metrics, tr = out
        return _trim(dict(metrics), size, n), _trim(tr, size, n), scenes
    return _trim(dict(out), size, n), scenes


def run_chunk(
    plan: Plan, worlds: np.ndarray, size: int, devices=None, setting_params=None, fn=None, traces: bool = False
):
    """Run world indices ``worlds`` (n,) padded to ``size`` worlds, sharded over ``devices``.

    Returns the chunk's columns: ``world``, the building columns and every
    metric column of ``mission.run_batch``, each ``(n,)`` (a column of shape
    ``(n, k)`` becomes ``name[0]`` ... ``name[k-1]``); with ``traces``
    (``fn`` is then a ``run_batch_with_traces``), ``(columns, traces)``.
    """
    n = len(worlds)
    if traces:
        out, tr, scenes = fly_worlds(plan, worlds, size, devices, True, fn, setting_params)
    else:
        out, scenes = fly_worlds(plan, worlds, size, devices, fn=fn, setting_params=setting_params)
    missing = [m for m in METRICS if m not in out]
    if missing:
        raise RuntimeError(f"mission.run_batch returned no column {missing}")
    cols = {"world": np.asarray(worlds, np.int64)}
    cols.update(building_columns(scenes))
    for k, v in out.items():
        v = np.asarray(v)
        if v.shape[:1] != (n,):
            raise RuntimeError(f"mission.run_batch column {k!r} has shape {v.shape}, expected ({size}, ...)")
        if v.ndim == 1:
            cols[k] = v
        else:
            flat = v.reshape(n, -1)
            for j in range(flat.shape[1]):
                cols[f"{k}[{j}]"] = flat[:, j]
    return (cols, tr) if traces else cols


# --------------------------------------------------------------------------------------------------
# The runner


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    names = ("uavjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "numpy", "rerun-sdk")
    return {"python": platform.python_version(), **{n: _version(n) for n in names}}


def _manifest(plan: Plan, chunk: int, n_chunks: int, devices) -> dict[str, Any]:
    return {
        "sweep_file": str(Path(plan.source).resolve()) if Path(plan.source).exists() else plan.source,
        "sweep_sha256": plan.text_sha256,
        "fingerprint": plan.fingerprint(),
        "sweep": plan.to_json(),
        "config": cfgmod.to_dict(plan.cfg),
        "raw": plan.raw,
        "axes": [a.to_json() for a in plan.axes],
        "settings": plan.settings,
        "seed": plan.seed,
        "n_worlds": plan.n_worlds,
        "chunk_size": chunk,
        "n_chunks": n_chunks,
        "versions": versions(),
        "devices": [str(d) for d in devices],
        "platform": devices[0].platform,
        "process_count": jax.process_count(),
        "argv": sys.argv,
        "status": "running",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "timings": {"chunks": []},
    }


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    p = Path(out_dir) / "manifest.json"
    if not p.exists():
        raise ConfigError(f"{out_dir}: no manifest.json (not a sweep output directory)")
    return json.loads(p.read_text())


def _clear_outputs(out: Path) -> None:
    for name in ("results.parquet", "results.csv", "summary.csv", "recording.rrd", "manifest.json"):
        (out / name).unlink(missing_ok=True)
    for sub in ("chunks", "plots"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)


def run_sweep(
    path: str | Path | None,
    out_dir: str | Path,
    resume: bool = False,
    chunk: int | None = None,
    record: Sequence[int] = (),
    progress: bool = True,
    on_chunk: Callable[[int], None] | None = None,
    fn: Callable | None = None,
    traces_fn: Callable | None = None,
    make_plots: bool = True,
    recording: bool = True,
    fly_only: bool = False,
):
    """Run a sweep file (``None``: the built-in default) into ``out_dir``.

    Args:
      path: sweep TOML file.
      out_dir: output directory (created). Without ``resume`` its old
        outputs are removed first.
      resume: keep the chunks a previous run of the same file finished.
      chunk: worlds per chunk (default: :func:`auto_chunk_size`); rounded up
        to a multiple of the local device count.
      record: world indices to add to the rerun recording.
      progress: show a tqdm bar (worlds/s, ETA).
      on_chunk: called with the chunk index after each chunk is written.
      fn: ``run_batch`` replacement (default ``uavjax.mission.run_batch``).
      traces_fn: ``run_batch_with_traces`` replacement (default from ``uavjax.mission``).
      make_plots: write the plots.
      recording: write ``recording.rrd`` (re-flies the picked worlds with traces).
      fly_only: fly and write the chunks, then stop (no tables, plots or recording, so no
        pandas/pyarrow/rerun needed: for a GPU machine without them; a later ``resume`` run
        elsewhere finds every chunk finished and writes the outputs).

    Returns:
      The results table (``pandas.DataFrame``, one row per world); ``None`` with ``fly_only``.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    plan = load_sweep(path)
    out = Path(out_dir)
    record = _check_worlds(list(record), plan.n_worlds, "--record")
    devices = _local_devices()
    n_dev = len(devices)
    pid, n_proc = jax.process_index(), jax.process_count()

    old = None
    if resume and (out / "manifest.json").exists():
        old = read_manifest(out)
        if old.get("fingerprint") != plan.fingerprint():
            raise ConfigError(
                f"{out}: --resume needs the same sweep file as the interrupted run "
                f"({old.get('sweep_file')}); start a fresh output directory"
            )
        if chunk is not None and math.ceil(chunk / n_dev) * n_dev != old["chunk_size"]:
            raise ConfigError(f"--chunk {chunk}: the interrupted run used chunks of {old['chunk_size']} worlds")
        chunk = old["chunk_size"]
    elif not resume and pid == 0:
        _clear_outputs(out)
    if chunk is None:
        chunk = auto_chunk_size(plan.cfg, plan.n_worlds, devices)
    elif chunk < 1:
        raise ConfigError(f"--chunk: must be >= 1, got {chunk}")
    chunk = math.ceil(chunk / n_dev) * n_dev
    n_chunks = math.ceil(plan.n_worlds / chunk)
    (out / "chunks").mkdir(parents=True, exist_ok=True)

    manifest = _manifest(plan, chunk, n_chunks, devices)
    if old is not None:
        manifest["started"] = old.get("started", manifest["started"])
        manifest["timings"] = old.get("timings", manifest["timings"])
        manifest["resumed"] = old.get("resumed", 0) + 1
    if pid == 0:
        _write_json(out / "manifest.json", manifest)

    sp = _setting_params(plan)
    mine = [k for k in range(n_chunks) if k % n_proc == pid]
    todo, done_worlds = [], 0
    for k in mine:
        worlds = np.arange(k * chunk, min((k + 1) * chunk, plan.n_worlds))
        if resume and _load_chunk(chunk_path(out, k), worlds) is not None:
            done_worlds += len(worlds)
        else:
            todo.append((k, worlds))
    total = sum(len(w) for _, w in todo) + done_worlds
    # Small sweeps keep every world's traces, so the recording needs no second flight.
    keep_traces = recording and plan.n_worlds <= RECORD_REUSE_MAX and (fn is None) == (traces_fn is None)
    cached: list[tuple[np.ndarray, Any]] = []
    bar = tqdm(total=total, initial=done_worlds, unit=" worlds", disable=not progress, desc="sweep", smoothing=0.3)
    timings = manifest["timings"]
    try:
        for k, worlds in todo:
            t0 = time.perf_counter()
            if keep_traces:
                cols, tr = run_chunk(plan, worlds, chunk, devices, sp, traces_fn, traces=True)
                cached.append((worlds, tr))
            else:
                cols = run_chunk(plan, worlds, chunk, devices, sp, fn)
            _atomic_write(chunk_path(out, k), lambda fh, cols=cols: np.savez(fh, **cols))
            dt = time.perf_counter() - t0
            timings["chunks"].append(
                {"chunk": k, "worlds": int(len(worlds)), "wall_s": dt, "process": pid, "compiles": k == todo[0][0]}
            )
            bar.update(len(worlds))
            bar.set_postfix(chunk=f"{k + 1}/{n_chunks}")
            if pid == 0:
                _write_json(out / "manifest.json", manifest)
            if on_chunk is not None:
                on_chunk(k)
    finally:
        bar.close()

    if n_proc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("uavjax-sweep-chunks")
        if pid != 0:
            return None
    if fly_only:
        manifest.update(status="flown")
        _write_json(out / "manifest.json", manifest)
        return None

    from uavjax import results

    cols = [
        _load_chunk(chunk_path(out, k), np.arange(k * chunk, min((k + 1) * chunk, plan.n_worlds)))
        for k in range(n_chunks)
    ]
    if any(c is None for c in cols):
        raise RuntimeError(f"{out}: chunk files are missing after the run")
    table = results.build_table(plan, cols)
    results.write_table(table, out)
    summary = results.summarize(table, [a.path for a in plan.axes], seed=plan.seed)
    results.write_summary(summary, out)
    if make_plots:
        axes = [a.to_json() for a in plan.axes]
        results.make_plots(table, summary, axes, out / "plots", mode=plan.mode, seed=plan.seed)

    rec_worlds = list(dict.fromkeys(list(plan.record) + list(record)))
    picks = results.pick_worlds(table, plan.rank_by)
    t_rec = time.perf_counter()
    if recording:
        _record(plan, table, picks, rec_worlds, out / "recording.rrd", traces_fn, chunk, cached)
    t_end = time.perf_counter()

    steady = [c for c in timings["chunks"] if not c.get("compiles")]
    run_s = sum(c["wall_s"] for c in timings["chunks"])
    timings.update(
        total_s=t_end - t_start,
        chunks_s=run_s,
        record_s=t_end - t_rec,
        worlds_per_s=plan.n_worlds / run_s if run_s > 0 else None,
        worlds_per_s_without_compile=(
            sum(c["worlds"] for c in steady) / sum(c["wall_s"] for c in steady) if steady else None
        ),
    )
    manifest.update(
        status="done", finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), recorded=picks | {"record": rec_worlds}
    )
    _write_json(out / "manifest.json", manifest)
    return table


def _concat(trees: list):
    """Concatenate batched pytrees along the world axis (0-d leaves are taken from the first)."""
    if len(trees) == 1:
        return trees[0]

    def cat(*xs):
        if not np.ndim(xs[0]):
            return xs[0]
        return jnp.concatenate(xs) if isinstance(xs[0], jax.Array) else np.concatenate(xs)  # PRNG keys stay jax

    return jax.tree_util.tree_map(cat, *trees)


RECORD_REUSE_MAX = 64  # pad the recording batch to the chunk size up to this size (reuses its compile)


def _record(
    plan: Plan, table, picks: dict[str, int], extra: list[int], path: Path, traces_fn, chunk: int, cached=()
) -> None:
    """Write the rerun recording of the picked worlds (their kept traces, else re-flown with traces)."""
    from uavjax import viz

    labels: dict[int, list[str]] = {}
    for name, w in picks.items():
        labels.setdefault(int(w), []).append(name)
    for w in extra:
        labels.setdefault(int(w), []).append("requested")
    worlds = np.asarray(list(labels), np.int64)
    if len(worlds) == 0:
        return
    have = np.concatenate([w for w, _ in cached]) if cached else np.zeros(0, np.int64)
    if np.isin(worlds, have).all():
        pos = {int(w): i for i, w in enumerate(have)}
        traces = _concat([tr for _, tr in cached])
        idx = np.asarray([pos[int(w)] for w in worlds])
        traces = jax.tree_util.tree_map(lambda x: x[idx] if np.ndim(x) else x, traces)
        metrics = None
    elif chunk <= RECORD_REUSE_MAX:  # pieces of the chunk size: the sweep's compiled program serves
        pieces = [
            fly_worlds(plan, worlds[i : i + chunk], chunk, traces=True, fn=traces_fn)
            for i in range(0, len(worlds), chunk)
        ]
        metrics, traces = (_concat([p[j] for p in pieces]) for j in (0, 1))
    else:
        metrics, traces, _ = fly_worlds(plan, worlds, traces=True, fn=traces_fn)
    rows = table.set_index("world").loc[worlds].reset_index()
    names = [f"{'_'.join(labels[int(w)])}_w{int(w)}" for w in worlds]
    viz.record_sweep(path, traces, names, rows, rank_by=plan.rank_by, metrics=metrics)


# --------------------------------------------------------------------------------------------------
# CLI


def _parse_record(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--record: expected world indices like 3,17,42, got {text!r}") from None


def cmd_sweep(args) -> int:
    """``uavjax sweep [FILE] --out DIR [--resume] [--chunk N] [--record W,...] [--fly-only] [--distributed ...]``."""
    out = args.out or str(Path("runs") / (Path(args.file).stem if args.file else "default"))
    if args.distributed:
        init_distributed(args.distributed)
    table = run_sweep(
        args.file,
        out,
        resume=args.resume,
        chunk=args.chunk,
        record=_parse_record(args.record or ""),
        progress=not args.no_progress,
        fly_only=args.fly_only,
    )
    if table is not None:
        print(f"{len(table)} worlds -> {out}/results.parquet, summary.csv, plots/, recording.rrd")
    elif args.fly_only:
        print(f"chunks -> {out}/chunks; `uavjax sweep FILE --out {out} --resume` writes the tables")
    return 0


def cmd_report(args) -> int:
    """``uavjax report DIR``: summary and plots again from the saved results."""
    from uavjax import results

    written = results.report(args.dir)
    print("\n".join(str(p) for p in written))
    return 0


def register_cli(subparsers) -> None:
    """Add the ``sweep`` and ``report`` commands to an ``argparse`` subparsers object."""
    p = subparsers.add_parser("sweep", help="run a parameter sweep (default: the built-in small sweep)")
    p.add_argument("file", nargs="?", default=None, help="sweep TOML file (default: built-in default_sweep.toml)")
    p.add_argument("--out", default=None, help="output directory (default: runs/<file stem>)")
    p.add_argument("--resume", action="store_true", help="keep chunks an interrupted run finished")
    p.add_argument("--chunk", type=int, default=None, help="worlds per chunk (default: from a memory estimate)")
    p.add_argument("--record", default=None, metavar="W,...", help="extra world indices to record with rerun")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--fly-only", action="store_true",
        help="fly and write the chunks only (no tables, plots, recording: pandas/pyarrow/rerun not needed)",
    )
    p.add_argument(
        "--distributed", nargs="?", const="auto", default=None, metavar="HOST:PORT,N,I",
        help="one of N processes of a multi-host sweep (jax.distributed; without a value, from the cluster "
        "environment, e.g. SLURM); DIR must be on a shared file system",
    )
    p.set_defaults(func=cmd_sweep)
    r = subparsers.add_parser("report", help="re-make summary.csv and plots from a sweep directory")
    r.add_argument("dir", help="sweep output directory")
    r.set_defaults(func=cmd_report)
