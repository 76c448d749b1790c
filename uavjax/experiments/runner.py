"""Running a sweep: chunks of worlds sharded over devices, resumable, multi-host.

Running (:func:`run_sweep`) writes into ``DIR``::

    manifest.json          config, expanded axes, versions, devices, chunk size, timings
    chunks/chunk_00000.npz one per finished chunk (written atomically; --resume skips them)
    results.parquet/.csv   one row per world
    cracks.parquet/.csv    one row per true crack of every world (matched or not, its error)
    summary.csv            per setting and metric: mean, median, p95, bootstrap 95% CIs, worlds
                           without a value, seeds and effective sample size, and the paired
                           difference to the reference setting (``sweep.reference``)
    plots/*.png            see :mod:`uavjax.experiments.plots`
    recording.rrd          rerun recording of the best, median and worst worlds (and --record's)
    facade_maps/<name>.png their facade maps (GSD per wall cell, cracks, faults)
    images/<name>/         with --save-images: their capture frames (PNG) and captures.csv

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

Several processes on one machine: ``uavjax sweep FILE --out DIR --workers N``
starts N - 1 peers of the same command (``run_sweep(shard=(i, N))``,
independent processes without ``jax.distributed``, so each compiles for its
own device 0 and the compile cache serves them), flies chunks
``k % N == 0`` itself, waits for the peers to exit and assembles.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.core import config as cfgmod
from uavjax.core.config import ConfigError
from uavjax.experiments.schema import METRICS, building_columns
from uavjax.experiments.sweepfile import Plan, _check_worlds, _setting_params, load_sweep, versions, world_inputs
from uavjax.mission import hooks, pipeline, sizing
from uavjax.mission.settings import Config
from uavjax.perception import localise

log = logging.getLogger(__name__)

CPU_CHUNK_CAP = 256  # worlds per chunk on CPU: bounds the work lost on a kill
GPU_CHUNK_CAP_PER_DEVICE = 65536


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


BARRIER_TIMEOUT_S = 7 * 24 * 3600.0  # processes wait for the slowest one's chunks, however long


def _barrier(name: str) -> None:
    """Wait until every process of a ``jax.distributed`` run reaches ``name``.

    Through the coordination service's barrier (as jax's own checkpointing does), not a collective:
    ``multihost_utils.sync_global_devices`` is a gloo all-gather on CPU, which gives up after 30 s, and
    the processes reach the end of their chunks minutes apart.
    """
    from jax._src import distributed

    distributed.global_state.client.wait_at_barrier(name, int(BARRIER_TIMEOUT_S * 1000))


def _local_devices() -> list:
    return list(jax.local_devices())


def estimate_world_bytes(cfg: Config) -> int:
    """Rough device memory one world needs during a mission (bytes).

    The trajectory records (``n_slow`` rows of ~64 floats, kept for the
    traces), the two capture buffers (``max_captures`` rows of ~128 floats:
    tile probabilities and poses), the route (``max_waypoints`` rows of ~16)
    and the coverage grid (``coverage_max_cells`` x ~16), plus a fixed
    allowance for the MJX model/data fields, sensor and estimator state and
    the loop's temporaries, times a safety factor 4.
    """
    sim = cfg.sim
    n_slow = int(math.ceil(sim.max_time_s * sim.slow_hz))
    buffers = (
        n_slow * 64
        + 2 * cfg.mission.max_captures * 128
        + cfg.route.max_waypoints * 16
        + cfg.mission.coverage_max_cells * 16
    )
    return 4 * (4 * buffers + 256 * 1024)


def auto_chunk_size(cfg: Config, n_worlds: int, devices: Sequence | None = None, n_proc: int = 1) -> int:
    """Worlds per chunk: fits half the device memory, capped, a multiple of the device count.

    On CPU the cap is ``CPU_CHUNK_CAP`` (compute, not memory, is the limit there).

    The chunks are then made equal so the padding of the last one is small, and at least as many
    as the ``n_proc`` processes sharing them (a multiple of it), so none of them idles.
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
        if per_dev < 1:
            raise ConfigError(
                f"one world needs ~{per_world / 2**20:.0f} MiB (sim.max_time_s, mission.max_captures, "
                f"route.max_waypoints), more than half of the device's {stats['bytes_limit'] / 2**20:.0f} MiB"
            )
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
    if n_worlds >= n_proc:
        n_chunks = math.ceil(n_chunks / n_proc) * n_proc
    size = math.ceil(n_worlds / n_chunks)
    return math.ceil(size / n_dev) * n_dev


