import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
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


# The longest tests on the 2-core CI (minutes each: a mission or closed-loop compile and flight),
# longest first. With `pytest -n 2 --dist loadgroup --no-loadscope-reorder` (make test) each entry
# is one unit of work and they start first; every other test goes with its file (or with the
# entry AFTER names), which keeps each module-scoped fixture in one worker.
HEAVY = (
    "test_default_closed_loop.py",
    "test_mission.py",
    "test_avoid.py::test_closed_loop_pole_on_the_route",
    "test_loop.py::test_batched_worlds_differ_as_expected_and_match_a_batch_of_their_own",
    "test_avoid.py::test_closed_loop_movers_crossing_the_route",
    "test_sized_flight.py",
    "test_tune.py",
    "test_sweep.py",
)


# Tests that run in another entry's worker, after it: the notebook's mission is test_sweep's tiny
# sweep, whose programs that worker has just left in the persistent compile cache.
AFTER = {"test_notebooks.py::test_one_mission_runs": "test_sweep.py"}


def _test_name(item) -> str:
    return f"{item.path.name}::{getattr(item, 'originalname', item.name)}"


def xdist_group(item) -> str:
    test = _test_name(item)
    return AFTER.get(test) or (test if test in HEAVY else item.path.name)


def pytest_collection_modifyitems(config, items):
    rank = {}
    for item in items:
        group = xdist_group(item)
        item.add_marker(pytest.mark.xdist_group(group))
        rank[item.nodeid] = (HEAVY.index(group) if group in HEAVY else len(HEAVY), _test_name(item) in AFTER)
    items.sort(key=lambda it: rank[it.nodeid])
