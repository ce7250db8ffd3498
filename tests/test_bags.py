"""ROS 2 bags in and out (issue 15 §3): the simulator writes an episode as a bag, bag2session replays it.

Real parts throughout: rosbags writes and reads real MCAP bags, the episode and the replay talk to the
real daemon over Zenoh on loopback, the simulator ray-casts a small tower scene with Embree.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest
import trimesh

from magician.client import frames
from magician.schemas import MoveReport
from magician.simulator import bags, cli
from magician.simulator.bag_reader import BagFrame, BagReader, SkippedFrame, read_plans
from magician.simulator.bag_session import drive_session
from magician.simulator.bag_writer import BagWriter

STEPS = 10
PLANNER_ARGS = ("--strategy", "magician", "--seed", "0", "--horizon", "5", "--beam-width", "4")
"""The episode's and the replay's session: the paper's planner, a shorter look-ahead to keep the test fast."""


@pytest.fixture(scope="module")
def tower(tmp_path_factory):
    """A tower on an open ground quad, as a mesh file, and its scene spec as ``magician-sim spec -o`` writes it."""
    folder = tmp_path_factory.mktemp("tower")
    body = trimesh.creation.box(extents=(6.0, 6.0, 12.0))
    body.apply_translation((0.0, 0.0, 6.0))
    ground = trimesh.Trimesh(vertices=[[-20, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]], faces=[[0, 1, 2], [0, 2, 3]])
    mesh_path = folder / "tower.obj"
    trimesh.util.concatenate([body, ground]).export(mesh_path)
    spec_path = folder / "tower.spec.json"
    assert cli.main(["spec", str(mesh_path), "-o", str(spec_path)]) == 0
    # Edited as a user would: a coarser grid makes the ground truth (one render per grid pose) 6x
    # cheaper; the start looks at the tower from the -X side, level.
    spec = json.loads(spec_path.read_text())
    spec.update(nx=5, ny=5, nz=2, start_indices=[[0, 2, 1, 2, 0]])
    spec_path.write_text(json.dumps(spec))
    return mesh_path, spec_path


@pytest.fixture(scope="module")
def recorded(daemon, tower, tmp_path_factory):
    """A 10-step magician episode run by ``magician-sim run --bag`` (in this process, over Zenoh to
    the test daemon): the bag and the episode's result."""
    mesh_path, spec_path = tower
    out = tmp_path_factory.mktemp("episode")
    bag = out / "episode_bag"
    assert cli.main(["run", "--scene", str(mesh_path), "--spec", str(spec_path), "--steps", str(STEPS), *PLANNER_ARGS,
                     "--bag", str(bag), "--out", str(out / "run"), "--connect", daemon.endpoint,
                     "--planner", daemon.planner, "--no-progress", "--cache-dir", str(out / "cache")]) == 0
    return bag, json.loads((out / "run" / "result.json").read_text())


def test_a_bag_written_by_the_simulator_replays_to_the_same_plans(daemon, tower, recorded, tmp_path, capsys):
    """The issue's round trip: the bag's frames drive a new session (same spec, seed, strategy) over
    real Zenoh, and it plans what the episode planned."""
    _, spec_path = tower
    bag, result = recorded
    out = tmp_path / "plans.json"
    capsys.readouterr()
    assert cli.main(["bag2session", str(bag), "--spec", str(spec_path), *PLANNER_ARGS, "--json", str(out),
                     "--connect", daemon.endpoint, "--planner", daemon.planner]) == 0
    stdout = capsys.readouterr().out
    replayed = json.loads(out.read_text())["plans"]
    in_bag = read_plans(bag)
    assert len(in_bag) == len(result["plan_statuses"]) == STEPS
    assert len(replayed) == STEPS + 1  # one more: the episode asks no plan after its last frame
    assert [p["status"] for p in replayed[:STEPS]] == result["plan_statuses"]
    for k, (new, old) in enumerate(zip(replayed, in_bag)):
        assert new["frame"] == old["frame"] == k
        assert new["actions"] == old["actions"], f"plan {k}"
        np.testing.assert_allclose(np.asarray(new["poses"]), old["poses"], atol=1e-9, err_msg=f"plan {k}")
        np.testing.assert_allclose(new["gains"], old["gains"], rtol=1e-9)
    # The episode executed each plan's first move.
    assert [p["actions"][0] for p in replayed[:STEPS]] == [a.removeprefix("refused:") for a in result["actions"]]
    assert f"frame    0 t=    1.000 s  plan   0  {replayed[0]['status']:<12} first {replayed[0]['actions'][0]}" in stdout
    assert f"{STEPS + 1} plans, {STEPS + 1} frames observed, 0 skipped" in stdout


