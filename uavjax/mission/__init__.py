"""The two-flight inspection mission over a batch of worlds, its config and its metrics."""
