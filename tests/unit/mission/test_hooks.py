"""The capture hook's batching of due worlds and the frame slots of the capture buffer."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uavjax.mission import hooks
from uavjax.mission.types import empty_captures, with_frames, without_frames


def _detect(x, k):
    """A stand-in for the camera + CNN of one world: a tile vector, an 8-bit frame and a scalar."""
    frame = (jnp.arange(6, dtype=jnp.float32).reshape(2, 3) * x[0] + k).astype(jnp.uint8)
    return x * 2.0, frame, jnp.sum(x)


@pytest.mark.parametrize("bucket", [1, 2, 4])
def test_detect_due_returns_every_output_of_the_due_worlds_only(bucket):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(1, 5, (5, 4)), jnp.float32)
    k = jnp.arange(5, dtype=jnp.float32)
    due = jnp.array([True, False, True, True, False])
    probs, frames, sums = jax.jit(lambda a, b, d: hooks.detect_due(_detect, (a, b), d, bucket))(x, k, due)
    assert probs.shape == (5, 4) and frames.shape == (5, 2, 3) and frames.dtype == jnp.uint8 and sums.shape == (5,)
    want = jax.vmap(_detect)(x, k)
    for got, ref in zip((probs, frames, sums), want, strict=True):
        np.testing.assert_array_equal(np.asarray(got)[np.asarray(due)], np.asarray(ref)[np.asarray(due)])


def test_frame_slots_are_added_and_stripped_back_to_the_plain_tree():
    w, m, t = 3, 7, 5
    route = SimpleNamespace(capture=jnp.zeros(4, bool), fault_index=jnp.zeros(4, jnp.int32))
    one = empty_captures(m, t, None, route, False)
    caps = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (w,) + x.shape), one)
    kept = with_frames(caps, 6, 8)
    assert kept.image_u8.shape == (w, m, 6, 8) and kept.image_u8.dtype == jnp.uint8
    assert kept.crack_px.shape == (w, m, 6, 8) and kept.crack_px.dtype == bool
    assert kept.crack_frac.shape == (w, m)
    assert jax.tree_util.tree_structure(without_frames(kept)) == jax.tree_util.tree_structure(caps)
