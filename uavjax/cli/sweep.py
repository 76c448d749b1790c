"""``uavjax sweep`` and ``uavjax report``: run a sweep file, re-make its report."""

from __future__ import annotations

import argparse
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


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(t) for t in text.split(","))
    except ValueError:
        raise ConfigError(f"--shard: expected I,N, got {text!r}") from None
    if not 0 < i < n:
        raise ConfigError(f"--shard: expected I,N with 0 < I < N, got {text!r}")
    return i, n


class _Peers:
    """Processes 1..n-1 of a ``--workers n`` sweep: this command again, each flying its share of the chunks.

    They are independent processes (no ``jax.distributed``): each compiles for its own CPU device, so
    the persistent compile cache serves them as it serves a one-process run. Their output goes to
    ``OUT/workers/worker_I.log``.
    """

    def __init__(self, args, out: str, n: int):
        self.args, self.out, self.n = args, out, n
        self.procs: list[subprocess.Popen] = []

    def start(self, chunk: int) -> None:
        a = self.args
        argv = [sys.executable, "-m", "uavjax.cli.main", "sweep"] + ([a.file] if a.file else [])
        argv += ["--out", self.out, "--chunk", str(chunk), "--no-progress", "--no-recording"]
        argv += ["--resume"] if a.resume else []
        for t in a.set or []:
            argv += ["--set", t]
        logs = Path(self.out) / "workers"
        logs.mkdir(parents=True, exist_ok=True)
        for i in range(1, self.n):
            with open(logs / f"worker_{i}.log", "w") as fh:
                cmd = argv + ["--shard", f"{i},{self.n}"]
                self.procs.append(subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT))

    def wait(self) -> None:
        """Return once every peer has exited; raise if one failed (its chunks are missing)."""
        failed = [i for i, p in enumerate(self.procs, start=1) if p.wait() != 0]
        if failed:
            raise RuntimeError(f"uavjax sweep: worker(s) {failed} failed: see {self.out}/workers/")

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def cmd_sweep(args) -> int:
    """``uavjax sweep [FILE] --out DIR [--resume] [--chunk N] [--record W,...] [--fly-only] [--workers N]``.

    (or ``--distributed [HOST:PORT,N,I]``, one of N processes started elsewhere.)
    """
    out = args.out or str(Path("runs") / (Path(args.file).stem if args.file else "default"))
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    if args.workers > 1 and (args.distributed or args.shard):
        raise ConfigError("--workers starts its own processes on this machine; it does not combine with --distributed")
    if args.distributed:
        init_distributed(args.distributed)
    peers = _Peers(args, out, args.workers) if args.workers > 1 else None
    shard = (0, args.workers) if peers else (_parse_shard(args.shard) if args.shard else None)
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
            shard=shard,
            on_start=peers.start if peers else None,
            wait_peers=peers.wait if peers else None,
        )
    except BaseException:
        if peers:  # an error or Ctrl-C here: stop the peers too
            peers.kill()
        raise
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
        help="fly the chunks in N processes on this machine, alternate chunks (one mission process already "
        "keeps more than one core busy, so N workers gain less than N times: docs/PERFORMANCE.md; on a GPU, "
        "keep 1). The progress bar counts this process's chunks; the others log to OUT/workers/",
    )
    p.add_argument("--shard", default=None, help=argparse.SUPPRESS)  # I,N: a --workers peer (set by it)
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