def test_the_bag_holds_the_episode_s_frames_and_poses_in_ros_conventions(recorded):
    bag, result = recorded
    with BagReader(bag, pose_topic=bags.POSE_TOPIC) as reader:
        got = list(reader.frames())
        topics = reader.topics
    assert all(isinstance(f, BagFrame) for f in got) and len(got) == STEPS + 1
    assert [f.stamp_ns for f in got] == [bags.stamp_ns(k) for k in range(STEPS + 1)]
    np.testing.assert_allclose(np.array([f.pose for f in got]), np.asarray(result["poses"]), atol=1e-12)
    assert got[0].depth.dtype == np.float32 and got[0].depth_scale is None
    assert np.isposinf(got[0].depth).any() and (got[0].depth[np.isfinite(got[0].depth)] > 0).all()
    assert got[0].last_move is None and all(f.last_move.outcome in ("made", "refused") for f in got[1:])
    assert topics[bags.PATH_TOPIC] == "nav_msgs/msg/Path" and topics[bags.TF_STATIC_TOPIC] == "tf2_msgs/msg/TFMessage"


def test_the_tf_chain_with_a_static_mount_gives_the_poses_of_pose_stamped(recorded):
    """map -> camera_link on /tf, camera_link -> camera_optical_frame on /tf_static: chained at each
    image stamp, the same optical pose as /camera/pose; read at camera_link, body axes convert to it."""
    bag, _ = recorded
    with BagReader(bag, pose_topic=bags.POSE_TOPIC) as reader:
        stamped = [f.pose for f in reader.frames()]
    with BagReader(bag, tf=True) as reader:
        chained = [f.pose for f in reader.frames()]
        assert set(reader.tf_tree.static) == {bags.OPTICAL_FRAME}
    with BagReader(bag, tf=True, camera_frame=bags.BODY_FRAME, pose_frame="body") as reader:
        body = [f.pose for f in reader.frames()]
    with BagReader(bag, tf=True, camera_frame=bags.BODY_FRAME, pose_frame="optical") as reader:
        body_read_as_optical = [f.pose for f in reader.frames()]
    np.testing.assert_allclose(chained, stamped, atol=1e-12)
    np.testing.assert_allclose(body, stamped, atol=1e-12)
    assert not np.allclose(body_read_as_optical, stamped, atol=1e-3), "the body frame's axes differ: the flag matters"


def _write_wall_frames(path, spec, frame, encoding="32FC1", n=3, pose_stamps=None):
    """``n`` frames of the fixture's wall, the camera stepping along +Y; pose ``k`` stamped
    ``pose_stamps[k]`` (default: as its image)."""
    depth, pose = frame(spec)
    depth = depth.copy()
    depth[0, :4] = np.inf  # nothing within range
    depth[1, :4] = 70.0  # beyond what 16UC1 holds
    poses = []
    with BagWriter(path, depth_encoding=encoding) as writer:
        for k in range(n):
            T = pose.copy()
            T[1, 3] += 0.5 * k
            poses.append(T)
            ns = bags.stamp_ns(k)
            writer.write_depth(ns, depth)
            writer.write_camera_info(ns, spec.sensor_intrinsics)
            writer.write_pose(ns if pose_stamps is None else pose_stamps[k], T)
    return depth, poses


def test_16uc1_depth_reaches_the_planner_in_millimetres(client, small_spec, frame, tmp_path):
    spec = small_spec(strategy="greedy", seed=0)
    depth, _ = _write_wall_frames(tmp_path / "mm", spec, frame, encoding="16UC1")
    _write_wall_frames(tmp_path / "m", spec, frame, encoding="32FC1")
    with BagReader(tmp_path / "mm", pose_topic=bags.POSE_TOPIC) as reader:
        first = next(reader.frames())
    assert first.depth.dtype == np.uint16 and first.depth_scale == bags.DEPTH_SCALE_16UC1
    assert (first.depth[2:] == 5000).all() and (first.depth[:2, :4] == 0).all(), "5 m -> 5000 mm; inf and 70 m -> 0"
    results = {}
    for name in ("mm", "m"):
        with client.create_session(spec) as session, BagReader(tmp_path / name, pose_topic=bags.POSE_TOPIC) as reader:
            replay = drive_session(session, reader, last=True, on_plan=lambda line: None)
            results[name] = (session.state().n_map_points, replay.plans[-1]["actions"])
    assert results["mm"][0] > 0
    assert results["mm"] == results["m"], "the wall at 5 m is the same map in millimetres as in metres"


