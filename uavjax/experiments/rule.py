"""The mission's detection rule, chosen per weights file on rendered training worlds.

A rule is ``(localise.threshold, min_votes, min_captures)``: the tile probability that counts as
a detection, the detections a cluster needs to become a fault, and the distinct captures they must
come from. The inspection flight does not depend on what the CNN says (its route is planned from
the building), so one flight per world serves every rule and every weights file:

1. fly the worlds' inspections once (``mission.visit_faults`` off), keeping the captures;
2. classify every capture again with each weights file (:class:`uavjax.experiments.imagelog.Renderer`
   re-renders the frame from the stored true pose and noise key);
3. localise and match under each rule of a grid: false alarms per world and recall;
4. per weights, keep the rule with the fewest false alarms per world among those whose mean
   recall is at least a floor: the reference rule's recall
   (:data:`uavjax.perception.localise.FALLBACK_RULE` with the first weights) less ``tolerance``,
   or a given recall; ties go to the higher recall, then the lower threshold.

The figures are those of the inspection's faults, before the revisit refines their positions
(the revisit moves faults; it neither adds nor removes them). ``uavjax cnn rule --write`` stores
the chosen rule in the weights' metadata (``mission_rule``), where the mission reads it
(:func:`uavjax.mission.hooks.detection_rule`). Choose on worlds of their own seed, never on the
worlds the rule is then evaluated on.
"""

from __future__ import annotations

import dataclasses
import itertools
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from uavjax.experiments import imagelog
from uavjax.experiments.runner import fly_worlds
from uavjax.experiments.sweepfile import Plan, world_inputs
from uavjax.mission import pipeline
from uavjax.mission.types import Captures
from uavjax.perception import localise
from uavjax.perception.cnn import network


def inspection_cfg(cfg):
    """``cfg`` flying the inspection only (the rule study needs no revisit)."""
    return cfg.replace(mission=cfg.mission.replace(visit_faults=False))


def inspection_plan(plan: Plan) -> Plan:
    """``plan`` flying the inspection only."""
    return dataclasses.replace(
        plan, cfg=inspection_cfg(plan.cfg), setting_cfgs=[inspection_cfg(c) for c in plan.setting_cfgs]
    )


def fly_inspections(
    plan: Plan, worlds: Sequence[int], chunk: int, progress: bool = True, cache: str | Path | None = None
) -> list[dict[str, Any]]:
    """Fly the inspections of ``worlds`` in chunks of ``chunk``; per chunk ``{params, scenes, caps}`` (host).

    ``cache``: a pickle of the flown chunks, written after flying and reused when it holds the same
    plan (fingerprint), worlds and chunk size (another rule grid or weights file needs no re-flight)."""
    plan = inspection_plan(plan)
    worlds = np.asarray(worlds, np.int64)
    tag = dict(fingerprint=plan.fingerprint(), worlds=worlds.tolist(), chunk=int(chunk))
    if cache is not None and Path(cache).exists():
        with open(cache, "rb") as f:
            held = pickle.load(f)
        if held["tag"] == tag:
            # Per-world values come from the plan again (the config's fields may have grown since).
            return [dict(c, params=jax.device_get(world_inputs(plan, c["worlds"])[0])) for c in held["chunks"]]
    mission = pipeline.Mission(plan.cfg)
    out = []
    for i in tqdm(range(0, len(worlds), chunk), desc="inspections", unit=" chunks", disable=not progress):
        idx = worlds[i : i + chunk]
        _, tr, _ = fly_worlds(plan, idx, size=chunk, traces=True, fn=mission.run_with_traces)
        params = jax.device_get(world_inputs(plan, idx)[0])
        out.append(dict(worlds=idx, params=params, scenes=tr.scenes, caps=tr.caps1))
    if cache is not None:
        with open(cache, "wb") as f:
            pickle.dump(dict(tag=tag, chunks=[{k: v for k, v in c.items() if k != "params"} for c in out]), f)
    return out


def classify_again(renderer: imagelog.Renderer, params, caps: Captures) -> np.ndarray:
    """Tile probabilities ``(W, M, T)`` of a batch's captures under ``renderer``'s weights (0 in unused slots)."""
    probs = np.zeros(np.shape(caps.probs), np.float32)
    for w in range(probs.shape[0]):
        fr = renderer.frames(imagelog.world_of(params, w), imagelog.world_of(caps, w))
        probs[w, fr["slots"]] = fr["probs"]
    return probs


def grid(thresholds: Sequence[float], min_votes: Sequence[float], min_captures: Sequence[float]) -> list[tuple]:
    """Every ``(threshold, min_votes, min_captures)`` of the three value lists."""
    return [tuple(map(float, r)) for r in itertools.product(thresholds, min_votes, min_captures)]


def score(mission: pipeline.Mission, params, scenes, caps: Captures, rule: tuple[float, float, float]) -> dict:
    """Per-world ``false_alarms`` and ``recall`` (W,) of the inspection's faults under one rule."""
    w = np.shape(caps.mask)[0]
    values = {k: jnp.full(w, v, jnp.float32) for k, v in zip(localise.RULE_FIELDS, rule, strict=True)}
    _, fmask, dist = mission.faults_from(params.replace(localise=params.localise.replace(**values)), scenes, caps)
    m = localise.match_metrics(
        np.asarray(dist), np.asarray(fmask), np.asarray(scenes.crack_mask), np.asarray(params.localise.gate_m)
    )
    return dict(false_alarms=m["false_alarms"].astype(float), recall=m["recall"])


