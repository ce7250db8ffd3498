"""The baselines of the supplementary Tables 6-7 that issue 14 adds: ``fisher`` (FisherRF-style
information on the Gaussians, to frontier targets) and ``scone`` (SCONE-style volumetric visibility
gain, one step), in-process and over a real daemon."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from magician.client import Unimplemented
from magician.schemas import (STRATEGY_NAMES, Box, DroneGridSpace, Intrinsics, ObserveRequest, PlannerOptions, PlanParams, PlanStatus,
                              SessionSpec, pose_from_angles)
from magician.service.fisher import information_priors, view_information, fisher_scores
from magician.service.gaussians import ImaginedGaussians
from magician.service.proxies import ProxyPoints
from magician.service.render import PLANNING_RENDER, RenderSettings
from magician.service.render.reference import project_view
from magician.service.scone import ray_visibility
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.scenes.spec import auto_spec
from magician.simulator.sensor import DepthSensor

SENSOR = Intrinsics.from_vertical_fov(96, 54, 60.0)
PLANNING = Intrinsics.from_vertical_fov(48, 27, 60.0)
SMALL = Intrinsics.from_vertical_fov(16, 12, 50.0)


def gaussians_of(means, opacities, scale: float) -> ImaginedGaussians:
    means = torch.as_tensor(np.asarray(means), dtype=torch.float32)
    n = len(means)
    return ImaginedGaussians(means, torch.as_tensor(np.asarray(opacities), dtype=torch.float32).reshape(n), scale,
                             torch.ones(n), torch.arange(n))


def wall(x: float, spacing: float = 0.5, half: float = 2.5) -> np.ndarray:
    """[K, 3] a square of points in the plane ``x``, centred on the axis, ``half`` metres each way."""
    grid = np.arange(-half, half + 1e-9, spacing)
    y, z = np.meshgrid(grid, grid, indexing="ij")
    return np.stack([np.full(y.size, x), y.ravel(), z.ravel()], 1)


# ---------------------------------------------------------------- fisher: the information


def test_a_view_of_well_observed_gaussians_gains_less_information_than_a_view_of_unobserved_ones():
    ahead, behind = wall(5.0), wall(-5.0)
    gaussians = gaussians_of(np.concatenate([ahead, behind]), np.full(len(ahead) + len(behind), 0.9), 0.25)
    # Three executed views of the wall ahead (+X), none of the one behind.
    history = np.stack([pose_from_angles((0.0, dy, 0.0), 0.0, 0.0) for dy in (-0.3, 0.0, 0.3)])
    candidates = np.stack([pose_from_angles((0.0, 0.0, 0.0), 0.0, 0.0), pose_from_angles((0.0, 0.0, 0.0), 0.0, math.pi)])
    settings = replace(PLANNING_RENDER, max_range=20.0)
    scores, accumulated = fisher_scores(gaussians, history, candidates, PLANNING, settings, information_priors(0.5))
    assert (accumulated[: len(ahead)].sum(1) > 0).any() and float(accumulated[len(ahead):].abs().sum()) == 0.0
    assert scores[1] > 0 and scores[0] < 0.25 * scores[1], scores
    # Without that history the two views are mirror images of each other, and gain alike.
    alike, _ = fisher_scores(gaussians, history[:0], candidates, PLANNING, settings, information_priors(0.5))
    assert alike[0] == pytest.approx(alike[1], rel=1e-3)


def normalised_depth(means: np.ndarray, opacities: np.ndarray, scale: float, c2w: np.ndarray,
                     settings: RenderSettings) -> np.ndarray:
    """[H, W] ``sum w z / sum w`` of the renderer's compositing (package docstring of render), in float64."""
    front, z, u, v, conic = project_view(means, np.linalg.inv(c2w), scale, SMALL, settings)
    depth = np.zeros((SMALL.height, SMALL.width))
    for py in range(SMALL.height):
        for px in range(SMALL.width):
            d = np.stack([px + 0.5 - u, py + 0.5 - v], 1)
            q = np.einsum("ni,nij,nj->n", d, conic, d)
            alpha = np.minimum(0.99, opacities[front] * np.exp(-0.5 * q))
            T, num, den = 1.0, 0.0, 0.0
            for k in np.nonzero(alpha >= 1.0 / 255.0)[0]:
                if T * (1.0 - alpha[k]) < settings.t_stop:
                    break
                num, den = num + alpha[k] * T * z[k], den + alpha[k] * T
                T *= 1.0 - alpha[k]
            depth[py, px] = num / den if den > 0 else 0.0
    return depth