def test_a_frame_without_a_pose_within_max_dt_is_skipped_and_said_so(tmp_path, small_spec, frame):
    spec = small_spec()
    stamps = [bags.stamp_ns(0), bags.stamp_ns(1), bags.stamp_ns(2) + 300_000_000, bags.stamp_ns(3)]
    _, poses = _write_wall_frames(tmp_path / "bag", spec, frame, n=4, pose_stamps=stamps)
    with BagReader(tmp_path / "bag", pose_topic=bags.POSE_TOPIC, max_dt=0.05) as reader:
        got = list(reader.frames())
    assert [type(f) for f in got] == [BagFrame, BagFrame, SkippedFrame, BagFrame]
    assert got[2].index == 2 and "nearest sample 0.100 s away (max-dt 0.050 s)" in got[2].reason
    np.testing.assert_allclose(got[3].pose, poses[3])
    # Within a wider tolerance the pose is interpolated between its neighbours at 1.1 s and 1.3 s.
    with BagReader(tmp_path / "bag", pose_topic=bags.POSE_TOPIC, max_dt=0.15) as reader:
        got = list(reader.frames())
    assert all(isinstance(f, BagFrame) for f in got)
    np.testing.assert_allclose(got[2].pose[:3, 3], (poses[1][:3, 3] + poses[3][:3, 3]) / 2, atol=1e-12)


