"""The notebooks run top to bottom (nbclient) and their .ipynb copies match the jupytext sources."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jupytext
import nbformat
import numpy as np
import pandas as pd
import pytest
from nbclient import NotebookClient

from uavjax.experiments import recording, results, schema

ROOT = Path(__file__).resolve().parents[2]
NB = ROOT / "notebooks"
NAMES = ("compare_localisation", "one_mission")


def _code_cells(nb) -> list[str]:
    return [c.source.strip() for c in nb.cells if c.cell_type == "code"]


@pytest.mark.parametrize("name", NAMES)
def test_ipynb_matches_its_jupytext_source(name):
    src = jupytext.read(NB / f"{name}.py")
    ipynb = nbformat.read(NB / f"{name}.ipynb", as_version=4)
    assert _code_cells(src) == _code_cells(ipynb), f"regenerate: jupytext --to ipynb notebooks/{name}.py"


def _execute(name: str, cwd: Path) -> nbformat.NotebookNode:
    nb = jupytext.read(NB / f"{name}.py")
    client = NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(cwd)}})
    client.execute()
    return nb


def _outputs(nb) -> str:
    text = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            text.append(o.get("text", "") + json.dumps(o.get("data", {}).get("text/plain", "")))
    return "\n".join(text)


def _small_results(out: Path) -> pd.DataFrame:
    """A results set with a kp x sigma grid, in the sweep directory layout."""
    rng = np.random.default_rng(0)
    kp = np.repeat([0.5, 1.0, 2.0], 8)
    sigma = np.tile(np.repeat([0.01, 0.05], 4), 3)
    n = len(kp)
    rmse = sigma * 20 * rng.uniform(0.5, 1.5, n)
    err = rmse + 0.2 * kp + rng.normal(0, 0.05, n)
    err[3] = np.nan
    df = pd.DataFrame(
        {
            "world": np.arange(n),
            "seed": 0,
            "setting": np.arange(n) // 4,
            "building": 0,
            "crack_placement": 0,
            "noise_seed": np.arange(n) % 4,
            "control.pid.kp": kp,
            "sensors.imu1.accel_noise_mps2_rthz": sigma,
            "building_height_m": 5.0,
        }
        | {m: rng.uniform(0, 1, n) for m in schema.METRICS}
        | {"loc_err_median_m": err, "loc_err_p95_m": err * 2, "est_pos_rmse_m": rmse}
        | {"loc_err_median_m_wall_projection": err, "loc_err_median_m_drone_position": err + 4.0}
    )
    results.write_table(df, out)
    axes = [
        {"path": "control.pid.kp", "kind": "grid", "values": [0.5, 1.0, 2.0]},
        {"path": "sensors.imu1.accel_noise_mps2_rthz", "kind": "grid", "values": [0.01, 0.05]},
    ]
    (out / "manifest.json").write_text(json.dumps({"axes": axes, "seed": 0, "sweep": {"mode": "grid"}}))
    return df


def test_compare_localisation_runs(tmp_path, monkeypatch):
    out = tmp_path / "res"
    _small_results(out)
    monkeypatch.setenv("UAVJAX_RESULTS", str(out))
    nb = _execute("compare_localisation", tmp_path)
    text = _outputs(nb)
    assert "24 worlds, 6 settings" in text
    assert "PID gains: ['control.pid.kp']" in text
    assert "worlds with no localised crack: 1 of 24" in text
    assert "drone_position" in text and "no per-method columns" not in text
    images = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert images >= 3


def test_one_mission_runs(tmp_path, monkeypatch):
    from test_sweep import TINY_SWEEP

    sweep_file = tmp_path / "tiny.toml"
    sweep_file.write_text(TINY_SWEEP)
    rrd = tmp_path / "one.rrd"
    monkeypatch.setenv("UAVJAX_SWEEP", str(sweep_file))
    monkeypatch.setenv("UAVJAX_WORLD", "1")
    monkeypatch.setenv("UAVJAX_RRD", str(rrd))
    monkeypatch.setenv("UAVJAX_PAD_TO", "2")  # the chunk size of test_sweep's runs: same compiled program
    nb = _execute("one_mission", tmp_path)
    text = _outputs(nb)
    assert "world 1 of" in text and "recorded ticks" in text
    counts = recording.read_recording(rrd)
    assert counts["/world_0/building"] == 1 and counts["/world_0/drone/true"] > 1
    assert counts["/world_0/camera/true/image"] >= 1
    diff = re.search(r"largest re-classification difference ([0-9.e+-]+)", text)
    assert diff and float(diff.group(1)) < 1e-4, text
    assert (tmp_path / "facade_map.png").read_bytes()[:4] == b"\x89PNG"
