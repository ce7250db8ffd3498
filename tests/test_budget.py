"""The memory estimate of a session (service/budget.py): it grows with what decides memory, bounds
what a real session holds, and refuses what no machine could hold; the sizes the CLI parses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from magician.schemas import (
    Box,
    DroneGridSpace,
    ErrorCode,
    Intrinsics,
    ObserveRequest,
    PlannerOptions,
    PlanParams,
    SessionSpec,
)
from magician.service import budget
from magician.service.budget import (
    MAX_PLANNING_PIXELS,
    SessionCost,
    check_limits,
    default_budget_bytes,
    estimate_plan,
    estimate_session,
    plan_breakdown,
    parse_size,
    physical_memory_bytes,
    process_rss_bytes,
    tensor_bytes,
)
from magician.service.errors import ServiceError
from magician.service.occupancy import create_occupancy
from magician.service.session_state import MAX_MAP_POINTS, SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.scenes.spec import auto_spec
from magician.simulator.sensor import DepthSensor

SENSOR = Intrinsics.from_vertical_fov(96, 54, 60.0)
PLANNING = Intrinsics.from_vertical_fov(48, 27, 60.0)


def spec_with(density: float = 1.0, planning: Intrinsics | None = None, strategy: str = "magician",
              occupancy: str = "geometric", **params) -> SessionSpec:
    space = DroneGridSpace(camera_box=Box(min=(-30, -30, 1), max=(30, 30, 25)), nx=10, ny=10, nz=4)
    return SessionSpec(bounds=Box(min=(-25, -25, 0), max=(25, 25, 20)), action_space=space, strategy=strategy,
                       planning_intrinsics=planning, params=PlanParams(**params),
                       planner=PlannerOptions(proxy_density=density, occupancy=occupancy))


# ---------------------------------------------------------------- what the estimate follows


def test_estimate_grows_with_proxy_density():
    costs = [estimate_session(spec_with(density=d)) for d in (0.5, 1, 4, 16, 64)]
    for smaller, larger in zip(costs, costs[1:]):
        assert smaller.proxies < larger.proxies
        assert smaller.planning < larger.planning
        assert smaller.total < larger.total


def test_estimate_grows_with_planning_pixels():
    cameras = [Intrinsics.from_vertical_fov(w, h, 60.0) for w, h in ((57, 32), (114, 64), (228, 128), (456, 256))]
    plans = [estimate_session(spec_with(planning=c)).planning for c in cameras]
    assert plans == sorted(plans) and len(set(plans)) == len(plans)


def test_plan_estimate_grows_with_beam_width_and_horizon():
    spec = spec_with()
    base = estimate_plan(spec, PlanParams())
    assert estimate_plan(spec, PlanParams(beam_width=40)) > base
    assert estimate_plan(spec, PlanParams(horizon=40)) > base


def test_learned_occupancy_costs_more_than_geometric():
    geometric, learned = (estimate_session(spec_with(occupancy=o)) for o in ("geometric", "learned"))
    assert learned.proxies > geometric.proxies  # the [P, 14] feature grid
    assert learned.observe > geometric.observe  # the feature rows rewritten per frame


def test_strategies_are_charged_what_they_run():
    random, magician = (estimate_plan(spec_with(strategy=s), PlanParams()) for s in ("random", "magician"))
    assert random < magician  # no occupancy, Gaussians or renders
    without_escape = estimate_plan(spec_with(), PlanParams(trap_steps=0))
    assert without_escape <= magician


def test_every_strategy_has_its_own_charge_and_scone_renders_nothing():
    assert set(budget.STRATEGY_SEARCHES) == set(STRATEGIES)  # none falls back to the catch-all charge
    scone, magician = (plan_breakdown(spec_with(strategy=s), PlanParams()) for s in ("scone", "magician"))
    assert scone["render_chunk"] == scone["view_effects"] == 0 < magician["render_chunk"]
    assert scone["frontier"] > 0  # its escape searches the frontier
    fisher = plan_breakdown(spec_with(strategy="fisher"), PlanParams(trap_steps=0))
    assert fisher["render_chunk"] > 0 and fisher["frontier"] > 0  # renders and its frontier targets, escape or not


def test_session_cost_adds_up_and_describes_itself():
    cost = SessionCost(proxies=9_000_000, map=112_000_000, planning=180_000_000, observe=60_000_000)
    assert cost.resident == 121_000_000 and cost.working == 180_000_000 and cost.total == 301_000_000
    assert cost.describe() == "proxies 9 MB + map 112 MB + planning 180 MB = 301 MB"
    assert cost.as_dict()["total"] == cost.total


# ---------------------------------------------------------------- against a real session


@pytest.fixture(scope="module")
def towers():
    """Two towers on a ground slab, ~30 m across; depth from Embree (as tests/test_strategies.py)."""
    parts = [trimesh.creation.box(extents=(40, 40, 1.0)).apply_translation((0, 0, -0.5))]
    for x, h in ((-6, 10.0), (6, 6.0)):
        parts.append(trimesh.creation.box(extents=(5, 5, h)).apply_translation((x, 0, h / 2)))
    mesh = trimesh.util.concatenate(parts)
    scene_spec = auto_spec(mesh, "towers", seed=0)
    return scene_spec, DepthSensor(mesh, SENSOR, max_range=scene_spec.sensor_range)


@pytest.mark.parametrize("occupancy", ["geometric", "learned"])
def test_a_small_session_holds_fewer_tensor_bytes_than_its_estimate(towers, occupancy):
    scene_spec, sensor = towers
    spec = SessionSpec(bounds=scene_spec.bounds, action_space=scene_spec.action_space(), sensor_intrinsics=SENSOR,
                       planning_intrinsics=PLANNING, sensor_range=scene_spec.sensor_range,
                       params=PlanParams(beam_width=4, horizon=4),
                       planner=PlannerOptions(proxy_density=0.15, occupancy=occupancy))
    state = SessionState("budget", spec, torch.device("cpu"), STRATEGIES["magician"], create_occupancy(spec.planner))
    space = scene_spec.action_space()
    first = scene_spec.start_indices[0]
    for seq, index in enumerate([first] + [s for _, s in space.neighbours(first)[:2]]):
        pose = space.pose(index)
        state.integrate(ObserveRequest(seq=seq, depth=sensor.render(pose), pose=pose))
    state.plan(spec.params)
    cost = estimate_session(spec)
    held_proxies = tensor_bytes(state.proxies, state.occupancy)
    held_map = tensor_bytes(state.map)
    assert 0 < held_proxies <= cost.proxies
    assert 0 < held_map <= cost.map
    # The proxies' state is what the estimate counts per point, not a loose multiple of it.
    assert cost.proxies <= 1.5 * held_proxies


def test_a_map_at_its_cap_holds_fewer_tensor_bytes_than_the_estimate():
    spec = spec_with(density=0.5)
    state = SessionState("cap", spec, torch.device("cpu"), STRATEGIES["magician"])
    lo, voxel = np.asarray(spec.bounds.min), spec.voxel_size
    nx, ny = (int(e // voxel) for e in spec.bounds.extent[:2])
    rng = np.random.default_rng(0)
    layer = 0
    while len(state.map) < MAX_MAP_POINTS:  # 4 jittered points in every voxel of a slab, layer by layer
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        cells = np.repeat(np.stack([ix.ravel(), iy.ravel(), np.full(ix.size, layer)], 1), 4, 0)
        state.map.add(torch.from_numpy((lo + (cells + rng.uniform(0.05, 0.95, cells.shape)) * voxel).astype(np.float32)))
        layer += 1
    state.map.thinned(state.collision_radius / 2.0)  # the obstacle cache every plan builds
    assert len(state.map) == MAX_MAP_POINTS
    assert tensor_bytes(state.map) <= estimate_session(spec).map


# ---------------------------------------------------------------- what no machine can hold


def test_a_16384_squared_planning_camera_is_over_any_sane_budget():
    huge = Intrinsics.from_vertical_fov(16384, 16384, 60.0)
    spec = spec_with(planning=huge)
    assert estimate_session(spec).total > 2**38  # hundreds of GB: a render chunk holds 7 such views
    assert estimate_plan(spec, PlanParams(beam_width=1, horizon=1)) > 2**38
    with pytest.raises(ServiceError) as refused:
        check_limits(spec)
    assert refused.value.code == ErrorCode.RESOURCE_EXHAUSTED
    assert refused.value.details == {"planning_pixels": 16384 * 16384, "limit": MAX_PLANNING_PIXELS}


def test_the_default_planning_camera_is_within_the_limits():
    check_limits(spec_with())
    full = Intrinsics.from_vertical_fov(456, 256, 60.0)
    check_limits(spec_with(planning=full))  # planning at the sensor's own resolution is allowed


# ---------------------------------------------------------------- the machine and the CLI


def test_default_budget_is_within_the_physical_memory():
    physical = physical_memory_bytes()
    assert 0 < default_budget_bytes() <= physical
    limit = budget.cgroup_limit_bytes()
    if limit is not None:
        assert default_budget_bytes() <= limit


def test_process_rss_is_positive_and_within_the_physical_memory():
    assert 0 < process_rss_bytes() < physical_memory_bytes()


@pytest.mark.parametrize("text, expected", [
    ("1048576", 1048576), ("1048576B", 1048576), ("64k", 64 * 2**10), ("512M", 512 * 2**20), ("512MB", 512 * 2**20),
    ("3G", 3 * 2**30), ("3GiB", 3 * 2**30), ("3gb", 3 * 2**30), ("1.5G", 3 * 2**29), (" 2 T ", 2 * 2**40),
    (4096, 4096),
])
def test_parse_size_reads_bytes_and_binary_units(text, expected):
    assert parse_size(text) == expected


@pytest.mark.parametrize("text", ["", "G", "abc", "3X", "3 GG", "-1G", "0", "0.5", "nan", "1e9", "3GiBB"])
def test_parse_size_refuses_anything_else_with_what_it_accepts(text):
    with pytest.raises(ValueError, match="invalid size"):
        parse_size(text)
