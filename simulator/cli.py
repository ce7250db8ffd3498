"""``magician-sim``: play the robot in a ray-cast scene against a running planner daemon."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from magician.schemas import DEFAULT_ENDPOINT, OCCUPANCY_MODELS, STRATEGY_NAMES
from magician.schemas.keys import check_name

log = logging.getLogger("magician.simulator")


def add_episode_arguments(parser: argparse.ArgumentParser, steps: int) -> None:
    """Arguments shared by ``magician-sim run`` and ``magician demo``."""
    from .scenes.library import BUILTIN_SCENES

    parser.add_argument("--scene", default="castle",
                        help=f"built-in scene name ({', '.join(sorted(BUILTIN_SCENES))}), the path of any OBJ/GLB/PLY/STL mesh, or a MACARONS / "
                        "Macarons++ scene folder holding a mesh and settings.json (default: %(default)s)")
    parser.add_argument("--up-axis", choices=("z", "y"), default="z",
                        help="up axis of a mesh file; many OBJ and all glTF files are Y-up (default: %(default)s)")
    parser.add_argument("--spec", default=None,
                        help="scene spec JSON (bounds, camera box, grid, starts); generated when absent")
    parser.add_argument("--strategy", default="magician", choices=STRATEGY_NAMES,
                        help="planner strategy for the session (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=steps, help="moves in the episode (default: %(default)s)")
    parser.add_argument("--start", type=int, default=0, help="index of the scene's start pose (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene and of the session (default: %(default)s)")
    parser.add_argument("--horizon", type=int, default=None, help="plan look-ahead N_d (default: the planner's)")
    parser.add_argument("--beam-width", type=int, default=None, help="beam width N_b (default: the planner's)")
    parser.add_argument("--execute-steps", type=int, default=None, help="moves executed per plan N_f (default: 1)")
    parser.add_argument("--occupancy", default=None, choices=OCCUPANCY_MODELS,
                        help="occupancy model of the session: geometric (thin shell), shell_fill (thick shell and "
                        "columns) or learned (the shipped 3-D U-Net) (default: the planner's, geometric)")
    parser.add_argument("--plan-timeout", type=float, default=120.0, help="seconds to wait for one plan (default: %(default)s)")
    parser.add_argument("--pose-noise", type=float, nargs=2, default=(0.0, 0.0), metavar=("METRES", "DEGREES"),
                        help="Gaussian noise on the poses the planner receives: translation sigma per axis and "
                        "rotation sigma about a random axis, e.g. 0.5 3 as in the paper's supplementary B.3 "
                        "(the robot and the coverage use the true pose; default: none)")
    parser.add_argument("--cache-dir", default=None, help="ground-truth cache folder (default: ~/.cache/magician)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    from .scenes import spec as defaults

    parser = argparse.ArgumentParser(
        prog="magician-sim",
        description="Ray-cast robot simulator for the MAGICIAN planner service. It renders depth from a "
        "mesh with Embree, streams posed frames to a planner daemon over Zenoh, executes the planned "
        "moves that do not collide with the true mesh, and scores coverage of the visible surface.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one closed-loop episode against a daemon",
                         description="Run one closed-loop episode and write result.json, episode.png "
                         "and plans.json (each plan's path and beams, for magician-sim replay).")
    add_episode_arguments(run, steps=100)
    run.add_argument("--connect", default=DEFAULT_ENDPOINT, help="daemon endpoint (default: %(default)s)")
    run.add_argument("--planner", default="default", help="planner name of the daemon (default: %(default)s)")
    run.add_argument("--out", default="runs/episode", help="output folder (default: %(default)s)")
    run.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the daemon (default: %(default)s)")
    from .viz import viz_argument  # --viz: the live viewer (README "Live viewer"); rerun is optional

    run.add_argument("--viz", type=viz_argument, default=None, metavar="SPEC",
                     help="show the episode live in rerun: save:FILE.rrd records it, serve[:PORT] serves the web "
                     "viewer on loopback (needs pip install 'magician[viz]')")
    run.add_argument("--bag", default=None, metavar="OUT",
                     help="also write the episode as a ROS 2 bag folder OUT: depth, CameraInfo, poses, TF, planned "
                     "paths (needs rosbags: pip install 'magician[ros]'; see docs/ros2.md)")

    spec = sub.add_parser(
        "spec", help="write the scene spec of a scene (edit it, pass it back with --spec)",
        description="Print or write a scene's spec as JSON. Without --robot it is the spec a run would use "
        "(a spec file beside the mesh, a MACARONS folder's settings.json converted, or a generated one); "
        "with --robot a fresh one is generated for that robot from the mesh and --seed.")
    spec.add_argument("scene_path", nargs="?", default=None, metavar="SCENE",
                      help="built-in scene name, mesh file or MACARONS folder (same as --scene)")
    spec.add_argument("--scene", default=None, help="same as SCENE (default: castle)")
    spec.add_argument("--up-axis", choices=("z", "y"), default="z", help="up axis of a mesh file (default: %(default)s)")
    spec.add_argument("--seed", type=int, default=0, help="seed of the scene and of the start poses (default: %(default)s)")
    spec.add_argument("-o", "--out", default=None, help="JSON file to write (default: print)")
    spec.add_argument("--robot", choices=("drone", "planar"), default=None,
                      help="generate a spec for this robot: drone grid around the scene, or a wheeled robot on "
                      "the free floor of an indoor mesh")
    spec.add_argument("--clearance", type=float, default=defaults.DRONE_CLEARANCE, help="drone: metres kept from surfaces (default: %(default)s)")
    spec.add_argument("--camera-height", type=float, default=None,
                      help="planar: camera z in the world, metres (default: floor height + 1.2)")
    spec.add_argument("--robot-radius", type=float, default=defaults.PLANAR_ROBOT_RADIUS,
                      help="planar: metres the camera centre keeps from surfaces along every move (default: %(default)s)")
    spec.add_argument("--step", type=float, default=defaults.PLANAR_STEP, help="planar: forward move, metres (default: %(default)s)")
    spec.add_argument("--turn-deg", type=float, default=defaults.PLANAR_TURN_DEG, help="planar: turn angle, degrees (default: %(default)s)")
    spec.add_argument("--no-arcs", dest="arcs", action="store_false",
                      help="planar: only forward moves and turns in place (default: also turn-and-drive moves)")
    spec.add_argument("--body", choices=("cylinder", "sphere"), default="cylinder",
                      help="planar: collision body, a column from the floor to the camera or a sphere round the camera "
                      "(default: %(default)s)")
    spec.add_argument("--pitch-deg", type=float, default=defaults.PLANAR_PITCH_DEG, help="planar: camera elevation, degrees (default: %(default)s)")
    from .bag_session import add_bag2session_arguments  # magician-sim bag2session (docs/ros2.md)

    add_bag2session_arguments(sub.add_parser(
        "bag2session", help="feed a ROS bag's posed depth frames to a planner session and print its plans",
        description="Read depth (sensor_msgs/Image), intrinsics (CameraInfo) and the camera pose (PoseStamped or TF) "
        "from a ROS 1/2 bag, time-synchronised, send them to a new session and print the plan after each frame."))
    for p in (run, spec):
        p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    from .replay import add_replay_parser  # magician-sim replay RESULTS_DIR

    add_replay_parser(sub)
    return parser


def prepare_scene(args):
    """Load the scene and its visible-surface ground truth (computed once, then cached)."""
    from .ground_truth import visible_surface
    from .scenes.library import load_scene

    scene = load_scene(args.scene, up_axis=args.up_axis, seed=args.seed, spec_path=args.spec)
    n_starts = scene.spec.n_starts
    if not 0 <= args.start < n_starts:
        raise SystemExit(f"--start {args.start} is out of range: scene {scene.name} has "
                         f"{n_starts} start poses (0..{n_starts - 1})")
    gt = visible_surface(scene, cache_dir=args.cache_dir, progress=not args.no_progress)
    return scene, gt


def episode_config(args):
    from .episode import EpisodeConfig

    return EpisodeConfig(steps=args.steps, start=args.start, strategy=args.strategy, seed=args.seed,
                         horizon=args.horizon, beam_width=args.beam_width, execute_steps=args.execute_steps,
                         plan_timeout=args.plan_timeout, pose_noise_m=args.pose_noise[0],
                         pose_noise_deg=args.pose_noise[1], occupancy=args.occupancy,
                         return_beams=True)  # plans.json keeps them for replay, a viewer draws them


def write_outputs(result, scene, out: str | Path) -> tuple[Path, Path]:
    from .plots import plot_episode

    import dataclasses

    from .metrics import episode_metrics

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # The motion metrics go into the file as the bench puts them into its rows (under "extra").
    motion = episode_metrics(result.poses, result.actions, result.coverage, result.plan_statuses, result.plan_times_s,
                             max_move_length=scene.spec.action_space().max_move_length)
    dataclasses.replace(result, extra={**result.extra, **motion}).save(out / "result.json")
    spec = scene.spec
    png = plot_episode(result, scene.mesh, out / "episode.png", bounds=spec.bounds,
                       camera_box=spec.planar.area if spec.robot == "planar" else spec.camera_box)
    return out / "result.json", png


def episode_rows(result, scene) -> list[tuple[str, str]]:
    """The summary printed after ``magician-sim run``; the motion metrics are derived from the
    result's record, as the bench derives them (:func:`~magician.simulator.metrics.episode_metrics`)."""
    import numpy as np

    from .metrics import episode_metrics

    motion = episode_metrics(result.poses, result.actions, result.coverage, result.plan_statuses, result.plan_times_s,
                             max_move_length=scene.spec.action_space().max_move_length)
    distance_auc = motion["coverage_distance_auc"]
    return [
        ("scene", f"{scene.name} ({len(scene.mesh.faces)} triangles, hash {scene.hash})"),
        ("strategy", result.strategy),
        ("start pose", str(result.start)),
        ("steps", str(result.steps)),
        ("final coverage", f"{result.final_coverage:.3f}"),
        ("AUC", f"{result.auc:.3f}"),
        ("path length (m)", f"{motion['path_length_m']:.1f}"),
        ("coverage-vs-distance AUC", "-" if distance_auc is None else
         f"{distance_auc:.3f} (budget {result.steps} x {motion['max_move_length_m']:.2f} m)"),
        ("steps to 90 % of the final", str(motion["steps_to_90"])),
        ("rotating in place", f"{100 * motion['rotation_fraction']:.0f} % of steps"),
        ("rotating in place, no gain", f"{100 * motion['idle_rotation_fraction']:.0f} % of steps"),
        ("refused moves", str(result.refused_moves)),
        ("escapes", str(motion["escapes"])),
        ("plan p50 (ms)", f"{1000 * float(np.median(result.plan_times_s)):.1f}" if result.plan_times_s else "-"),
        ("plan time per step (ms)", f"{1000 * motion['plan_s_per_step']:.1f}"),
        ("observe p50 (ms)", f"{1000 * float(np.median(result.observe_times_s)):.1f}"),
        ("ground-truth points", str(result.n_gt_points)),
        ("episode wall time (s)", f"{result.wall_time_s:.1f}"),
    ]


