"""Route planning: buffered footprint, inspection laps, fault visits, wall coverage.

Everything here is a pure single-world JAX function (``jax.vmap`` it over
worlds) with static shapes: variable-length results are padded and masked.

Buffered footprint
  The outward offset of the footprint polygon by ``buffer_m``. Convex corners
  get a join: ``"manhattan"`` (the paper's L1 offset; a chamfer, shapely's
  ``join_style="bevel"``), ``"square"`` (L-inf; a mitre) or ``"round"``
  (``corner_points`` points on the arc, shapely's ``quad_segs =
  corner_points - 1``). It is computed as GEOS does: the raw offset curve
  (offset edges, joins, and a detour through the vertex at concave corners)
  is cut at its self-intersections, and a piece is dropped when a point just
  outside it (on its exterior, right-hand side) lies in the union of the
  footprint, the edge bands and the corner pieces; collinear overlaps (two
  mitres over a narrow court) are kept once. So narrow courts (a U court
  narrower than two buffers) fill in. The L1 chamfer passes a convex corner
  at d / sqrt(2) (2.83 m for d = 4 m) in Euclidean distance; "square" and
  "round" keep d (round: less the chord sagitta, d (1 - cos(45 deg / (n - 1)))).

Inspection route (:func:`plan_inspection`)
  Take off at home to ``takeoff_alt_m``; fly to the lap start (the point of
  the buffered polygon nearest home); fly laps counter-clockwise around the
  buffered polygon at altitudes ``min_alt_m ... H - d tan(vfov/2 - pitch)``
  (the last lap's image reaches the roof line), spaced by at most
  ``(1 - overlap)`` times the image's vertical footprint on the wall at the
  stand-off ``d``; climb at the lap start; fly back above home; land. Every
  leg is densified to at most ``spacing_m`` between waypoints. Yaw (body +x =
  camera) faces the nearest wall point, so it turns smoothly along chamfers
  and arcs; at a concave corner vertex it takes the bisector.

Fault visits (:func:`plan_fault_visits`)
  Viewpoints at ``fault_standoff_m`` along the nearest wall's outward normal
  (pushed out to the stand-off polygon if a second wall is closer), joined
  by shortest paths on the visibility graph of the buffered polygon's
  vertices, start and viewpoints (edges must not enter the footprint
  buffered by ``min(buffer, standoff) - 1 cm``); all-pairs shortest paths by
  Floyd-Warshall; order nearest-neighbour then 2-opt; altitude linear in the
  path length along each leg; hover ``hover_s`` at each viewpoint.

Coverage (:func:`coverage`)
  Fraction of the wall area (footprint walls x height, on a grid) seen by at
  least one capture: inside the pinhole frustum, facing the camera, not
  occluded by the building's boxes, and with a ground sampling distance
  ``GSD = range * pixel_angle / cos(incidence)`` at most ``max_gsd_m``, where
  ``pixel_angle = 2 tan(hfov / 2) / width_px`` (= 1 / focal length in px, so
  a head-on GSD equals ``uavjax.camera.gsd_m``).

Capture interval default: 2 s (the paper flies 10 s), i.e. a capture every
4 m of lap at 2 m/s. With a GSD limit of 1.5x the head-on GSD at the stand-off
(18.75 mm/px for 640 px / 90 deg at 4 m, head-on 12.5 mm/px; 27 mm/px for
256 px / 60 deg, head-on 18 mm/px) each capture images a wall disc of radius
~2.8 m sharply; captures 4 m apart and laps 2.4-4.2 m apart (overlap 0.3)
then cover the walls of a 20 x 12 x 10 m block to 0.96 / 0.95, against 0.40 /
0.35 at 10 s (tests/test_planning.py). A max GSD of 5 mm/px is out of reach
at a 4 m stand-off with these cameras (640 px / 90 deg needs <= 1.6 m).
"""

from __future__ import annotations

TAKEOFF, INSPECT, RETURN, VISIT, LAND, DONE = 0, 1, 2, 3, 4, 5
PHASE_NAMES = ("takeoff", "inspect", "return", "visit", "land", "done")
