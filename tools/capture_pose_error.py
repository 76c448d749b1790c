"""How far the pose estimate is off at each capture, inspection and fault visits apart.

    python tools/capture_pose_error.py [SWEEP] --worlds 16 --chunk 16 [--set k=v ...] [--world W]

Flies the sweep's first ``--worlds`` worlds through the whole mission and prints, per flight, the
horizontal error of the estimated position at the capture instants (median, 90th percentile, share
over 0.5 m; estimate minus truth, world frame) and each world's median. With ``--world W`` also that
world's captures in time order with their error's x / y components: an error along one axis at a
time is the along-wall drift that scan matching to a flat wall cannot observe
(models/MODEL_CARD.md, revisit confirmation). Prints JSON lines.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from uavjax.cli.main import enable_compile_cache
from uavjax.experiments import runner, sweepfile
from uavjax.mission import pipeline


def world_captures(caps) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each world's used capture slots of a flight, in time order: ``(t_s (N,), err_w (N, 3) m)``
    (estimate minus truth)."""
    mask = np.asarray(caps.mask, bool)
    err = np.asarray(caps.est_pos_w) - np.asarray(caps.true_pos_w)
    t_s = np.asarray(caps.t_s)
    out = []
    for i in range(len(mask)):
        order = np.argsort(t_s[i][mask[i]])
        out.append((t_s[i][mask[i]][order], err[i][mask[i]][order]))
    return out


def summary(worlds: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Horizontal error statistics (m) over every world's captures, and each world's median."""
    h = [np.linalg.norm(e[:, :2], axis=-1) for _, e in worlds]
    per_world = [float(np.median(x)) if x.size else None for x in h]
    used = np.concatenate(h)
    if used.size == 0:
        return dict(captures=0, per_world_median_m=per_world)
    return dict(
        captures=int(used.size),
        median_m=float(np.median(used)),
        p90_m=float(np.percentile(used, 90)),
        max_m=float(used.max()),
        share_over_0p5m=float(np.mean(used > 0.5)),
        per_world_median_m=per_world,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="?", help="sweep file (default: the built-in default)")
    ap.add_argument("--worlds", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--world", type=int, help="also list this world's captures in time order")
    a = ap.parse_args(argv)
    enable_compile_cache()
    plan, _ = runner.size_plan(sweepfile.load_sweep(a.sweep, [sweepfile.parse_override(t) for t in a.set]))
    mission = pipeline.Mission(plan.cfg)
    devices, sp = runner._local_devices(), sweepfile._setting_params(plan)
    flights: dict[str, list] = {"inspection": [], "visits": []}
    for start in range(0, a.worlds, a.chunk):
        worlds = np.arange(start, min(start + a.chunk, a.worlds))
        _, tr, _ = runner.fly_worlds(plan, worlds, a.chunk, devices, True, mission.run_with_traces, sp)
        flights["inspection"] += world_captures(tr.caps1)
        if tr.caps2 is not None:
            flights["visits"] += world_captures(tr.caps2)
    for name, worlds in flights.items():
        if not worlds:
            continue
        print(json.dumps(dict(flight=name, **summary(worlds))))
        if a.world is not None and a.world < len(worlds):
            t_s, err = worlds[a.world]
            rows = [
                dict(t_s=round(float(t), 1), err_x_m=round(float(e[0]), 3), err_y_m=round(float(e[1]), 3))
                for t, e in zip(t_s, err, strict=True)
            ]
            print(json.dumps(dict(flight=name, world=a.world, captures=rows)))


if __name__ == "__main__":
    main()
