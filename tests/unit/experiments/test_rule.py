"""The detection-rule choice (`uavjax cnn rule`) on hand-made tables."""

import itertools

import pandas as pd
import pytest

from uavjax.experiments import rule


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