@pytest.mark.parametrize("method", ["compiled", "front_to_back"])
def test_the_information_is_the_squared_derivative_of_the_normalised_depth(method):
    """Opacity: exact. Centre, across the optical axis: up to the footprint's change of size and
    shape with the centre, which the closed form leaves out (a few per cent here)."""
    means = np.array([[0.3, 5.0, 0.1], [-0.2, 6.0, -0.2], [0.1, 7.0, 0.3]])
    opacities = np.array([0.6, 0.7, 0.8])
    c2w = pose_from_angles((0.0, 0.0, 0.0), 0.0, math.pi / 2)  # looking along +Y: world X is across the image
    settings = RenderSettings(max_range=50.0, t_stop=1e-3, dilation=0.0, method=method)
    info = view_information(gaussians_of(means, opacities, 0.3), c2w[None], SMALL, settings)
    total = torch.zeros(3, 4, dtype=torch.float64).index_add_(0, info.gaussian, info.value).numpy()
    eps = 1e-5
    for g in range(3):
        up, down = opacities.copy(), opacities.copy()
        up[g] += eps
        down[g] -= eps
        d_o = (normalised_depth(means, up, 0.3, c2w, settings) - normalised_depth(means, down, 0.3, c2w, settings)) / (2 * eps)
        assert total[g, 3] == pytest.approx(float((d_o**2).sum()), rel=1e-3)
        up, down = means.copy(), means.copy()
        up[g, 0] += eps
        down[g, 0] -= eps
        d_x = (normalised_depth(up, opacities, 0.3, c2w, settings) - normalised_depth(down, opacities, 0.3, c2w, settings)) / (2 * eps)
        assert total[g, 0] == pytest.approx(float((d_x**2).sum()), rel=0.05)


def test_the_compiled_information_equals_the_tensor_reduction():
    rng = np.random.default_rng(3)
    means = rng.uniform((-4, 3, -2), (4, 12, 2), size=(300, 3))
    gaussians = gaussians_of(means, rng.uniform(0.55, 1.0, 300), 0.3)
    poses = np.stack([pose_from_angles((rng.uniform(-1, 1), 0.0, 0.0), rng.uniform(-0.2, 0.2), math.pi / 2 + a)
                      for a in rng.uniform(-0.3, 0.3, 5)])
    sums = []
    for method in ("compiled", "front_to_back"):
        info = view_information(gaussians, poses, PLANNING, replace(PLANNING_RENDER, max_range=30.0, method=method))
        key = info.view * len(gaussians) + info.gaussian
        sums.append(torch.zeros(len(poses) * len(gaussians), 4, dtype=torch.float64).index_add_(0, key, info.value))
    scale = float(sums[1].abs().max())
    assert scale > 0
    torch.testing.assert_close(sums[0], sums[1], rtol=1e-3, atol=1e-4 * scale)


# ---------------------------------------------------------------- scone: the visibility


def lattice_index(proxies: ProxyPoints, points: torch.Tensor) -> torch.Tensor:
    """[M] the proxy (= lattice cell) each point lies in."""
    _, ny, nz = proxies.lattice_shape
    cell = proxies.cell_index(points)
    return (cell[:, 0] * ny + cell[:, 1]) * nz + cell[:, 2]


