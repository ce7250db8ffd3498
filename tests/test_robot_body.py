"""The wheeled robot's body is a vertical cylinder from the floor to the camera (issue 12 §3), in the
simulator's safety layer (FCL against the true mesh) and in the planner's collision test (the map's
points in the body's height band): a table lower than the camera blocks it, the floor never does."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from magician.schemas import Box, Intrinsics, ObserveRequest, PlannerOptions, PlanParams, PlanarSpace, SessionSpec
from magician.service.collision import CollisionChecker
from magician.service.gaussians import build_gaussians
from magician.service.pipeline import collision_checker
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.robot import PlanarRobot
from magician.simulator.robot_body import GROUND_CLEARANCE, CylinderBody
from magician.simulator.scenes import load_scene
from magician.simulator.scenes.spec import SceneSpec, auto_spec
from magician.simulator.sensor import DepthSensor

CAMERA, RADIUS = 1.2, 0.3
TABLE_TOP = 0.75


def box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return trimesh.creation.box(extents=hi - lo).apply_translation((lo + hi) / 2)


def room_with_table() -> trimesh.Trimesh:
    """A 6 x 6 m room (floor top at z = 0) with a 1 x 1 m table top at 0.75 m around (1.5, 0)."""
    parts = [box((-3.2, -3.2, -0.2), (3.2, 3.2, 0.0)),
             box((-3.2, 3.0, 0.0), (3.2, 3.2, 2.5)), box((-3.2, -3.2, 0.0), (3.2, -3.0, 2.5)),
             box((-3.2, -3.0, 0.0), (-3.0, 3.0, 2.5)), box((3.0, -3.0, 0.0), (3.2, 3.0, 2.5)),
             box((1.0, -0.5, TABLE_TOP - 0.04), (2.0, 0.5, TABLE_TOP))]
    return trimesh.util.concatenate(parts)


def at(x: float, y: float) -> np.ndarray:
    return np.array([x, y, CAMERA])


@pytest.fixture(scope="module")
def mesh() -> trimesh.Trimesh:
    return room_with_table()


@pytest.fixture(scope="module")
def cylinder(mesh) -> PlanarRobot:
    return PlanarRobot(mesh, radius=RADIUS, body="cylinder", bottom=GROUND_CLEARANCE, camera_height=CAMERA)


# ---------------------------------------------------------------- the simulator's safety layer


def test_the_sphere_drives_under_a_table_and_the_cylinder_does_not(mesh, cylinder):
    sphere = PlanarRobot(mesh, radius=RADIUS, body="sphere")
    under = (at(0.0, 0.0), at(1.5, 0.0))  # the camera passes 0.45 m above the table top
    assert sphere.segment_is_free(*under)
    assert not cylinder.segment_is_free(*under)
    assert not cylinder.position_is_free(at(1.5, 0.0))


def test_the_cylinder_keeps_its_radius_from_the_table_edge_horizontally(cylinder):
    assert not cylinder.segment_is_free(at(0.0, 0.0), at(0.8, 0.0))  # 0.2 m from the edge at x = 1
    assert cylinder.segment_is_free(at(0.0, 0.0), at(0.6, 0.0))  # 0.4 m
    # Grazing: parallel to the table's side at y = 0.5, 0.2 m beside it; no end point is near.
    assert not cylinder.segment_is_free(at(0.5, 0.7), at(2.5, 0.7))
    assert cylinder.segment_is_free(at(0.5, 0.9), at(2.5, 0.9))


def test_the_floor_never_blocks_the_cylinder(cylinder):
    assert cylinder.segment_is_free(at(-2.0, -2.0), at(-0.5, -2.0))
    assert cylinder.positions_are_free(np.array([at(-2.0, 2.0), at(0.0, -2.0)])).all()


def test_the_cylinder_is_as_exact_as_a_dense_sample_of_its_positions(mesh, cylinder):
    """A swept move is free exactly when the body is free at every point along it (sampled every
    centimetre here, which a 4 cm thick table cannot slip between)."""
    rng = np.random.default_rng(3)
    starts = np.c_[rng.uniform(-2.5, 2.5, (40, 2)), np.full(40, CAMERA)]
    heading = rng.uniform(0, 2 * np.pi, 40)
    ends = starts + 1.0 * np.c_[np.cos(heading), np.sin(heading), np.zeros(40)]
    swept = cylinder.segments_are_free(starts, ends)
    samples = np.linspace(0.0, 1.0, 101)
    dense = np.array([cylinder.segments_are_free(a + samples[:, None] * (b - a), a + samples[:, None] * (b - a)).all()
                      for a, b in zip(starts, ends)])
    np.testing.assert_array_equal(swept, dense)
    assert 0 < swept.sum() < len(swept)  # the sample holds both kinds


def test_a_cylinder_body_needs_its_bottom_and_a_sensible_shape(mesh):
    with pytest.raises(ValueError, match="bottom"):
        PlanarRobot(mesh, radius=RADIUS, body="cylinder")
    with pytest.raises(ValueError, match="above its bottom"):
        CylinderBody(mesh, RADIUS, bottom=1.0, top=0.5)
    with pytest.raises(ValueError, match="'cylinder' or 'sphere'"):
        PlanarRobot(mesh, radius=RADIUS, body="cube")


# ---------------------------------------------------------------- the scene spec


def test_a_planar_spec_is_a_cylinder_standing_on_the_floor(mesh):
    spec = auto_spec(mesh, "table room", robot="planar", camera_height=CAMERA)
    planar = spec.planar
    assert planar.body == "cylinder" and planar.floor_z == pytest.approx(0.0, abs=1e-6)
    space = spec.action_space()
    assert space.body_bottom == pytest.approx(GROUND_CLEARANCE)
    assert space.body_band(RADIUS) == pytest.approx((GROUND_CLEARANCE, CAMERA + RADIUS))
    robot = spec.make_robot(mesh)
    assert robot.body == "cylinder" and not robot.position_is_free(at(1.5, 0.0))
    # No start stands where the column would meet the table.
    for k in range(spec.n_starts):
        assert robot.position_is_free(spec.start_pose(k)[:3, 3])
    sphere = auto_spec(mesh, "table room", robot="planar", camera_height=CAMERA, body="sphere")
    assert sphere.action_space().body_bottom is None and sphere.make_robot(mesh).body == "sphere"


def test_a_spec_file_without_the_floor_gets_it_from_the_mesh(mesh, tmp_path):
    spec = auto_spec(mesh, "table room", robot="planar", camera_height=CAMERA)
    blob = spec.model_dump(mode="json")
    del blob["planar"]["floor_z"], blob["planar"]["body"]  # a file written before the cylinder
    mesh_path, spec_path = tmp_path / "room.ply", tmp_path / "room.spec.json"
    mesh.export(mesh_path)
    spec_path.write_text(json.dumps(blob))
    assert SceneSpec.load(spec_path).planar.floor_z is None
    scene = load_scene(str(mesh_path))
    assert scene.spec.planar.body == "cylinder"
    assert scene.spec.planar.floor_z == pytest.approx(0.0, abs=1e-6)
    assert scene.spec.action_space().body_bottom == pytest.approx(GROUND_CLEARANCE)


def test_the_wire_refuses_a_body_bottom_above_the_camera():
    area = Box(min=(-1, -1, 0), max=(1, 1, 2))
    with pytest.raises(ValueError, match="below camera_height"):
        PlanarSpace(area=area, camera_height=1.0, body_bottom=1.5)


# ---------------------------------------------------------------- the planner's collision test


def test_the_planner_counts_only_obstacles_in_the_body_band():
    table = np.array([[1.0 + 0.1 * i, 0.0, TABLE_TOP] for i in range(11)])  # a row of table-top points
    floor = np.array([[x, y, 0.0] for x in np.linspace(-2, 2, 9) for y in np.linspace(-2, 2, 9)])
    points = np.concatenate([table, floor])
    under = (at(0.0, 0.0)[None], at(1.5, 0.0)[None])
    sphere = CollisionChecker(points, RADIUS)
    column = CollisionChecker(points, RADIUS, band=(GROUND_CLEARANCE, CAMERA + RADIUS))
    assert sphere.segments_free(*under)[0]  # 0.45 m above the table top: the ball passes
    assert not column.segments_free(*under)[0]
    beside = (at(-1.0, -1.0)[None], at(-1.0, 1.0)[None])  # over bare floor only
    assert column.segments_free(*beside)[0]
    high = CollisionChecker(np.array([[0.5, 0.0, CAMERA + RADIUS + 0.2]]), RADIUS, band=(GROUND_CLEARANCE, CAMERA + RADIUS))
    assert high.segments_free(*under)[0]  # a shelf above the body's top does not block it


def test_a_planar_session_plans_around_a_table_it_has_seen(mesh):
    """The session takes the band from its action space; the checker its plans use then blocks the
    move under the table that the sphere allowed, and the body's sweep frees the column it stood in."""
    area = Box(min=(-2.5, -2.5, 0.0), max=(2.5, 2.5, 2.0))
    space = PlanarSpace(area=area, camera_height=CAMERA, step=0.5, body_bottom=GROUND_CLEARANCE)
    sensor_intrinsics = Intrinsics.from_vertical_fov(96, 54, 60.0)
    spec = SessionSpec(bounds=Box(min=(-3.2, -3.2, -0.2), max=(3.2, 3.2, 2.5)), action_space=space,
                       sensor_intrinsics=sensor_intrinsics, planning_intrinsics=sensor_intrinsics.scaled(0.5),
                       sensor_range=10.0, params=PlanParams(horizon=3, beam_width=3),
                       planner=PlannerOptions(collision_radius=RADIUS))
    state = SessionState("table", spec, torch.device("cpu"), STRATEGIES["magician"])
    sensor = DepthSensor(mesh, sensor_intrinsics, max_range=10.0)
    pose = space.pose((0.0, 0.0, 0.0))  # facing +X, the table 1 m ahead, below the camera
    state.integrate(ObserveRequest(seq=0, depth=sensor.render(pose), pose=pose))
    view = state.view()
    checker = collision_checker(view, build_gaussians(state.proxies, state.occupancy.predict(state.proxies)))
    # The band starts one proxy spacing above the body's bottom: lower, the map cannot tell an
    # obstacle from the floor (and the floor's own imagined shell lies there).
    assert checker.band == pytest.approx((GROUND_CLEARANCE + state.proxies.spacing, CAMERA + RADIUS))
    table_ahead = (at(0.0, 0.0)[None], at(1.5, 0.0)[None])
    assert not checker.segments_free(*table_ahead)[0]
    z = state.proxies.positions[:, 2]
    horizontal = torch.linalg.vector_norm(state.proxies.positions[:, :2], dim=1)
    column = (horizontal < RADIUS) & (z > GROUND_CLEARANCE) & (z < CAMERA + RADIUS)
    assert column.sum() > 0
    assert bool(state.proxies.swept[column].all())  # the proxies the robot stands among are free, down to its bottom
    outcome = state.plan_outcome(spec.params, False)
    assert outcome.result.actions
    xy = outcome.result.poses[:, :2, 3]
    over_table = (np.abs(xy[:, 0] - 1.5) < 0.5 + RADIUS) & (np.abs(xy[:, 1]) < 0.5 + RADIUS)
    assert not over_table.any(), xy  # the trajectory keeps the column off the table
