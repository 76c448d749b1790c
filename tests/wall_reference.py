"""Shapely reference geometry shared by the tests (not a test module)."""

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon


def wall_yaw_errors(pos_w, yaw_rad, fp: Polygon):
    """Camera yaw vs the direction to the nearest wall of footprint ``fp``, at points ``pos_w (T, >=2)``.

    Returns ``err_deg (T,)``, ``margin_m (T,)`` (second-nearest minus nearest wall distance: small
    next to corners, where the nearest wall is ambiguous) and ``dist_m (T,)`` (to the nearest wall).
    """
    xy = np.asarray(pos_w)[:, :2]
    coords = np.asarray(fp.exterior.coords)
    edges = [LineString([coords[i], coords[i + 1]]) for i in range(len(coords) - 1)]
    pts = shapely.points(xy)
    de = np.sort(np.stack([shapely.distance(pts, e) for e in edges], axis=1), axis=1)
    near = shapely.get_coordinates(shapely.shortest_line(pts, fp.exterior)).reshape(-1, 2, 2)[:, 1]
    want = np.arctan2(near[:, 1] - xy[:, 1], near[:, 0] - xy[:, 0])
    err = np.degrees(np.abs((np.asarray(yaw_rad) - want + np.pi) % (2 * np.pi) - np.pi))
    return err, de[:, 1] - de[:, 0], de[:, 0]