def write_spec(args) -> int:
    """``magician-sim spec``: print or write the scene's spec (generated afresh with ``--robot``)."""
    import json

    from .scenes.library import load_scene, scene_mesh
    from .scenes.spec import auto_spec

    if args.scene_path and args.scene and args.scene_path != args.scene:
        raise SystemExit(f"two scenes given: {args.scene_path!r} and --scene {args.scene!r}")
    name = args.scene_path or args.scene or "castle"
    try:
        if args.robot is None:
            spec = load_scene(name, up_axis=args.up_axis, seed=args.seed).spec
        else:
            scene_name, mesh = scene_mesh(name, args.up_axis, args.seed)
            spec = auto_spec(mesh, scene_name, seed=args.seed, clearance=args.clearance, robot=args.robot,
                             camera_height=args.camera_height, robot_radius=args.robot_radius, step=args.step,
                             turn_deg=args.turn_deg, pitch_deg=args.pitch_deg, body=args.body,
                             arcs=args.arcs)
    except ValueError as exc:
        print(f"magician-sim spec: {exc}", file=sys.stderr)
        return 2
    if args.out:
        spec.save(args.out)
        print(f"wrote {args.out}")
    else:
        print(json.dumps(spec.model_dump(mode="json"), indent=2))
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command == "spec":
        return write_spec(args)
    if args.command == "bag2session":
        from .bag_session import bag2session

        return bag2session(args)

    if args.command == "replay":
        from .replay import run_replay

        return run_replay(args)

    from magician.client import PlannerClient, PlannerError

    from .episode import run_episode
    from .plots import summary_table
    from .replay import PLANS_FILE, PlanLog
    from .viz import open_episode_viz

    check_name(args.planner)
    from .bag_session import bag_observers

    observers = bag_observers(args.bag)  # run --bag OUT: the episode as a ROS 2 bag (checked before the work)
    scene, gt = prepare_scene(args)
    plan_log = PlanLog()  # plans.json, for magician-sim replay
    viz = open_episode_viz(args.viz, scene, f"{scene.name} start {args.start} {args.strategy}")
    observers = [*observers, plan_log, *([viz] if viz else [])]
    try:
        with PlannerClient(connect=args.connect, planner=args.planner) as client:
            client.wait_until_ready(timeout=args.wait)
            result = run_episode(client, scene, gt, episode_config(args), progress=not args.no_progress,
                                 observers=observers)
    except PlannerError as exc:
        print(f"magician-sim: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    json_path, png = write_outputs(result, scene, args.out)
    plan_log.save(Path(args.out) / PLANS_FILE)
    print(summary_table(episode_rows(result, scene)))
    print(f"wrote {json_path} and {png}")
    if viz is not None:
        viz.recording.serve_until_interrupted()  # --viz serve: the web viewer stays up until Ctrl-C
    return 0


if __name__ == "__main__":
    sys.exit(main())
