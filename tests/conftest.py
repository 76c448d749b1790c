import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _drop_compiled_programs():
    """Free each module's compiled programs after it: the whole suite runs in one process, and
    holding every module's missions made the sweep CLI test abort in XLA while it serialised its
    executable into the persistent cache (it passes alone, at 3 GB peak RSS)."""
    yield
    import jax

    jax.clear_caches()
    gc.collect()
