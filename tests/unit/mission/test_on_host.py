"""The plan stage's host detour (``pipeline._on_host``, used when the default backend is an accelerator)."""

import jax
import jax.numpy as jnp
import numpy as np

from uavjax.mission import pipeline


def test_on_host_gives_the_stage_s_outputs_where_its_inputs_lie():
    # Inputs sharded over a (one-device) mesh, as the runner shards a chunk: the stage's own outputs
    # on the host CPU would carry a single-device sharding, so the placement check can fail here too.
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("world",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("world"))
    x = jax.device_put(jnp.arange(12.0).reshape(4, 3), sharding)
    key = jax.device_put(jax.random.split(jax.random.key(0), 4), sharding)

    def stage(a, k):
        return {"twice": 2 * a, "draw": jax.vmap(jax.random.uniform)(k)}

    want = jax.jit(stage)(x, key)
    got = pipeline._on_host(jax.jit(stage), x, key)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name])
        assert got[name].sharding == sharding, name
