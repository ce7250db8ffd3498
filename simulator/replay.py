"""``magician-sim replay RESULTS_DIR``: a finished run's viewer recording, rebuilt without planning again.

``magician-sim run`` writes ``plans.json`` beside ``result.json``: the session's spec and, per plan,
its chosen path and its final beams (the :data:`MAX_SAVED_BEAMS` of most gain), camera centres
rounded to a millimetre. The replay takes the true poses, the actions and the coverage from
``result.json``, renders every frame again from the scene (the result names it and its hash;
``--scene`` points at it when it is a file), and sends the frames, with the poses the planner was
told (pose noise is seeded, so it draws the same noise), to a fresh session of the same spec on a
planner: observing alone rebuilds the surface map and the Imagined Gaussians the run's planner had
at each frame, and no plan is asked for. The planner is the one at ``--connect``, else one started
on loopback for the replay.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from magician.schemas import PlanResult, SessionSpec

PLANS_FILE = "plans.json"
PLANS_FORMAT = 1
MAX_SAVED_BEAMS = 32
"""Beams kept per plan in ``plans.json`` (of most gain): the file stays a few MB for a long run."""


class PlanLog:
    """An :class:`~magician.simulator.episode.EpisodeObserver` that keeps what a replay needs and
    ``result.json`` lacks: the session's spec, and each plan's path and beams."""

    def __init__(self):
        self.spec: Optional[SessionSpec] = None
        self.plans: list[dict] = []

    def on_frame(self, *args) -> None:
        pass

    def on_plan(self, step: int, plan: PlanResult, session) -> None:
        self.spec = session.spec
        beams = sorted(plan.beams or (), key=lambda b: -b.gain)[:MAX_SAVED_BEAMS]
        self.plans.append({
            "step": step, "status": plan.status.value, "path": _centres(plan.poses), "gains": list(plan.gains),
            "beams": [{"path": _centres(b.poses), "gain": float(b.gain)} for b in beams],
        })

    def close(self) -> None:
        pass

    def save(self, path: str | Path) -> None:
        body = {"format": PLANS_FORMAT, "session_spec": None if self.spec is None else self.spec.model_dump(mode="json"),
                "plans": self.plans}
        Path(path).write_text(json.dumps(body))


def _centres(poses) -> list[list[float]]:
    return np.round(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3], 3).tolist()


def load_plans(path: Path) -> tuple[SessionSpec, dict[int, dict]]:
    body = json.loads(path.read_text())
    if body.get("format") != PLANS_FORMAT:
        raise ValueError(f"{path}: plans format {body.get('format')!r}; this replay reads {PLANS_FORMAT}")
    if body["session_spec"] is None:
        raise ValueError(f"{path}: the run made no plan")
    return SessionSpec.model_validate(body["session_spec"]), {p["step"]: p for p in body["plans"]}


def frame_steps(actions: list[str]) -> list[int]:
    """The steps at which the run captured a frame: the first, and every one but a hold (a plan
    without moves keeps the robot still, and no frame is taken)."""
    return [0] + [k + 1 for k, action in enumerate(actions) if not action.startswith("hold:")]


def add_replay_parser(sub) -> argparse.ArgumentParser:
    """The ``replay`` subcommand of ``magician-sim``."""
    from magician.schemas import DEFAULT_ENDPOINT

    from .viz import viz_argument

    replay = sub.add_parser(
        "replay", help="rebuild a finished run's viewer recording, without planning again",
        description="Turn the run in RESULTS_DIR (result.json and plans.json of magician-sim run) into the viewer "
        "recording --viz makes, without planning again: frames are rendered again from the scene and observed by a "
        "fresh planner session of the run's spec, which rebuilds the map and the Imagined Gaussians.")
    replay.add_argument("results_dir", metavar="RESULTS_DIR", help="folder of a magician-sim run")
    replay.add_argument("--viz", type=viz_argument, default=None, metavar="SPEC",
                        help="save:FILE.rrd or serve[:PORT] (default: save:RESULTS_DIR/replay.rrd)")
    replay.add_argument("--scene", default=None, help="the run's scene, when it is a mesh file or folder (default: "
                        "the built-in scene the result names)")
    replay.add_argument("--up-axis", choices=("z", "y"), default="z", help="up axis of a mesh file (default: %(default)s)")
    replay.add_argument("--spec", default=None, help="the run's scene spec JSON, if it had one")
    replay.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help=f"a planner daemon to observe on (default: start one on loopback; e.g. {DEFAULT_ENDPOINT})")
    replay.add_argument("--planner", default="default", help="planner name with --connect (default: %(default)s)")
    replay.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"),
                        help="device of the planner the replay starts (default: %(default)s)")
    replay.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    return replay


def run_replay(args) -> int:
    from .episode import EpisodeResult
    from .scenes.library import load_scene
    from .viz import VizSpec, VizUnavailable

    folder = Path(args.results_dir)
    try:
        result = EpisodeResult.load(folder / "result.json")
        spec, plans = load_plans(folder / PLANS_FILE)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"magician-sim replay: {folder} is not a finished magician-sim run: {exc}", file=sys.stderr)
        return 2
    try:
        scene = load_scene(args.scene or result.scene, up_axis=args.up_axis, seed=result.seed, spec_path=args.spec)
    except ValueError as exc:
        print(f"magician-sim replay: {exc}; pass the run's scene with --scene", file=sys.stderr)
        return 2
    if scene.hash != result.scene_hash:
        print(f"magician-sim replay: scene {scene.name} (hash {scene.hash}) is not the run's (hash {result.scene_hash}); "
              "pass the run's mesh with --scene (and --spec, --up-axis as the run had them)", file=sys.stderr)
        return 2
    viz = args.viz or VizSpec("save", path=folder / "replay.rrd")
    try:
        recording = _replay(result, scene, spec, plans, viz, args)
    except VizUnavailable as exc:
        print(f"magician-sim replay: {exc}", file=sys.stderr)
        return 2
    if viz.kind == "save":
        print(f"wrote {viz.path}")
    recording.serve_until_interrupted()
    return 0


def _replay(result, scene, spec: SessionSpec, plans: dict[int, dict], viz, args):
    """Observe every frame of ``result`` on a planner session of ``spec`` and log the recording."""
    from contextlib import ExitStack

    from magician.client import PlannerClient

    from .daemon import loopback_endpoint, start_daemon, stop_daemon
    from .pose_noise import PoseNoise
    from .rig import simulator_for
    from .viz import MAX_VIEWER_GAUSSIANS, MAX_VIEWER_POINTS, Recording, RerunLog, image_plane_distance

    recording = Recording(viz, f"replay {scene.name} start {result.start} {result.strategy}", bounds=spec.bounds)
    log = RerunLog(recording)
    sensor = simulator_for(scene).sensor
    noise = PoseNoise(result.extra.get("pose_noise_m", 0.0), result.extra.get("pose_noise_deg", 0.0),
                      seed=(result.seed, result.start))
    with ExitStack() as stack:
        endpoint, planner = args.connect, args.planner
        if endpoint is None:
            endpoint, planner = loopback_endpoint(), "replay"
            folder = Path(args.results_dir)
            process = start_daemon(endpoint, planner, args.device, folder / "replay-service.log")
            stack.callback(stop_daemon, process)
        client = stack.enter_context(PlannerClient(connect=endpoint, planner=planner))
        client.wait_until_ready(timeout=60.0)
        session = stack.enter_context(client.create_session(spec))
        sent = None
        for step in frame_steps(result.actions):
            pose = np.asarray(result.poses[step], dtype=np.float64)
            depth = sensor.render(pose)
            sent = noise(pose)
            session.observe(depth, sent)
            log.at(step)
            log.camera(pose, sensor.intrinsics, depth, image_plane_distance(spec.bounds))
            log.coverage(result.coverage[step])
            log.state(session.state(include_points=True, max_points=MAX_VIEWER_POINTS,
                                    include_gaussians=True, max_gaussians=MAX_VIEWER_GAUSSIANS))
            for plan_step in range(step, _next_frame(step, result.actions)):
                plan = plans.get(plan_step)
                if plan is not None:
                    log.at(plan_step)
                    log.plan(sent[:3, 3], np.asarray(plan["path"]).reshape(-1, 3),
                             [(np.asarray(b["path"]), b["gain"]) for b in plan["beams"]])
    recording.close()
    return recording


def _next_frame(step: int, actions: list[str]) -> int:
    """The step of the frame after ``step`` (plans made at the hold steps between belong to ``step``'s frame)."""
    k = step + 1
    while k <= len(actions) and actions[k - 1].startswith("hold:"):
        k += 1
    return k
