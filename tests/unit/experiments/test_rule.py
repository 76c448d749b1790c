"""The detection-rule choice (`uavjax cnn rule`) on hand-made tables."""

import itertools
from types import SimpleNamespace

import pandas as pd
import pytest

from uavjax.cli import main as cli
from uavjax.experiments import rule
from uavjax.experiments.sweepfile import load_sweep


def _table(values: dict) -> pd.DataFrame:
    rows = [
        dict(
            weights=w,
            threshold=t,
            min_votes=v,
            min_captures=1.0,
            false_alarms_per_world=fa,
            false_alarms_se=0.1,
            recall=rec,
            recall_se=0.01,
            n_worlds=8,
            n_worlds_with_cracks=8,
        )
        for (w, t, v), (fa, rec) in values.items()
    ]
    return pd.DataFrame(rows)


def test_choice_is_the_fewest_false_alarms_that_hold_the_reference_recall():
    vals = {
        ("a.npz", 0.9, 1.0): (6.0, 0.85),  # the reference (FALLBACK_RULE with the first weights)
        ("a.npz", 0.9, 2.0): (2.0, 0.845),  # within the tolerance
        ("a.npz", 0.9, 3.0): (1.0, 0.80),  # fewer false alarms, but loses recall
        ("a.npz", 0.95, 2.0): (2.0, 0.86),  # a tie on false alarms: the higher recall wins
        ("b.npz", 0.9, 1.0): (9.0, 0.95),
        ("b.npz", 0.5, 4.0): (0.5, 0.84),  # b is held to a's recall, not its own
        ("b.npz", 0.7, 4.0): (0.25, 0.70),
    }
    ref, floor, chosen = rule.choose(_table(vals), tolerance=0.01)
    assert floor == pytest.approx(0.84)
    assert (ref["weights"], ref["threshold"], ref["min_votes"]) == ("a.npz", 0.9, 1.0)
    assert (chosen["a.npz"]["threshold"], chosen["a.npz"]["min_votes"]) == (0.95, 2.0)
    assert (chosen["b.npz"]["threshold"], chosen["b.npz"]["min_votes"]) == (0.5, 4.0)
    # Brute force over the rows: nothing that holds the recall has fewer false alarms.
    for w, c in chosen.items():
        held = [fa for (ww, _, _), (fa, rec) in vals.items() if ww == w and rec >= ref["recall"] - 0.01]
        assert c["false_alarms_per_world"] == min(held)


def test_grid_is_the_product_of_the_lists():
    g = rule.grid((0.9, 0.95), (1, 2, 3), (1, 2))
    assert len(g) == 12 and len(set(g)) == 12 and (0.95, 3.0, 2.0) in g


def test_weights_with_no_rule_holding_the_recall_get_none_and_the_reference_is_required():
    vals = {("a.npz", 0.9, 1.0): (6.0, 0.85), ("b.npz", 0.9, 1.0): (1.0, 0.5)}
    _, _, chosen = rule.choose(_table(vals))
    assert set(chosen) == {"a.npz"}
    _, floor, chosen = rule.choose(_table(vals), recall_floor=0.4)  # an absolute floor instead
    assert floor == 0.4 and chosen["b.npz"]["false_alarms_per_world"] == 1.0
    grid = {("a.npz", t, v): (1.0, 1.0) for t, v in itertools.product((0.5, 0.95), (1.0, 2.0))}
    with pytest.raises(ValueError, match="reference"):
        rule.choose(_table(grid))


def _sweep(tmp_path, classifier="truth_mask"):
    p = tmp_path / "s.toml"
    p.write_text(f'[mission]\nclassifier = "{classifier}"\n\n[sweep]\nseed = 3\nbuildings = 3\n')
    return p


def test_flights_cache_is_reused_only_for_the_same_plan_worlds_and_chunk(tmp_path, monkeypatch):
    flown = []

    def fake_fly(plan, idx, size, traces, fn):  # stands in for the flight: records what was asked
        assert traces and not plan.cfg.mission.visit_faults  # inspection only
        idx = [int(i) for i in idx]
        flown.append(idx)
        return None, SimpleNamespace(scenes=f"scenes{idx}", caps1=f"caps{idx}"), None

    monkeypatch.setattr(rule, "fly_worlds", fake_fly)
    plan, cache = load_sweep(_sweep(tmp_path)), tmp_path / "f.pkl"
    a = rule.fly_inspections(plan, [0, 1, 2], 2, progress=False, cache=cache)
    assert flown == [[0, 1], [2]] and cache.exists()
    b = rule.fly_inspections(plan, [0, 1, 2], 2, progress=False, cache=cache)
    assert len(flown) == 2  # reused
    assert [c["caps"] for c in b] == [c["caps"] for c in a] == ["caps[0, 1]", "caps[2]"]
    assert b[1]["params"].localise.threshold.shape == (1,)  # per-world values rebuilt from the plan
    rule.fly_inspections(plan, [0, 1, 2], 3, progress=False, cache=cache)  # another chunk: flown again
    assert flown[-1] == [0, 1, 2]


def test_rule_cli_refuses_to_write_a_rule_without_cnn_weights(tmp_path, capsys):
    assert cli.main(["cnn", "rule", str(_sweep(tmp_path)), "--out", str(tmp_path / "o"), "--write"]) == 2
    assert "classifier" in capsys.readouterr().err and not (tmp_path / "o").exists()
