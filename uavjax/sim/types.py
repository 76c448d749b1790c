"""The flight loop's data: its config sections, waypoints, navigation input, state, record, hooks.

State and record are ``flax.struct`` dataclasses of one world (batched ``(W, ...)`` under ``vmap``);
the config sections are per-world Params trees (``core.config.param`` fields).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from uavjax.core.config import ConfigError, param
from uavjax.vehicle import control


@struct.dataclass
class SimConfig:
    """Loop rates and horizon (static: they set shapes and compiled code)."""

    dt_s: float = param(0.002, lo=1e-4, hi=0.01, static=True, doc="physics step, s (500 Hz)")
    ctrl_hz: float = param(50.0, lo=1.0, static=True, doc="outer control rate, Hz")
    slow_hz: float = param(0.5, lo=0.01, static=True, doc="camera tick rate, Hz (captures happen on these ticks)")
    record_hz: float = param(10.0, lo=0.01, static=True, doc="trajectory record / lidar scan rate, Hz")
    max_time_s: float = param(600.0, lo=0.0, lo_open=True, static=True, doc="mission horizon, s")
    contacts: bool = param(True, static=True, doc="contact dynamics on (collisions are physical)")
    physics: str = param(
        "mjx",
        choices=("mjx", "analytic"),
        static=True,
        doc="body dynamics: MuJoCo MJX, or the same rigid body in closed form with hard contacts (vehicle.rigid)",
    )
    shrink_min_worlds: int = param(
        -1,
        lo=-1,
        static=True,
        doc="finished worlds leave the flight batch: once at most half of it flies, the rest fly on as a batch "
        "half the size, down to this many worlds (each size compiles the flight once more); 0: the batch flies "
        "whole; -1: 8 on a CPU, 0 on an accelerator",
    )

    def check(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        sub = 1.0 / (self.ctrl_hz * self.dt_s)
        if abs(sub - round(sub)) > 1e-6:
            raise ConfigError(f"{p}ctrl_hz: 1/(ctrl_hz*dt_s) must be an integer, got {sub:g}")
        per = self.ctrl_hz / self.record_hz
        if abs(per - round(per)) > 1e-6:
            raise ConfigError(f"{p}record_hz: ctrl_hz/record_hz must be an integer, got {per:g}")
        per = self.record_hz / self.slow_hz
        if abs(per - round(per)) > 1e-6:
            raise ConfigError(f"{p}slow_hz: record_hz/slow_hz must be an integer, got {per:g}")

    @property
    def n_sub(self) -> int:
        return round(1.0 / (self.ctrl_hz * self.dt_s))

    @property
    def n_ctrl_per_slow(self) -> int:
        return round(self.ctrl_hz / self.slow_hz)

    @property
    def n_rec_per_slow(self) -> int:
        return round(self.record_hz / self.slow_hz)

    @property
    def n_slow(self) -> int:
        return int(-(-self.max_time_s * self.slow_hz // 1))


@struct.dataclass
class FollowConfig:
    """Waypoint follower (per world)."""

    accept_m: float = param(
        2.0, lo=0.0, lo_open=True, doc="pass-through waypoint acceptance radius (carrot distance), m"
    )
    precise_m: float = param(0.15, lo=0.0, lo_open=True, doc="acceptance radius at hover/final waypoints, m")
    hover_m: float = param(
        0.5,
        lo=0.0,
        lo_open=True,
        doc="acceptance radius at hover waypoints (fault viewpoints), m; hover time accumulates while inside",
    )
    precise_speed_mps: float = param(0.3, lo=0.0, lo_open=True, doc="max speed to accept a hover waypoint, m/s")
    land_radius_m: float = param(
        0.3, lo=0.0, lo_open=True, doc="landing: descend only within this horizontal distance of the pad, m"
    )
    touchdown_m: float = param(
        0.1,
        lo=0.0,
        lo_open=True,
        doc="landing: landed (motors off) once this close above the final waypoint's height and slow, m",
    )
    max_speed_mps: float = param(50.0, lo=0.0, lo_open=True, doc="speed above which a world is diverged, m/s")
    max_range_m: float = param(2000.0, lo=0.0, lo_open=True, doc="distance from home that flags divergence, m")
    max_angvel_rad_s: float = param(40.0, lo=0.0, lo_open=True, doc="body rate that flags divergence, rad/s")


@struct.dataclass
class Waypoints:
    """A padded waypoint list for one world (leading ``(W,)`` axis when batched)."""

    pos_w: jax.Array  # (N, 3) m
    yaw_rad: jax.Array  # (N,) rad, camera (body +x) heading
    hover_s: jax.Array  # (N,) s, hold time at the waypoint (0: pass through)
    phase: jax.Array  # (N,) int32, mission phase label
    mask: jax.Array  # (N,) bool
    avoid_scale: jax.Array | None = None  # (N,) avoidance threshold scale (a court pass: < 1); None: 1

    @classmethod
    def from_list(cls, pos_w, yaw_rad=None, hover_s=None, phase=None, n_max=None):
        pos_w = jnp.asarray(pos_w, jnp.float32)
        n = pos_w.shape[0]
        n_max = n if n_max is None else n_max
        pad = lambda a, v: jnp.concatenate([a, jnp.full((n_max - n,) + a.shape[1:], v, a.dtype)])  # noqa: E731
        yaw = jnp.zeros(n) if yaw_rad is None else jnp.asarray(yaw_rad, jnp.float32)
        hov = jnp.zeros(n) if hover_s is None else jnp.asarray(hover_s, jnp.float32)
        ph = jnp.ones(n, jnp.int32) if phase is None else jnp.asarray(phase, jnp.int32)
        return cls(
            pos_w=pad(pos_w, 0.0),
            yaw_rad=pad(yaw, 0.0),
            hover_s=pad(hov, 0.0),
            phase=pad(ph, 0),
            mask=pad(jnp.ones(n, bool), False),
        )


@struct.dataclass
class Nav:
    """What the controller believes (truth or the estimator's output)."""

    pos_w: jax.Array  # (3,) m
    vel_w: jax.Array  # (3,) m/s
    quat_wxyz: jax.Array  # (4,) body->world
    angvel_b: jax.Array  # (3,) rad/s


@struct.dataclass
class Metrics:
    """Per-world accumulators."""

    path_length_m: jax.Array  # ()
    energy_j: jax.Array  # ()
    collisions: jax.Array  # () int32, contact onsets with anything but the floor
    in_contact: jax.Array  # () bool
    min_clearance_m: jax.Array  # () hull surface to nearest building/obstacle geom
    phase_time_s: jax.Array  # (6,) time spent in each phase label
    done_time_s: jax.Array  # () time the last waypoint was reached (inf if never)
    # Control quality while flying (not done, not diverged): tilt and thrust of the true body.
    tilt_max_rad: jax.Array  # () peak tilt of the body z axis from the world z axis
    thrust_n_s: jax.Array  # () integral of the total rotor thrust (mean thrust: over the flying time)
    thrust_peak_n: jax.Array  # () peak total rotor thrust
    rotor_peak_n: jax.Array  # () peak thrust of a single rotor
    # Hover waypoints (fault viewpoints, court stops), on the position the controller flies on:
    # overshoot past the waypoint along the approach and settling inside the hover radius, of the
    # waypoint now targeted and summed over the completed ones.
    hover_n: jax.Array  # () int32, hover waypoints completed
    overshoot_max_m: jax.Array  # () peak overshoot over completed hover waypoints
    overshoot_sum_m: jax.Array  # () sum of each completed waypoint's peak overshoot
    settle_max_s: jax.Array  # () longest settling over completed hover waypoints
    settle_sum_s: jax.Array  # () sum of settling times
    wp_overshoot_m: jax.Array  # () peak overshoot at the current waypoint so far
    wp_in_s: jax.Array  # () first time inside the hover radius of the current waypoint (inf: not yet)
    wp_out_s: jax.Array  # () last time outside that radius after wp_in_s (-inf: never)

    @classmethod
    def zeros(cls) -> Metrics:
        """Accumulators of a world that has not flown."""
        inf, z = jnp.array(jnp.inf), jnp.array(0.0)
        return cls(
            path_length_m=z,
            energy_j=z,
            collisions=jnp.array(0, jnp.int32),
            in_contact=jnp.array(False),
            min_clearance_m=inf,
            phase_time_s=jnp.zeros(6),
            done_time_s=inf,
            tilt_max_rad=z,
            thrust_n_s=z,
            thrust_peak_n=z,
            rotor_peak_n=z,
            hover_n=jnp.array(0, jnp.int32),
            overshoot_max_m=z,
            overshoot_sum_m=z,
            settle_max_s=z,
            settle_sum_s=z,
            wp_overshoot_m=z,
            wp_in_s=inf,
            wp_out_s=-inf,
        )


@struct.dataclass
class SimState:
    data: mjx.Data
    ctrl: control.ControlState
    wp_idx: jax.Array  # () int32
    hold_s: jax.Array  # () time held at the current waypoint
    t_s: jax.Array  # ()
    done: jax.Array  # () bool
    diverged: jax.Array  # () bool
    metrics: Metrics
    tick: jax.Array  # () int32, control ticks since the start
    acc_mean: jax.Array  # (6,) mean qacc (linear world, angular body) over the last control tick
    est: Any = None  # estimator state (Hooks.nav), if any
    avoid: Any = None  # avoidance / lidar state (Hooks.avoid, Hooks.mid), if any
    aux: Any = None  # slow-stage state (Hooks.slow: capture buffer), if any


@struct.dataclass
class Trajectory:
    """Downsampled record (one row per record tick, ``sim.record_hz``)."""

    t_s: jax.Array  # (T,)
    pos_w: jax.Array  # (T, 3)
    vel_w: jax.Array  # (T, 3)
    quat_wxyz: jax.Array  # (T, 4)
    target_w: jax.Array  # (T, 3)
    est_pos_w: jax.Array  # (T, 3) position the drone believed (truth when flying on truth)
    phase: jax.Array  # (T,) int32
    valid: jax.Array  # (T,) bool (False after the loop stopped)
    detail: Any = None  # dict of (T, ...) arrays: a detailed record (make_rollout(detail=True)), else None


@struct.dataclass
class Hooks:
    """Optional stages plugged into the loop (all static Python callables; None = absent).

    nav(params, state, d, tick, acc_mean) -> (Nav, state)     at every control tick (estimator); acc_mean (6,)
                                                             is qacc averaged over the last tick (what an IMU's
                                                             delta-velocity output reports, free of aliasing);
                                                             tick: the control tick of this flight, the same in
                                                             every world (not batched), so schedules on it
                                                             (sensor rates) can be real branches
    avoid(params, state, nav, true_pos_w, vel_sp_w, target_w, dt, scale) -> (vel_sp_w, state, skip)
        (``scale``: the waypoint's avoidance threshold scale, Waypoints.avoid_scale)
                                                             at every control tick; true_pos_w (3,) for scoring
                                                             contacts on the true state;
                                                             skip () bool: the pass-through target is blocked,
                                                             go on to the next waypoint
    mid(params, mx, d, state, key) -> state                  at every record tick (e.g. lidar)
    probe(params, s: SimState) -> dict                      at every record tick of a detailed record
                                                             (make_rollout(detail=True)): what the hooks'
                                                             state holds worth recording (estimate,
                                                             covariance, scan), one world
    slow(params, mx, s: SimState, wps, mx_axes) -> SimState  at every slow tick (e.g. camera capture), on the
                                                             whole batch: every argument has the leading (W,)
                                                             axis (mx: where mx_axes, its vmap axes, say so), so
                                                             it can work on the worlds that need it only;
                                                             it must leave a world that was done or diverged
                                                             before the tick as it is
    """

    nav: Any = struct.field(pytree_node=False, default=None)
    avoid: Any = struct.field(pytree_node=False, default=None)
    mid: Any = struct.field(pytree_node=False, default=None)
    slow: Any = struct.field(pytree_node=False, default=None)
    probe: Any = struct.field(pytree_node=False, default=None)


@struct.dataclass
class Worlds:
    """A batch of worlds ready to fly: the shared C model and the per-world MJX model."""

    mx: mjx.Model  # batched: per-world geom fields have a leading (W,) axis
    in_axes: mjx.Model = struct.field(pytree_node=False)
    ids: tuple = struct.field(pytree_node=False)  # (hull_geom, quad_body, n_obs_boxes, n_obs_cyls)
    mx_single: mjx.Model = struct.field(pytree_node=False)
    physics: str = struct.field(pytree_node=False, default="mjx")  # sim.physics
