"""``UAVJAX_TIMING=1``: each mission stage's wall time, its inputs' queued work left out."""

import logging
import time

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.mission import pipeline


def test_stage_timer_waits_for_its_inputs_first(monkeypatch, caplog):
    """A stage's time starts once its inputs exist: work still queued for them (an earlier stage's
    asynchronous dispatch) is not counted, so a slow producer is not charged to the next stage."""
    monkeypatch.setenv("UAVJAX_TIMING", "1")
    slow = jax.jit(lambda x: jax.lax.fori_loop(0, 400, lambda _, y: jnp.tanh(y @ y.T) @ y, x))
    x = jnp.ones((256, 256)) / 256
    jax.block_until_ready(slow(x))  # compiled
    t0 = time.perf_counter()
    jax.block_until_ready(slow(x))
    producer_s = time.perf_counter() - t0
    stage = jax.jit(lambda a: a + 1.0)
    jax.block_until_ready(stage(x))  # compiled: the stage itself takes microseconds
    queued = slow(x)  # dispatched, not waited for
    with caplog.at_level(logging.INFO, logger=pipeline.log.name):
        out = pipeline._timed("stage", lambda a, meta: stage(a[0]), (queued, "not an array"), None)
    np.testing.assert_allclose(np.asarray(out), np.asarray(queued) + 1.0)
    logged = [r.getMessage() for r in caplog.records if "[uavjax timing] stage:" in r.getMessage()]
    assert len(logged) == 1
    assert float(logged[0].split(":")[1].split()[0]) < max(0.05, producer_s / 4), (logged, producer_s)
