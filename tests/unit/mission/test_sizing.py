"""Buffers sized from the plan: buildings that overflowed the old fixed sizes now fit, or are refused."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from buildings import fixed_building

from uavjax.core import phases
from uavjax.core.config import ConfigError, broadcast
from uavjax.guidance import planning, visits
from uavjax.mission import coverage, hooks, pipeline, settings, sizing
from uavjax.world import scene as sc

# Deliberately small buffers: each is what a building below overflows.
SMALL_BUFFERS = {
    "route": {"max_laps": 4, "max_waypoints": 256},
    "mission": {"coverage_max_cells": 1024, "coverage_max_columns": 64},
}


def _building(shape: str, lx: float, ly: float, h: float, arm: float = 0.3):
    return sc.sample_scenes(jax.random.key(5), fixed_building(shape, lx, ly, h, arm, n_cracks=2), 1)


def _one(tree):
    return jax.tree_util.tree_map(lambda x: x[0], tree)


def _route(cfg, scenes):
    params = broadcast(cfg, 1)
    _, vfov, pitch = hooks.camera_angles(params)
    plan = jax.jit(jax.vmap(lambda s, p, v, pi: planning.plan_inspection(s, p.route, v, pi)))
    return _one(plan(scenes, params, vfov, pitch))


TOWER = ("rect", 10.0, 10.0, 45.0)
HALL = ("rect", 80.0, 20.0, 6.0)


@pytest.mark.parametrize("building", [TOWER, HALL], ids=["tower", "hall"])
def test_fit_sizes_laps_waypoints_and_grid(building):
    cfg = settings.from_mapping(SMALL_BUFFERS)
    scenes = _building(*building)
    needs = sizing.world_needs(cfg, broadcast(cfg, 1), scenes)
    old = _route(cfg, scenes)
    fitted, report = sizing.fit(cfg, needs)
    new = _route(fitted, scenes)

    # The waypoint count is predicted exactly; the fitted route is whole, the old one was cut.
    assert not bool(new.overflow) and int(new.n) == int(needs.waypoints[0]) == int(new.n_needed)
    assert bool(old.overflow) or bool(old.laps_capped)
    if building is HALL:
        assert bool(old.overflow) and int(old.n_needed) == int(new.n_needed)
    assert fitted.route.max_waypoints >= needs.waypoints[0]
    assert report["buffers"]["route.max_waypoints"]["before"] == 256

    # Laps: every lap planned, and (independently of the planner's formula) the last lap's image
    # reaches the roof line while neighbouring laps overlap as configured.
    assert not bool(new.laps_capped) and int(new.n_laps) == int(needs.laps[0])
    rc = fitted.route
    vfov = float(hooks.camera_angles(broadcast(fitted, 1))[1][0])
    half = 0.5 * vfov
    pos = np.asarray(new.pos_w)[: int(new.n)]
    lap = (np.asarray(new.phase)[: int(new.n) - 1] == phases.INSPECT) & (np.abs(np.diff(pos[:, 2])) < 1e-4)
    alts = np.unique(np.round(pos[:-1][lap, 2], 3))  # heights of the level legs: the laps
    assert len(alts) == int(new.n_laps)
    assert alts[-1] + rc.buffer_m * math.tan(half) >= building[3] - 1e-3
    assert np.all(np.diff(alts) <= (1 - rc.overlap) * 2 * rc.buffer_m * math.tan(half) + 1e-3)
    if building is TOWER:
        assert bool(old.laps_capped) and fitted.route.max_laps >= int(needs.laps[0]) > 4

    # Coverage grid: truncated at the old sizes, whole at the fitted ones.
    s0 = _one(scenes)
    g_old = coverage.wall_grid(s0, 0.5, cfg.mission.coverage_max_cells, cfg.mission.coverage_max_columns)
    g_new = coverage.wall_grid(s0, 0.5, fitted.mission.coverage_max_cells, fitted.mission.coverage_max_columns)
    assert bool(g_old["overflow"]) and not bool(g_new["overflow"])
    assert int(np.sum(g_new["mask"])) == int(needs.grid_cells[0])
    perimeter = 2 * (building[1] + building[2])
    np.testing.assert_allclose(float(np.sum(g_new["area_m2"])), perimeter * building[3], rtol=1e-4)


@pytest.mark.parametrize("building", [TOWER, HALL, ("U", 30.0, 24.0, 8.0, 0.35)], ids=["tower", "hall", "U"])
def test_visit_route_bound_holds_for_max_faults_spread_over_the_walls(building):
    cfg = settings.from_mapping({"route": {"max_faults": 16}})
    scenes = _building(*building)
    needs = sizing.world_needs(cfg, broadcast(cfg, 1), scenes)
    fitted, _ = sizing.fit(cfg, needs)
    s0 = _one(scenes)
    # 16 faults on the walls, far apart (every other wall point of a walk around the footprint),
    # at alternating heights: the tour crosses the building many times.
    fp = np.asarray(s0.fp_xy_w)[np.asarray(s0.fp_mask)]
    ring = np.concatenate([fp, fp[:1]])
    pts = np.concatenate([np.linspace(a, b, 5, endpoint=False) for a, b in zip(ring[:-1], ring[1:], strict=True)])
    idx = np.argsort(np.arange(len(pts)) % 2, kind="stable")[:16]
    z = np.where(np.arange(16) % 2, 0.8 * building[3], 1.0)
    faults = jnp.asarray(np.concatenate([pts[idx], z[:, None]], axis=1), jnp.float32)
    route = jax.jit(visits.plan_fault_visits)(s0, fitted.route, faults, jnp.ones(16, bool), s0.home_w)
    assert not bool(route.overflow)
    assert int(route.n_needed) <= int(needs.visit_waypoints[0]) <= fitted.route.max_waypoints


def test_strict_sizing_refuses_naming_the_setting_and_value():
    cfg = settings.from_mapping({**SMALL_BUFFERS, "mission": {**SMALL_BUFFERS["mission"], "auto_size": False}})
    scenes = _building(*TOWER)
    needs = sizing.world_needs(cfg, broadcast(cfg, 1), scenes)
    with pytest.raises(ConfigError, match=rf"route.max_laps = 4 is too small: world 0 needs {int(needs.laps[0])}"):
        sizing.fit(cfg, needs)


def test_horizon_shorter_than_the_plan_warns_with_the_value(caplog):
    cfg = settings.from_mapping({"sim": {"max_time_s": 60.0}})
    scenes = _building(*HALL)
    needs = sizing.world_needs(cfg, broadcast(cfg, 1), scenes)
    # The plan at the speed limits: at least the laps' length at 2 m/s.
    assert needs.inspection_s[0] > needs.route_m[0] / cfg.control.max_speed_mps * 0.99
    _, report = sizing.fit(cfg, needs)
    assert "set sim.max_time_s >=" in report["horizon"]["warning"]
    assert "sim.max_time_s" in caplog.text


def test_mission_refuses_an_unsized_batch_before_flying():
    cfg = settings.from_mapping(SMALL_BUFFERS)
    scenes = _building(*TOWER)
    mission = pipeline.Mission(cfg)
    with pytest.raises(ConfigError, match="route.max_laps"):
        mission.run(broadcast(cfg, 1), scenes, jax.random.key(0))
    assert mission.flight is None  # nothing flew


def test_fault_slots_grow_to_every_qualifying_cluster():
    cfg = settings.from_mapping({"route": {"max_faults": 4}})
    full = np.ones((3, 4), bool)
    # Nothing left out: the setting stays.
    assert sizing.fault_slots(cfg, 4, full, np.zeros(3, np.int32)) == 4
    # World 1 kept 4 and left out 21: 25 slots wanted, rounded up to the quantum.
    assert sizing.fault_slots(cfg, 4, full, np.array([0, 21, 3])) == 32
    # Only leftover points (the +1 of cluster's count) with free slots: more candidates, so more slots.
    assert sizing.fault_slots(cfg, 4, np.zeros((1, 4), bool), np.array([1])) == 16
    # At most the setting's limit; with auto_size off, never more than the setting.
    assert sizing.fault_slots(cfg, 4, full, np.array([0, 1000, 0])) == 256
    strict = settings.from_mapping({"route": {"max_faults": 4}, "mission": {"auto_size": False}})
    assert sizing.fault_slots(strict, 4, full, np.array([0, 21, 3])) == 4


def test_visit_buffer_grows_to_the_planned_route_and_only_pads_it():
    """Sixteen faults on a hall's walls need more than a 64-waypoint buffer: the visit buffer is
    raised to what the planned route needs, and a longer buffer only adds padding."""
    cfg = settings.from_mapping({"route": {"max_faults": 16, "max_waypoints": 64}})
    s0 = _one(_building(*HALL))
    fp = np.asarray(s0.fp_xy_w)[np.asarray(s0.fp_mask)]
    ring = np.concatenate([fp, fp[:1]])
    pts = np.concatenate([np.linspace(a, b, 4, endpoint=False) for a, b in zip(ring[:-1], ring[1:], strict=True)])
    faults = jnp.asarray(np.concatenate([pts, np.full((16, 1), 2.0)], axis=1), jnp.float32)
    plan = jax.jit(visits.plan_fault_visits)
    mask = jnp.ones(16, bool)
    short = plan(s0, cfg.route, faults, mask, s0.home_w)
    assert bool(short.overflow)
    n = sizing.visit_waypoints(cfg, short)
    assert n % sizing.WAYPOINT_QUANTUM == 0 and n >= int(short.n_needed) > 64
    fitted = plan(s0, cfg.route.replace(max_waypoints=n), faults, mask, s0.home_w)
    assert not bool(fitted.overflow) and int(fitted.n) == int(short.n_needed)
    # Planned into twice the buffer, the first n rows are the same route.
    longer = plan(s0, cfg.route.replace(max_waypoints=2 * n), faults, mask, s0.home_w)
    for field in ("pos_w", "yaw_rad", "phase", "capture", "hover_s", "fault_index", "mask"):
        np.testing.assert_array_equal(np.asarray(getattr(longer, field))[:n], np.asarray(getattr(fitted, field)), field)
    assert not np.asarray(longer.mask)[n:].any()
    strict = cfg.replace(mission=cfg.mission.replace(auto_size=False))
    assert sizing.visit_waypoints(strict, short) == 64
