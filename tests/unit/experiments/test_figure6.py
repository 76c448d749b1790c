"""The Fig. 6 command's set-up: one flight on the truth, estimators that differ only in what they fuse."""

import numpy as np

from uavjax.experiments import figure6
from uavjax.sensing import sensors


def test_the_curves_differ_only_in_the_filters_inputs():
    cfg = figure6.figure6_config(max_time_s=30.0)
    assert cfg.mission.nav_source == "truth" and not cfg.mission.visit_faults
    assert (cfg.control.pid.kp, cfg.control.pid.kd, cfg.control.pid.ki) == (1.0, 0.5, 0.0001)
    assert cfg.sim.max_time_s == 30.0
    flags = {c: figure6._flags(c) for c in figure6.CURVES}
    assert not any(flags["one_imu"].values()) and not any(flags["imu_only"].values())
    assert {k for k, v in flags["baro_range"].items() if v} == {"use_baro", "use_range"}
    assert all(flags["all_aiding"].values())


def test_imu_2_weighed_out_of_the_fusion():
    s = sensors.SensorsConfig()
    loud = s.replace(
        imu2=s.imu2.replace(
            accel_noise_mps2_rthz=1000 * s.imu2.accel_noise_mps2_rthz,
            gyro_noise_rps_rthz=1000 * s.imu2.gyro_noise_rps_rthz,
        )
    )
    wa, wg = sensors.imu_weights(loud)
    np.testing.assert_allclose(np.asarray(wa), [1.0, 0.0], atol=2e-6)
    np.testing.assert_allclose(np.asarray(wg), [1.0, 0.0], atol=2e-6)
    wa0, _ = sensors.imu_weights(s)
    np.testing.assert_allclose(np.asarray(wa0), [0.5, 0.5])
