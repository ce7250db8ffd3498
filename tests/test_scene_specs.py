"""Scene spec files for both robots, the planar robot's safety layer, planar ground truth, pose noise."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from magician.schemas import Box, DroneGridSpace, PlanarSpace, check_rigid
from magician.simulator.cli import build_parser, episode_config, main
from magician.simulator.episode import EpisodeConfig, execute_action, run_episode
from magician.simulator.ground_truth import accessible_poses, visible_surface
from magician.simulator.pose_noise import PoseNoise
from magician.simulator.robot import PlanarRobot, segment_triangle_distance
from magician.simulator.scenes.spec import PlanarRobotSpec, SceneSpec, auto_spec, floor_height
from magician.simulator.scenes import Scene, load_scene, mesh_hash

CAMERA_HEIGHT, RADIUS = 1.2, 0.3
WALL_H, WALL_T = 2.5, 0.2


def box(center, size) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(center))


def room_boxes(door: float = 1.0, ground: float = 0.0) -> list[tuple[tuple, tuple]]:
    """(centre, size) of a floor and walls: two 4 x 4 m rooms side by side (inside x -4..4, y -2..2),
    split at x = 0 by a wall with a door ``door`` metres wide around y = 0. ``ground`` extends the
    floor that far beyond the outer walls."""
    half_gap = door / 2.0
    side = (2.0 - half_gap)  # length of each piece of the middle wall
    return [
        ((0.0, 0.0, -0.1), (8.4 + 2 * ground, 4.4 + 2 * ground, 0.2)),  # floor, top at z = 0
        ((0.0, 2.1, WALL_H / 2), (8.4, WALL_T, WALL_H)), ((0.0, -2.1, WALL_H / 2), (8.4, WALL_T, WALL_H)),
        ((-4.1, 0.0, WALL_H / 2), (WALL_T, 4.0, WALL_H)), ((4.1, 0.0, WALL_H / 2), (WALL_T, 4.0, WALL_H)),
        ((0.0, half_gap + side / 2, WALL_H / 2), (WALL_T, side, WALL_H)),
        ((0.0, -half_gap - side / 2, WALL_H / 2), (WALL_T, side, WALL_H)),
    ]


def room(door: float = 1.0, ground: float = 0.0) -> trimesh.Trimesh:
    return trimesh.util.concatenate([box(c, s) for c, s in room_boxes(door, ground)])


def distance_to_boxes(points: np.ndarray, boxes) -> np.ndarray:
    """Analytic distance from points [N, 3] to the nearest surface of the solid boxes."""
    per_box = []
    for center, size in boxes:
        q = np.abs(points - np.asarray(center)) - np.asarray(size) / 2
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(np.max(q, axis=1), 0.0)
        per_box.append(np.abs(outside + inside))
    return np.min(per_box, axis=0)


def at(x: float, y: float, z: float = CAMERA_HEIGHT) -> np.ndarray:
    return np.array([x, y, z])


@pytest.fixture(scope="module")
def room_mesh() -> trimesh.Trimesh:
    return room()


@pytest.fixture(scope="module")
def room_spec(room_mesh) -> SceneSpec:
    return auto_spec(room_mesh, "room", seed=0, robot="planar")


@pytest.fixture(scope="module")
def robot(room_mesh) -> PlanarRobot:
    return PlanarRobot(room_mesh, radius=RADIUS)


# ---------------------------------------------------------------- spec files

OLD_DRONE_SPEC = {  # a spec file as written before planar robots existed
    "name": "tiny", "bounds": {"min": [-2.0, -2.0, -0.5], "max": [4.0, 6.0, 3.0]},
    "camera_box": {"min": [-5.0, -5.0, -1.0], "max": [7.0, 9.0, 5.0]}, "nx": 4, "ny": 4, "nz": 2,
    "n_elevation": 3, "n_azimuth": 6, "start_indices": [[0, 0, 0, 1, 0]],
    "coverage_epsilon": 0.2, "sensor_range": 30.0, "gt_voxel_size": 0.1, "robot_clearance": 0.5,
}


def test_an_old_drone_spec_file_still_loads(tmp_path):
    path = tmp_path / "tiny.spec.json"
    path.write_text(json.dumps(OLD_DRONE_SPEC, indent=2))
    spec = SceneSpec.load(path)
    assert spec.robot == "drone" and isinstance(spec.action_space(), DroneGridSpace)
    assert spec.n_starts == 1 and spec.start_pose(0).shape == (4, 4)


def test_a_drone_spec_is_written_in_the_old_layout(tmp_path):
    spec = SceneSpec.model_validate(OLD_DRONE_SPEC)
    spec.save(tmp_path / "again.json")
    assert json.loads((tmp_path / "again.json").read_text()) == OLD_DRONE_SPEC


def test_a_drone_spec_with_a_custom_elevation_range_keeps_it(tmp_path):
    spec = SceneSpec.model_validate(OLD_DRONE_SPEC | {"elevation_min_deg": -45.0, "elevation_max_deg": 45.0})
    spec.save(tmp_path / "custom.json")
    assert SceneSpec.load(tmp_path / "custom.json") == spec
    assert np.degrees(spec.action_space().elevations()).tolist() == pytest.approx([-45.0, 0.0, 45.0])


def test_planar_spec_json_round_trip(room_spec, tmp_path):
    path = tmp_path / "room.spec.json"
    room_spec.save(path)
    assert SceneSpec.load(path) == room_spec
    data = json.loads(path.read_text())
    assert list(data) == ["name", "robot", "bounds", "planar", "coverage_epsilon", "sensor_range", "gt_voxel_size"]
    assert data["robot"] == "planar" and set(data["planar"]["starts"][0]) == {"x", "y", "yaw_deg"}


def test_planar_spec_gives_the_planar_action_space(room_spec):
    space = room_spec.action_space()
    assert isinstance(space, PlanarSpace)
    assert (space.camera_height, space.step, space.turn_deg, space.arcs) == (CAMERA_HEIGHT, 0.5, 60.0, True)
    start = room_spec.planar.starts[0].state()
    labels = [label for label, _ in space.neighbours(start)]
    assert set(labels) <= set(PlanarSpace.MOVES) and {"turn_left", "turn_right"} <= set(labels)
    assert len(labels) <= space.max_moves == 5


def test_planar_start_pose_is_level_at_the_camera_height(room_spec):
    for k in range(room_spec.n_starts):
        pose = room_spec.start_pose(k)
        check_rigid(pose)
        assert pose[2, 3] == pytest.approx(CAMERA_HEIGHT) and abs(pose[2, 2]) < 1e-9  # optical axis horizontal
        start = room_spec.planar.starts[k]
        assert math.degrees(math.atan2(pose[1, 2], pose[0, 2])) % 360 == pytest.approx(start.yaw_deg % 360)


def test_start_pose_out_of_range_is_a_clear_error(room_spec):
    with pytest.raises(ValueError, match="out of range"):
        room_spec.start_pose(5)


def test_a_planar_spec_with_drone_fields_is_rejected(room_spec):
    data = room_spec.model_dump(mode="json") | {"nx": 4}
    with pytest.raises(ValueError, match="nx"):
        SceneSpec.model_validate(data)


def test_a_planar_spec_without_its_settings_is_rejected(room_spec):
    data = room_spec.model_dump(mode="json")
    del data["planar"]
    with pytest.raises(ValueError, match="planar"):
        SceneSpec.model_validate(data)


def test_planar_settings_on_a_drone_spec_are_rejected(room_spec):
    with pytest.raises(ValueError, match='"robot": "planar"'):
        SceneSpec.model_validate(OLD_DRONE_SPEC | {"planar": room_spec.planar.model_dump(mode="json")})


def test_a_planar_start_outside_the_area_is_rejected(room_spec):
    settings = room_spec.planar.model_dump(mode="json")
    settings["starts"] = [{"x": 50.0, "y": 0.0, "yaw_deg": 0.0}]
    with pytest.raises(ValueError, match="outside the area"):
        PlanarRobotSpec.model_validate(settings)


def test_auto_spec_rejects_an_unknown_robot(room_mesh):
    with pytest.raises(ValueError, match="drone' or 'planar"):
        auto_spec(room_mesh, "room", robot="boat")


# ---------------------------------------------------------------- automatic planar spec


def test_floor_height_is_the_floor_top(room_mesh):
    assert floor_height(room_mesh) == pytest.approx(0.0)
    assert floor_height(room_mesh.copy().apply_translation((0, 0, 3.0))) == pytest.approx(3.0)


def test_planar_starts_are_collision_free_distinct_and_in_the_rooms(room_spec):
    starts = np.array([[s.x, s.y, CAMERA_HEIGHT] for s in room_spec.planar.starts])
    assert len(starts) == 5 and len({(x, y) for x, y, _ in starts}) == 5
    assert np.all(distance_to_boxes(starts, room_boxes()) >= RADIUS)
    inside = (np.abs(starts[:, 0]) < 4.0) & (np.abs(starts[:, 1]) < 2.0)
    assert inside.all()


def test_planar_area_is_the_free_floor_inside_the_walls(room_spec):
    area = room_spec.planar.area
    # inner wall faces at x = +-4, y = +-2; the robot keeps 0.3 m, the area adds half a grid cell
    assert -4.0 <= area.min[0] <= -3.5 and 3.5 <= area.max[0] <= 4.0
    assert -2.0 <= area.min[1] <= -1.5 and 1.5 <= area.max[1] <= 2.0


def test_planar_auto_spec_is_deterministic_in_its_seed(room_mesh, room_spec):
    assert auto_spec(room_mesh, "room", seed=0, robot="planar") == room_spec
    assert auto_spec(room_mesh, "room", seed=1, robot="planar").planar.starts != room_spec.planar.starts


def test_planar_auto_spec_takes_the_camera_height_and_robot_settings(room_mesh):
    spec = auto_spec(room_mesh, "room", robot="planar", camera_height=0.8, robot_radius=0.25, step=0.4, turn_deg=45.0)
    planar = spec.planar
    assert (planar.camera_height, planar.robot_radius, planar.step, planar.turn_deg) == (0.8, 0.25, 0.4, 45.0)


def test_planar_auto_spec_refuses_a_camera_height_outside_the_scene(room_mesh):
    with pytest.raises(ValueError, match="camera_height"):
        auto_spec(room_mesh, "room", robot="planar", camera_height=10.0)


def test_planar_auto_spec_refuses_a_camera_too_close_to_the_floor(room_mesh):
    with pytest.raises(ValueError, match="no free floor"):
        auto_spec(room_mesh, "room", robot="planar", camera_height=0.1, body="sphere")  # the sphere meets the floor
    with pytest.raises(ValueError, match="body's bottom"):
        auto_spec(room_mesh, "room", robot="planar", camera_height=0.03)  # below the cylinder's ground clearance


# ---------------------------------------------------------------- planar robot


def test_planar_robot_refuses_a_move_into_a_wall(robot):
    assert not robot.segment_is_free(at(-3.0, 1.0), at(-3.0, 3.0))  # through the north wall


def test_planar_robot_refuses_to_end_closer_than_its_radius_to_a_wall(robot):
    assert not robot.segment_is_free(at(-3.0, 0.0), at(-3.0, 1.8))  # 0.2 m from the wall face at y = 2
    assert robot.segment_is_free(at(-3.0, 0.0), at(-3.0, 1.6))  # 0.4 m


def test_planar_robot_refuses_to_graze_a_wall_it_never_crosses(robot):
    # Parallel to the wall face at y = 2, 0.2 m from it: no ray along the path would hit anything.
    assert not robot.segment_is_free(at(-3.5, 1.8), at(-0.5, 1.8))


def test_planar_robot_refuses_a_doorway_narrower_than_itself():
    narrow = PlanarRobot(room(door=0.5), radius=RADIUS)  # 0.25 m to each jamb from the middle
    assert not narrow.segment_is_free(at(-1.0, 0.0), at(1.0, 0.0))


def test_planar_robot_drives_through_a_wide_doorway(robot):
    assert robot.segment_is_free(at(-1.0, 0.0), at(1.0, 0.0))  # 0.5 m to each jamb


def test_planar_robot_accepts_moves_in_the_open(robot):
    assert robot.segment_is_free(at(-3.0, -1.0), at(-1.0, 1.0))
    assert robot.positions_are_free(np.array([at(-2.0, 0.0), at(2.0, 0.0)])).all()


def test_planar_robot_sees_a_pole_thinner_than_any_probe_spacing():
    pole = box((0.0, 0.2, 1.0), (0.02, 0.02, 2.0))  # 2 cm thick, 0.19 m from the path
    assert not PlanarRobot(pole, radius=RADIUS).segment_is_free(at(-2.0, 0.0), at(2.0, 0.0))
    assert PlanarRobot(pole, radius=0.15).segment_is_free(at(-2.0, 0.0), at(2.0, 0.0))


def test_a_place_inside_a_solid_is_not_free():
    pillar = box((0.0, 0.0, 1.5), (2.0, 2.0, 3.0))  # the centre is 1 m from every face
    assert not PlanarRobot(pillar, radius=RADIUS).position_is_free(at(0.0, 0.0))


def test_planar_robot_turns_in_place_even_next_to_a_wall(robot):
    here = np.eye(4)
    here[:3, 3] = at(-3.0, 1.9)  # 0.1 m from the wall: it could not drive here, but it stands here
    turned = here.copy()
    turned[:3, :3] = trimesh.transformations.rotation_matrix(0.5, (0, 0, 1))[:3, :3]
    counting = PlanarRobot(robot.caster.mesh, radius=RADIUS, caster=robot.caster)
    assert counting.try_move(here, turned)
    farther = here.copy()
    farther[1, 3] = 2.5
    assert not counting.try_move(here, farther)
    assert (counting.accepted_moves, counting.refused_moves) == (1, 1)


def test_segment_triangle_distance_matches_a_dense_brute_force():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 3))
    b = a + rng.normal(size=(40, 3))
    b[:5] = a[:5]  # points
    triangles = rng.normal(size=(40, 3, 3))
    exact = segment_triangle_distance(a, b, triangles)
    u = np.linspace(0.0, 1.0, 101)
    s, t = np.meshgrid(u, u)
    s, t = s[s + t <= 1], t[s + t <= 1]
    for i in range(len(a)):
        on_segment = a[i] + u[:, None] * (b[i] - a[i])
        v0, v1, v2 = triangles[i]
        on_triangle = v0 + s[:, None] * (v1 - v0) + t[:, None] * (v2 - v0)
        brute = np.min(np.linalg.norm(on_segment[:, None] - on_triangle[None], axis=2))
        assert exact[i] <= brute + 1e-9 and brute - exact[i] < 0.05


# ---------------------------------------------------------------- planar ground truth


def test_planar_accessible_poses_are_free_level_headings_inside_the_walls():
    mesh = room(ground=3.0)  # the floor runs 3 m beyond the outer walls: free, supported, unreachable
    spec = auto_spec(room(), "room", seed=0, robot="planar")
    wide = spec.planar.model_copy(update={"area": Box(min=(-7.0, -5.0, 0.9), max=(7.0, 5.0, 1.5))})
    spec = spec.model_copy(update={"planar": wide})
    poses = accessible_poses(spec, PlanarRobot(mesh, radius=RADIUS))
    positions = poses[:, :3, 3]
    assert len(poses) > 0 and len(poses) % 12 == 0  # 360 / 30 headings per place
    assert np.allclose(positions[:, 2], CAMERA_HEIGHT) and np.allclose(poses[:, 2, 2], 0.0)
    assert np.all(np.abs(positions[:, 0]) < 4.0) and np.all(np.abs(positions[:, 1]) < 2.0)
    assert np.all(distance_to_boxes(positions, room_boxes(ground=3.0)) >= RADIUS)
    # both rooms are reachable through the door
    assert (positions[:, 0] < -1.0).any() and (positions[:, 0] > 1.0).any()


def test_planar_ground_truth_sees_the_rooms_from_inside_only(room_mesh, room_spec, tmp_path):
    scene = Scene(name="room", mesh=room_mesh, spec=room_spec, hash=mesh_hash(room_mesh))
    gt = visible_surface(scene, cache_dir=tmp_path, progress=False)
    assert len(gt) > 1000
    outer = (np.abs(gt[:, 0]) > 4.05) | (np.abs(gt[:, 1]) > 2.05)  # outer faces of the outer walls
    assert not outer.any()
    on_floor = np.abs(gt[:, 2]) < 0.02
    assert on_floor.sum() > 100


# ---------------------------------------------------------------- pose noise


def pose_at(position, yaw: float = 0.3) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))[:3, :3]
    T[:3, 3] = position
    return T


def rotation_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))


def test_pose_noise_has_the_requested_statistics():
    noise = PoseNoise(0.5, 3.0, seed=7)
    T = pose_at((1.0, 2.0, 3.0))
    samples = [noise(T) for _ in range(4000)]
    offsets = np.array([S[:3, 3] - T[:3, 3] for S in samples])
    assert np.allclose(offsets.mean(axis=0), 0.0, atol=0.04)
    assert np.allclose(offsets.std(axis=0), 0.5, rtol=0.06)
    angles = np.degrees([rotation_angle(S[:3, :3] @ T[:3, :3].T) for S in samples])
    assert math.sqrt(np.mean(angles ** 2)) == pytest.approx(3.0, rel=0.06)  # |N(0, 3)| has rms 3
    skew = [S[:3, :3] @ T[:3, :3].T for S in samples]
    axes = np.array([[R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]] for R in skew])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    assert np.allclose(np.abs(axes).mean(axis=0), 0.5, atol=0.03)  # |component| of a uniform unit vector: mean 1/2
    for S in samples[:50]:
        check_rigid(S)


def test_pose_noise_is_deterministic_in_its_seed():
    T = pose_at((0.0, 0.0, 1.0))
    a, b, c = PoseNoise(0.5, 3.0, seed=(3, 1)), PoseNoise(0.5, 3.0, seed=(3, 1)), PoseNoise(0.5, 3.0, seed=(3, 2))
    first, second, other = [a(T) for _ in range(5)], [b(T) for _ in range(5)], [c(T) for _ in range(5)]
    assert all(np.array_equal(x, y) for x, y in zip(first, second))
    assert not np.array_equal(first[0], other[0])


def test_zero_pose_noise_is_the_identity():
    T = pose_at((4.0, -1.0, 2.0))
    noise = PoseNoise(0.0, 0.0, seed=0)
    out = noise(T)
    assert np.array_equal(out, T) and out is not T and not noise.enabled


def test_negative_pose_noise_is_rejected():
    with pytest.raises(ValueError, match="sigma_m"):
        PoseNoise(-0.1, 0.0)


def test_execute_action_reaches_the_planned_pose_from_the_true_state(room_spec):
    space = room_spec.action_space()
    start = room_spec.start_pose(0)
    for label, state in space.neighbours(space.snap(start)):
        assert np.array_equal(execute_action(space, start, label), space.pose(state))
    assert execute_action(space, start, "jump") is None


# ---------------------------------------------------------------- closed loop and CLI


# A tenth of the planner's default proxy points: the rooms are small and the observes ~5x faster.


@pytest.fixture(scope="module")
def room_scene(room_mesh, room_spec, tmp_path_factory) -> tuple[Scene, np.ndarray]:
    scene = Scene(name="room", mesh=room_mesh, spec=room_spec, hash=mesh_hash(room_mesh))
    return scene, visible_surface(scene, cache_dir=tmp_path_factory.mktemp("gt"), progress=False)


def test_planar_episode_drives_inside_the_rooms(client, room_scene):
    scene, gt = room_scene
    result = run_episode(client, scene, gt, EpisodeConfig(steps=5, seed=2, strategy="random", proxy_density=0.1),
                         progress=False)
    poses = np.asarray(result.poses)
    assert len(result.coverage) == 6 and result.coverage[-1] >= result.coverage[0] > 0
    assert np.allclose(poses[:, 2, 3], CAMERA_HEIGHT)
    assert np.all(distance_to_boxes(poses[:, :3, 3], room_boxes()) >= RADIUS)


def test_pose_noise_episodes_are_reproducible_and_keep_true_poses(client, room_scene):
    scene, gt = room_scene
    config = EpisodeConfig(steps=2, seed=5, strategy="random", pose_noise_m=0.5, pose_noise_deg=3.0, proxy_density=0.1)
    a = run_episode(client, scene, gt, config, progress=False)
    b = run_episode(client, scene, gt, config, progress=False)
    assert np.array_equal(np.asarray(a.poses), np.asarray(b.poses)) and a.coverage == b.coverage
    assert a.extra == {"pose_noise_m": 0.5, "pose_noise_deg": 3.0}
    poses = np.asarray(a.poses)
    assert np.allclose(poses[:, 2, 3], CAMERA_HEIGHT) and np.allclose(poses[:, 2, 2], 0.0)  # true poses: level


def test_sim_spec_writes_an_editable_planar_spec_that_load_scene_uses(tmp_path, capsys):
    mesh_path = tmp_path / "house.obj"
    room().export(mesh_path)
    out = tmp_path / "house.spec.json"
    assert main(["spec", str(mesh_path), "--robot", "planar", "--robot-radius", "0.25", "-o", str(out)]) == 0
    text = out.read_text()
    assert '\n  "robot": "planar",\n' in text  # indented, one field per line
    spec = SceneSpec.load(out)
    assert spec.planar.robot_radius == 0.25
    assert load_scene(str(mesh_path)).spec == spec  # picked up beside the mesh


def test_sim_spec_reports_a_bad_scene_clearly(tmp_path, capsys):
    assert main(["spec", str(tmp_path / "missing.obj"), "--robot", "planar"]) == 2
    assert "missing.obj" in capsys.readouterr().err


def test_sim_run_takes_pose_noise():
    args = build_parser().parse_args(["run", "--pose-noise", "0.5", "3"])
    config = episode_config(args)
    assert (config.pose_noise_m, config.pose_noise_deg) == (0.5, 3.0)
    assert episode_config(build_parser().parse_args(["run"])).pose_noise_m == 0.0


def test_the_rig_of_a_scene_gives_each_robot_kind_its_own_safety_layer():
    from magician.simulator.rig import simulator_for
    from magician.simulator.robot import Robot

    planar, drone = load_scene("indoor_simple"), load_scene("statue")
    for scene, kind in ((planar, PlanarRobot), (drone, Robot)):
        rig = simulator_for(scene)
        assert type(rig.robot) is kind
        assert rig.sensor.max_range == scene.spec.sensor_range
        assert rig.robot.caster is rig.caster and rig.sensor.caster is rig.caster  # one BVH per scene
