"""``uavjax figure6``: the paper's Fig. 6 idea, dead reckoning vs aided Kalman filters on one flight."""

from __future__ import annotations

import argparse
import json

from uavjax.experiments.figure6 import run_figure6


def _figure6_cmd(args) -> int:
    summary = run_figure6(args.out, seed=args.seed, max_time_s=args.max_time_s)
    print(json.dumps(summary, indent=2))
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser(
        "figure6",
        help="the paper's Fig. 6 idea: IMU dead reckoning vs aided Kalman filters on one flight",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", required=True, help="directory for figure6.png and figure6.json")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-time-s", type=float, default=None, help="horizon (default: the built-in default's)")
    p.set_defaults(func=_figure6_cmd)
