"""The plan stage's host detour (``pipeline._on_host``, used when the default backend is an accelerator)."""

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.mission import pipeline


def test_on_host_gives_the_stage_s_outputs_where_its_inputs_lie():
    x = jax.device_put(jnp.arange(12.0).reshape(4, 3))
    key = jax.random.split(jax.random.key(0), 4)

    def stage(a, k):
        return {"twice": 2 * a, "draw": jax.vmap(jax.random.uniform)(k)}

    want = jax.jit(stage)(x, key)
    got = pipeline._on_host(jax.jit(stage), x, key)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name])
        assert got[name].sharding == x.sharding, name
    # Host arrays in: the outputs land on the default device.
    got = pipeline._on_host(jax.jit(stage), np.asarray(x), key)
    assert got["twice"].devices() == {jax.devices()[0]}
