"""The bench's crazyflow side: which interpreter runs it (crazyflow pins its own jax)."""

import importlib.util
import os
import sys

import pytest

from uavjax.experiments import bench


def test_crazyflow_python_prefers_the_variable_then_this_interpreter_then_the_own_venv(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("UAVJAX_CRAZYFLOW_PYTHON", "/opt/cf/bin/python")
    assert bench.crazyflow_python() == "/opt/cf/bin/python"
    monkeypatch.delenv("UAVJAX_CRAZYFLOW_PYTHON")
    here = importlib.util.find_spec("crazyflow") is not None
    assert bench.crazyflow_python() == (sys.executable if here else None)
    if not here:
        assert bench.bench_crazyflow(4, 10) is None  # the bench prints a "skipped" row for it
        own = tmp_path / bench.CRAZYFLOW_VENV / "bin" / "python"
        own.parent.mkdir(parents=True)
        own.write_text("")
        assert bench.crazyflow_python() == os.path.join(os.getcwd(), bench.CRAZYFLOW_VENV, "bin", "python")


@pytest.mark.skipif(bench.crazyflow_python() is None, reason="no crazyflow environment (make crazyflow-env)")
def test_crazyflow_stage_runs_beside_the_analytic_loop():
    rows = bench.run([8], 200, stages=("closed_loop_analytic", "crazyflow"), out=lambda _: None)
    cf = rows[1]
    assert cf["stage"] == "crazyflow" and cf["world_steps_per_s"] > 0 and cf["jax"]
    assert cf["ratio_analytic_over_crazyflow"] == pytest.approx(rows[0]["world_steps_per_s"] / cf["world_steps_per_s"])
