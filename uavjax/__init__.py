"""uavjax: batched UAV building-inspection simulation over MuJoCo MJX."""

__version__ = "0.1.0"