def _head(x, k: int):
    return x[:k]


def size_plan(plan: Plan, batch: int = 1024) -> tuple[Plan, dict]:
    """The plan with its buffers sized for every world of the sweep (:func:`uavjax.mission.sizing.fit`).

    Plans every world's route (no flight), in batches of ``batch`` worlds padded to one
    shape. Returns ``(plan, report)``; the report also goes into the sweep's manifest.
    """
    n = plan.n_worlds
    size = min(batch, n)
    needs = []
    for start in range(0, n, size):
        w = np.arange(start, min(start + size, n))
        padded = np.concatenate([w, np.full(size - len(w), w[-1], np.int64)])
        params, scenes, _ = world_inputs(plan, padded)
        got = sizing.world_needs(plan.cfg, params, scenes)
        needs.append(jax.tree_util.tree_map(partial(_head, k=len(w)), got))
    cfg, report = sizing.fit(plan.cfg, sizing.concat(needs))
    changed = {k: v["after"] for k, v in report["buffers"].items() if v["after"] != v["before"]}
    if changed:

        def resize(c):
            for path, value in changed.items():
                c = sizing.set_path(c, path, value)
            return c

        plan = dataclasses.replace(plan, cfg=resize(plan.cfg), setting_cfgs=[resize(c) for c in plan.setting_cfgs])
    return plan, report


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


def timing_path(out_dir: Path, k: int) -> Path:
    """A chunk's timing row, written beside it in a multi-process run (process 0 gathers them)."""
    return chunk_path(out_dir, k).with_suffix(".json")


def _gather_timings(out: Path, own: list[dict], n_chunks: int) -> list[dict]:
    """Every process's chunk timing rows (``own``: this process's, with a resumed run's older rows)."""
    rows = {c["chunk"]: c for c in own}
    for k in range(n_chunks):
        p = timing_path(out, k)
        if p.exists():
            rows[k] = json.loads(p.read_text())
    return [rows[k] for k in sorted(rows)]


def _rates(chunks: list[dict], n_proc: int, flown_s: float) -> dict[str, float | None]:
    """Throughput figures of a run's chunk rows (``timings`` in the manifest).

    One process: worlds over the summed chunk wall times. Several processes fly at once, so the
    rate is the worlds over ``flown_s`` (the wall time from the first chunk to the barrier), and the
    rate without compiles adds up each process's own steady rate (chunks after its first). A resumed
    multi-process run counts the earlier run's chunks over this run's ``flown_s``: an overestimate.
    """
    run_s = sum(c["wall_s"] for c in chunks)
    n_worlds = sum(c["worlds"] for c in chunks)
    steady = [c for c in chunks if not c.get("compiles")]
    per_proc: dict[int, list[dict]] = {}
    for c in steady:
        per_proc.setdefault(c.get("process", 0), []).append(c)
    steady_rate = sum(sum(c["worlds"] for c in cs) / sum(c["wall_s"] for c in cs) for cs in per_proc.values())
    wall_s = run_s if n_proc == 1 else flown_s
    return dict(
        chunks_s=run_s,
        flown_s=flown_s,
        worlds_per_s=n_worlds / wall_s if wall_s > 0 else None,
        worlds_per_s_without_compile=steady_rate if steady else None,
    )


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

    ``fn(params, scenes, keys)`` flies the batch (default: a new :class:`uavjax.mission.pipeline.Mission`
    of the plan's config, ``run`` or, with ``traces``, ``run_with_traces``; pass a held Mission's
    method to reuse its compiled programs).

    Returns:
      ``(metrics, scenes)`` or, with ``traces``, ``(metrics, traces, scenes)``:
      the mission's metric columns (and its :class:`~uavjax.mission.types.MissionOutput`) of the
      ``n`` worlds and their batched scenes (host arrays).
    """
    if fn is None:
        mission = pipeline.Mission(plan.cfg)
        fn = mission.run_with_traces if traces else mission.run
    devices = _local_devices() if devices is None else list(devices)
    worlds = np.asarray(worlds, np.int64)
    n = len(worlds)
    size = _padded_size(n, len(devices), size)
    padded = np.concatenate([worlds, np.full(size - n, worlds[-1], np.int64)])
    params, scenes, keys = world_inputs(plan, padded, setting_params)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("world",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("world"))
    out = fn(*_shard((params, scenes, keys), sharding))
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
    metric column of the mission, each ``(n,)`` (a column of shape
    ``(n, k)`` becomes ``name[0]`` ... ``name[k-1]``); with ``traces``
    (``fn`` is then a ``Mission.run_with_traces``), ``(columns, traces)``.
    """
    n = len(worlds)
    if traces:
        out, tr, scenes = fly_worlds(plan, worlds, size, devices, True, fn, setting_params)
    else:
        out, scenes = fly_worlds(plan, worlds, size, devices, fn=fn, setting_params=setting_params)
    missing = [m for m in METRICS if m not in out]
    if missing:
        raise RuntimeError(f"the mission returned no column {missing}")
    cols = {"world": np.asarray(worlds, np.int64)}
    cols.update(building_columns(scenes))
    for k, v in out.items():
        v = np.asarray(v)
        if v.shape[:1] != (n,):
            raise RuntimeError(f"the mission's column {k!r} has shape {v.shape}, expected ({size}, ...)")
        if v.ndim == 1:
            cols[k] = v
        else:
            flat = v.reshape(n, -1)
            for j in range(flat.shape[1]):
                cols[f"{k}[{j}]"] = flat[:, j]
    return (cols, tr) if traces else cols


