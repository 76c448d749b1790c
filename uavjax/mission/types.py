"""The mission's config section and the data it carries: estimator bundle, capture buffers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from uavjax.core.config import param
from uavjax.estimation import estimator
from uavjax.guidance import planning
from uavjax.sensing import sensors
from uavjax.sim.types import SimState, Trajectory
from uavjax.world.scene import Scene

NAV_SOURCES = ("estimate", "truth")
CLASSIFIERS = ("cnn", "truth_mask")


@struct.dataclass
class MissionConfig:
    nav_source: str = param("estimate", choices=NAV_SOURCES, static=True, doc="what the controller flies on")
    classifier: str = param("cnn", choices=CLASSIFIERS, static=True, doc="crack detector: the CNN or the true mask")
    visit_faults: bool = param(True, static=True, doc="fly the second (fault-visit) phase")
    max_captures: int = param(256, lo=1, hi=1 << 16, static=True, doc="capture buffer slots per world")
    auto_size: bool = param(
        True,
        static=True,
        doc="raise buffer sizes the planned mission needs more of before flight (off: refuse the run instead)",
    )
    coverage_max_cells: int = param(8192, lo=1, hi=1 << 22, static=True, doc="coverage grid cells per world")
    coverage_max_columns: int = param(1024, lo=1, hi=1 << 18, static=True, doc="coverage grid columns per world")
    mask_tile_frac: float = param(0.002, lo=0.0, hi=1.0, doc="truth_mask detector: crack pixel fraction of a tile")
    revisit_radius_m: float = param(
        0.6, lo=0.0, lo_open=True, doc="distance to a viewpoint that triggers re-imaging, m"
    )
    coverage_max_gsd_m: float = param(0.025, lo=0.0, lo_open=True, doc="sharpest GSD that counts as covered, m/px")
    coverage_grid_m: float = param(0.5, lo=0.05, doc="wall grid cell for coverage, m")
    weights: str = param("", static=True, doc="CNN weights file ('' = the shipped uavjax/perception/cnn/crack_cnn.npz)")
    render_bucket: int = param(
        0,
        lo=0,
        static=True,
        doc="worlds rendered and classified together at a capture tick (0: 1 on a CPU, up to 64 elsewhere)",
    )


@struct.dataclass
class EstBundle:
    """Sensor + estimator state of one world, with running error statistics."""

    sens: sensors.SensorState
    est: estimator.EstimatorState
    geom: sensors.BuildingGeom
    key: jax.Array
    est_pos_w: jax.Array  # (3,) estimated position at the last tick
    nav_pos_w: jax.Array  # (3,) position the controller used (the estimate, or the truth when flying on truth)
    nav_quat: jax.Array  # (4,) attitude the controller used
    err_sq_sum: jax.Array  # () sum of squared position errors, m^2
    err_max_m: jax.Array  # ()
    nees_sum: jax.Array  # () position NEES summed over ticks
    nees_in_3sigma: jax.Array  # () ticks whose position error lay inside the filter's 3-sigma ellipsoid
    att_err_max_rad: jax.Array  # ()
    n: jax.Array  # () ticks


@struct.dataclass
class Captures:
    """Capture buffer of one world (padded; ``n`` used, ``overflow`` dropped)."""

    n: jax.Array  # () int32
    overflow: jax.Array  # () int32 captures that did not fit
    t_s: jax.Array  # (M,)
    true_pos_w: jax.Array  # (M, 3)
    true_quat: jax.Array  # (M, 4)
    true_vel_w: jax.Array  # (M, 3) m/s (the render's motion blur)
    render_key: jax.Array  # (M, K) uint32, key data of the render's sensor noise (re-rendering reproduces the frame)
    est_pos_w: jax.Array  # (M, 3)
    est_quat: jax.Array  # (M, 4)
    probs: jax.Array  # (M, T) tile crack probabilities
    mask: jax.Array  # (M,) bool
    fault: jax.Array  # (M,) int32 fault re-imaged (-1: inspection capture)
    last_t_s: jax.Array  # () time of the last capture
    last_pos_w: jax.Array  # (3,) true position at the last capture
    scene: Scene
    wp_capture: jax.Array  # (N,) bool, capture waypoints of the route
    wp_fault: jax.Array  # (N,) int32, fault index of viewpoint waypoints
    revisit: jax.Array  # () bool: fault-visit phase (slot = fault index) instead of inspection
    # The frames themselves, for flights that keep them (:func:`with_frames`; None otherwise): what a
    # recording of a few worlds shows, so it need not render the captures again.
    image_u8: jax.Array | None = None  # (M, H, W) uint8, the frame as its PNG holds it
    crack_px: jax.Array | None = None  # (M, H, W) bool, pixels the true crack covers
    crack_frac: jax.Array | None = None  # (M,) true crack coverage of the frame, area fraction


def empty_captures(m: int, n_tiles: int, scene: Scene, route: planning.Route, revisit: bool) -> Captures:
    return Captures(
        n=jnp.array(0, jnp.int32),
        overflow=jnp.array(0, jnp.int32),
        t_s=jnp.zeros(m),
        true_pos_w=jnp.zeros((m, 3)),
        true_quat=jnp.zeros((m, 4)).at[:, 0].set(1.0),
        true_vel_w=jnp.zeros((m, 3)),
        render_key=jnp.zeros((m,) + jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0))).shape, jnp.uint32),
        est_pos_w=jnp.zeros((m, 3)),
        est_quat=jnp.zeros((m, 4)).at[:, 0].set(1.0),
        probs=jnp.zeros((m, n_tiles)),
        mask=jnp.zeros(m, bool),
        fault=jnp.full(m, -1, jnp.int32),
        last_t_s=jnp.array(-1e9),
        last_pos_w=jnp.full(3, 1e9),
        scene=scene,
        wp_capture=route.capture,
        wp_fault=route.fault_index,
        revisit=jnp.array(revisit),
    )


def with_frames(caps: Captures, height_px: int, width_px: int) -> Captures:
    """Batched capture buffers ``(W, M, ...)`` with empty frame slots of ``height_px x width_px``
    (:attr:`Captures.image_u8` and the crack fields), for a flight that keeps its frames."""
    w, m = caps.mask.shape
    return caps.replace(
        image_u8=jnp.zeros((w, m, height_px, width_px), jnp.uint8),
        crack_px=jnp.zeros((w, m, height_px, width_px), bool),
        crack_frac=jnp.zeros((w, m), jnp.float32),
    )


def without_frames(caps: Captures) -> Captures:
    """``caps`` without its frames: the tree every stage after the flight is compiled for."""
    return caps.replace(image_u8=None, crack_px=None, crack_frac=None)


@struct.dataclass
class MissionOutput:
    """Everything a batch of missions produced, batched ``(W, ...)`` (host or device arrays).

    The ``*_refined`` / visit fields are None when ``mission.visit_faults`` is off. ``F`` is
    ``route.max_faults``, or more where the batch's qualifying clusters needed more slots
    (:func:`uavjax.mission.sizing.fault_slots`); the visit routes' ``N`` likewise.
    """

    scenes: Scene  # the worlds as flown (obstacles placed)
    routes: planning.Route  # inspection routes
    traj1: Trajectory  # inspection flight, at the record rate
    state1: SimState  # state after the inspection flight
    caps1: Captures  # inspection captures
    faults: jax.Array  # (W, F, 3) m, faults localised from the inspection captures
    fault_conf: jax.Array  # (W, F) summed tile confidence per fault
    fault_votes: jax.Array  # (W, F) detections per fault
    fault_mask: jax.Array  # (W, F) bool
    fault_dropped: jax.Array  # (W,) int32, qualifying clusters left out (more than F slots)
    fault_mask_other: jax.Array  # (W, F) bool, the other localisation method's faults
    dist_fc_other: jax.Array  # (W, F, C) m, the other method's fault-to-crack distances
    final: SimState  # state at the end of the mission (after the visits, if flown)
    coverage: jax.Array  # (W,) fraction of wall area seen sharply by the inspection captures
    unreachable_frac: jax.Array  # (W,) fraction of wall area no stand-off viewpoint can see
    coverage_reachable: jax.Array  # (W,) coverage of the reachable wall area
    coverage_overflow: jax.Array  # (W,) bool, the wall grid did not fit mission.coverage_max_cells / _columns
    coverage_wall: jax.Array  # (W, V) coverage of each footprint edge's wall (NaN for padding edges)
    dist_fc: jax.Array  # (W, F, C) m, fault-to-crack distances of the inspection faults
    visits: planning.Route | None = None  # fault-visit routes
    traj2: Trajectory | None = None  # fault-visit flight
    state2: SimState | None = None  # state after the fault visits
    caps2: Captures | None = None  # re-imaging captures at the faults
    faults_refined: jax.Array | None = None  # (W, F, 3) m, faults after pooling the revisit detections
    dist_fc_refined: jax.Array | None = None  # (W, F, C) m, their fault-to-crack distances
    fault_revisit_votes: jax.Array | None = None  # (W, F) int32 revisit detections near each fault
    fault_revisited: jax.Array | None = None  # (W, F) bool, a revisit capture viewed the fault
    fault_mask_revisit: jax.Array | None = None  # (W, F) bool, the faults reported after the revisit
