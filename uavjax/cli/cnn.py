"""``uavjax cnn train`` / ``eval`` / ``rule``: train and evaluate the crack classifier, choose its detection rule."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from uavjax.perception.cnn import realdata
from uavjax.perception.cnn.dataset import (
    LABEL_CLEAN_COV,
    LABEL_MIN_COV,
    LABEL_MIN_PEAK,
    REAL_MIN_PX_AT_64,
    TEST_SEED_OFFSET,
    real_min_crack_px,
)
from uavjax.perception.cnn.evaluation import evaluate_frames, evaluate_real
from uavjax.perception.cnn.network import DEFAULT_WEIGHTS, HIDDEN, TILE_PX, WIDTHS, load_model
from uavjax.perception.cnn.training import train

# ----------------------------------------------------------------------------- CLI

# The rule grid (`cnn rule`): tile thresholds and cluster supports tried.
THRESHOLDS = (0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99)
MIN_VOTES = (1.0, 2.0, 3.0, 4.0, 6.0)
MIN_CAPTURES = (1.0, 2.0, 3.0)


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return v


def _widths(text: str) -> tuple[int, ...]:
    parts = [t.strip() for t in text.split(",")]
    if len(parts) != 4 or not all(t.isdigit() and int(t) > 0 for t in parts):
        raise argparse.ArgumentTypeError(f"4 positive comma-separated ints, got {text!r}")
    return tuple(map(int, parts))


def _cmd_train(args) -> int:
    try:
        res = _train_from_args(args)
    except ValueError as e:  # e.g. --widths narrower than the --init model's, a mismatched --data-cache
        print(f"uavjax cnn train: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=None if args.json else 2, default=float))
    return 0


def _train_from_args(args) -> dict:
    return train(
        steps=args.steps,
        batch=args.batch,
        seed=args.seed,
        lr=args.lr,
        out=args.out,
        test_tiles=args.test_tiles,
        chunk=args.chunk,
        time_budget_s=args.time_budget_s,
        data_tiles=args.data_tiles,
        data_cache=args.data_cache,
        dump_test=args.dump_test,
        init=args.init,
        widths=args.widths,
        hidden=args.hidden,
        brick_frac=args.brick_frac,
        real_dir=args.real,
        real_frac=args.real_frac,
        real_cache=args.real_cache,
        mined=args.mined,
        mined_frac=args.mined_frac,
    )


def _fmt(m: dict) -> str:
    keys = ("accuracy", "precision", "recall", "f1", "n_crack", "n_clean", "n_ambiguous", "confusion")
    return "\n".join(f"{k:>12}: {m[k]}" for k in keys if k in m)


def _cmd_eval(args) -> int:
    model = load_model(args.weights)
    if args.images:
        if not args.masks:
            raise SystemExit("cnn eval: --images needs --masks")
        res = evaluate_real(model, args.images, args.masks, args.tile, args.threshold, args.max_images, progress=True)
    else:
        if args.tile and args.tile != model.tile_px:
            raise SystemExit(f"cnn eval: rendered evaluation uses the model's tile size ({model.tile_px})")
        res = evaluate_frames(model, jax.random.PRNGKey(args.seed + TEST_SEED_OFFSET), args.frames, args.threshold)
    res["weights"] = str(args.weights or DEFAULT_WEIGHTS)
    print(json.dumps(res, default=float) if args.json else _fmt(res))
    return 0


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"comma-separated numbers, got {text!r}") from None


def _cmd_rule(args) -> int:
    # The mission stack is imported here: `cnn train` / `eval` need only the classifier.
    from uavjax.experiments import rule
    from uavjax.experiments.sweepfile import load_sweep
    from uavjax.perception.cnn import network

    plan = load_sweep(args.sweep)
    if args.write and plan.cfg.mission.classifier != "cnn":
        print(
            f"uavjax cnn rule: error: --write needs mission.classifier = 'cnn', the sweep has "
            f"{plan.cfg.mission.classifier!r}",
            file=sys.stderr,
        )
        return 2
    weights = args.weights or [""]
    if plan.cfg.mission.weights not in weights:
        print(
            f"uavjax cnn rule: error: the sweep flies {plan.cfg.mission.weights or 'the shipped weights'!r}: "
            "pass them as the first --weights",
            file=sys.stderr,
        )
        return 2
    worlds = np.arange(plan.n_worlds if args.worlds is None else min(args.worlds, plan.n_worlds))
    chunks = rule.fly_inspections(
        plan, worlds, min(args.chunk, len(worlds)), progress=not args.no_progress, cache=args.flights
    )
    rules = rule.grid(args.thresholds, args.min_votes, args.min_captures)
    table = rule.rule_table(plan.cfg, chunks, weights, rules, progress=not args.no_progress)
    ref, floor, chosen = rule.choose(table, args.tolerance, args.recall_floor)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "rule_table.csv", index=False)
    meta = {w: rule.rule_metadata(r, ref, floor, plan, len(worlds)) for w, r in chosen.items()}
    (out / "rule.json").write_text(json.dumps(dict(reference=ref, chosen=meta), indent=2, default=float))
    md = rule.to_markdown(ref, chosen) + f"\n\nrecall floor {floor:.3f}, {len(worlds)} worlds of {args.sweep}"
    (out / "rule.md").write_text(md + "\n")
    print(md)
    missing = [w for w in table.weights.unique() if w not in chosen]
    for w in missing:
        print(f"no rule of the grid reaches the recall floor for {w}", file=sys.stderr)
    if args.write:
        for w, m in meta.items():
            network.update_meta(w, {"mission_rule": m})
            print(f"wrote mission_rule into {w}")
    return 1 if missing else 0


def _cmd_mine(args) -> int:
    from uavjax.experiments import mining
    from uavjax.experiments.sweepfile import load_sweep

    plan = load_sweep(args.sweep)
    if plan.cfg.mission.classifier != "cnn":
        kind = plan.cfg.mission.classifier
        print(f"uavjax cnn mine: error: the sweep's classifier is {kind!r}, not 'cnn'", file=sys.stderr)
        return 2
    model = load_model(args.weights)
    worlds = np.arange(plan.n_worlds if args.worlds is None else min(args.worlds, plan.n_worlds))
    mined = mining.mine_tiles(
        plan,
        worlds,
        min(args.chunk, len(worlds)),
        model,
        min_prob=args.min_prob,
        seed=args.seed,
        progress=not args.no_progress,
        flights=args.flights,
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **mined, min_prob=args.min_prob, sweep=str(args.sweep))
    print(json.dumps(dict(out=str(args.out), min_prob=args.min_prob, **mining.counts(mined))))
    return 0


def register_cli(subparsers) -> argparse.ArgumentParser:
    """Add the ``cnn`` command (``train``, ``eval``, ``rule``, ``mine``) to an argparse subparsers object."""
    p = subparsers.add_parser("cnn", help="train / evaluate the crack classifier")
    sp = p.add_subparsers(dest="cnn_command", required=True)
    t = sp.add_parser("train", help="train on tiles rendered on the fly; writes one .npz of weights")
    t.add_argument("--steps", type=int, default=6000, help="optimiser steps (default 6000)")
    t.add_argument("--batch", type=int, default=256, help="tiles per step (default 256)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (AdamW, cosine decay)")
    t.add_argument("--out", default=str(DEFAULT_WEIGHTS), help="weights file to write (.npz)")
    t.add_argument("--test-tiles", type=int, default=4096, help="held-out rendered tiles for the final test")
    t.add_argument("--chunk", type=int, default=50, help="steps per jitted call")
    t.add_argument(
        "--data-tiles",
        type=int,
        default=0,
        help="render a fixed set of N tiles first and train on augmented draws from it (CPU mode); "
        "0 renders every batch afresh (GPU mode)",
    )
    t.add_argument("--data-cache", default=None, help="npz file to keep / reuse the rendered --data-tiles set")
    t.add_argument("--init", default=None, help="start from these weights (fine-tuning) instead of random")
    t.add_argument("--dump-test", default=None, help="npz file for the held-out tiles' stats and probabilities")
    t.add_argument("--time-budget-s", type=float, default=None, help="cut the steps to end training within this")
    t.add_argument(
        "--widths",
        type=_widths,
        default=None,
        help=f"conv channels, 4 comma-separated ints (default {','.join(map(str, WIDTHS))}); with --init, "
        "larger ones widen the loaded model keeping its function, default its own",
    )
    t.add_argument(
        "--hidden",
        type=_positive_int,
        default=None,
        help=f"dense layer size (default {HIDDEN}); with --init, a larger one widens the loaded model",
    )
    t.add_argument(
        "--brick-frac",
        type=_fraction,
        default=None,
        help="share of brick worlds in the training tiles, 0..1 (default: the mission's mix, 25%%); "
        "the held-out test keeps the mission's mix",
    )
    t.add_argument(
        "--real",
        default=None,
        metavar="DIR",
        help="mix real photographs into training: a folder laid out like real_cracks_train "
        f"(deepcrack/, brickwork/, plaster_pavement/; e.g. ${realdata.ENV}); never the evaluation sets",
    )
    t.add_argument("--real-frac", type=_fraction, default=0.5, help="share of each batch from --real (default 0.5)")
    t.add_argument("--real-cache", default=None, help="npz file to keep / reuse the tiles cut from --real")
    t.add_argument(
        "--mined",
        default=None,
        metavar="NPZ",
        help="mix in tiles of the mission's own captures (`uavjax cnn mine`): its false alarms as hard negatives",
    )
    t.add_argument("--mined-frac", type=_fraction, default=0.25, help="share of each batch from --mined (default 0.25)")
    t.add_argument("--json", action="store_true", help="print the result as one line of JSON")
    t.set_defaults(func=_cmd_train)
    e = sp.add_parser(
        "eval",
        help="accuracy on rendered frames or on real photographs",
        description=(
            f"Without --images: render fresh frames (default camera, 2-6 m stand-off), cut the centred "
            f"{TILE_PX} px tile grid and label tiles from the rendered crack coverage (crack: >= "
            f"{LABEL_MIN_COV:g} px covered and a pixel >= {LABEL_MIN_PEAK:.0%} covered; clean: < "
            f"{LABEL_CLEAN_COV:g} px; else ambiguous, left out). With --images DIR --masks DIR: real "
            "photographs (any format opencv reads, converted to grey with BGR2GRAY), masks are same-stem "
            "PNGs (non-zero = crack); tiles of --tile px are cut on the centred grid and resized to the "
            f"model's tile size; a tile is 'crack' when its mask has >= ceil({REAL_MIN_PX_AT_64} * tile / 64) "
            f"crack pixels ({real_min_crack_px(64)} at 64 px, {real_min_crack_px(32)} at 32 px), 'clean' "
            "when it has none; tiles in between are ambiguous and left out."
        ),
    )
    e.add_argument("--images", help="folder of real photographs")
    e.add_argument("--masks", help="folder of same-stem PNG masks (non-zero = crack)")
    e.add_argument("--tile", type=int, default=None, help="tile size cut from the photographs, px (default: model's)")
    e.add_argument("--weights", default=None, help=f"weights file (default {DEFAULT_WEIGHTS})")
    e.add_argument("--threshold", type=float, default=0.5, help="probability threshold for 'crack'")
    e.add_argument("--frames", type=int, default=32, help="rendered frames when evaluating without --images")
    e.add_argument("--max-images", type=int, default=None, help="use only the first N photographs")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=_cmd_eval)
    r = sp.add_parser(
        "rule",
        help="choose the mission's detection rule (threshold, min_votes, min_captures) per weights on training worlds",
        description=(
            "Fly the sweep's worlds' inspections once, classify their captures again with each --weights, "
            "and score every (threshold, min_votes, min_captures) of the grid: false alarms per world and "
            "recall of the inspection's faults. Per weights, the rule with the fewest false alarms whose "
            "recall reaches the floor (the reference's, threshold 0.9 / 1 tile / 1 capture with the first "
            "weights, less --tolerance; or --recall-floor) is chosen; --write stores it in the weights' "
            "metadata, which the mission uses where localise.threshold / min_votes / min_captures are "
            "left at their defaults. Writes rule_table.csv, rule.json and rule.md to --out."
        ),
    )
    r.add_argument("sweep", help="sweep file of the training worlds (its seed apart from the evaluation's)")
    r.add_argument("--weights", action="append", help="weights file, repeatable (default: the shipped ones)")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--worlds", type=_positive_int, default=None, help="fly only the first N worlds")
    r.add_argument("--chunk", type=_positive_int, default=16, help="worlds per flown batch (default 16)")
    r.add_argument("--thresholds", type=_floats, default=THRESHOLDS, help="comma-separated tile thresholds")
    r.add_argument("--min-votes", type=_floats, default=MIN_VOTES, help="comma-separated cluster supports")
    r.add_argument("--min-captures", type=_floats, default=MIN_CAPTURES, help="comma-separated capture supports")
    r.add_argument(
        "--tolerance", type=float, default=0.01, help="recall the chosen rule may lose to the reference (default 0.01)"
    )
    r.add_argument("--recall-floor", type=float, default=None, help="an absolute recall floor instead of --tolerance")
    r.add_argument("--flights", default=None, help="pickle to keep / reuse the flown inspections (same sweep)")
    r.add_argument("--write", action="store_true", help="store each chosen rule in its weights' metadata")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=_cmd_rule)
    mn = sp.add_parser(
        "mine",
        help="tiles of the mission's own captures for training, its false alarms as hard negatives",
        description="Fly the inspections of a sweep's worlds (its seed apart from the rule's training worlds and "
        "the evaluation's: sweeps/mine_training.toml), render every capture again, and keep its crack tiles, "
        "its clean tiles the weights score at >= --min-prob (hard negatives) and as many other clean tiles; "
        "writes an npz for `uavjax cnn train --mined`.",
    )
    mn.add_argument("sweep", help="sweep file of the mining worlds")
    mn.add_argument("--out", required=True, help="npz file to write")
    mn.add_argument("--weights", default=None, help=f"weights whose false alarms are mined (default {DEFAULT_WEIGHTS})")
    mn.add_argument("--worlds", type=_positive_int, default=None, help="fly only the first N worlds")
    mn.add_argument("--chunk", type=_positive_int, default=16, help="worlds per flown batch (default 16)")
    mn.add_argument(
        "--min-prob", type=_fraction, default=0.5, help="clean tiles at this probability are hard negatives"
    )
    mn.add_argument("--seed", type=int, default=0, help="seed of the other clean tiles' draw")
    mn.add_argument("--flights", default=None, help="pickle to keep / reuse the flown inspections (same sweep)")
    mn.add_argument("--no-progress", action="store_true")
    mn.set_defaults(func=_cmd_mine)
    return p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="uavjax")
    register_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)