# --------------------------------------------------------------------------------------------------
# The runner


def _manifest(plan: Plan, chunk: int, n_chunks: int, devices, n_proc: int) -> dict[str, Any]:
    return {
        "sweep_file": str(Path(plan.source).resolve()) if Path(plan.source).exists() else plan.source,
        "sweep_sha256": plan.text_sha256,
        "fingerprint": plan.fingerprint(),
        "sweep": plan.to_json(),
        "config": cfgmod.to_dict(plan.cfg),
        # What the localise rule fields left at their sentinels resolve to.
        "weights_rule": dict(
            zip(localise.RULE_FIELDS, hooks.detection_rule(hooks.load_classifier(plan.cfg)), strict=True)
        ),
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
        "process_count": n_proc,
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
    for name in (
        "results.parquet",
        "results.csv",
        "cracks.parquet",
        "cracks.csv",
        "summary.csv",
        "recording.rrd",
        "manifest.json",
    ):
        (out / name).unlink(missing_ok=True)
    for sub in ("chunks", "plots", "images", "facade_maps"):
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
    overrides: Sequence[tuple[str, Any]] = (),
    save_images: bool = False,
    shard: tuple[int, int] | None = None,
    on_start: Callable[[int], None] | None = None,
    wait_peers: Callable[[], None] | None = None,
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
      fn: ``fn(params, scenes, keys) -> metric columns`` flying a batch (default: ``run`` of one
        :class:`uavjax.mission.pipeline.Mission` built for the sweep, compiled once for all chunks).
      traces_fn: the same returning ``(columns, MissionOutput)`` (default: that Mission's
        ``run_with_traces``).
      make_plots: write the plots.
      recording: write ``recording.rrd`` (the picked worlds with a detailed record and their
        capture frames; re-flown unless the sweep is small enough to keep every world's traces).
      save_images: also write the recorded worlds' image logs (``images/<name>/``: a PNG per
        capture and ``captures.csv``, :mod:`uavjax.experiments.imagelog`).
      fly_only: fly and write the chunks, then stop (no tables, plots or recording, so no
        pandas/pyarrow/rerun needed: for a GPU machine without them; a later ``resume`` run
        elsewhere finds every chunk finished and writes the outputs).
      overrides: ``(dotted key, value)`` pairs set in the sweep file before it is validated
        (:func:`uavjax.experiments.sweepfile.load_sweep`; ``uavjax sweep --set``).
      shard: ``(i, n)``: this is process ``i`` of ``n`` independent processes on one machine
        (``uavjax sweep --workers n``; no ``jax.distributed``, so each compiles for its own device 0
        and the compile cache serves them all). It flies chunks ``k % n == i``. Process 0 clears,
        writes the manifest, calls ``on_start``, flies its share, calls ``wait_peers`` (which returns
        once the others have exited) and assembles; the others only fly and return ``None``.
      on_start: called with the chunk size once the outputs are cleared and the manifest written
        (where process 0 starts its peers).
      wait_peers: called by process 0 of a ``shard`` run after its own chunks.

    Returns:
      The results table (``pandas.DataFrame``, one row per world); ``None`` with ``fly_only``.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    plan, sized = size_plan(load_sweep(path, overrides))
    out = Path(out_dir)
    record = _check_worlds(list(record), plan.n_worlds, "--record")
    devices = _local_devices()
    n_dev = len(devices)
    pid, n_proc = shard if shard is not None else (jax.process_index(), jax.process_count())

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
        chunk = auto_chunk_size(plan.cfg, plan.n_worlds, devices, n_proc)
    elif chunk < 1:
        raise ConfigError(f"--chunk: must be >= 1, got {chunk}")
    chunk = math.ceil(chunk / n_dev) * n_dev
    n_chunks = math.ceil(plan.n_worlds / chunk)
    (out / "chunks").mkdir(parents=True, exist_ok=True)

    manifest = _manifest(plan, chunk, n_chunks, devices, n_proc)
    manifest["sizing"] = sized
    manifest["warnings"] = list(plan.warnings)
    if pid == 0:
        for line in plan.warnings:
            log.warning("uavjax sweep: %s", line)
    if old is not None:
        manifest["started"] = old.get("started", manifest["started"])
        manifest["timings"] = old.get("timings", manifest["timings"])
        manifest["resumed"] = old.get("resumed", 0) + 1
    if pid == 0:
        _write_json(out / "manifest.json", manifest)
        if on_start is not None:
            on_start(chunk)

    # Small sweeps keep every world's traces, so the recording needs no second flight; their
    # flights keep the detailed record the recording shows (nothing flown depends on it).
    keep_traces = recording and plan.n_worlds <= RECORD_REUSE_MAX and (fn is None) == (traces_fn is None)
    own_mission = fn is None and traces_fn is None
    if own_mission:
        # Fewer still keep their frames too, so the recording renders nothing again.
        frames = keep_traces and plan.n_worlds * pipeline.frame_bytes(plan.cfg) <= FRAMES_REUSE_MAX_BYTES
        mission = pipeline.Mission(plan.cfg, detail=keep_traces, frames=frames)
        fn, traces_fn = mission.run, mission.run_with_traces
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
    cached: list[tuple[np.ndarray, Any]] = []
    bar = tqdm(total=total, initial=done_worlds, unit=" worlds", disable=not progress, desc="sweep", smoothing=0.3)
    timings = manifest["timings"]
    t_fly = time.perf_counter()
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
            row = {"chunk": k, "worlds": int(len(worlds)), "wall_s": dt, "process": pid, "compiles": k == todo[0][0]}
            timings["chunks"].append(row)
            if n_proc > 1:  # process 0 gathers every process's rows after the barrier
                _write_json(timing_path(out, k), row)
            bar.update(len(worlds))
            bar.set_postfix(chunk=f"{k + 1}/{n_chunks}")
            if pid == 0:
                _write_json(out / "manifest.json", manifest)
            if on_chunk is not None:
                on_chunk(k)
    finally:
        bar.close()

    if n_proc > 1:
        if shard is None:
            _barrier("uavjax-sweep-chunks")
        elif pid == 0 and wait_peers is not None:
            wait_peers()
        if pid != 0:
            return None
        timings["chunks"] = _gather_timings(out, timings["chunks"], n_chunks)
    flown_s = time.perf_counter() - t_fly
    if fly_only:
        manifest.update(status="flown")
        _write_json(out / "manifest.json", manifest)
        return None

    # Imported here, not at the top: they need pandas / matplotlib, which a --fly-only machine may lack.
    from uavjax.experiments import plots, results

    cols = [
        _load_chunk(chunk_path(out, k), np.arange(k * chunk, min((k + 1) * chunk, plan.n_worlds)))
        for k in range(n_chunks)
    ]
    if any(c is None for c in cols):
        raise RuntimeError(f"{out}: chunk files are missing after the run")
    table = results.build_table(plan, cols)
    results.write_table(table, out)
    counts = sizing.overflow_counts({c: table[c].to_numpy() for c in table.columns})
    manifest["overflow"] = counts
    for line in sizing.overflow_warnings(counts, len(table)):
        log.warning("uavjax sweep: %s", line)
    summary, _ = results.write_statistics(table, out, [a.path for a in plan.axes], plan.seed, plan.reference)
    if make_plots:
        axes = [a.to_json() for a in plan.axes]
        plots.make_plots(table, summary, axes, out / "plots", mode=plan.mode, seed=plan.seed)

    rec_worlds = list(dict.fromkeys(list(plan.record) + list(record)))
    picks = results.pick_worlds(table, plan.rank_by)
    t_rec = time.perf_counter()
    if recording:
        if own_mission and not keep_traces:  # the re-flight keeps the detailed record (its own compile)
            traces_fn = pipeline.Mission(plan.cfg, detail=True).run_with_traces
        _record(plan, table, picks, rec_worlds, out, traces_fn, chunk, cached, sp, save_images, progress)
    t_end = time.perf_counter()

    timings.update(total_s=t_end - t_start, record_s=t_end - t_rec, **_rates(timings["chunks"], n_proc, flown_s))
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


RECORD_REUSE_MAX = 64  # sweeps up to this size keep every world's traces for the recording
# ... and their frames too where all of them fit in this (the built-in default's: 2 x 113 MB)
FRAMES_REUSE_MAX_BYTES = 512 << 20


def _record(
    plan: Plan,
    table,
    picks: dict[str, int],
    extra: list[int],
    out: Path,
    traces_fn,
    chunk: int,
    cached=(),
    setting_params=None,
    save_images: bool = False,
    progress: bool = False,
) -> None:
    """Write ``out/recording.rrd`` of the picked worlds (their kept traces, else re-flown with traces),
    with their capture frames, and their facade maps (``out/facade_maps/<name>.png``); with
    ``save_images`` also their image logs (``out/images/<name>/``)."""
    from tqdm.auto import tqdm

    # Needs rerun-sdk and OpenCV, which a --fly-only machine may lack.
    from uavjax.experiments import facademap, imagelog, recording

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
        # Indexed where they lie, not gathered into the picks' order: a gather copies every leaf
        # (the kept frames too: ~0.7 s for the built-in default's 2 worlds).
        pos = {int(w): i for i, w in enumerate(have)}
        traces = _concat([tr for _, tr in cached])
        at = [pos[int(w)] for w in worlds]
        metrics = None
    else:
        metrics, traces, _ = fly_worlds(plan, worlds, traces=True, fn=traces_fn, setting_params=setting_params)
        at = list(range(len(worlds)))
    rows = table.set_index("world").loc[worlds].reset_index()
    names = [f"{'_'.join(labels[int(w)])}_w{int(w)}" for w in worlds]
    params = jax.device_get(world_inputs(plan, worlds, setting_params)[0])
    renderer = imagelog.Renderer(plan.cfg)
    frames, contexts = [], []
    for i, name in enumerate(tqdm(names, desc="capture frames", unit=" worlds", disable=not progress)):
        p_w = renderer.resolve(imagelog.world_of(params, i))
        frames.append(imagelog.capture_rows(plan.cfg, p_w, traces, at[i], renderer))
        contexts.append(recording.world_context(plan.cfg, p_w, renderer.tile_px))
        if save_images:
            imagelog.write_image_log(out / "images" / name, frames[-1])
        facademap.facade_map_for_world(
            out / "facade_maps" / f"{name}.png", plan.cfg, params, traces, at[i], title=name, params_at=i
        )
    recording.record_sweep(
        out / "recording.rrd",
        traces,
        names,
        rows,
        positions=at,
        rank_by=plan.rank_by,
        metrics=metrics,
        frames=frames,
        contexts=contexts,
        progress=progress,
    )
