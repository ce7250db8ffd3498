"""``magician viewer``: watch a running session from outside, through the SDK with the session's token.

It polls the session's ``state`` (its surface map and Imagined Gaussians included) every
``--interval`` seconds and logs each new frame's camera, map and Gaussians under the entity paths
of :mod:`magician.simulator.viz`, until Ctrl-C, ``--polls`` polls, or the session closes. A viewer
from outside sees neither the depth frames nor the plans (the robot's client has them; run the
robot with ``magician-sim run --viz`` for those), and it draws the trajectory of the frames it saw.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def add_viewer_parser(sub) -> argparse.ArgumentParser:
    """The ``viewer`` subcommand of ``magician``."""
    from magician.schemas import DEFAULT_ENDPOINT

    from .viz import viz_argument

    viewer = sub.add_parser(
        "viewer", help="attach a live 3-D viewer to a running session (needs magician[viz])",
        description="Attach to a running planner session with its id and token and show its surface map, Imagined "
        "Gaussians and camera in rerun, polling its state until interrupted or the session closes.")
    viewer.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                        help="the planner's Zenoh endpoint (default: %(default)s)")
    viewer.add_argument("--planner", default="default", help="planner name (default: %(default)s)")
    viewer.add_argument("--session", required=True, metavar="ID", help="the session's id")
    viewer.add_argument("--token", required=True, help="the session's token (from create_session)")
    viewer.add_argument("--viz", type=viz_argument, default=None, metavar="SPEC",
                        help="save:FILE.rrd or serve[:PORT] (default: serve, the web viewer on loopback)")
    viewer.add_argument("--interval", type=float, default=1.0, metavar="S", help="seconds between polls (default: %(default)s)")
    viewer.add_argument("--polls", type=int, default=None, metavar="N", help="stop after N polls (default: never)")
    return viewer


def run_viewer(args) -> int:
    from magician.client import PlannerClient, PlannerError
    from magician.schemas.keys import check_name

    from .viz import VizSpec, VizUnavailable

    if not args.interval > 0 or (args.polls is not None and args.polls < 1):
        print("magician viewer: --interval must be > 0 and --polls >= 1", file=sys.stderr)
        return 2
    try:
        check_name(args.planner)
    except ValueError as exc:
        print(f"magician viewer: {exc}", file=sys.stderr)
        return 2
    spec = args.viz or VizSpec("serve")
    try:
        with PlannerClient(connect=args.connect, planner=args.planner) as client:
            session = client.session(args.session, args.token)
            recording = _watch(session, spec, args.interval, args.polls)
    except (PlannerError, VizUnavailable) as exc:
        print(f"magician viewer: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    recording.serve_until_interrupted()
    return 0


def _watch(session, spec, interval: float, polls):
    """Poll ``session`` and log every new frame; returns the (closed) recording."""
    from magician.client import SessionNotFound

    from .viz import MAX_VIEWER_GAUSSIANS, MAX_VIEWER_POINTS, Recording, RerunLog, image_plane_distance

    bounds = session.spec.bounds
    recording = Recording(spec, f"session {session.id}", bounds=bounds)
    log = RerunLog(recording)
    seen_frames, done = 0, 0
    try:
        while polls is None or done < polls:
            if done:
                time.sleep(interval)
            done += 1
            try:
                state = session.state(include_points=True, max_points=MAX_VIEWER_POINTS,
                                      include_gaussians=True, max_gaussians=MAX_VIEWER_GAUSSIANS)
            except SessionNotFound:
                print(f"[viewer] session {session.id} closed", flush=True)
                break
            if state.n_frames == seen_frames or state.current_pose is None:
                continue  # nothing new: the map and the Gaussians change only with frames
            seen_frames = state.n_frames
            log.at(state.n_frames - 1)
            log.camera(np.asarray(state.current_pose), state.spec.sensor_intrinsics, None, image_plane_distance(bounds))
            log.state(state)
    except KeyboardInterrupt:
        pass
    finally:
        recording.close()
    return recording
