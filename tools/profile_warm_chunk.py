"""A process's per-run overhead on the built-in default: its first chunk against a second of the same worlds.

    python tools/profile_warm_chunk.py

With the caches warm (a run of ``uavjax sweep`` before), the first chunk's extra time is what a new
process pays before flying: tracing and loading its programs (docs/PERFORMANCE.md, stored program traces).
Prints one JSON line.
"""

import json
import time

import numpy as np

from uavjax.cli.main import enable_compile_cache
from uavjax.experiments import runner, sweepfile
from uavjax.mission import pipeline


def main():
    enable_compile_cache()
    plan, _ = runner.size_plan(sweepfile.load_sweep(None))
    devices, sp = runner._local_devices(), sweepfile._setting_params(plan)
    mission = pipeline.Mission(plan.cfg)
    worlds = np.arange(plan.n_worlds)
    chunks = []
    for _ in range(2):
        t = time.perf_counter()
        runner.run_chunk(plan, worlds, len(worlds), devices, sp, mission.run)
        chunks.append(time.perf_counter() - t)
    out = dict(first_chunk_s=round(chunks[0], 1), second_chunk_s=round(chunks[1], 1))
    out["overhead_s"] = round(chunks[0] - chunks[1], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
