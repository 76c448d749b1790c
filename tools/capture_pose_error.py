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


def capture_errors(caps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(err_w (W, N, 3) m, t_s (W, N), mask (W, N))`` of a flight's capture buffers."""
    mask = np.asarray(caps.mask, bool)
    err = np.asarray(caps.est_pos_w) - np.asarray(caps.true_pos_w)
    return err, np.asarray(caps.t_s), mask


def summary(err: np.ndarray, mask: np.ndarray) -> dict:
    """Horizontal error statistics (m) over the used capture slots."""
    h = np.linalg.norm(err[..., :2], axis=-1)
    used = h[mask]
    per_world = [float(np.median(h[i, mask[i]])) if mask[i].any() else None for i in range(len(h))]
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
        flights["inspection"].append(capture_errors(tr.caps1))
        if tr.caps2 is not None:
            flights["visits"].append(capture_errors(tr.caps2))
    for name, parts in flights.items():
        if not parts:
            continue
        # Chunks can hold different capture-slot counts: score each chunk's slots, then join the worlds.
        err = [p[0] for p in parts]
        mask = [p[2] for p in parts]
        n = max(m.shape[1] for m in mask)
        err = np.concatenate([np.pad(e, ((0, 0), (0, n - e.shape[1]), (0, 0))) for e in err])
        t_s = np.concatenate([np.pad(p[1], ((0, 0), (0, n - p[1].shape[1]))) for p in parts])
        mask = np.concatenate([np.pad(m, ((0, 0), (0, n - m.shape[1]))) for m in mask])
        print(json.dumps(dict(flight=name, **summary(err, mask))))
        if a.world is not None and a.world < len(mask):
            m = mask[a.world]
            order = np.argsort(t_s[a.world][m])
            rows = [
                dict(t_s=round(float(t), 1), err_x_m=round(float(e[0]), 3), err_y_m=round(float(e[1]), 3))
                for t, e in zip(t_s[a.world][m][order], err[a.world][m][order], strict=True)
            ]
            print(json.dumps(dict(flight=name, world=a.world, captures=rows)))


if __name__ == "__main__":
    main()
