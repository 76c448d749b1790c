"""``uavjax sweep`` and ``uavjax report``: run a sweep file, re-make its report."""

from __future__ import annotations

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
        recording=not args.no_recording,
        save_images=args.save_images,
        overrides=[parse_override(t) for t in args.set or []],
    )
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
