"""Markdown table of a sweep's results by building class (docs/RESULTS.md's building tables).

    python tools/building_table.py RUN_DIR [RUN_DIR_B]

Rows: every world, grouped by footprint shape; columns: the medians (and totals for counts) of
coverage, court-wall coverage (U blocks: footprint edges 3-5), unreachable wall, recall, false
alarms, localisation error, mission time and the overflow counters (summed over the worlds).
With a second directory (the same sweep with one setting changed) the table shows both, A / B.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from uavjax.mission.sizing import OVERFLOW_COLUMNS

COURT = ["coverage_wall[3]", "coverage_wall[4]", "coverage_wall[5]"]


def _rows(df: pd.DataFrame) -> dict[str, dict[str, str]]:
    out = {}
    for shape, g in [("all", df), *sorted(df.groupby("building_shape"))]:
        u = g[g["building_shape"] == "U"]
        flags = {c: int((g[c] > 0).sum()) for c in OVERFLOW_COLUMNS if c in g}
        out[str(shape)] = {
            "worlds": f"{len(g)}",
            "size (m), median": (
                f"{g.building_length_m.median():.0f} x {g.building_width_m.median():.0f} x "
                f"{g.building_height_m.median():.0f}"
            ),
            "laps": f"{g.n_laps.median():.0f}",
            "coverage": f"{g.coverage.median():.3f}",
            "court walls (U)": f"{np.nanmedian(u[COURT].to_numpy()):.3f}" if len(u) else "-",
            "unreachable": f"{g.unreachable_frac.median():.3f}",
            "recall": f"{g.recall.mean():.2f}",
            "false alarms": f"{g.false_alarms.mean():.1f}",
            "loc err median (m)": f"{np.nanmedian(g.loc_err_median_m):.2f}",
            "mission (s)": f"{g.mission_time_s.median():.0f}",
            "finished": f"{int(g.finished.sum())}/{len(g)}",
            "collisions": f"{int(g.collisions.sum())}",
            "overflow worlds": ", ".join(f"{k} {v}" for k, v in flags.items() if v) or "none",
        }
    return out


def main(argv: list[str]) -> int:
    runs = [Path(a) for a in argv[1:]]
    tables = [_rows(pd.read_parquet(r / "results.parquet")) for r in runs]
    keys = list(next(iter(tables[0].values())))
    print("| shape | " + " | ".join(keys) + " |")
    print("|" + "---|" * (len(keys) + 1))
    for shape in tables[0]:
        cells = [" / ".join(t[shape][k] for t in tables if shape in t) for k in keys]
        print(f"| {shape} | " + " | ".join(cells) + " |")
    for r in runs:
        m = json.loads((r / "manifest.json").read_text())
        sized = {k: (v["before"], v["after"]) for k, v in m.get("sizing", {}).get("buffers", {}).items()}
        t = m.get("timings", {})
        print(f"\n{r}: sized {sized}; chunk {m.get('chunk_size')}, {t.get('chunks_s', 0):.0f} s of chunks")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