def test_a_proxy_behind_an_occupied_wall_is_less_visible_than_one_in_the_open():
    proxies = ProxyPoints.create(Box(min=(-10, -10, -2), max=(10, 10, 2)), count=4000, seed=0)
    x, y = proxies.positions[:, 0], proxies.positions[:, 1]
    occupancy = torch.where((x > 2.0) & (x < 3.5) & (y < 0.0), 1.0, 0.0)  # a wall across the rays towards -Y
    origin = np.zeros(3)
    targets = torch.tensor([[6.0, -3.0, 0.0], [6.0, 3.0, 0.0]])
    behind, in_the_open = ray_visibility(origin, targets, lattice_index(proxies, targets), occupancy, proxies).tolist()
    assert in_the_open == 1.0 and behind < 1e-6
    # Partly occupied space all around: partly visible, and less so the more of it the ray crosses.
    fog = torch.full((len(proxies),), 0.2)
    targets = torch.tensor([[2.0, 0.0, 0.0], [8.0, 0.0, 0.0]])
    near, far = ray_visibility(origin, targets, lattice_index(proxies, targets), fog, proxies).tolist()
    assert 0.0 < far < near < 1.0


# ---------------------------------------------------------------- both, on a session


@pytest.fixture(scope="module")
def world():
    """Two towers on a ground slab, ~30 m across; depth from Embree."""
    parts = [trimesh.creation.box(extents=(40, 40, 1.0)).apply_translation((0, 0, -0.5))]
    for x, h in ((-6, 10.0), (6, 6.0)):
        parts.append(trimesh.creation.box(extents=(5, 5, h)).apply_translation((x, 0, h / 2)))
    mesh = trimesh.util.concatenate(parts)
    spec = auto_spec(mesh, "towers", seed=0)
    return mesh, spec, DepthSensor(mesh, SENSOR, max_range=spec.sensor_range)


def session_spec(world, strategy: str, seed: int = 0) -> SessionSpec:
    _, scene_spec, _ = world
    return SessionSpec(bounds=scene_spec.bounds, action_space=scene_spec.action_space(), sensor_intrinsics=SENSOR,
                       planning_intrinsics=PLANNING, sensor_range=scene_spec.sensor_range, strategy=strategy, seed=seed,
                       params=PlanParams(horizon=4), planner=PlannerOptions(proxy_density=0.15))


def start_poses(world, n: int = 2) -> list[np.ndarray]:
    _, spec, _ = world
    space = spec.action_space()
    first = spec.start_indices[0]
    return [space.pose(first)] + [space.pose(nxt) for _, nxt in space.neighbours(first)[: n - 1]]


@pytest.mark.parametrize("strategy", ["fisher", "scone"])
def test_same_seed_same_frames_same_plan(world, strategy):
    plans = []
    for _ in range(2):
        spec = session_spec(world, strategy, seed=7)
        state = SessionState("baseline", spec, torch.device("cpu"), STRATEGIES[strategy])
        for seq, pose in enumerate(start_poses(world)):
            state.integrate(ObserveRequest(seq=seq, depth=world[2].render(pose), pose=pose))
        plans.append(state.plan(spec.params, return_beams=True))
    a, b = plans
    assert a.status is PlanStatus.OK, a.reason
    assert a.actions and a.actions == b.actions and a.gains == b.gains and np.array_equal(a.poses, b.poses)
    assert [beam.gain for beam in a.beams] == [beam.gain for beam in b.beams]
    assert len(a.beams) > 1 and a.beams[0].gain == max(beam.gain for beam in a.beams) > 0
    # fisher goes to the view it chose (FisherRF); scone takes its one step and looks again
    assert a.execute_steps == (len(a.actions) if strategy == "fisher" else 1)


def test_scone_draws_from_the_session_generator(world):
    spec = session_spec(world, "scone", seed=7)
    state = SessionState("baseline", spec, torch.device("cpu"), STRATEGIES["scone"])
    for seq, pose in enumerate(start_poses(world)):
        state.integrate(ObserveRequest(seq=seq, depth=world[2].render(pose), pose=pose))
    view = state.view()
    outcome = state.strategy(view, spec.params, False)
    assert outcome.update.rng_state is not None and outcome.update.rng_state != view.rng_state
    other = session_spec(world, "scone", seed=8)
    moved = SessionState("other", other, torch.device("cpu"), STRATEGIES["scone"])
    for seq, pose in enumerate(start_poses(world)):
        moved.integrate(ObserveRequest(seq=seq, depth=world[2].render(pose), pose=pose))
    assert moved.plan(other.params).gains != state.plan(spec.params).gains  # other draws, other estimate