def _mean_se(x: np.ndarray) -> tuple[float, float, int]:
    x = x[np.isfinite(x)]
    n = len(x)
    return (float(np.mean(x)) if n else np.nan), (float(np.std(x, ddof=1) / np.sqrt(n)) if n > 1 else np.nan), n


def rule_table(
    cfg,
    chunks: list[dict[str, Any]],
    weights: Sequence[str],
    rules: Sequence[tuple[float, float, float]],
    progress: bool = True,
) -> pd.DataFrame:
    """One row per (weights, rule): false alarms per world and recall, mean and s.e.

    ``cfg``: the flights' config; ``chunks``: as :func:`fly_inspections` gives them.
    ``weights``: weights files ('' = the shipped ones); the flight's own are used as flown.
    ``rules``: ``(threshold, min_votes, min_captures)`` each (:func:`grid`). Every world counts in
    every row (recall over the worlds with a crack)."""
    cfg = inspection_cfg(cfg)
    mission = pipeline.Mission(cfg)
    rows = []
    for wts in weights:
        cfg_w = cfg.replace(mission=cfg.mission.replace(weights=wts))
        renderer = imagelog.Renderer(cfg_w)
        if renderer.tile_px != mission.tile_px:
            raise ValueError(f"{wts or 'shipped weights'}: tile {renderer.tile_px} px, the flight's {mission.tile_px}")
        same = wts == cfg.mission.weights
        per_chunk = []
        for c in tqdm(chunks, desc=f"classify {Path(wts).name or 'shipped'}", disable=not progress or same):
            probs = np.asarray(c["caps"].probs) if same else classify_again(renderer, c["params"], c["caps"])
            per_chunk.append(c["caps"].replace(probs=probs))
        for r in tqdm(rules, desc=f"rules {Path(wts).name or 'shipped'}", disable=not progress):
            fa, rec = [], []
            for c, caps in zip(chunks, per_chunk, strict=True):
                s = score(mission, c["params"], c["scenes"], caps, r)
                fa.append(s["false_alarms"])
                rec.append(s["recall"])
            fa_m, fa_se, n = _mean_se(np.concatenate(fa))
            rec_m, rec_se, n_rec = _mean_se(np.concatenate(rec))
            rows.append(
                dict(
                    weights=wts or str(network.DEFAULT_WEIGHTS),
                    **dict(zip(localise.RULE_FIELDS, r, strict=True)),
                    false_alarms_per_world=fa_m,
                    false_alarms_se=fa_se,
                    recall=rec_m,
                    recall_se=rec_se,
                    n_worlds=n,
                    n_worlds_with_cracks=n_rec,
                )
            )
    return pd.DataFrame(rows)


def choose(
    table: pd.DataFrame, tolerance: float = 0.01, recall_floor: float | None = None
) -> tuple[dict[str, Any], float, dict[str, dict[str, Any]]]:
    """The reference row, the recall floor and, per weights, the chosen rule's row (module docstring).

    The floor is the reference's recall less ``tolerance``, or ``recall_floor`` when given."""
    first = table["weights"].iloc[0]
    is_ref = table.weights == first
    for k, v in zip(localise.RULE_FIELDS, localise.FALLBACK_RULE, strict=True):
        is_ref &= table[k] == v
    if not is_ref.any():
        raise ValueError(f"the grid must contain the reference rule {localise.FALLBACK_RULE}")
    ref = table[is_ref].iloc[0].to_dict()
    floor = ref["recall"] - tolerance if recall_floor is None else float(recall_floor)
    chosen = {}
    for wts, t in table.groupby("weights", sort=False):
        ok = t[t.recall >= floor]
        if ok.empty:
            continue
        best = ok.sort_values(["false_alarms_per_world", "recall", "threshold"], ascending=[True, False, True])
        chosen[wts] = best.iloc[0].to_dict()
    return ref, floor, chosen


def rule_metadata(row: dict[str, Any], ref: dict[str, Any], floor: float, plan: Plan, n_worlds: int) -> dict:
    """The ``mission_rule`` metadata entry for a chosen row."""
    figures = ("false_alarms_per_world", "recall")
    return dict(
        **{k: row[k] for k in localise.RULE_FIELDS + figures},
        reference=dict(weights=Path(ref["weights"]).name, **{k: ref[k] for k in localise.RULE_FIELDS + figures}),
        recall_floor=floor,
        chosen_on=dict(
            sweep=Path(plan.source).name,
            seed=plan.seed,
            worlds=n_worlds,
            fingerprint=plan.fingerprint(),
            faults="inspection, before the revisit",
        ),
    )


def to_markdown(ref: dict[str, Any], chosen: dict[str, dict[str, Any]]) -> str:
    """The reference and chosen rules as a Markdown table."""
    lines = [
        "| weights | threshold | min_votes | min_captures | false alarms / world | recall |",
        "|---|---|---|---|---|---|",
    ]

    def line(tag: str, r: dict[str, Any]) -> str:
        return (
            f"| {tag}{Path(r['weights']).name} | {r['threshold']:g} | {r['min_votes']:g} | {r['min_captures']:g} | "
            f"{r['false_alarms_per_world']:.2f} +- {r['false_alarms_se']:.2f} | "
            f"{r['recall']:.3f} +- {r['recall_se']:.3f} |"
        )

    lines.append(line("reference: ", ref))
    lines += [line("", r) for r in chosen.values()]
    return "\n".join(lines)


__all__ = [
    "choose",
    "classify_again",
    "fly_inspections",
    "grid",
    "inspection_cfg",
    "inspection_plan",
    "rule_metadata",
    "rule_table",
    "score",
    "to_markdown",
]
