"""Where a mission flight's time goes: a per-thunk profile of one flight of a chunk of a sweep.

    python tools/profile_flight.py [SWEEP] [WORLDS] [TOP] [FLIGHT] [--set KEY=VALUE ...]

Flies the first ``WORLDS`` (default 4, at most the sweep's) worlds of ``SWEEP`` (default ``-``: the
built-in default sweep) as one chunk, as the sweep runner does, keeping the arguments of each
flight (``loop.Flight``), then flies flight ``FLIGHT`` (0, the default: the inspection; 1: the fault visits) again under
``jax.profiler`` and prints the ``TOP`` (default 40) XLA thunks by time per world, with their call
counts, output shapes and source lines (``profile_frame.thunk_table``). A ``while`` / ``cond``
thunk's time includes the thunks inside it. The profiler keeps ~1 M trace events (about the first
300 physics steps of a 4-world batch), and a 20 s flight's trace ran out of this machine's 24 GiB:
keep the flight short, e.g. ``--set sim.max_time_s=6``.
"""

from __future__ import annotations

import sys

import numpy as np
from profile_frame import thunk_table

from uavjax.core import programs
from uavjax.experiments import runner, sweepfile
from uavjax.mission import pipeline
from uavjax.sim import loop


class _Stop(Exception):
    pass


def parse_args(argv: list[str], defaults: tuple[int, ...]):
    """``(sweep path or None, --set overrides, ints after the sweep with these defaults)``."""
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    pos = [a for i, a in enumerate(argv) if a != "--set" and (i == 0 or argv[i - 1] != "--set")]
    path = None if not pos or pos[0] == "-" else pos[0]
    return path, sets, [int(pos[i + 1]) if len(pos) > i + 1 else d for i, d in enumerate(defaults)]


def flight_call(path, sets, n_worlds: int, which: int = 0, fly: bool = True):
    """``(jitted rollout, its arguments, n_worlds)`` of flight ``which`` (0: the inspection, 1: the
    fault visits) of the first ``n_worlds`` worlds of a sweep, run as one chunk as the sweep runner
    does. ``fly=False`` stops at the inspection's call (nothing flown; ``which`` must be 0)."""
    plan, _ = runner.size_plan(sweepfile.load_sweep(path, [sweepfile.parse_override(t) for t in sets]))
    if n_worlds > plan.n_worlds:
        print(f"{plan.source} has {plan.n_worlds} worlds: using those")
        n_worlds = plan.n_worlds
    calls = []
    orig = loop.Flight.__call__

    def keep(self, params, worlds, wps, state):
        calls.append((self, params, worlds, wps, state))
        if not fly:
            raise _Stop
        return orig(self, params, worlds, wps, state)

    loop.Flight.__call__ = keep
    mission = pipeline.Mission(plan.cfg)
    worlds = np.arange(n_worlds)
    try:
        runner.run_chunk(plan, worlds, n_worlds, runner._local_devices(), sweepfile._setting_params(plan), mission.run)
    except _Stop:
        pass
    finally:
        loop.Flight.__call__ = orig
    flight, params, wl, wps, state = calls[which]
    wps, state = loop._like_batch((wps, state), wps.mask)
    fn = flight._fn.jitted if isinstance(flight._fn, programs.Program) else flight._fn
    return fn, (wl.mx, params, wps, state), n_worlds


def main(argv: list[str]) -> None:
    path, sets, (n_worlds, top, which) = parse_args(argv, (4, 40, 0))
    fn, args, n_worlds = flight_call(path, sets, n_worlds, which)
    thunk_table(fn, args, n_worlds, top, "world")


if __name__ == "__main__":
    main(sys.argv[1:])