# ---------------------------------------------------------------- everywhere a strategy is chosen


def test_the_tables_list_the_strategies_in_the_order_of_the_supplementary_tables():
    from magician.simulator.bench.report_rows import ordered_strategies

    assert STRATEGY_NAMES == ("random", "scone", "greedy", "fisher", "frontier", "magician") == tuple(STRATEGIES)
    rows = [{"strategy": s} for s in ("magician", "fisher", "frontier", "random", "greedy", "scone", "mine")]
    assert ordered_strategies(rows) == ["random", "scone", "greedy", "fisher", "frontier", "magician", "mine"]
    assert ordered_strategies(rows[:3]) == ["fisher", "frontier", "magician"]


def test_the_simulator_and_the_bench_accept_both_and_default_to_magician():
    from magician.simulator.bench.cli import build_parser as bench_parser
    from magician.simulator.cli import build_parser as sim_parser

    assert sim_parser().parse_args(["run"]).strategy == "magician"
    assert sim_parser().parse_args(["run", "--strategy", "fisher"]).strategy == "fisher"
    assert sim_parser().parse_args(["run", "--strategy", "scone"]).strategy == "scone"
    assert bench_parser().parse_args(["--strategies", "scone", "fisher"]).strategies == ["scone", "fisher"]
    with pytest.raises(SystemExit):
        sim_parser().parse_args(["run", "--strategy", "fisherrf"])
    assert SessionSpec.model_fields["strategy"].default == "magician"


@pytest.mark.parametrize("strategy", ["fisher", "scone"])
def test_a_short_closed_loop_over_zenoh_plans_valid_moves(client, world, strategy):
    mesh, scene_spec, sensor = world
    spec = session_spec(world, strategy, seed=3)
    space = spec.action_space
    pose = start_poses(world, 1)[0]
    with client.create_session(spec) as session:
        for step in range(4):
            session.observe(sensor.render(pose), pose)
            plan = session.plan(timeout=120)
            assert plan.strategy == strategy and plan.status is PlanStatus.OK, plan.reason
            moves = dict(space.neighbours(space.snap(pose)))
            assert plan.actions[0] in moves
            np.testing.assert_allclose(plan.poses[0], space.pose(moves[plan.actions[0]]), atol=1e-9)
            pose = plan.poses[0]


def test_an_unknown_strategy_is_still_rejected_with_the_list_of_known_ones(client, world):
    with pytest.raises(Unimplemented, match="unknown strategy 'fisherrf'") as caught:
        client.create_session(session_spec(world, "fisherrf"))
    assert "fisher" in str(caught.value) and "scone" in str(caught.value)


def test_fisher_without_a_reachable_target_says_so_instead_of_failing():
    """A robot with nowhere to go (a one-pose action space): the frontier search finds no target, and
    the plan says no_free_move with the reason (it was an internal error on the default suite's
    cathedral, where no target was left)."""
    mesh = trimesh.creation.box(extents=(4, 4, 4)).apply_translation((8, 0, 2))
    space = DroneGridSpace(camera_box=Box(min=(-0.5, -0.5, 1.5), max=(0.5, 0.5, 2.5)), nx=1, ny=1, nz=1,
                           n_elevation=1, n_azimuth=1)
    spec = SessionSpec(bounds=Box(min=(-10, -10, 0), max=(12, 10, 6)), action_space=space, sensor_intrinsics=PLANNING,
                       sensor_range=30.0, strategy="fisher", planner=PlannerOptions(proxy_density=0.1))
    state = SessionState("nowhere", spec, torch.device("cpu"), STRATEGIES["fisher"])
    pose = space.pose(space.snap(space.pose((0, 0, 0, 0, 0))))
    state.integrate(ObserveRequest(seq=0, depth=DepthSensor(mesh, PLANNING, max_range=30.0).render(pose), pose=pose))
    plan = state.plan(spec.params)
    assert plan.status is PlanStatus.NO_FREE_MOVE and not plan.actions
    assert "offers no move" in plan.reason
