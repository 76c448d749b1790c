"""``uavjax mission``: one world end to end, with its captures table, facade map and rerun recording.

Writes to ``--out``: ``summary.json`` (the world's metrics), ``captures.csv`` (the paper's image
log, :mod:`uavjax.experiments.imagelog`) and ``facade_map.png``; ``--save-images DIR`` adds a
PNG per capture beside its CSV, ``--rerun FILE`` a recording.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from uavjax.core.config import broadcast
from uavjax.experiments import facademap, imagelog, recording, sweepfile
from uavjax.mission import settings, sizing
from uavjax.mission.pipeline import Mission
from uavjax.perception import localise
from uavjax.world.scene import sample_scenes


def _mission_cmd(args) -> int:
    data = settings.load(args.config) if args.config else settings.load(sweepfile.BUILTIN)
    data = {k: v for k, v in data.items() if k != "sweep"}
    cfg = settings.from_mapping(data)

    scenes = sample_scenes(jax.random.key(args.seed), cfg.scene, 1)
    cfg, _ = sizing.fit(cfg, sizing.world_needs(cfg, broadcast(cfg, 1), scenes))
    params = broadcast(cfg, 1)
    mission = Mission(cfg, detail=bool(args.rerun))
    metrics, out = mission.run_with_traces(params, scenes, jax.random.key(args.seed + 1))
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
    # The paper's log: every capture re-rendered at its true pose (the frame the CNN saw).
    renderer = imagelog.Renderer(cfg, mission.model)
    params_w = renderer.resolve(imagelog.world_of(params, 0))
    loc = params_w.localise
    summary["detection_rule"] = {k: float(getattr(loc, k)) for k in localise.RULE_FIELDS}
    (outdir / "summary.json").write_text(json.dumps(summary, indent=2))
    rows = imagelog.capture_rows(cfg, params_w, out, 0, renderer)
    imagelog.write_image_log(outdir, rows, images=False)
    if args.save_images:
        imagelog.write_image_log(args.save_images, rows, images=True)
    facademap.facade_map_for_world(outdir / "facade_map.png", cfg, params, out, 0)
    if args.rerun:
        ctx = recording.world_context(cfg, params_w, renderer.tile_px)
        recording.record_mission(args.rerun, out, 0, metrics, frames=rows, ctx=ctx)
    print(json.dumps(summary))
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser(
        "mission", help="fly one world end to end", formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--config", help="TOML mission config (default: the built-in default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--rerun", help="write a rerun recording to this .rrd file (with frames, scans, covariance)")
    p.add_argument(
        "--save-images",
        metavar="DIR",
        help="write every capture's frame (PNG) and captures.csv (poses, CNN verdict) to DIR",
    )
    p.set_defaults(func=_mission_cmd)
