"""Point clouds in (issue 15 §5): ``observe`` takes a posed point cloud instead of a depth image.

The clouds are real lidar-like scans: a 360-degree fan of rays from the sensor, cast with Embree
against a mesh. A cloud's points join the map, the space along its rays is carved, every occupancy
model gets a frame it can use, a point-cloud session plans over real Zenoh, bad clouds get typed
errors (locally and from the daemon), and a journaled point-cloud session restores exactly.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
import trimesh
from pydantic import ValidationError

from magician.client import InvalidArgument
from magician.schemas import (
    ENCODING, PROTOCOL_VERSION, Box, CreateSessionRequest, DroneGridSpace, ErrorCode, ObserveRequest, PlannerOptions,
    PlanParams, PlanStatus, SessionSpec, depth_to_points, pack, pixel_rays, procedure_key, session_key, unpack,
    validation_error_body,
)
from magician.schemas.point_cloud import MAX_CLOUD_POINTS
from magician.service.budget import estimate_frame, estimate_session, process_rss_bytes
from magician.service.dispatch import Dispatcher
from magician.service.journal import JournalStore, restore
from magician.service.occupancy import create_occupancy
from magician.service.point_cloud import FACE_ROTATIONS, cloud_frame
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.sensor import RayCaster

BOX = Box(min=(-10.0, -10.0, 0.0), max=(10.0, 10.0, 10.0))
RANGE = 15.0
START = (1, 2, 1, 2, 0)  # x = -4, y = 0, z = 4, level, looking along +X


def scene() -> trimesh.Trimesh:
    """Ground, a block ahead of the sensor and a pillar behind it."""
    ground = trimesh.creation.box(extents=(40.0, 40.0, 0.2)).apply_translation((0.0, 0.0, -0.1))
    block = trimesh.creation.box(extents=(4.0, 6.0, 5.0)).apply_translation((5.0, 0.0, 2.5))
    pillar = trimesh.creation.box(extents=(1.0, 1.0, 6.0)).apply_translation((-8.0, 3.0, 3.0))
    return trimesh.util.concatenate([ground, block, pillar])


@pytest.fixture(scope="module")
def caster() -> RayCaster:
    return RayCaster(scene())


def make_spec(occupancy: str = "geometric", density: float = 0.5, sensor_range: float = RANGE) -> SessionSpec:
    space = DroneGridSpace(camera_box=Box(min=(-8.0, -8.0, 1.0), max=(8.0, 8.0, 7.0)), nx=5, ny=5, nz=3)
    return SessionSpec(bounds=BOX, action_space=space, sensor_range=sensor_range, strategy="magician", seed=5,
                       params=PlanParams(horizon=3, beam_width=3),
                       planner=PlannerOptions(proxy_density=density, occupancy=occupancy))


def sensor_directions(n_azimuth: int = 360, elevations_deg=np.linspace(-30.0, 30.0, 24)) -> np.ndarray:
    """[N, 3] unit rays of a spinning lidar in its OpenCV frame: the spin axis is the camera's -Y
    (up for a level camera), azimuth 0 along the optical axis +Z."""
    e = np.radians(np.asarray(elevations_deg))[:, None]
    a = np.linspace(0.0, 2.0 * math.pi, n_azimuth, endpoint=False)[None, :]
    rays = np.stack([np.cos(e) * np.sin(a), -np.sin(e) * np.ones_like(a), np.cos(e) * np.cos(a)], axis=-1)
    return rays.reshape(-1, 3)


def lidar_scan(caster: RayCaster, pose: np.ndarray, max_return: float = 2.0 * RANGE, frame: str = "world",
               **fan) -> np.ndarray:
    """[N, 3] float32 returns of one scan from ``pose`` (world frame, or the pose's sensor frame);
    the lidar reaches ``max_return`` metres, beyond the session's range, and rays that hit nothing
    return no point (as a real lidar)."""
    local = sensor_directions(**fan)
    world_dirs = local @ pose[:3, :3].T
    t, _ = caster.cast(np.broadcast_to(pose[:3, 3], world_dirs.shape), world_dirs, max_t=max_return)
    hit = np.isfinite(t)
    if frame == "sensor":
        return (local[hit] * t[hit, None]).astype(np.float32)
    return (pose[:3, 3] + world_dirs[hit] * t[hit, None]).astype(np.float32)


def start_pose(spec: SessionSpec) -> np.ndarray:
    return spec.action_space.pose(START)


ORIGIN = start_pose(make_spec())[:3, 3]


def new_session(spec: SessionSpec) -> SessionState:
    return SessionState("cloud", spec, torch.device("cpu"), STRATEGIES[spec.strategy], create_occupancy(spec.planner))


def first_hit(caster: RayCaster, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance from ORIGIN to each point, distance to the first surface along that ray)."""
    offsets = points - ORIGIN
    distance = np.linalg.norm(offsets, axis=1)
    t, _ = caster.cast(np.broadcast_to(ORIGIN, offsets.shape), offsets / distance[:, None])
    return distance, t


# ------------------------------------------------------------------ the request


def cloud_request(**changes) -> dict:
    body = {"seq": 0, "points": np.tile(np.float32([1.0, 2.0, 3.0]), (10, 1)), "pose": np.eye(4)}
    body.update(changes)
    return {k: v for k, v in body.items() if v is not None}


@pytest.mark.parametrize("changes, says", [
    ({"depth": np.ones((48, 64), np.float32)}, "exactly one of depth (an image) and points (a point cloud), got both"),
    ({"points": None}, "exactly one of depth (an image) and points (a point cloud), got neither"),
    ({"points": np.zeros((10, 4), np.float32)}, "points must be an [N, 3] array (x, y, z per row), got shape [10, 4]"),
    ({"points": np.zeros(30, np.float32)}, "got shape [30]"),
    ({"points": np.zeros((2, 5, 3), np.float32)}, "got shape [2, 5, 3]"),
    ({"points": np.zeros((10, 3), np.float64)}, "points dtype must be float32 (metres), got float64"),
    ({"points": np.array([[1, 2, 3], [np.nan, 0, 0], [0, np.inf, 0]], np.float32)},
     "points holds 2 rows with NaN or inf (the first is row 1)"),
    ({"points": np.array([[2e5, 0, 0]], np.float32)}, "beyond +-100000 m"),
    ({"depth_scale": 0.001}, "depth_scale applies to a depth image only, not to points"),
    ({"intrinsics": {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0, "width": 64, "height": 48}},
     "intrinsics applies to a depth image only"),
    ({"points_frame": "camera"}, "Input should be 'world' or 'sensor'"),
    ({"points": None, "depth": np.ones((48, 64), np.float32), "points_frame": "world"},
     "points_frame applies to points only"),
])
def test_a_bad_cloud_request_is_refused_as_invalid_argument(changes, says):
    with pytest.raises(ValidationError) as info:
        ObserveRequest.model_validate(cloud_request(**changes))
    body = validation_error_body(info.value, "observe request")
    assert body.code == ErrorCode.INVALID_ARGUMENT and says in body.message, body.message


def test_a_cloud_over_the_point_limit_is_resource_exhausted():
    too_many = np.zeros((MAX_CLOUD_POINTS + 1, 3), np.float32)
    with pytest.raises(ValidationError) as info:
        ObserveRequest.model_validate(cloud_request(points=too_many))
    body = validation_error_body(info.value, "observe request")
    assert body.code == ErrorCode.RESOURCE_EXHAUSTED
    assert f"point cloud of {MAX_CLOUD_POINTS + 1} points exceeds the limit of {MAX_CLOUD_POINTS}" in body.message


def test_an_empty_cloud_and_a_cloud_on_the_wire_are_accepted():
    assert ObserveRequest.model_validate(cloud_request(points=np.zeros((0, 3), np.float32))).points.shape == (0, 3)
    sent = ObserveRequest(**cloud_request(points_frame="sensor"))
    received = ObserveRequest.model_validate(unpack(pack(sent)))
    assert received.points_frame == "sensor" and np.array_equal(received.points, sent.points)
    assert received.depth is None


# ------------------------------------------------------------------ the cube of views


def test_the_cube_faces_are_rotations_that_cover_every_direction_once():
    assert all(abs(np.linalg.det(R) - 1.0) < 1e-12 and np.allclose(R.T @ R, np.eye(3)) for R in FACE_ROTATIONS)
    optical_axes = FACE_ROTATIONS[:, :, 2]
    assert np.array_equal(np.abs(optical_axes).sum(0), [2, 2, 2])  # +-X, +-Y, +-Z, one face each


def test_a_sensor_frame_cloud_gives_the_views_and_points_of_the_same_world_cloud(caster):
    pose = start_pose(make_spec())
    pose[:3, :3] = pose[:3, :3] @ trimesh.transformations.rotation_matrix(0.4, [0, 1, 0])[:3, :3]  # any heading
    world = cloud_frame(lidar_scan(caster, pose), pose, "world", RANGE)
    sensor = cloud_frame(lidar_scan(caster, pose, frame="sensor"), pose, "sensor", RANGE)
    assert len(world.points) == len(sensor.points) > 1000
    np.testing.assert_allclose(sensor.points, world.points, atol=1e-4)
    assert [v.intrinsics for v in sensor.views] == [v.intrinsics for v in world.views]
    for a, b in zip(world.views, sensor.views):
        np.testing.assert_allclose(a.T_wc, b.T_wc)
        differ = (a.depth - b.depth).abs() > 1e-3
        assert float(differ.float().mean()) < 0.03  # a point on a pixel border may round either way


@pytest.mark.parametrize("n_azimuth, elevations_deg, max_pixel_deg", [
    (360, np.linspace(-30.0, 30.0, 24), 3.0),  # 1 x 2.6-degree steps: pixels as coarse as the beam spacing
    (1024, np.linspace(-15.0, 15.0, 64), 1.0),  # a dense 64-beam fan: finer pixels
])
def test_the_faces_of_a_scan_have_no_holes_in_its_band_and_hold_the_nearest_returns(n_azimuth, elevations_deg,
                                                                                      max_pixel_deg):
    """Inside a room every ray returns: the faces' pixels within the fan's elevation band are all
    filled (the resolution follows the scan's density), and each holds the distance of its rays."""
    room = RayCaster(trimesh.creation.box(extents=(30.0, 24.0, 12.0)).apply_translation((2.0, 1.0, 3.0)))
    pose = start_pose(make_spec())
    cloud = cloud_frame(lidar_scan(room, pose, n_azimuth=n_azimuth, elevations_deg=elevations_deg), pose, "world", 40.0)
    assert len(cloud.views) == 4  # the fan never reaches the faces above and below
    band = 0.9 * float(np.max(elevations_deg))
    for view in cloud.views:
        side = view.intrinsics.width
        assert 90.0 / side <= max_pixel_deg
        depth = view.depth.numpy()
        rays = (pixel_rays(view.intrinsics).reshape(-1, 3) @ view.T_wc[:3, :3].T)
        elevation = np.degrees(np.arcsin(rays[:, 2] / np.linalg.norm(rays, axis=1))).reshape(side, side)
        in_band = np.abs(elevation) < band
        assert (depth[in_band] > 0).mean() > 0.98 and not (depth[np.abs(elevation) > band / 0.9 + 5.0] > 0).any()
        filled = depth > 0
        centres = depth_to_points(np.where(filled, depth, 0.0).astype(np.float32), view.intrinsics, view.T_wc)
        distance, hit = first_hit(room, centres)
        # A pixel's centre ray is not one of its returns: off by a pixel's footprint on the walls at most.
        assert np.median(np.abs(hit - distance) / distance) < math.radians(90.0 / side)


def test_points_beyond_the_range_carve_but_are_not_mapped(caster):
    """A lidar that reaches a wall 3 m beyond the session's range: no point joins the map, and the
    proxies along its rays are carved up to the range, not beyond."""
    short_range = 8.0
    spec = make_spec(sensor_range=short_range)
    session = new_session(spec)
    pose = start_pose(spec)
    # A wall 3 m beyond the range, straight ahead (rays within +-10 degrees).
    wall = trimesh.creation.box(extents=(0.2, 80.0, 80.0)).apply_translation((ORIGIN[0] + short_range + 3.0, 0, 0))
    points = lidar_scan(RayCaster(wall), pose, max_return=3.0 * short_range, n_azimuth=60,
                        elevations_deg=np.linspace(-10.0, 10.0, 9))
    points = points[np.abs(points[:, 1]) < 3.0]  # the part of the wall straight ahead
    reply = session.integrate(ObserveRequest(seq=0, points=points, pose=pose))
    assert reply.integrated and reply.n_valid_pixels == 0 and reply.n_map_points == 0
    proxies = session.proxies
    positions = proxies.positions.numpy()
    offsets = positions - ORIGIN
    distance = np.linalg.norm(offsets, axis=1)
    ahead = (np.abs(offsets[:, 1]) < 0.5) & (np.abs(offsets[:, 2]) < 0.5) & (offsets[:, 0] > 1.0)
    carved = proxies.carved.numpy()
    assert carved[ahead & (distance < short_range - 1.0)].mean() > 0.9
    assert ahead[distance > short_range + 0.5].sum() > 5 and not carved[ahead & (distance > short_range + 0.5)].any()


# ------------------------------------------------------------------ integration into a session


def test_a_scan_maps_its_points_and_carves_along_its_rays(caster):
    spec = make_spec()
    session = new_session(spec)
    pose = start_pose(spec)
    points = lidar_scan(caster, pose)
    reply = session.integrate(ObserveRequest(seq=0, points=points, pose=pose))
    assert reply.integrated and reply.n_frames == 1 and 1000 < reply.n_map_points <= len(points)
    assert reply.n_valid_pixels == int((np.linalg.norm(points - ORIGIN, axis=1) <= RANGE).sum())

    proxies = session.proxies
    positions = proxies.positions.numpy().astype(np.float64)
    distance, hit = first_hit(caster, positions)
    offsets = positions - ORIGIN
    elevation = np.degrees(np.arcsin(offsets[:, 2] / np.maximum(distance, 1e-9)))
    in_fan = (np.abs(elevation) < 28.0) & (distance > 1.0) & (distance < RANGE - 1.0)
    margin = 2.0 * proxies.spacing
    free = in_fan & np.isfinite(hit) & (hit > distance + margin)  # its ray returns from beyond it
    hidden = in_fan & (hit < distance - margin)  # a surface stands between the sensor and the proxy
    assert free.sum() > 500 and hidden.sum() > 100
    carved, seen = proxies.carved.numpy(), proxies.ever_in_view.numpy()
    assert seen[free].mean() > 0.95 and carved[free].mean() > 0.9
    assert carved[hidden].mean() < 0.02
    # Nothing above or below the fan is in view: a lidar sees only where its rays go.
    assert not seen[(np.abs(elevation) > 50.0) & (distance < RANGE - 1.0)].any()


def test_a_repeated_seq_of_a_cloud_is_acknowledged_not_integrated_again(caster):
    spec = make_spec()
    session = new_session(spec)
    pose = start_pose(spec)
    request = ObserveRequest(seq=4, points=lidar_scan(caster, pose), pose=pose)
    first = session.integrate(request)
    frustum_counts = session.proxies.n_in_frustum.clone()
    again = session.integrate(request)
    assert first.integrated and not again.integrated and again.n_frames == 1
    assert torch.equal(session.proxies.n_in_frustum, frustum_counts)


def test_an_empty_scan_is_a_frame_that_carves_nothing():
    """A lidar that got no return (all sky) still reports where it was: the pose joins the history,
    no proxy is seen (no ray returned, so nothing is known free)."""
    spec = make_spec()
    session = new_session(spec)
    reply = session.integrate(ObserveRequest(seq=0, points=np.zeros((0, 3), np.float32), pose=start_pose(spec)))
    assert reply.integrated and reply.n_frames == 1 and reply.n_map_points == 0 and reply.n_valid_pixels == 0
    assert not bool(session.proxies.ever_in_view.any())


@pytest.mark.parametrize("occupancy", ["geometric", "shell_fill", "learned"])
def test_every_occupancy_model_predicts_and_plans_from_clouds(caster, occupancy):
    spec = make_spec(occupancy, density=0.25)
    session = new_session(spec)
    pose = start_pose(spec)
    for seq in range(2):
        session.integrate(ObserveRequest(seq=seq, points=lidar_scan(caster, pose), pose=pose))
        result = session.plan(spec.params)
        assert result.status == PlanStatus.OK and len(result.poses) > 0
        pose = result.poses[0]
    occupancy_now = session.occupancy.predict(session.proxies)
    assert occupancy_now.shape == (len(session.proxies),)
    assert bool(((occupancy_now >= 0) & (occupancy_now <= 1)).all())
    assert bool((occupancy_now[session.proxies.carved] == 0).all())
    assert bool((occupancy_now > 0.5).any())  # the scanned surfaces give Imagined Gaussians


# ------------------------------------------------------------------ the memory budget


def test_a_cloud_the_budget_cannot_hold_is_refused_and_a_small_one_is_integrated(caster):
    """The daemon sizes a cloud's working set by its point count (``estimate_frame``): with 300 MB
    free beyond the session's reservation a scan goes in, a 4M-point cloud (~2 GB estimated) is
    ``resource_exhausted`` with the figures, and the session is untouched."""
    spec = make_spec()
    budget = process_rss_bytes() + estimate_session(spec).total + 300 * 2**20
    dispatcher = Dispatcher("inproc", "cpu", memory_budget=budget)
    ok, raw = dispatcher.handle(procedure_key("inproc", "create_session"), pack(CreateSessionRequest(spec=spec)))
    assert ok, unpack(raw)
    created = unpack(raw)
    key = session_key("inproc", created["session_id"], "observe")
    pose = start_pose(spec)
    assert estimate_frame(spec, ObserveRequest(seq=0, points=np.ones((10, 3), np.float32), pose=pose)) < \
        estimate_frame(spec, ObserveRequest(seq=0, points=np.ones((10**6, 3), np.float32), pose=pose))
    huge = ObserveRequest(token=created["token"], seq=0, points=np.ones((MAX_CLOUD_POINTS, 3), np.float32), pose=pose)
    ok, raw = dispatcher.handle(key, pack(huge))
    body = unpack(raw)
    assert not ok and body["code"] == "resource_exhausted" and "this frame would need about" in body["message"]
    assert body["details"]["estimate_bytes"] == estimate_frame(spec, huge)
    scan = ObserveRequest(token=created["token"], seq=0, points=lidar_scan(caster, pose), pose=pose)
    ok, raw = dispatcher.handle(key, pack(scan))
    assert ok and unpack(raw)["integrated"] and unpack(raw)["n_frames"] == 1


# ------------------------------------------------------------------ the journal


def test_a_journaled_cloud_session_restores_exactly(caster, tmp_path):
    spec = make_spec("learned", density=0.25)
    live = new_session(spec)
    header = {"session_id": live.session_id, "token": "t0ken", "spec": spec.model_dump(mode="json"),
              "created_at": live.created_at}
    journal = JournalStore(tmp_path, snapshot_every=1000).create(live.session_id, header)
    pose = start_pose(spec)
    for seq, frame in enumerate(["world", "sensor", "world"]):
        payload = pack(ObserveRequest(seq=seq, points=lidar_scan(caster, pose, frame=frame), pose=pose,
                                      points_frame=frame))
        live.integrate(ObserveRequest.model_validate(unpack(payload)))
        journal.observe(payload)
        outcome = live.strategy(live.view(), spec.params, False)
        live.apply(outcome.update)
        journal.plan(outcome.update, f"req-{seq}", pack(outcome.result))
        pose = outcome.result.poses[0]
    journal.detach()
    want = copy.deepcopy(live.state_dict())

    (recovered,) = JournalStore(tmp_path).recover()

    def build(header: dict) -> SessionState:
        restored_spec = SessionSpec.model_validate(header["spec"])
        return SessionState(header["session_id"], restored_spec, torch.device("cpu"),
                            STRATEGIES[restored_spec.strategy], create_occupancy(restored_spec.planner))

    session, last = restore(recovered, build)
    assert last[0] == "req-2" and session.n_frames == 3 and session.last_seq == 2
    assert_same_state(session.state_dict(), want)
    next_request = ObserveRequest(seq=3, points=lidar_scan(caster, pose), pose=pose)
    live.integrate(next_request)
    session.integrate(next_request)
    a, b = live.plan(spec.params), session.plan(spec.params)
    assert a.actions == b.actions and a.gains == b.gains


def assert_same_state(a, b, path: str = "state") -> None:
    """Exact equality of two state dicts (tensors bit for bit), the map's rebuilt-on-demand cache aside."""
    if path == "state.map.thinned_voxels":
        return
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, path
        assert torch.equal(a.nan_to_num(), b.nan_to_num()) and torch.equal(a.isnan(), b.isnan()), path
    elif isinstance(a, dict):
        assert set(a) == set(b), path
        for key in a:
            assert_same_state(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


# ------------------------------------------------------------------ over real Zenoh


def raw_call(zenoh_session, key: str, payload: bytes) -> tuple[bool, dict]:
    for reply in zenoh_session.get(key, payload=payload, encoding=ENCODING, timeout=10.0):
        if reply.ok is not None:
            return True, unpack(reply.ok.payload.to_bytes())
        return False, unpack(reply.err.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


def test_a_point_cloud_session_plans_over_zenoh(client, caster):
    spec = make_spec()
    with client.create_session(spec) as session:
        pose = start_pose(spec)
        n_map_points = 0
        for step in range(3):
            frame = "sensor" if step == 1 else "world"
            reply = session.observe_points(lidar_scan(caster, pose, frame=frame).astype(np.float64), pose,
                                           frame=frame, timeout=30.0)
            assert reply.integrated and reply.n_frames == step + 1 and reply.n_map_points > n_map_points
            n_map_points = reply.n_map_points
            plan = session.plan(timeout=60.0)
            assert plan.status == PlanStatus.OK and len(plan.actions) > 0 and len(plan.poses) == len(plan.actions)
            pose = plan.poses[0]
        state = session.state()
        assert state.n_frames == 3 and state.n_map_points == n_map_points


def test_a_bad_cloud_is_refused_locally_and_by_the_daemon(client, caster):
    spec = make_spec()
    with client.create_session(spec) as session:
        bad = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0]], np.float32)
        with pytest.raises(InvalidArgument, match="NaN or inf"):
            session.observe_points(bad, start_pose(spec))
        key = session_key(client.planner, session.id, "observe")
        both = {"protocol_version": PROTOCOL_VERSION, "token": session.token, "seq": 0, "pose": np.eye(4),
                "points": np.zeros((4, 3), np.float32), "depth": np.ones((48, 64), np.float32)}
        ok, body = raw_call(client.zenoh_session, key, pack(both))
        assert not ok and body["code"] == "invalid_argument" and "got both" in body["message"]
        ok, body = raw_call(client.zenoh_session, key, pack({**both, "depth": None, "points": bad}))
        assert not ok and body["code"] == "invalid_argument" and "NaN or inf" in body["message"]
        reply = session.observe_points(lidar_scan(caster, start_pose(spec)), start_pose(spec), seq=0, timeout=30.0)
        assert reply.integrated and reply.n_frames == 1  # the refusals changed nothing
