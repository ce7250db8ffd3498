"""``magician``: the umbrella command. ``magician demo`` runs the whole system on one machine;
``magician viewer`` attaches a live 3-D viewer to a running session (:mod:`.viewer`).

The demo starts ``magician-service`` as a child process on a free loopback port, waits for its
liveliness token, runs a closed-loop episode on the built-in scene over real Zenoh, prints a
summary, writes the figure and shuts the daemon down.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from .cli import add_episode_arguments, episode_config, episode_rows, prepare_scene, write_outputs
from .daemon import loopback_endpoint, start_daemon, stop_daemon


def run_demo(args) -> int:
    from magician.client import PlannerClient, PlannerError

    from .episode import run_episode
    from .plots import summary_table

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    endpoint = loopback_endpoint()
    planner = f"demo-{os.getpid()}"
    print(f"[demo] starting magician-service on {endpoint} (planner '{planner}', log {out / 'service.log'})")
    daemon = start_daemon(endpoint, planner, args.device, out / "service.log")
    try:
        # Load the scene and its ground truth while the daemon starts.
        scene, gt = prepare_scene(args)
        with PlannerClient(connect=endpoint, planner=planner) as client:
            client.wait_until_ready(timeout=60.0)
            health = client.health()
            print(f"[demo] planner ready: version {health.version}, device {health.device}, "
                  f"strategies {', '.join(health.strategies)}")
            result = run_episode(client, scene, gt, episode_config(args), progress=not args.no_progress)
    except PlannerError as exc:
        print(f"[demo] planner error: {type(exc).__name__}: {exc} (see {out / 'service.log'})", file=sys.stderr)
        return 1
    finally:
        rc = stop_daemon(daemon)
        print(f"[demo] daemon stopped (exit code {rc})")
    json_path, png = write_outputs(result, scene, out)
    rows = episode_rows(result, scene) + [("demo wall time (s)", f"{time.perf_counter() - t0:.1f}")]
    print(summary_table(rows))
    print(f"[demo] wrote {json_path} and {png}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="magician", description="MAGICIAN planner service: umbrella command.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="start a daemon and run a short closed-loop episode on the built-in scene",
        description="Start magician-service on a free loopback port, run a closed-loop episode over real "
        "Zenoh on a built-in scene, print a summary table, write result.json and episode.png, and stop.",
    )
    add_episode_arguments(demo, steps=30)
    demo.add_argument("--device", default="auto", choices=("cpu", "cuda", "auto"), help="planner device (default: %(default)s)")
    demo.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    from .viewer import add_viewer_parser  # magician viewer: watch a running session (README "Live viewer")

    add_viewer_parser(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "demo":
        return run_demo(args)
    if args.command == "viewer":
        from .viewer import run_viewer

        return run_viewer(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
