"""The root config tree: one section per subsystem.

Loaded from TOML by :func:`load` / :func:`from_mapping`; static fields set
shapes and compiled code, all other leaves are per-world and may be swept.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from flax import struct

from uavjax.core.config import ConfigError, from_dict, param
from uavjax.estimation.inertial import EstimationConfig
from uavjax.guidance.avoid import AvoidConfig
from uavjax.guidance.planning import RouteConfig
from uavjax.mission.types import MissionConfig
from uavjax.perception.localise import LocaliseConfig
from uavjax.sensing.camera import CameraConfig
from uavjax.sensing.lidar import LidarConfig
from uavjax.sensing.sensors import SensorsConfig
from uavjax.sim.types import FollowConfig, SimConfig
from uavjax.vehicle.control import ControlConfig
from uavjax.world.obstacles import ObstacleConfig
from uavjax.world.scene import SceneConfig


@struct.dataclass
class Config:
    sim: SimConfig = param(SimConfig())
    scene: SceneConfig = param(SceneConfig())
    control: ControlConfig = param(ControlConfig())
    follow: FollowConfig = param(FollowConfig())
    route: RouteConfig = param(RouteConfig())
    sensors: SensorsConfig = param(SensorsConfig())
    estimation: EstimationConfig = param(EstimationConfig())
    camera: CameraConfig = param(CameraConfig())
    localise: LocaliseConfig = param(LocaliseConfig())
    mission: MissionConfig = param(MissionConfig())
    lidar: LidarConfig = param(LidarConfig())
    avoid: AvoidConfig = param(AvoidConfig())
    obstacles: ObstacleConfig = param(ObstacleConfig())

    def check(self, path: str = "") -> None:
        """Cross-section checks (each subsection validated itself)."""
        for need, have, what in (("n_poles", "n_obstacle_cyls", "poles"), ("n_ledges", "n_obstacle_boxes", "ledges")):
            n, slots = getattr(self.obstacles, need), getattr(self.scene, have)
            if n > slots:
                raise ConfigError(f"obstacles.{need}: {n} {what} need scene.{have} >= that (is {slots})")
        if self.route.court_pass and self.avoid.law != "off":
            # In a court pass the threshold scales with the stand-off (threshold x standoff / buffer):
            # under the walls only if it is under them on the laps; the safety stop does not scale.
            a, r = self.avoid, self.route
            reach = np.asarray(a.threshold_m) + np.asarray(a.release_m)
            if np.any(reach >= np.asarray(r.buffer_m)):
                raise ConfigError(
                    f"avoid.threshold_m: threshold + release_m ({np.max(reach):g} m) must be below route.buffer_m "
                    f"({r.buffer_m!r}) for court passes (or set route.court_pass = false)"
                )
            if np.any(np.asarray(r.court_min_standoff_m) <= np.asarray(a.stop_m)):
                raise ConfigError(
                    f"route.court_min_standoff_m: must be above avoid.stop_m ({a.stop_m!r} m), "
                    f"got {r.court_min_standoff_m!r} (or set route.court_pass = false)"
                )


def from_mapping(data: dict[str, Any] | None) -> Config:
    """Validated root config from a nested mapping (unknown keys raise)."""
    return from_dict(Config, data)


def load(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; syntax errors become ``ConfigError`` naming the file."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
