"""``uavjax mission``: one world end to end, with its captures table and rerun recording."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import jax
import numpy as np

from uavjax.core.config import broadcast
from uavjax.experiments import recording, sweepfile
from uavjax.mission import settings, sizing
from uavjax.mission.pipeline import Mission
from uavjax.mission.types import MissionOutput
from uavjax.world.scene import sample_scenes


def captures_csv(path: Path, out: MissionOutput, world: int = 0) -> None:
    """The paper's capture log: image index, time, estimated pose, true pose, probability."""
    c = jax.tree_util.tree_map(lambda x: np.asarray(x)[world], out.caps1)
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(
            [
                "image",
                "t_s",
                "est_x",
                "est_y",
                "est_z",
                "est_qw",
                "est_qx",
                "est_qy",
                "est_qz",
                "true_x",
                "true_y",
                "true_z",
                "true_qw",
                "true_qx",
                "true_qy",
                "true_qz",
                "crack_prob",
            ]
        )
        for i in range(int(c.n)):
            wr.writerow(
                [
                    i,
                    f"{c.t_s[i]:.2f}",
                    *np.round(c.est_pos_w[i], 4),
                    *np.round(c.est_quat[i], 5),
                    *np.round(c.true_pos_w[i], 4),
                    *np.round(c.true_quat[i], 5),
                    f"{c.probs[i].max():.4f}",
                ]
            )


def _mission_cmd(args) -> int:

    data = settings.load(args.config) if args.config else settings.load(sweepfile.BUILTIN)
    data = {k: v for k, v in data.items() if k != "sweep"}
    cfg = settings.from_mapping(data)

    scenes = sample_scenes(jax.random.key(args.seed), cfg.scene, 1)
    cfg, _ = sizing.fit(cfg, sizing.world_needs(cfg, broadcast(cfg, 1), scenes))
    params = broadcast(cfg, 1)
    metrics, out = Mission(cfg).run_with_traces(params, scenes, jax.random.key(args.seed + 1))
    for line in sizing.overflow_warnings(sizing.overflow_counts(metrics), 1):
        print(f"warning: {line}", file=sys.stderr)
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    finite = lambda x: None if isinstance(x, float) and not np.isfinite(x) else x  # noqa: E731
    summary = {
        k: ([finite(x) for x in np.asarray(v[0]).tolist()] if np.ndim(v) > 1 else finite(np.asarray(v[0]).item()))
        for k, v in metrics.items()
    }
    summary["seed"] = args.seed
    (outdir / "summary.json").write_text(json.dumps(summary, indent=2))
    captures_csv(outdir / "captures.csv", out)
    if args.rerun:
        recording.record_mission(args.rerun, out, 0, metrics)
    print(json.dumps(summary))
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser(
        "mission", help="fly one world end to end", formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--config", help="TOML mission config (default: the built-in default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--rerun", help="write a rerun recording to this .rrd file")
    p.set_defaults(func=_mission_cmd)
