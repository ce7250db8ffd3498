"""Diagnostic: where do the novel Imagined Gaussians lie along an episode, and can any view see them?

A look-ahead planner chases the gain of novel Gaussians (occupancy > 0.5, not on an observed
surface). When a model imagines surfaces that no allowed camera can see (the ground running on
under a building, the faces inside a wall), that gain never materialises: the robot hovers where
the render promises novelty and coverage plateaus. This script runs one in-process episode (no
Zenoh; the scene loaded as ``magician-bench`` loads it) and prints, every ``--every`` steps, the
coverage, the plan's first-step gain, the number of novel Gaussians and the fraction of them
within one and two proxy spacings of the ground truth's visible surface (the points the benchmark
scores). A script that measures and prints, not a test.

    python bench/phantom_gaussians.py --scene bridge --start 4 --occupancy learned
    python bench/phantom_gaussians.py --scene bridge --start 4 --occupancy learned \\
        --weights my_weights --occupancy-weights runs/occupancy
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
from scipy.spatial import cKDTree

from magician.schemas import OCCUPANCY_MODELS, ObserveRequest, depth_to_points
from magician.service.occupancy import create_occupancy
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.episode import EpisodeConfig, execute_action, session_spec_for
from magician.simulator.ground_truth import visible_surface
from magician.simulator.metrics import CoverageTracker
from magician.simulator.rig import simulator_for
from magician.simulator.scenes import load_scene


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="bridge", help="built-in scene name or mesh file (default bridge)")
    parser.add_argument("--start", type=int, default=4, help="start pose index (default 4)")
    parser.add_argument("--steps", type=int, default=80, help="moves (default 80)")
    parser.add_argument("--strategy", default="magician", choices=sorted(STRATEGIES))
    parser.add_argument("--occupancy", default="learned", choices=OCCUPANCY_MODELS)
    parser.add_argument("--weights", default=None, help="learned weights by name (default: the shipped ones)")
    parser.add_argument("--occupancy-weights", action="append", default=[], metavar="DIR",
                        help="extra folder of weights (*.pt), as magician-service --occupancy-weights")
    parser.add_argument("--every", type=int, default=10, help="print every N steps (default 10)")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    scene = load_scene(args.scene)
    rig = simulator_for(scene)
    config = EpisodeConfig(strategy=args.strategy, start=args.start, occupancy=args.occupancy,
                           occupancy_weights=args.weights)
    spec = session_spec_for(scene, config, rig.sensor)
    state = SessionState("phantoms", spec, torch.device("cpu"), STRATEGIES[spec.strategy],
                         create_occupancy(spec.planner, args.occupancy_weights))
    gt = visible_surface(scene, progress=False)
    visible, tracker = cKDTree(gt), CoverageTracker(gt, scene.spec.coverage_epsilon)
    space, pose, rows = spec.action_space, scene.spec.start_pose(args.start), []
    print(f"{scene.name} start {args.start}, {args.strategy} with {args.occupancy}"
          f"{' ' + args.weights if args.weights else ''}: proxy spacing {state.proxies.spacing:.2f} m")
    print("| step | coverage | first-step gain | Gaussians | novel | novel within 1 spacing of the visible surface | within 2 |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for step in range(args.steps + 1):
        depth = rig.sensor.render(pose)
        state.integrate(ObserveRequest(seq=step, depth=depth, pose=pose))
        coverage = tracker.update(depth_to_points(depth, rig.sensor.intrinsics, pose, scene.spec.sensor_range))
        plan = state.plan(spec.params)
        if step % args.every == 0 or step == args.steps:
            proxies = state.proxies
            gaussian = state.occupancy.predict(proxies) > 0.5
            novel = gaussian & ~proxies.observed
            distance, _ = visible.query(proxies.positions[novel].numpy()) if bool(novel.any()) else (np.zeros(0), None)
            row = {"step": step, "coverage": float(coverage), "gain": float(plan.gains[0]) if plan.gains else 0.0,
                   "gaussians": int(gaussian.sum()), "novel": int(novel.sum()),
                   "near_1": float(np.mean(distance < proxies.spacing)) if len(distance) else float("nan"),
                   "near_2": float(np.mean(distance < 2 * proxies.spacing)) if len(distance) else float("nan")}
            rows.append(row)
            print(f"| {step} | {row['coverage']:.3f} | {row['gain']:.1f} | {row['gaussians']} | {row['novel']} | "
                  f"{row['near_1']:.2f} | {row['near_2']:.2f} |", flush=True)
        if step == args.steps:
            break
        for action in plan.actions[: plan.execute_steps]:
            target = execute_action(space, pose, action)
            if target is None or not rig.robot.try_move(pose, target):
                break
            pose = target
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
