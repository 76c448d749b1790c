"""Where a camera frame's time goes: a per-thunk profile of rendering and classifying frames one at a time.

    python tools/profile_frame.py [N_FRAMES] [TOP]

Renders ``N_FRAMES`` (default 8) vision-bench poses (``bench.vision_poses``: 2-6 m off a wall, 80 %
facing a crack) and classifies their tiles, one frame at a time as a CPU sweep does (``lax.map``),
traces one run with ``jax.profiler`` and prints the ``TOP`` (default 30) XLA thunks by time per frame,
each with its output shape and the source lines it came from (the compiled HLO's stack frames).
A ``while`` / ``cond`` thunk's time includes the thunks inside it.
"""

from __future__ import annotations

import collections
import gzip
import json
import re
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from uavjax.experiments import bench
from uavjax.perception.cnn import network
from uavjax.sensing import camera


def _source_lines(hlo: str):
    """``stack_frame_id -> "file:line < caller:line"`` from the HLO text's stack-frame tables."""
    files, locs, frames, sec = {}, {}, {}, None
    for line in hlo.split("\n"):
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            sec = line
        elif not line.strip():
            sec = None
        elif sec == "FileNames":
            i, f = line.split(" ", 1)
            files[int(i)] = f.strip('"').split("/")[-1]
        elif sec == "FileLocations":
            m = re.match(r"(\d+) \{file_name_id=(\d+) .*? line=(\d+)", line)
            locs[int(m[1])] = f"{files[int(m[2])]}:{m[3]}"
        elif sec == "StackFrames":
            m = re.match(r"(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)", line)
            frames[int(m[1])] = (int(m[2]), int(m[3]))

    def where(fid: int) -> str:
        out, seen = [], set()
        while fid in frames and fid not in seen and len(out) < 3:
            seen.add(fid)
            loc, fid = frames[fid]
            out.append(locs[loc])
        return " < ".join(out)

    return where


def thunk_table(fn, args, n_units: int, top: int, unit: str) -> None:
    """Print the ``top`` XLA thunks of one traced call of the jitted ``fn(*args)`` (after a warm-up call),
    in ms per ``unit`` (``n_units`` of them in the call), with output shape and source lines."""
    jax.block_until_ready(fn(*args))  # compile, warm
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            jax.block_until_ready(fn(*args))
        trace = next(Path(tmp).rglob("*.trace.json.gz"))
        events = json.load(gzip.open(trace))["traceEvents"]
    hlo = fn.lower(*args).compile().as_text()
    where = _source_lines(hlo)
    shape_and_frame = {}
    for line in hlo.split("\n"):
        m = re.match(r"\s*(?:ROOT )?%(\S+) = (\S+) .*stack_frame_id=(\d+)", line)
        if m:
            shape_and_frame[m[1]] = (m[2][:36], int(m[3]))
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("ThunkExecutor", "$", "Slinky", "Pjit")):
            total[e["name"]] += e["dur"]
            count[e["name"]] += 1
    print(f"{n_units} {unit}s; ms per {unit}, thunk, calls, output, source ({len(events)} trace events)")
    for name, us in total.most_common(top):
        shape, fid = shape_and_frame.get(name, ("?", -1))
        print(f"{us / 1000 / n_units:9.3f}  {name[:30]:30s} {count[name]:8d} {shape:36s} {where(fid)}")


def main(n_frames: int = 8, top: int = 30) -> None:
    cam = camera.CameraConfig()
    args = bench.vision_poses(cam, n_frames)
    gs = network.split_model(network.load_model())

    def one(a):
        image = camera.render(cam, a[0], a[1], a[2], jnp.zeros(3), a[3])[0]
        return network.classify_tiles(gs, image)

    thunk_table(jax.jit(lambda *a: jax.lax.map(one, a)), args, n_frames, top, "frame")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
