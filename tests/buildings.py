"""One building of fixed size and shape, for tests that need a particular footprint."""

from uavjax.world import scene as sc


def fixed_building(shape: str, lx: float, ly: float, h: float, arm: float = 0.4, **extra) -> sc.SceneConfig:
    """A SceneConfig that draws only this building: ``shape`` (rect / L / T / U), ``lx x ly x h`` m,
    arms ``arm`` of the extent, centred at the origin; ``extra`` sets other fields (e.g. n_cracks)."""
    return sc.SceneConfig(
        shape_probs=tuple(1.0 if s == shape else 0.0 for s in sc.SHAPES),
        length_m=(lx, lx),
        width_m=(ly, ly),
        height_m=(h, h),
        arm_frac=(arm, arm),
        offset_m=0.0,
        **extra,
    )
