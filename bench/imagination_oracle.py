"""Diagnostic: how much does the long-horizon beam search gain over greedy when the occupancy
model can imagine the unseen? A script that measures and prints, not a planner.

The geometric occupancy model gives never-seen space the prior 0.5, so it holds no Imagined
Gaussians: the gain only sees the thin shell around surfaces already observed, and a 10-step
look-ahead has little more to look at than one step. This script swaps in an **oracle** occupancy
(distance of each proxy to the true mesh, the best a learned model could predict) in-process,
without Zenoh, and runs ``magician`` and ``greedy`` side by side on the same starts. The oracle
uses ground truth, so it is for this diagnosis only and never reachable from the daemon.

    python bench/imagination_oracle.py --steps 100 --starts 0 1 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from magician.schemas import ObserveRequest, depth_to_points
from magician.service.occupancy import GeometricOccupancy
from magician.service.proxies import ProxyPoints
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.episode import EpisodeConfig, session_spec_for
from magician.simulator.ground_truth import visible_surface
from magician.simulator.metrics import CoverageTracker, auc
from magician.simulator.rig import simulator_for
from magician.simulator.scenes import load_scene


class OracleOccupancy:
    """Carved → 0 (what the sensor showed stays true); everything else from the true surface: the
    geometric model's shell profile around the *true* surface, 0 (free) farther away."""

    def __init__(self, mesh: trimesh.Trimesh, proxies: ProxyPoints, shell: GeometricOccupancy):
        thickness = shell.thickness_factor * proxies.spacing
        # Distance to a dense surface sample (a tenth of the shell thickness apart): exact closest-point
        # queries on 64k proxies take minutes in trimesh, and the profile is smooth at this scale.
        step = thickness / 10.0
        samples, _ = trimesh.sample.sample_surface(mesh, int(mesh.area / step**2) + 1, seed=0)
        distance, _ = cKDTree(samples).query(proxies.positions.cpu().numpy().astype(np.float64))
        d = torch.as_tensor(distance, dtype=torch.float32, device=proxies.device)
        profile = 0.5 + (shell.max_occupancy - 0.5) * torch.exp(-0.5 * (d / thickness) ** 2)
        self.prior = torch.where(d > 3.0 * thickness, torch.zeros_like(profile), profile)

    name = "oracle"
    drops_hidden = False  # a thin shell, as the geometric model's

    def observe(self, proxies: ProxyPoints, frame) -> None:
        """Nothing to learn from a frame: carving is read from the proxies at every prediction."""

    def reset(self) -> None:
        """No per-session state."""

    def predict(self, proxies: ProxyPoints) -> torch.Tensor:
        return torch.where(proxies.carved, torch.zeros_like(self.prior), self.prior)


def closed_loop(scene, gt, strategy: str, start: int, steps: int, occupancy_for=None) -> dict:
    """One in-process episode (no Zenoh): {"auc", "final", "wall_s", "coverage"}. ``occupancy_for``:
    proxies -> the session's occupancy model (default: the session's own, geometric)."""
    rig = simulator_for(scene)
    sensor, robot = rig.sensor, rig.robot
    spec = session_spec_for(scene, EpisodeConfig(strategy=strategy, start=start), sensor)
    state = SessionState("in-process", spec, torch.device("cpu"), STRATEGIES[spec.strategy])
    if occupancy_for is not None:
        state.occupancy = occupancy_for(state.proxies)
    tracker = CoverageTracker(gt, scene.spec.coverage_epsilon)
    pose = scene.spec.start_pose(start)
    coverage, t0 = [], time.perf_counter()
    for step in range(steps + 1):
        depth = sensor.render(pose)
        state.integrate(ObserveRequest(seq=step, depth=depth, pose=pose))
        coverage.append(tracker.update(depth_to_points(depth, sensor.intrinsics, pose, scene.spec.sensor_range)))
        if step == steps:
            break
        plan = state.plan(spec.params)
        if plan.actions and robot.try_move(pose, plan.poses[0]):
            pose = plan.poses[0]
    return {"auc": auc(coverage), "final": coverage[-1], "wall_s": time.perf_counter() - t0, "coverage": coverage}


def run(scene, gt, strategy: str, start: int, steps: int, oracle: bool) -> dict:
    occupancy_for = (lambda proxies: OracleOccupancy(scene.mesh, proxies, GeometricOccupancy())) if oracle else None
    return {"strategy": strategy, "occupancy": "oracle" if oracle else "geometric", "start": start,
            **closed_loop(scene, gt, strategy, start, steps, occupancy_for)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="castle")
    parser.add_argument("--starts", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--strategies", nargs="+", default=["magician", "greedy"])
    parser.add_argument("--out", default="runs/bench/imagination_oracle.jsonl")
    args = parser.parse_args(argv)
    scene = load_scene(args.scene)
    gt = visible_surface(scene, progress=False)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["strategy"], r["occupancy"], r["start"]) for r in map(json.loads, out.read_text().splitlines())} if out.exists() else set()
    for strategy in args.strategies:
        for start in args.starts:
            if (strategy, "oracle", start) in done:
                continue
            row = run(scene, gt, strategy, start, args.steps, oracle=True)
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(f"{strategy:9s} oracle start {start}: AUC {row['auc']:.3f} final {row['final']:.3f} ({row['wall_s']:.0f} s)",
                  flush=True)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    print("\n| strategy | occupancy | starts | AUC mean ± std | final mean ± std |\n|---|---|---|---|---|")
    for strategy in args.strategies:
        rs = [r for r in rows if r["strategy"] == strategy and r["start"] in args.starts]
        a, f = np.array([r["auc"] for r in rs]), np.array([r["final"] for r in rs])
        print(f"| {strategy} | oracle | {len(rs)} | {a.mean():.3f} ± {a.std():.3f} | {f.mean():.3f} ± {f.std():.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
