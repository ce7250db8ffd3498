"""``magician-sim bag2session``: a ROS bag's posed depth frames, fed to a planner session, plans printed.

The session needs what a bag does not hold: the bounds to map and the robot's action space. They
come from a scene spec (``--spec FILE``, as ``magician-sim spec -o`` writes it, or ``--scene NAME``);
the sensor's intrinsics come from the bag's CameraInfo. The frames (:class:`~.bag_reader.BagReader`)
go to ``session.observe`` in stamp order, and a plan is asked after every ``--every`` frames or only
after the last (``--last``). A bag written by ``magician-sim run --bag`` replays to the plans of its
episode, given the same spec, strategy, seed and planner options.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from magician.schemas import DEFAULT_ENDPOINT, OCCUPANCY_MODELS, STRATEGY_NAMES, Intrinsics, PlanResult, SessionSpec

from . import bags


def add_bag2session_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", metavar="BAG", help="ROS 2 bag folder (sqlite3 or mcap) or ROS 1 .bag file")
    topics = parser.add_argument_group("topics and frames")
    topics.add_argument("--depth-topic", default=bags.DEPTH_TOPIC,
                        help="sensor_msgs/Image, 32FC1 metres or 16UC1 millimetres (default: %(default)s)")
    topics.add_argument("--camera-info-topic", default=None,
                        help="sensor_msgs/CameraInfo (default: camera_info beside the depth topic)")
    topics.add_argument("--pose-topic", default=None,
                        help=f"geometry_msgs/PoseStamped (or Odometry) of the camera in the world frame "
                        f"(default without --tf: {bags.POSE_TOPIC})")
    topics.add_argument("--tf", action="store_true", help="chain /tf and /tf_static from the image's frame to the world frame instead")
    topics.add_argument("--world-frame", default=bags.WORLD_FRAME, help="the world frame of the poses (default: %(default)s)")
    topics.add_argument("--camera-frame", default=None, help="with --tf: the camera's TF frame (default: each image's frame_id)")
    topics.add_argument("--pose-frame", choices=("optical", "body"), default="optical",
                        help="axes of the pose read: optical (*_optical_frame: x right, y down, z forward; the planner's) "
                        "or body (camera_link: x forward, y left, z up) (default: %(default)s)")
    topics.add_argument("--max-dt", type=float, default=0.05,
                        help="seconds a pose may be from its image; frames without one are skipped (default: %(default)s)")
    topics.add_argument("--move-topic", default=None,
                        help=f"move reports as JSON std_msgs/String (default: {bags.MOVE_TOPIC} when the bag has it)")
    session = parser.add_argument_group("the session")
    session.add_argument("--spec", default=None, help="scene spec JSON (magician-sim spec -o): bounds, action space, sensor range")
    session.add_argument("--scene", default=None, help="or a scene (built-in name, mesh file, MACARONS folder) whose spec to use")
    session.add_argument("--up-axis", choices=("z", "y"), default="z", help="up axis of a --scene mesh file (default: %(default)s)")
    session.add_argument("--strategy", default="magician", choices=STRATEGY_NAMES, help="planner strategy (default: %(default)s)")
    session.add_argument("--seed", type=int, default=0, help="seed of the scene and of the session (default: %(default)s)")
    session.add_argument("--horizon", type=int, default=None, help="plan look-ahead N_d (default: the planner's)")
    session.add_argument("--beam-width", type=int, default=None, help="beam width N_b (default: the planner's)")
    session.add_argument("--execute-steps", type=int, default=None, help="moves executed per plan N_f (default: 1)")
    session.add_argument("--occupancy", default=None, choices=OCCUPANCY_MODELS, help="occupancy model (default: the planner's)")
    out = parser.add_argument_group("plans")
    when = out.add_mutually_exclusive_group()
    when.add_argument("--every", type=int, default=1, metavar="N", help="plan after every N-th frame (default: %(default)s)")
    when.add_argument("--last", action="store_true", help="plan only after the last frame")
    out.add_argument("--json", default=None, metavar="FILE", help="also write the plans to this JSON file")
    out.add_argument("--plan-timeout", type=float, default=120.0, help="seconds to wait for one plan (default: %(default)s)")
    parser.add_argument("--connect", default=DEFAULT_ENDPOINT, help="daemon endpoint (default: %(default)s)")
    parser.add_argument("--planner", default="default", help="planner name of the daemon (default: %(default)s)")
    parser.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the daemon (default: %(default)s)")
    parser.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))


@dataclass
class _Sensor:
    intrinsics: Intrinsics


def session_spec_from(scene_spec, name: str, config, intrinsics: Intrinsics) -> SessionSpec:
    """The session an episode of ``config`` on this scene spec opens, with the bag camera's ``intrinsics``."""
    from .episode import session_spec_for
    from .scenes import Scene

    # session_spec_for reads only the scene's name and spec and the sensor's intrinsics: the very
    # session the episode opened, without its mesh or ray caster.
    return session_spec_for(Scene(name=name, mesh=None, spec=scene_spec, hash=""), config, _Sensor(intrinsics))


def plan_record(frame, plan: PlanResult) -> dict:
    return {"frame": frame.index, "stamp_ns": frame.stamp_ns, "plan_index": plan.plan_index, "status": plan.status.value,
            "reason": plan.reason, "actions": list(plan.actions), "gains": [float(g) for g in plan.gains],
            "poses": np.asarray(plan.poses).tolist()}


