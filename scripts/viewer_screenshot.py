"""Reproduce docs/viewer.png: the live viewer after a short episode, screenshotted in a real browser.

It starts a planner daemon on loopback, records an 8-step magician episode on the castle scene to a
.rrd (as ``magician-sim run --viz save:...`` does), serves it with rerun's own web viewer bound to
127.0.0.1, opens that page in headless Chromium (software WebGL: SwiftShader) driven by Playwright,
and saves the screenshot.

Needs: pip install 'magician[viz]' playwright; apt-get install chromium (Playwright drives the system
Chromium, it downloads no browser). Usage: python scripts/viewer_screenshot.py [--out docs/viewer.png]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHROMIUM_FLAGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
    # WebGL without a GPU: ANGLE on SwiftShader.
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]


def record_episode(rrd: Path, steps: int, seed: int) -> None:
    """An episode on the castle, recorded to ``rrd`` with the layout of the screenshot."""
    from magician.client import PlannerClient
    from magician.simulator.daemon import loopback_endpoint, start_daemon, stop_daemon
    from magician.simulator.episode import EpisodeConfig, run_episode
    from magician.simulator.ground_truth import visible_surface
    from magician.simulator.scenes import load_scene
    from magician.simulator.viz import VizSpec, default_blueprint, open_episode_viz

    scene = load_scene("castle", seed=seed)
    gt = visible_surface(scene, progress=False)
    endpoint = loopback_endpoint()
    daemon = start_daemon(endpoint, "screenshot", "cpu", rrd.with_suffix(".service.log"))
    try:
        with PlannerClient(connect=endpoint, planner="screenshot") as client:
            client.wait_until_ready(timeout=60.0)
            viz = open_episode_viz(VizSpec("save", path=rrd), scene, f"castle start 0 magician")
            viz.recording.stream.send_blueprint(default_blueprint(scene.spec.bounds, collapse_panels=True))
            result = run_episode(client, scene, gt, EpisodeConfig(steps=steps, seed=seed, return_beams=True),
                                 progress=False, observers=[viz])
    finally:
        stop_daemon(daemon)
    print(f"recorded {steps} steps to {rrd}: final coverage {result.final_coverage:.3f}")


def screenshot(rrd: Path, out: Path, chromium: str, wait_s: float, size: tuple[int, int]) -> None:
    from playwright.sync_api import sync_playwright

    from magician.simulator.daemon import free_loopback_port
    from magician.simulator.viz import rerun_binary

    grpc_port, web_port = free_loopback_port(), free_loopback_port()
    server = subprocess.Popen([rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--port",
                               str(grpc_port), "--web-viewer-port", str(web_port), "--hide-welcome-screen", str(rrd)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(3.0)  # the server loads the file before it serves it
        with sync_playwright() as playwright, tempfile.TemporaryDirectory() as profile:
            browser = playwright.chromium.launch_persistent_context(
                profile, executable_path=chromium, headless=True, args=CHROMIUM_FLAGS,
                viewport={"width": size[0], "height": size[1]})
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy")
            page.wait_for_selector("canvas", timeout=60_000)
            time.sleep(wait_s)  # the wasm viewer streams the recording in and renders with software WebGL
            page.screenshot(path=str(out))
            browser.close()
    finally:
        server.terminate()
        server.wait(timeout=10)  # the server itself (not a wrapper): nothing is left behind
    print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/viewer.png", help="PNG to write (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=8, help="episode steps (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chromium", default="/usr/bin/chromium", help="browser executable (default: %(default)s)")
    parser.add_argument("--wait", type=float, default=25.0, help="seconds the page renders before the shot (default: %(default)s)")
    parser.add_argument("--size", type=int, nargs=2, default=(1280, 760), metavar=("W", "H"))
    args = parser.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as folder:
        rrd = Path(folder) / "episode.rrd"
        record_episode(rrd, args.steps, args.seed)
        screenshot(rrd, out, args.chromium, args.wait, tuple(args.size))
    return 0


if __name__ == "__main__":
    sys.exit(main())
