"""Choose ``localise.confirm_votes``: fault-list figures after the revisit for each confirmation rule.

    python tools/revisit_confirm.py SWEEP --worlds 64 --chunk 16 [--set k=v ...] [--save runs.npz]
    python tools/revisit_confirm.py --load runs.npz     # score stored flights again

Flies the sweep's first ``--worlds`` worlds through the whole mission (both flights) once, keeps each
fault's revisit evidence (``MissionOutput.fault_revisited``, ``fault_revisit_votes``) and scores the
reported faults for ``confirm_votes`` = 0 (every fault stays: the rule before), 1, 2, ... on the
same flights: false alarms per world and recall after the revisit (mean and standard error over the
worlds; recall over the worlds with a crack), beside the inspection's own figures. Confirmation only
filters the faults after both flights, so one run scores every rule. Prints a markdown table and
one JSON line per rule.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from uavjax.cli.main import enable_compile_cache
from uavjax.experiments import runner, sweepfile
from uavjax.mission import pipeline
from uavjax.perception import localise

KEEP = ("dist_fc", "dist_fc_refined", "fault_mask", "fault_revisited", "fault_revisit_votes")


def fly(path: str, n_worlds: int, chunk: int, overrides) -> dict[str, np.ndarray]:
    """The fault evidence of the sweep's first ``n_worlds`` worlds, flown ``chunk`` at a time."""
    plan, _ = runner.size_plan(sweepfile.load_sweep(path, overrides))
    if not plan.cfg.mission.visit_faults:
        raise SystemExit("the sweep flies no fault visits (mission.visit_faults = false): nothing to confirm")
    mission = pipeline.Mission(plan.cfg)
    devices, sp = runner._local_devices(), sweepfile._setting_params(plan)
    parts = []
    for start in range(0, n_worlds, chunk):
        worlds = np.arange(start, min(start + chunk, n_worlds))
        _, tr, scenes = runner.fly_worlds(plan, worlds, chunk, devices, True, mission.run_with_traces, sp)
        part = {k: np.asarray(getattr(tr, k)) for k in KEEP}
        part["crack_mask"] = np.asarray(scenes.crack_mask)
        part["gate_m"] = np.broadcast_to(np.asarray(plan.cfg.localise.gate_m, float), (len(worlds),)).copy()
        parts.append(part)
        print(f"worlds {worlds[0]}-{worlds[-1]} flown", flush=True)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def score(ev: dict[str, np.ndarray], max_votes: int) -> list[dict]:
    """One row per rule: the inspection's faults, then ``confirm_votes`` = 0 .. ``max_votes`` after the revisit."""
    rows = []
    m = localise.match_metrics(ev["dist_fc"], ev["fault_mask"], ev["crack_mask"], ev["gate_m"])
    rules = [("inspection", None)] + [(f"revisit, confirm_votes={k}", k) for k in range(max_votes + 1)]
    for name, k in rules:
        if k is not None:
            mask = localise.confirmed(k, ev["fault_mask"], ev["fault_revisited"], ev["fault_revisit_votes"])
            m = localise.match_metrics(ev["dist_fc_refined"], np.asarray(mask), ev["crack_mask"], ev["gate_m"])
        fa, fa_se = _mean_se(m["false_alarms"].astype(float))
        rec, rec_se = _mean_se(m["recall"])
        med = float(np.nanmedian(np.where(np.isfinite(m["loc_err_median_m"]), m["loc_err_median_m"], np.nan)))
        rows.append(
            dict(
                rule=name,
                confirm_votes=k,
                worlds=len(m["false_alarms"]),
                false_alarms_per_world=fa,
                false_alarms_se=fa_se,
                recall=rec,
                recall_se=rec_se,
                faults_per_world=float(np.mean(m["n_faults"])),
                loc_err_median_m=med,
            )
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="?", help="sweep file (default: the built-in default)")
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--max-votes", type=int, default=4)
    ap.add_argument("--save", help="store the flights' fault evidence (.npz)")
    ap.add_argument("--load", help="score stored evidence instead of flying")
    a = ap.parse_args(argv)
    if a.load:
        ev = dict(np.load(a.load))
    else:
        enable_compile_cache()
        ev = fly(a.sweep, a.worlds, a.chunk, [sweepfile.parse_override(t) for t in a.set])
        if a.save:
            np.savez(a.save, **ev)
    rows = score(ev, a.max_votes)
    print("| rule | false alarms per world | recall | faults per world | median loc. error, m |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['rule']} | {r['false_alarms_per_world']:.2f} +- {r['false_alarms_se']:.2f} | "
            f"{r['recall']:.3f} +- {r['recall_se']:.3f} | {r['faults_per_world']:.2f} | {r['loc_err_median_m']:.3f} |"
        )
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