def plan_line(frame, plan: PlanResult) -> str:
    """One readable line: which frame, the status, the first action and its gain."""
    first = f"first {plan.actions[0]} gain {plan.gains[0]:.1f}" if plan.actions else "no move"
    return (f"frame {frame.index:4d} t={frame.stamp_ns / 1e9:9.3f} s  plan {plan.plan_index:3d}  {plan.status.value:<12} "
            f"{first}  (total {plan.total_gain:.1f} over {len(plan.actions)} moves)")


@dataclass
class Replay:
    """What :func:`drive_session` did: the plans (:func:`plan_record`), frames observed and skipped."""

    plans: list[dict]
    observed: int
    skipped: int


def drive_session(session, reader, every: int = 1, last: bool = False, plan_timeout: float = 120.0,
                  on_plan: Callable[[str], None] = print, on_skip: Callable[[str], None] = print) -> Replay:
    """Observe every frame of ``reader`` (a :class:`~.bag_reader.BagReader`) in ``session``; plan after
    every ``every`` frames, or after the last only. A frame without a pose is skipped and said so."""
    from .bag_reader import SkippedFrame

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    replay, previous = Replay(plans=[], observed=0, skipped=0), None
    for item in reader.frames():
        if isinstance(item, SkippedFrame):
            replay.skipped += 1
            on_skip(f"skipped frame {item.index} at {item.stamp_ns / 1e9:.3f} s: {item.reason}")
            continue
        session.observe(item.depth, item.pose, intrinsics=item.intrinsics, depth_scale=item.depth_scale,
                        last_move=item.last_move, timestamp=item.stamp_ns / 1e9)
        replay.observed += 1
        previous = item
        if not last and replay.observed % every == 0:
            replay.plans.append(_plan(session, item, plan_timeout, on_plan))
    if replay.observed == 0:
        raise bags.BagError(f"{reader.path}: none of the {replay.skipped} depth frames has a camera pose")
    if last:
        replay.plans.append(_plan(session, previous, plan_timeout, on_plan))
    return replay


def _plan(session, frame, timeout: float, on_plan) -> dict:
    plan = session.plan(timeout=timeout)
    on_plan(plan_line(frame, plan))
    return plan_record(frame, plan)


def _scene_spec(args):
    from .scenes import SceneSpec

    if args.spec is not None:
        spec = SceneSpec.load(args.spec)
        return spec, spec.name
    if args.scene is None:
        raise SystemExit("magician-sim bag2session: the session needs the scene's bounds and action space: "
                         "pass --spec FILE (magician-sim spec -o FILE) or --scene NAME")
    from .scenes import load_scene

    scene = load_scene(args.scene, up_axis=args.up_axis, seed=args.seed)
    return scene.spec, scene.name


def _reader(args):
    from .bag_reader import BagReader

    pose_topic = args.pose_topic or (None if args.tf else bags.POSE_TOPIC)
    return BagReader(args.bag, depth_topic=args.depth_topic, pose_topic=pose_topic, tf=args.tf,
                     camera_info_topic=args.camera_info_topic, world_frame=args.world_frame,
                     camera_frame=args.camera_frame, pose_frame=args.pose_frame, max_dt=args.max_dt,
                     move_topic=args.move_topic)


def bag2session(args) -> int:
    """``magician-sim bag2session``: 0 on success, 1 when the planner fails, 2 for a bad bag or argument."""
    from magician.client import PlannerClient, PlannerError
    from magician.schemas.keys import check_name

    from .episode import EpisodeConfig

    check_name(args.planner)
    config = EpisodeConfig(strategy=args.strategy, seed=args.seed, horizon=args.horizon, beam_width=args.beam_width,
                           execute_steps=args.execute_steps, occupancy=args.occupancy)
    try:
        scene_spec, name = _scene_spec(args)
        with _reader(args) as reader:
            spec = session_spec_from(scene_spec, name, config, reader.first_intrinsics)
            with PlannerClient(connect=args.connect, planner=args.planner) as client:
                client.wait_until_ready(timeout=args.wait)
                with client.create_session(spec) as session:
                    replay = drive_session(session, reader, every=args.every, last=args.last,
                                                   plan_timeout=args.plan_timeout,
                                                   on_skip=lambda line: print(line, file=sys.stderr))
    except (bags.BagError, bags.RosbagsMissing, FileNotFoundError, ValueError) as exc:
        print(f"magician-sim bag2session: {exc}", file=sys.stderr)
        return 2
    except PlannerError as exc:
        print(f"magician-sim bag2session: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(f"{len(replay.plans)} plans, {replay.observed} frames observed, {replay.skipped} skipped")
    if args.json:
        Path(args.json).write_text(json.dumps({"bag": str(args.bag), "observed": replay.observed,
                                               "skipped": replay.skipped, "plans": replay.plans}, indent=1))
        print(f"wrote {args.json}")
    return 0


def bag_observers(path: Optional[str]) -> list:
    """``magician-sim run --bag OUT``: a :class:`~.bag_writer.BagWriter` for the episode, or none.
    Made before the episode runs, so a bad ``OUT`` (it exists, rosbags is missing) fails at once."""
    if path is None:
        return []
    from .bag_writer import BagWriter

    try:
        return [BagWriter(path)]
    except (FileExistsError, bags.RosbagsMissing) as exc:
        raise SystemExit(f"magician-sim run --bag: {exc}") from None
