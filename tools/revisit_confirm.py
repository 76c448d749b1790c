"""Choose ``localise.confirm_votes`` / ``confirm_threshold``: fault-list figures after the revisit per rule.

    python tools/revisit_confirm.py SWEEP --worlds 64 --chunk 16 [--set k=v ...] [--save runs.npz]
    python tools/revisit_confirm.py --load runs.npz     # score stored flights again

Flies the sweep's first ``--worlds`` worlds through the whole mission (both flights) once, keeps each
fault's revisit evidence (whether a re-imaging capture viewed it, and the crack probabilities of the
``TOP_K`` likeliest of its close-up tiles within each of :data:`SCOPES`' radii: ``localise.refine_radius_m``,
2 m, and every close-up tile on a wall, ``confirm_radius_m`` = ``VIEW_RADIUS_M``) and scores the reported
faults for every ``confirm_threshold`` x ``confirm_votes`` of the grid (votes 0: every fault stays,
the rule before) on the same flights: false alarms per world and recall after the revisit (mean and
standard error over the worlds; recall over the worlds with a crack), beside the inspection's own
figures. Confirmation only filters the faults after both flights, so one run scores every rule.
Prints a markdown table and one JSON line per rule, then the close-up evidence of true and false faults.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.cli.main import enable_compile_cache
from uavjax.experiments import runner, sweepfile
from uavjax.mission import hooks, pipeline
from uavjax.perception import localise

KEEP = ("dist_fc", "dist_fc_refined", "fault_mask", "fault_revisited")
TOP_K = 16  # close-up tiles kept per fault: votes above this are not scored
THRESHOLDS = (0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.99, 0.995, 0.999)
VIEW_RADIUS_M = 1e3  # a confirm_radius_m that takes every close-up tile on a wall
# The scopes scored: (name, evidence key, confirm_radius_m; None: refine_radius_m). "wide" reaches a
# fault localised near the matching gate's edge (1.5 m) from its crack, whose crack tiles land past 1 m.
SCOPES = (("near", "near_probs", None), ("wide", "wide_probs", 2.0), ("view", "view_probs", VIEW_RADIUS_M))
# Chunks are sized on their own worlds, so their fault-slot axis (1) can differ: padded with empty slots.
PAD = dict(dist_fc=np.inf, dist_fc_refined=np.inf, fault_mask=False, fault_revisited=False)
PAD.update(near_probs=-1.0, wide_probs=-1.0, view_probs=-1.0, crack_mask=False, gate_m=0.0)


def near_tile_probs(cfg, tile_px: int, params, scenes, caps2, faults, radius_m=None):
    """``(W, F, TOP_K)`` crack probabilities of each fault's close-up tiles (its own re-imaging
    captures, tiles on a wall) within ``radius_m`` (default ``refine_radius_m``), likeliest first, -1
    past the last."""
    centers, _ = hooks.tile_centers(cfg, tile_px)

    def one(p, scene, c, f):
        lc = p.localise.replace(threshold=jnp.asarray(-1.0))  # every tile on a wall, weight = probability
        pts, w = localise.detection_points(lc, p.camera, scene, c.probs, c.est_pos_w, c.est_quat, c.mask, centers)
        owner = jnp.repeat(jnp.where(c.mask, c.fault, -1), c.probs.shape[1])
        own = owner[None, :] == jnp.arange(f.shape[0])[:, None]
        r = lc.refine_radius_m if radius_m is None else radius_m
        near = own & (w[None] > 0) & (jnp.linalg.norm(pts[None] - f[:, None], axis=-1) <= r)
        return jax.lax.top_k(jnp.where(near, w[None], -1.0), TOP_K)[0]

    return jax.jit(jax.vmap(one))(params, scenes, caps2, faults)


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
        params = mission.resolve(sweepfile.world_inputs(plan, worlds, sp)[0])
        for _, key, r in SCOPES:
            probs = near_tile_probs(plan.cfg, mission.tile_px, params, tr.scenes, tr.caps2, tr.faults, r)
            part[key] = np.asarray(probs)
        part["crack_mask"] = np.asarray(scenes.crack_mask)
        part["gate_m"] = np.broadcast_to(np.asarray(plan.cfg.localise.gate_m, float), (len(worlds),)).copy()
        parts.append(part)
        print(f"worlds {worlds[0]}-{worlds[-1]} flown", flush=True)
    return {k: _concat_padded([p[k] for p in parts], PAD[k]) for k in parts[0]}


def _concat_padded(parts: list[np.ndarray], fill) -> np.ndarray:
    """Concatenate along worlds, padding every other axis to the largest part's size with ``fill``."""
    shape = np.max([p.shape for p in parts], axis=0)
    pads = [[(0, 0)] + [(0, n - m) for n, m in zip(shape[1:], p.shape[1:], strict=True)] for p in parts]
    return np.concatenate([np.pad(p, w, constant_values=fill) for p, w in zip(parts, pads, strict=True)])


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def score(ev: dict[str, np.ndarray], max_votes: int) -> list[dict]:
    """One row per rule: the inspection's faults, the revisit without confirmation, then every
    ``confirm_threshold`` x ``confirm_votes`` = 1 .. ``max_votes``, counting the close-up tiles within each
    stored scope's radius (:data:`SCOPES`)."""
    rows = []
    m = localise.match_metrics(ev["dist_fc"], ev["fault_mask"], ev["crack_mask"], ev["gate_m"])
    rules = [("inspection", None, None, None), ("revisit, no confirmation", None, 0, None)]
    radius = {key: r for _, key, r in SCOPES}
    for scope, key, _ in SCOPES:
        if key in ev:
            ks = range(1, max_votes + 1)
            rules += [(f"revisit, {k} tile(s) > {t}, {scope}", t, k, key) for t in THRESHOLDS for k in ks]
    for name, t, k, key in rules:
        if k is not None:  # after the revisit: the refined faults, those without confirmation left out
            mask = ev["fault_mask"]
            if key is not None:
                votes = np.sum(ev[key] > t, axis=-1)
                mask = np.asarray(localise.confirmed(k, mask, ev["fault_revisited"], votes))
            m = localise.match_metrics(ev["dist_fc_refined"], mask, ev["crack_mask"], ev["gate_m"])
        fa, fa_se = _mean_se(m["false_alarms"].astype(float))
        rec, rec_se = _mean_se(m["recall"])
        med = float(np.nanmedian(np.where(np.isfinite(m["loc_err_median_m"]), m["loc_err_median_m"], np.nan)))
        rows.append(
            dict(
                rule=name,
                confirm_threshold=t,
                confirm_votes=k,
                confirm_radius_m=radius.get(key),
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


def evidence_summary(ev: dict[str, np.ndarray]) -> list[dict]:
    """The close-up evidence of the revisited faults, split into true faults (matched to a crack after
    the revisit) and false ones: how many had any close-up tile near them, and the quartiles of their
    likeliest tile's probability (why a rule keeps or drops them)."""
    mask, revisited = ev["fault_mask"], ev["fault_revisited"]
    true = np.zeros(mask.shape, bool)
    for i in range(len(true)):
        fi, _, _ = localise.match_pairs(ev["dist_fc_refined"][i], mask[i], ev["crack_mask"][i], ev["gate_m"][i])
        true[i, fi] = True
    seen = mask & revisited
    n_tiles = np.sum(ev["near_probs"] >= 0, axis=-1)
    top = ev["near_probs"][..., 0]
    rows = []
    for name, kind in (("true faults", true), ("false faults", ~true)):
        sel = seen & kind
        t, n = top[sel], n_tiles[sel]
        with_tiles = t[n > 0]
        q = np.percentile(with_tiles, [25, 50, 75]) if len(with_tiles) else np.full(3, np.nan)
        rows.append(
            dict(
                faults=name,
                revisited=int(sel.sum()),
                unrevisited=int((mask & ~revisited & kind).sum()),
                with_close_up_tiles=int((n > 0).sum()),
                close_up_tiles_median=float(np.median(n)) if len(n) else float("nan"),
                top_prob_q25=float(q[0]),
                top_prob_median=float(q[1]),
                top_prob_q75=float(q[2]),
            )
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="?", help="sweep file (default: the built-in default)")
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--max-votes", type=int, default=3)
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
    print(
        "| faults | revisited | not revisited | with close-up tiles | close-up tiles (median) "
        "| likeliest tile's probability: q25 / median / q75 |"
    )
    print("|---|---|---|---|---|---|")
    for r in evidence_summary(ev):
        print(
            f"| {r['faults']} | {r['revisited']} | {r['unrevisited']} | {r['with_close_up_tiles']} | "
            f"{r['close_up_tiles_median']:.0f} | {r['top_prob_q25']:.3f} / {r['top_prob_median']:.3f} / "
            f"{r['top_prob_q75']:.3f} |"
        )


if __name__ == "__main__":
    main()
