"""A sweep's buffers are sized for every world it will fly, before the first chunk."""

import numpy as np

from uavjax.experiments import runner, sweepfile

TOWERS = """
[scene]
length_m = [8.0, 12.0]
width_m = [8.0, 12.0]
height_m = [10.0, 40.0]

[route]
max_laps = 2

[mission]
max_captures = 16

[sweep]
buildings = 6

[sweep.axes]
"route.buffer_m" = [3.5, 5.0]
"""


def test_size_plan_raises_every_setting_and_keeps_worlds(tmp_path):
    path = tmp_path / "towers.toml"
    path.write_text(TOWERS)
    plan = sweepfile.load_sweep(path)
    sized, report = runner.size_plan(plan, batch=4)  # 12 worlds in batches of 4: the padding is trimmed
    laps = report["buffers"]["route.max_laps"]
    assert laps["before"] == 2 and laps["after"] == laps["need"] > 2
    assert sized.cfg.route.max_laps == laps["after"]
    assert all(c.route.max_laps == laps["after"] for c in sized.setting_cfgs)
    assert sized.cfg.mission.max_captures == report["buffers"]["mission.max_captures"]["after"] > 16
    # The world that needs the most laps is a tallest building at the smaller stand-off.
    w = laps["world"]
    _, scenes, _ = sweepfile.world_inputs(plan, np.arange(plan.n_worlds))
    heights = np.asarray(scenes.height_m)
    assert plan.settings[plan.world_index(np.array([w]))["setting"][0]]["route.buffer_m"] == 3.5
    assert heights[w] == heights[plan.world_index(np.arange(plan.n_worlds))["setting"] == 0].max()
    # The same worlds as before sizing, with the sized static fields in their parameters.
    params, scenes2, keys = sweepfile.world_inputs(sized, np.arange(plan.n_worlds))
    np.testing.assert_array_equal(np.asarray(scenes2.height_m), heights)
    assert params.route.max_laps == laps["after"]
