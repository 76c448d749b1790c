"""The root config tree: one section per subsystem.

Loaded from TOML by :func:`load` / :func:`from_mapping`; static fields set
shapes and compiled code, all other leaves are per-world and may be swept.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from flax import struct

from uavjax.config import ConfigError, from_dict, param
from uavjax.control import ControlConfig
from uavjax.scene import SceneConfig
from uavjax.sim import FollowConfig, SimConfig


@struct.dataclass
class Config:
    sim: SimConfig = param(SimConfig())
    scene: SceneConfig = param(SceneConfig())
    control: ControlConfig = param(ControlConfig())
    follow: FollowConfig = param(FollowConfig())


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
