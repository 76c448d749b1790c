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

from pathlib import Path

from uavjax.core.config import ConfigError
from uavjax.experiments import report
from uavjax.experiments.runner import init_distributed, run_sweep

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

    written = report.report(args.dir)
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
        "--fly-only",
        action="store_true",
        help="fly and write the chunks only (no tables, plots, recording: pandas/pyarrow/rerun not needed)",
    )
    p.add_argument(
        "--distributed",
        nargs="?",
        const="auto",
        default=None,
        metavar="HOST:PORT,N,I",
        help="one of N processes of a multi-host sweep (jax.distributed; without a value, from the cluster "
        "environment, e.g. SLURM); DIR must be on a shared file system",
    )
    p.set_defaults(func=cmd_sweep)
    r = subparsers.add_parser("report", help="re-make summary.csv and plots from a sweep directory")
    r.add_argument("dir", help="sweep output directory")
    r.set_defaults(func=cmd_report)
