"""`uavjax cnn rule` on two small worlds: its figures are the mission's own."""

import json

import numpy as np
import pandas as pd
from test_mission import SMALL

from uavjax.cli import main as cli
from uavjax.experiments import runner
from uavjax.experiments.sweepfile import load_sweep
from uavjax.mission import pipeline
from uavjax.perception import localise


def _toml(d: dict, prefix: str = "") -> str:
    out, subs = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            subs.append(_toml(v, f"{prefix}{k}."))
        else:
            out.append(f"{k} = {json.dumps(v)}")
    head = f"[{prefix[:-1]}]\n" if prefix and out else ""
    return head + "\n".join(out) + "\n\n" + "".join(subs)


def test_rule_table_reproduces_the_missions_false_alarms_and_recall(tmp_path, capsys):
    sweep = tmp_path / "train.toml"
    sweep.write_text(_toml({**SMALL, "sweep": {"seed": 5, "buildings": 2}}))
    out = tmp_path / "rule"
    argv = ["cnn", "rule", str(sweep), "--out", str(out), "--thresholds", "0.5,0.9", "--min-votes", "1,2"]
    argv += ["--min-captures", "1,2", "--no-progress"]
    assert cli.main(argv + ["--write"]) == 2  # no CNN weights to write a rule into
    assert "classifier" in capsys.readouterr().err
    assert cli.main(argv) == 0
    table = pd.read_csv(out / "rule_table.csv")
    assert len(table) == 8 and (out / "rule.json").exists() and (out / "rule.md").exists()
    # The mission's own (pre-revisit) columns under two of the grid's rules, revisit flight and all.
    mission = pipeline.Mission(load_sweep(sweep).cfg)  # the rule is per-world: one program flies both
    for rule in ((0.9, 1.0, 1.0), (0.5, 2.0, 2.0)):
        sets = [(f"localise.{k}", v) for k, v in zip(localise.RULE_FIELDS, rule, strict=True)]
        plan = load_sweep(sweep, overrides=sets)
        metrics, _ = runner.fly_worlds(plan, [0, 1], size=2, fn=mission.run)
        row = table[(table.threshold == rule[0]) & (table.min_votes == rule[1]) & (table.min_captures == rule[2])]
        assert row.false_alarms_per_world.item() == np.mean(metrics["false_alarms"])
        assert row.recall.item() == np.nanmean(metrics["recall"])
