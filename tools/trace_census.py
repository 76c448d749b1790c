"""Where a mission flight's trace comes from: its jaxpr's equations by source file and function.

    python tools/trace_census.py [SWEEP] [WORLDS] [TOP] [--set KEY=VALUE ...]

Prepares the first ``WORLDS`` (default 2) worlds of ``SWEEP`` (default ``-``: the built-in default
sweep) as the sweep runner does, stops at the inspection flight's call (nothing is flown), traces
the flight (``jax.make_jaxpr`` of the jitted rollout, as an export of it does) and prints the trace's wall
time, its equation count (sub-jaxprs of loops, branches and nested jits included) and the ``TOP``
(default 30) source files and functions by equations, each equation charged to the innermost frame
of uavjax or MJX that made it ("?": none, e.g. the selects and broadcasts of a batched loop).
Every equation is traced in Python on one core and becomes HLO that XLA compiles, so this is where
a cold run's first ~10 s and part of its compile go; a function with many equations per call, or
called more often than it needs to be, is the place to look.
"""

from __future__ import annotations

import collections
import sys
import time

import jax
from jax._src import source_info_util
from profile_flight import flight_call, parse_args


def census(jaxpr, by_file: collections.Counter, by_fn: collections.Counter) -> int:
    """Count ``jaxpr``'s equations (recursively) into ``by_file`` / ``by_fn``; returns the total."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        frame = source_info_util.user_frame(eqn.source_info.traceback) if eqn.source_info.traceback else None
        name = f"{frame.file_name.rsplit('site-packages/', 1)[-1]}:{frame.function_name}" if frame else "?"
        by_fn[name] += 1
        by_file[name.split(":")[0]] += 1
        for p in eqn.params.values():
            for sub in p if isinstance(p, (list, tuple)) else (p,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += census(inner, by_file, by_fn)
    return n


def main(argv: list[str]) -> None:
    path, sets, (n_worlds, top) = parse_args(argv, (2, 30))
    fn, args, n_worlds = flight_call(path, sets, n_worlds, fly=False)
    t0 = time.perf_counter()
    closed = jax.make_jaxpr(fn)(*args)
    trace_s = time.perf_counter() - t0
    by_file, by_fn = collections.Counter(), collections.Counter()
    total = census(closed.jaxpr, by_file, by_fn)
    print(f"flight of {n_worlds} worlds: traced in {trace_s:.1f} s, {total} equations")
    for title, counts in (("source file", by_file), ("function", by_fn)):
        print(f"\n{'equations':>9}  {title}")
        for name, k in counts.most_common(top):
            print(f"{k:9d}  {name}")


if __name__ == "__main__":
    main(sys.argv[1:])
