"""``uavjax tune``: tune per-world settings by gradient through the simulator (:mod:`uavjax.experiments.tune`)."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from uavjax.experiments import tune


def _cmd(args) -> int:
    spec = tune.load_tune(args.file)
    if args.steps is not None:
        spec = dataclasses.replace(spec, steps=args.steps)
    if args.check_gradient:
        seg = tune.Segments(spec.train.cfg, spec.knobs, spec.objective, spec.weights, spec.segment_s)
        rows = tune.gradient_check(spec, seg, warmup=args.check_gradient, h=args.fd_step)
        print("knob world grad fd rel_err comparable")
        for r in rows:
            print(f"{r['knob']} {r['world']} {r['grad']:.6g} {r['fd']:.6g} {r['rel_err']:.3g} {r['comparable']}")
        ok = [r["rel_err"] for r in rows if r["comparable"]]
        if ok:
            print(f"comparable {len(ok)}/{len(rows)}: relative error median {np.median(ok):.2g}, max {max(ok):.2g}")
        return 0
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
    p.add_argument(
        "--check-gradient",
        type=int,
        default=0,
        metavar="K",
        help="instead of tuning: jax.grad of segment K+1 (after K from take-off) against central differences",
    )
    p.add_argument("--fd-step", type=float, default=1e-3, help="finite-difference step (optimiser coordinates)")
    p.set_defaults(func=_cmd)
