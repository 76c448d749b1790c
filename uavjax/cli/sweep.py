"""``uavjax sweep`` and ``uavjax report``: run a sweep file, re-make its report."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

from uavjax.core.config import ConfigError
from uavjax.experiments import report, results
from uavjax.experiments.runner import init_distributed, run_sweep
from uavjax.experiments.sweepfile import parse_override

# --------------------------------------------------------------------------------------------------
# CLI


def _parse_record(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--record: expected world indices like 3,17,42, got {text!r}") from None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start_workers(args, out: str, n: int, port: int) -> list[subprocess.Popen]:
    """Processes 1..n-1 of a ``--workers n`` sweep: this command again as ``--distributed`` peers.

    Their output goes to ``OUT/workers/worker_I.log``; they fly their share of the chunks and wait
    at the runner's barrier for process 0 (this one), which writes the tables and the recording.
    """
    argv = [sys.executable, "-m", "uavjax.cli.main", "sweep"] + ([args.file] if args.file else [])
    argv += ["--out", out, "--no-progress", "--no-recording"]
    argv += (["--resume"] if args.resume else []) + (["--fly-only"] if args.fly_only else [])
    argv += ["--chunk", str(args.chunk)] if args.chunk is not None else []
    for t in args.set or []:
        argv += ["--set", t]
    logs = Path(out) / "workers"
    logs.mkdir(parents=True, exist_ok=True)
    procs = []
    for i in range(1, n):
        with open(logs / f"worker_{i}.log", "w") as fh:
            cmd = argv + ["--distributed", f"localhost:{port},{n},{i}"]
            procs.append(subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT))
    return procs


def cmd_sweep(args) -> int:
    """``uavjax sweep [FILE] --out DIR [--resume] [--chunk N] [--record W,...] [--fly-only] [--workers N]``.

    (or ``--distributed [HOST:PORT,N,I]``, one of N processes started elsewhere.)
    """
    out = args.out or str(Path("runs") / (Path(args.file).stem if args.file else "default"))
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    if args.workers > 1 and args.distributed:
        raise ConfigError("--workers starts its own processes on this machine; it does not combine with --distributed")
    procs: list[subprocess.Popen] = []
    if args.workers > 1:
        port = _free_port()
        procs = _start_workers(args, out, args.workers, port)
        init_distributed(f"localhost:{port},{args.workers},0")
    elif args.distributed:
        init_distributed(args.distributed)
    try:
        table = run_sweep(
            args.file,
            out,
            resume=args.resume,
            chunk=args.chunk,
            record=_parse_record(args.record or ""),
            progress=not args.no_progress,
            fly_only=args.fly_only,
            recording=not args.no_recording,
            save_images=args.save_images,
            overrides=[parse_override(t) for t in args.set or []],
        )
    except BaseException:
        for p in procs:  # an error or Ctrl-C here: the workers would wait at the barrier
            p.kill()  # not terminate(): jax.distributed's preemption notifier takes SIGTERM
        raise
    finally:
        for p in procs:
            p.wait()
    failed = [i + 1 for i, p in enumerate(procs) if p.returncode != 0]
    if failed:
        print(f"uavjax sweep: worker(s) {failed} failed: see {out}/workers/", file=sys.stderr)
        return 1
    if table is not None:
        rec = "" if args.no_recording else ", recording.rrd" + (", images/" if args.save_images else "")
        print(f"{len(table)} worlds -> {out}/results.parquet, cracks.parquet, summary.csv, plots/{rec}")
    elif args.fly_only:
        print(f"chunks -> {out}/chunks; `uavjax sweep FILE --out {out} --resume` writes the tables")
    return 0


def cmd_report(args) -> int:
    """``uavjax report DIR``: summary and plots again from the saved results."""

    written = report.report(args.dir)
    print("\n".join(str(p) for p in written))
    return 0


def cmd_compare(args) -> int:
    """``uavjax compare DIR_A DIR_B ...``: one table of sweeps flown on the same worlds, paired to the first."""
    table = results.compare_sweeps(args.dirs, metrics=args.metrics.split(",") if args.metrics else None)
    if args.out:
        results.write_compare(table, args.out)
    print(results.compare_markdown(table))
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
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="set a key of the sweep file before it is validated, VALUE in TOML syntax (repeatable), "
        "e.g. --set sweep.buildings=4 --set mission.classifier=truth_mask",
    )
    p.add_argument("--no-recording", action="store_true", help="write no recording.rrd (no re-flight)")
    p.add_argument(
        "--save-images",
        action="store_true",
        help="also write the recorded worlds' capture frames and captures.csv to images/<name>/",
    )
    p.add_argument(
        "--fly-only",
        action="store_true",
        help="fly and write the chunks only (no tables, plots, recording: pandas/pyarrow/rerun not needed)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="fly the chunks in N processes on this machine (one XLA:CPU program keeps about one core "
        "busy: on a CPU machine, one worker per core; on a GPU, keep 1)",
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
    c = subparsers.add_parser(
        "compare", help="sweeps flown on the same worlds side by side, with paired differences to the first"
    )
    c.add_argument("dirs", nargs="+", help="sweep output directories (the first is the reference)")
    c.add_argument("--metrics", default=None, help="comma-separated metric columns (default: a headline set)")
    c.add_argument("--out", default=None, help="also write the table as CSV here")
    c.set_defaults(func=cmd_compare)
