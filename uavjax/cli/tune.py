"""``uavjax tune``: tune per-world settings by gradient through the simulator (:mod:`uavjax.experiments.tune`)."""

from __future__ import annotations

import argparse
import dataclasses

from uavjax.experiments import tune


def _cmd(args) -> int:
    spec = tune.load_tune(args.file)
    if args.steps is not None:
        spec = dataclasses.replace(spec, steps=args.steps)
    report = tune.run(spec, args.out, grid=not args.no_grid)
    print(tune.report_markdown(report))
    print(f"wrote {args.out}/tuned.toml, history.csv, curve.png, heldout.csv, report.json, report.md")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="tune settings (PID gains, filter noise) by gradient through the simulator",
        description=(
            "Tune the per-world float settings a tune file names ([tune.params], with bounds) by gradient "
            "through the simulator (analytic body, camera off), in segments of tune.segment_s chained over "
            "tune.horizon_s; then search [tune.grid] at the same simulated budget and compare tuned, the "
            "file's values and the best grid point on the held-out worlds ([tune.heldout]). "
            "Example: sweeps/tune_pid.toml."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("file", help="tune file (TOML): config sections, [sweep] (training worlds) and [tune]")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (default: tune.steps)")
    p.add_argument("--no-grid", action="store_true", help="skip the grid search")
    p.set_defaults(func=_cmd)
