"""``uavjax`` command line: sweep, report, mission, figure6, bench, cnn, tune."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import jax

from uavjax.cli import bench, cnn, figure6, mission, sweep, tune
from uavjax.core.config import ConfigError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavjax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for mod in (sweep, mission, figure6, bench, cnn, tune):
        mod.register_cli(sub)
    return p


def compile_cache_dir() -> Path | None:
    """Where compiled programs persist between runs (None: off, with ``UAVJAX_COMPILE_CACHE=0``).

    ``JAX_COMPILATION_CACHE_DIR`` when set, else ``$XDG_CACHE_HOME/uavjax/jax`` (``~/.cache/...``),
    so a second run of the same sweep loads its programs instead of compiling them.
    """
    if os.environ.get("UAVJAX_COMPILE_CACHE") == "0":
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "uavjax" / "jax"


def enable_compile_cache() -> Path | None:
    """Point jax's persistent compilation cache (and so the stored program traces) at
    :func:`compile_cache_dir`; returns it (None: off)."""
    cache = compile_cache_dir()
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(cache))
        # Every program, however small: a warm run otherwise recompiles ~150 small ones (eager ops,
        # helpers jitted outside the stages), seconds in all on a 2-core CPU.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return cache


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    enable_compile_cache()
    # UAVJAX_TIMING=1: the mission's stage wall times (logged by uavjax.mission.pipeline) on stderr.
    if os.environ.get("UAVJAX_TIMING") == "1":
        log = logging.getLogger("uavjax")  # uavjax's own records only, not jax's
        log.setLevel(logging.INFO)
        log.addHandler(logging.StreamHandler(sys.stderr))
        log.propagate = False  # a root handler (if a library set one up) would print each record twice
    try:
        rc = args.func(args)
    except ConfigError as e:
        print(f"uavjax: config error: {e}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