def test_a_missing_topic_is_an_error_that_lists_the_bag_s_topics(tmp_path, small_spec, frame, capsys):
    _write_wall_frames(tmp_path / "bag", small_spec(), frame)
    with pytest.raises(bags.BagError, match="no topic '/camera/depth/image_rect'") as info:
        with BagReader(tmp_path / "bag", depth_topic="/camera/depth/image_rect", pose_topic=bags.POSE_TOPIC):
            pass
    assert "/camera/depth/image (sensor_msgs/msg/Image)" in str(info.value)
    assert "/camera/pose (geometry_msgs/msg/PoseStamped)" in str(info.value)
    # The command says the same and exits 2, before it looks for a daemon.
    spec_path = tmp_path / "scene.json"
    rc = cli.main(["bag2session", str(tmp_path / "bag"), "--tf", "--spec", str(_scene_spec(spec_path)),
                   "--connect", "tcp/127.0.0.1:1", "--wait", "0.1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no topic '/tf'" in err and "/camera/depth/camera_info (sensor_msgs/msg/CameraInfo)" in err
    assert "/tf_static" not in err, "the bag lists only the topics it holds"


def _scene_spec(path):
    from magician.simulator.scenes import SceneSpec
    from magician.schemas import Box

    SceneSpec(name="box", bounds=Box(min=(-10, -10, 0), max=(10, 10, 20)), camera_box=Box(min=(-10, -10, 0), max=(10, 10, 20)),
              nx=5, ny=5, nz=3, start_indices=[[2, 2, 1, 2, 0]], coverage_epsilon=0.2, sensor_range=30.0,
              gt_voxel_size=0.1).save(path)
    return path


def test_run_bag_refuses_an_existing_folder_before_any_work(tmp_path):
    (tmp_path / "taken").mkdir()
    with pytest.raises(SystemExit, match="exists already"):
        cli.main(["run", "--bag", str(tmp_path / "taken"), "--scene", "no-such-scene"])


def test_move_reports_and_plans_travel_as_json_strings(tmp_path, small_spec, frame):
    """What ROS messages cannot hold (the move report, the plan's actions) is in std_msgs/String JSON."""
    spec = small_spec()
    depth, pose = frame(spec)
    report = MoveReport(outcome="refused", target=[1.0, 2.0, 3.0], travelled=0.25)
    with BagWriter(tmp_path / "bag", storage="sqlite3") as writer:
        writer.on_frame(0, depth, pose, pose, spec.sensor_intrinsics, 0.0, None)
        writer.on_frame(1, depth, pose, pose, spec.sensor_intrinsics, 0.0, report)
    with BagReader(tmp_path / "bag", tf=True) as reader:
        got = list(reader.frames())
    assert got[0].last_move is None and got[1].last_move == report
    np.testing.assert_allclose(got[1].pose, pose, atol=1e-12)
    assert np.allclose(frames.to_ros(pose) @ bags.optical_in_body(), pose)


def test_a_tf_lookup_goes_through_the_common_ancestor():
    """The world need not be the tree's root: odom -> camera through map (odom's parent)."""
    from magician.simulator.bag_reader import TfTree

    typestore = bags.require_rosbags()
    rng = np.random.default_rng(0)

    def rigid():
        q = rng.normal(size=4)
        return frames.pose_from_position_quaternion(rng.normal(size=3), q, order="wxyz")

    T_map_odom, T_map_cam = rigid(), rigid()
    tree = TfTree()
    for parent, child, T, static in (("map", "odom", T_map_odom, True), ("map", "cam", T_map_cam, False)):
        msg = typestore.types["tf2_msgs/msg/TFMessage"](transforms=[typestore.types["geometry_msgs/msg/TransformStamped"](
            header=bags.header(typestore, bags.START_NS, parent), child_frame_id=child,
            transform=bags.transform_msg(typestore, T))])
        tree.add(msg, static=static)
    T, why = tree.lookup("odom", "cam", bags.START_NS, max_dt_ns=0)
    np.testing.assert_allclose(T, frames.rigid_inverse(T_map_odom) @ T_map_cam, atol=1e-12)
    T, why = tree.lookup("elsewhere", "cam", bags.START_NS, max_dt_ns=0)
    assert T is None and "no TF chain from 'cam' to 'elsewhere'" in why


def test_without_rosbags_the_error_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rosbags", None)  # as if it were not installed: importing it fails
    with pytest.raises(bags.RosbagsMissing, match=r"pip install 'magician\[ros\]'"):
        BagWriter(tmp_path / "bag")
    with pytest.raises(SystemExit, match="needs the optional package rosbags"):
        cli.main(["run", "--bag", str(tmp_path / "bag"), "--scene", "no-such-scene"])
    assert not (tmp_path / "bag").exists()


def test_the_ros2_node_example_turns_ros_messages_into_plans(client, small_spec, frame, tmp_path):
    """examples/ros2_node.py cannot run without ROS, but its logic takes any objects with the ROS
    messages' fields: rosbags' messages, read from a bag, go through it to a real plan."""
    import importlib.util

    from rosbags.highlevel import AnyReader

    path = os.path.join(os.path.dirname(__file__), "..", "examples", "ros2_node.py")
    loaded = importlib.util.spec_from_file_location("ros2_node_example", path)
    example = importlib.util.module_from_spec(loaded)
    loaded.loader.exec_module(example)
    assert "rclpy" not in sys.modules, "the example imports ROS only inside main()"

    spec = small_spec(strategy="greedy")
    depth, poses = _write_wall_frames(tmp_path / "bag", spec, frame, encoding="16UC1", n=2)
    with AnyReader([tmp_path / "bag"], default_typestore=bags.require_rosbags()) as reader:
        by_topic: dict[str, list] = {}
        for connection, _, raw in reader.messages():
            by_topic.setdefault(connection.topic, []).append(reader.deserialize(raw, connection.msgtype))
    with BagReader(tmp_path / "bag", pose_topic=bags.POSE_TOPIC) as reader:
        expected = list(reader.frames())
    bridge = example.PlannerBridge(client, spec, plan_every=2)
    plans = []
    for k, msgs in enumerate(zip(by_topic[bags.DEPTH_TOPIC], by_topic[bags.CAMERA_INFO_TOPIC], by_topic[bags.POSE_TOPIC])):
        got_depth, scale = example.depth_from_image(msgs[0])
        assert scale == expected[k].depth_scale and np.array_equal(got_depth, expected[k].depth)
        assert example.intrinsics_from_camera_info(msgs[1]) == expected[k].intrinsics == spec.sensor_intrinsics
        np.testing.assert_allclose(example.pose_from_msg(msgs[2].pose), poses[k], atol=1e-12)
        plans.append(bridge.on_frame(*msgs))
    bridge.close()
    assert plans[0] is None and plans[1] is not None, "plan_every=2: a plan after the second frame"
    assert plans[1].poses.shape == (len(plans[1].actions), 4, 4) and len(plans[1].actions) >= 1
