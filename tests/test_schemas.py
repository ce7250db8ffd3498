"""Wire contracts as specifications: pose rigidity, depth validity, key expressions, the action spaces
and the pose convention (DESIGN §3-5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from magician.schemas import (
    Box,
    DroneGridSpace,
    Intrinsics,
    ObserveRequest,
    PlanarSpace,
    PlanParams,
    PlanRequest,
    alive_key,
    check_rigid,
    depth_to_points,
    parse_key,
    pose_from_angles,
    procedure_key,
    queryable_key,
    session_key,
)

BOX = Box(min=(0.0, 0.0, 0.0), max=(10.0, 10.0, 6.0))
GRID = DroneGridSpace(camera_box=BOX, nx=5, ny=5, nz=3)


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


# ---------------------------------------------------------------- poses


def test_rigid_pose_is_accepted_as_float64():
    T = _rotation_z(0.3)
    T[:3, 3] = [1, 2, 3]
    out = check_rigid(T.astype(np.float32))
    assert out.dtype == np.float64


@pytest.mark.parametrize("corrupt, says", [
    (lambda T: T.__setitem__((0, 3), np.nan), "NaN"),
    (lambda T: T.__setitem__((1, 1), np.inf), "NaN or infinite"),
    (lambda T: T.__setitem__(slice(None, 3), T[:3] * [[1.1], [1.0], [1.0]]), "orthonormal"),
    (lambda T: T.__setitem__((0, 1), 0.2), "orthonormal"),
    (lambda T: T.__setitem__(slice(None, 3), T[:3] * [[-1.0], [1.0], [1.0]]), "det \\+1"),
    (lambda T: T.__setitem__((3, 0), 0.5), "last row"),
    (lambda T: T.__setitem__((3, 3), 2.0), "last row"),
], ids=["nan", "inf", "scaled", "sheared", "det -1", "last row", "homogeneous scale"])
def test_non_rigid_pose_is_refused(corrupt, says):
    T = _rotation_z(0.7)
    corrupt(T)
    with pytest.raises(ValueError, match=says):
        check_rigid(T)


def test_pose_must_be_4x4():
    with pytest.raises(ValueError, match="4x4"):
        check_rigid(np.eye(3))


def test_rigidity_tolerance_is_1e_4():
    T = _rotation_z(0.2)
    T[0, 0] += 5e-5
    check_rigid(T)  # within tolerance
    T[0, 0] += 5e-4
    with pytest.raises(ValueError):
        check_rigid(T)


# ---------------------------------------------------------------- depth

INTR = Intrinsics.from_vertical_fov(8, 6)
POSE = np.eye(4)


def _observe(depth, **kw):
    return ObserveRequest(seq=0, depth=depth, pose=POSE, **kw)


def test_float32_depth_with_no_returns_is_accepted():
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, :3] = [0.0, np.nan, np.inf]
    metres = _observe(depth).depth_metres()
    assert metres[0, 0] == 0 and metres[0, 1] == 0 and np.isposinf(metres[0, 2])


@pytest.mark.parametrize("depth, says", [
    (np.full((6, 8), -0.5, np.float32), "negative"),
    (np.array([[1.0, -np.inf]], np.float32), "negative"),
    (np.ones((6, 8), np.float64), "dtype must be float32"),
    (np.ones((6, 8), np.int32), "dtype must be float32"),
    (np.ones((6, 8), np.uint16), "needs depth_scale"),
    (np.ones((2, 6, 8), np.float32), "2-D"),
], ids=["negative", "-inf", "float64", "int32", "uint16 without scale", "3-D"])
def test_invalid_depth_is_refused(depth, says):
    with pytest.raises(ValidationError, match=says):
        _observe(depth)


def test_uint16_depth_is_scaled_to_metres():
    request = _observe(np.full((6, 8), 1500, np.uint16), depth_scale=0.001)
    np.testing.assert_allclose(request.depth_metres(), 1.5)


def test_depth_scale_on_float_depth_is_refused():
    with pytest.raises(ValidationError, match="uint16 depth only"):
        _observe(np.ones((6, 8), np.float32), depth_scale=0.001)


def test_depth_shape_must_match_given_intrinsics():
    with pytest.raises(ValidationError, match="does not match intrinsics"):
        _observe(np.ones((8, 6), np.float32), intrinsics=INTR)


def test_back_projection_uses_z_depth_and_pixel_centres():
    depth = np.zeros((6, 8), np.float32)
    depth[2, 3] = 4.0
    (point,) = depth_to_points(depth, INTR, POSE)
    np.testing.assert_allclose(point[2], 4.0)  # z-depth, not ray length
    np.testing.assert_allclose(point[:2], [(3.5 - INTR.cx) / INTR.fx * 4, (2.5 - INTR.cy) / INTR.fy * 4], rtol=1e-6)


# ---------------------------------------------------------------- keys


def test_keys_are_built_and_parsed_back():
    assert procedure_key("p1", "health") == "magician/p1/@v1/health"
    assert session_key("p1", "s-9", "observe") == "magician/p1/@v1/sessions/s-9/observe"
    assert alive_key("p1") == "magician/p1/@v1/alive"
    assert queryable_key("p1") == "magician/p1/@v1/**"
    parsed = parse_key("magician/p1/@v1/sessions/s-9/observe")
    assert (parsed.planner, parsed.session_id, parsed.procedure) == ("p1", "s-9", "observe")
    assert parse_key("magician/p1/@v1/health").session_id is None


@pytest.mark.parametrize("key", ["other/p/@v1/health", "magician/p/@v2/health", "magician/p/@v1/a/b", "magician/p"])
def test_keys_outside_the_protocol_are_refused(key):
    with pytest.raises(ValueError):
        parse_key(key)


@pytest.mark.parametrize("name", ["a/b", "*", "x$y", "", "a" * 65, "sp ace"])
def test_names_that_cannot_be_a_key_chunk_are_refused(name):
    with pytest.raises(ValueError, match="must match"):
        session_key("p", name, "state")


# ---------------------------------------------------------------- drone grid


def test_inner_grid_pose_has_ten_neighbours_and_a_corner_fewer():
    assert len(GRID.neighbours((2, 2, 1, 2, 5))) == 10
    corner = GRID.neighbours((0, 0, 0, 0, 0))
    labels = [label for label, _ in corner]
    assert labels == ["x+", "y+", "z+", "elev+", "azim+", "azim-"]
    assert all(GRID.contains_index(index) for _, index in corner)


def test_azimuth_wraps_around():
    moves = dict(GRID.neighbours((1, 1, 1, 2, 0)))
    assert moves["azim-"] == (1, 1, 1, 2, GRID.n_azimuth - 1)
    assert dict(GRID.neighbours((1, 1, 1, 2, GRID.n_azimuth - 1)))["azim+"] == (1, 1, 1, 2, 0)


def test_every_neighbour_changes_one_index_by_one():
    start = (2, 3, 1, 4, 9)
    for _, index in GRID.neighbours(start):
        diff = [(a - b) % n if k == 4 else a - b for k, (a, b, n) in enumerate(zip(index, start, GRID.shape))]
        changed = [d for d in diff if d != 0]
        assert len(changed) == 1 and changed[0] in (1, -1, GRID.n_azimuth - 1)


def test_level_camera_at_azimuth_0_looks_along_x_with_y_down():
    T = pose_from_angles((0, 0, 0), elevation=0.0, azimuth=0.0)
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # optical axis +X
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # camera +Y is world -Z (down)
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)  # camera +X is to the right
    check_rigid(T)


def test_positive_elevation_looks_up_and_azimuth_turns_towards_y():
    T = pose_from_angles((0, 0, 0), elevation=math.radians(30), azimuth=math.radians(90))
    np.testing.assert_allclose(T[:3, 2], [0, math.cos(math.radians(30)), 0.5], atol=1e-12)


def test_grid_pose_snaps_back_to_its_index():
    for index in [(0, 0, 0, 0, 0), (4, 4, 2, 4, 9), (2, 1, 1, 3, 6)]:
        T = GRID.pose(index)
        assert GRID.camera_box.contains(T[:3, 3])
        assert GRID.snap(T) == index


# ---------------------------------------------------------------- planar


PLANAR = PlanarSpace(area=BOX, camera_height=1.2, step=1.0, turn_deg=90.0)


def test_planar_moves_forward_along_yaw_and_turns_in_place():
    moves = dict(PLANAR.neighbours((5.0, 5.0, 0.0)))
    np.testing.assert_allclose(moves["forward"], (6.0, 5.0, 0.0))
    np.testing.assert_allclose(moves["turn_left"], (5.0, 5.0, math.pi / 2))
    np.testing.assert_allclose(moves["turn_right"], (5.0, 5.0, 3 * math.pi / 2))


def test_planar_forward_is_refused_at_the_area_edge():
    labels = [label for label, _ in PLANAR.neighbours((9.5, 5.0, 0.0))]
    assert labels == ["turn_left", "turn_right"]


def test_planar_arcs_turn_then_drive_in_one_move_and_stay_inside_the_area():
    arcs = PLANAR.model_copy(update={"arcs": True})
    moves = arcs.neighbours((5.0, 5.0, 0.0))
    assert [label for label, _ in moves] == ["forward", "turn_left", "turn_right", "turn_left_forward",
                                             "turn_right_forward"]  # the plain moves first: their order breaks ties
    np.testing.assert_allclose(dict(moves)["turn_left_forward"], (5.0, 6.0, math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(dict(moves)["turn_right_forward"], (5.0, 4.0, 3 * math.pi / 2), atol=1e-12)
    edge = [label for label, _ in arcs.neighbours((5.0, 9.5, 0.0))]  # the left arc would leave the area
    assert edge == ["forward", "turn_left", "turn_right", "turn_right_forward"]
    assert (PLANAR.max_moves, arcs.max_moves) == (3, 5)
    assert PlanarSpace.model_validate(arcs.model_dump()) == arcs  # on the wire


def test_planar_pose_is_at_camera_height_and_state_round_trips():
    T = PLANAR.pose((2.0, 3.0, math.pi / 2))
    assert T[2, 3] == pytest.approx(1.2)
    np.testing.assert_allclose(PLANAR.snap(T), (2.0, 3.0, math.pi / 2), atol=1e-12)


# ---------------------------------------------------------------- plan parameters


def test_execute_steps_cannot_exceed_horizon():
    assert PlanParams(horizon=5, execute_steps=5).execute_steps == 5
    with pytest.raises(ValidationError, match="cannot exceed horizon"):
        PlanParams(horizon=3, execute_steps=4)


# ---------------------------------------------------------------- plan parameters


def test_a_plan_request_can_override_every_plan_parameter_within_the_same_limits():
    assert set(PlanParams.model_fields) < set(PlanRequest.model_fields)
    request = PlanRequest(discount=0.5, horizon=4)
    assert request.overrides() == {"discount": 0.5, "horizon": 4}
    merged = PlanParams().merged(**request.overrides())
    assert (merged.discount, merged.horizon, merged.beam_width) == (0.5, 4, PlanParams().beam_width)
    for bad in ({"discount": 0.0}, {"discount": 1.5}, {"horizon": 0}, {"beam_width": 257}, {"explored_fraction": -0.1}):
        with pytest.raises(ValidationError):
            PlanRequest(**bad)
    with pytest.raises(ValidationError, match="cannot exceed horizon"):
        PlanParams(horizon=3).merged(execute_steps=5)
    assert PlanParams().merged(horizon=None) == PlanParams()
