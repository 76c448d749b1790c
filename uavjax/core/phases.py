"""Flight phases labelling route waypoints and the simulation state (int32 codes)."""

from __future__ import annotations

TAKEOFF, INSPECT, RETURN, VISIT, LAND, DONE = 0, 1, 2, 3, 4, 5
PHASE_NAMES = ("takeoff", "inspect", "return", "visit", "land", "done")
