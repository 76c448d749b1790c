"""``uavjax`` command line: sweep, report, mission, bench, cnn."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from uavjax.core.config import ConfigError

# Each module adds its own sub-commands; a module missing in this checkout is skipped.
_MODULES = ("uavjax.cli.sweep", "uavjax.cli.mission", "uavjax.cli.bench", "uavjax.cli.cnn")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uavjax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for name in _MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:
                raise
            continue
        mod.register_cli(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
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
