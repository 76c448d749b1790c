"""Stored program traces (uavjax.core.programs): same bits as jax.jit, reused without tracing, keyed safely."""

import logging
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from uavjax.core import programs


@struct.dataclass
class _State:
    pos_m: jax.Array
    key: jax.Array
    n_steps: int = struct.field(pytree_node=False, default=3)


def _step(state: _State, gain):
    """A few steps of noisy decay: random draws, a static loop count and weak-typed scalars."""
    pos, key = state.pos_m, state.key
    for _ in range(state.n_steps):
        key, k = jax.random.split(key)
        pos = pos * (1.0 - 0.1 * gain) + 0.01 * jax.random.normal(k, pos.shape)
    return state.replace(pos_m=pos, key=key), {"norm_m": jnp.linalg.norm(pos)}


def _counted(calls: list):
    def fn(state, gain):
        calls.append(1)  # once per trace
        return _step(state, gain)

    return fn


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.delenv(programs.ENV_OFF, raising=False)
    before = jax.config.jax_compilation_cache_dir  # the suite's compile cache, given back after
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield tmp_path / "uavjax-programs"
    jax.config.update("jax_compilation_cache_dir", before)


def _args(n_steps=3, n=5):
    state = _State(pos_m=np.linspace(0.0, 1.0, n, dtype=np.float32), key=jax.random.key(7), n_steps=n_steps)
    return state, np.float32(0.5)


def _bits(tree):
    return [
        np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
        for x in jax.tree_util.tree_leaves(tree)
    ]


def test_stored_trace_is_reused_without_tracing_and_gives_the_jit_bits(store):
    ref = jax.jit(_step)(*_args())
    calls = []
    first = programs.Program(_counted(calls), "k", "step")(*_args())
    assert len(calls) == 1 and len(list(store.glob("step-*.exported"))) == 1
    # A new Program of the same key, as a later process makes it: loaded, not traced.
    again = programs.Program(_counted(calls), "k", "step")
    out = again(*_args())
    assert len(calls) == 1 and again.n_compiled == 1
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(ref)
    for a, b, c in zip(_bits(ref), _bits(first), _bits(out), strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    # Host inputs and the same inputs on the device are one program.
    again(*jax.device_put(_args()))
    assert len(calls) == 1 and again.n_compiled == 1


def test_a_different_key_static_field_or_shape_is_a_different_program(store):
    calls = []
    programs.Program(_counted(calls), "k", "step")(*_args())
    programs.Program(_counted(calls), "other", "step")(*_args())  # what the function closes over
    programs.Program(_counted(calls), "k", "step")(*_args(n_steps=4))  # static data of the input tree
    programs.Program(_counted(calls), "k", "step")(*_args(n=6))  # shapes
    assert len(calls) == 4 and len(list(store.glob("step-*.exported"))) == 4
    state4, gain = _args(n_steps=4)
    np.testing.assert_array_equal(
        programs.Program(_step, "k", "step")(state4, gain)[0].pos_m, jax.jit(_step)(state4, gain)[0].pos_m
    )


@struct.dataclass
class _Tagged:
    pos_m: jax.Array
    tags: tuple = struct.field(pytree_node=False, default=())


def test_equal_static_data_shared_differently_is_one_program(store):
    """Equal static data whose objects are shared in one tree and copies in the other (as a dtype
    one process had interned): pickle's memo writes them differently, the program digest must not."""
    tag = ("joint", 1.5)
    shared = _Tagged(pos_m=np.ones(3, np.float32), tags=(tag, tag))
    copied = _Tagged(pos_m=np.ones(3, np.float32), tags=(tag, tuple(list(tag))))
    assert shared.tags == copied.tags and shared.tags[1] is not copied.tags[1]
    assert pickle.dumps(jax.tree_util.tree_structure(shared)) != pickle.dumps(jax.tree_util.tree_structure(copied))
    calls = []

    def fn(x):
        calls.append(1)
        return x.pos_m * 2.0

    programs.Program(fn, "k", "tagged")(shared)
    programs.Program(fn, "k", "tagged")(copied)  # a later process: loaded, not traced again
    assert len(calls) == 1 and len(list(store.glob("tagged-*.exported"))) == 1


def test_off_without_a_cache_dir_or_when_switched_off(store, monkeypatch):
    calls = []
    monkeypatch.setenv(programs.ENV_OFF, "0")
    programs.Program(_counted(calls), "k", "step")(*_args())
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.delenv(programs.ENV_OFF)
    programs.Program(_counted(calls), "k", "step")(*_args())
    assert len(calls) == 2 and not store.exists()


def test_a_torn_file_is_exported_again(store, caplog):
    calls = []
    programs.Program(_counted(calls), "k", "step")(*_args())
    (path,) = store.glob("step-*.exported")
    path.write_bytes(path.read_bytes()[:100])
    with caplog.at_level(logging.WARNING, logger=programs.__name__):
        out = programs.Program(_counted(calls), "k", "step")(*_args())
    assert len(calls) == 2 and "unreadable" in caplog.text
    np.testing.assert_array_equal(out[0].pos_m, jax.jit(_step)(*_args())[0].pos_m)
    programs.Program(_counted(calls), "k", "step")(*_args())  # the file written again is whole
    assert len(calls) == 2


def test_a_function_jax_cannot_export_runs_as_a_jit(store, caplog):
    def with_callback(x):
        return jax.pure_callback(lambda a: np.asarray(a) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    prog = programs.Program(with_callback, "k", "cb")
    with caplog.at_level(logging.WARNING, logger=programs.__name__):
        np.testing.assert_array_equal(prog(np.ones(3, np.float32)), 2 * np.ones(3))
    assert "not exportable" in caplog.text and not list(store.glob("cb-*"))
    np.testing.assert_array_equal(prog(np.ones(3, np.float32)), 2 * np.ones(3))


def test_code_digest_covers_the_package_sources(tmp_path, monkeypatch):
    assert programs.code_digest() == programs.code_digest()
    assert len(programs.code_digest()) == 64
    assert programs.array_digest({"w": np.ones(2)}) != programs.array_digest({"w": np.zeros(2)})
    # Any file of the package, sources and data alike, enters the digest.
    (tmp_path / "mod.py").write_text("x = 1\n")
    (tmp_path / "weights.npz").write_bytes(b"a")
    monkeypatch.setattr(programs, "_PACKAGE_ROOT", tmp_path)
    digests = []
    for path, text in ((None, None), ("mod.py", b"x = 2\n"), ("weights.npz", b"b")):
        if path:
            (tmp_path / path).write_bytes(text)
        programs.code_digest.cache_clear()
        digests.append(programs.code_digest())
    programs.code_digest.cache_clear()
    assert len(set(digests)) == 3


def test_gpu_devices_export_for_their_lowering_platform():
    """A CUDA device's ``platform`` is "gpu", which an export for it must not name (its call then fails)."""
    cpu = jax.devices("cpu")[0]
    assert programs.lowering_platform(cpu) == "cpu"

    class FakeGpu:
        platform = "gpu"

    assert programs.lowering_platform(FakeGpu()) in ("cuda", "rocm")
