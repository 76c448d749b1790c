"""A stand-in for ``Mission.run`` that flies nothing: each world's metrics are drawn from its
noise key and scaled by its swept Kp, so a table built from them tells apart worlds, seeds and
settings at no compile cost (for the runner's multi-process test). It builds the worlds' MJX models
as a mission does, so device placement under ``jax.distributed`` is exercised."""

import jax
import jax.numpy as jnp

from uavjax.experiments.schema import METRICS
from uavjax.sim import loop


def run_batch(params, scenes, keys):
    """``{metric: (W,)}`` for ``params`` (per-world Config), ``scenes`` (W worlds), ``keys`` (W,)."""
    # As a mission does (its device placement must work in every process); build_worlds reads only
    # static fields, so the batched Config serves as the config.
    loop.build_worlds(params, scenes)
    u = jax.vmap(lambda k: jax.random.uniform(k, (len(METRICS),)))(keys)  # (W, n_metrics)
    u = u * params.control.pid.kp[:, None]
    return {m: u[:, i] for i, m in enumerate(METRICS)} | {"collisions": jnp.zeros(keys.shape[0], jnp.int32)}
