"""Diagnostic: does the gain a plan promises for its first move materialise when the robot makes it?

The planner picks moves by the rendered gain of Imagined Gaussians; the benchmark scores the
ground-truth points the next frame covers. An occupancy model whose imagined surfaces are not
there (or that no view can see) promises gain that never arrives, and the robot spends steps on
it. This script runs one in-process episode per model on the same scene and start (the scene
loaded as ``magician-bench`` loads it, no Zenoh) and prints, per model:

- Spearman rho between the first move's promised gain and the ground-truth points that move's
  frame newly covers, over the steps;
- the fraction of steps whose move was promised at least a tenth of the episode's median promise
  and covered less than 0.1 % of the ground truth ("empty promises");
- the episode's AUC and final coverage.

A script that measures and prints, not a test::

    python bench/promised_gain.py --scene runs/meshes/kiva_pod.obj --start 2
    python bench/promised_gain.py --scene castle --start 1 --models geometric learned --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
from scipy.stats import spearmanr

from magician.schemas import OCCUPANCY_MODELS, MoveReport, ObserveRequest, depth_to_points
from magician.service.occupancy import create_occupancy
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.episode import EpisodeConfig, execute_action, session_spec_for
from magician.simulator.ground_truth import visible_surface
from magician.simulator.metrics import CoverageTracker
from magician.simulator.rig import simulator_for
from magician.simulator.scenes import load_scene

EMPTY_COVERAGE = 1e-3
"""A move whose frame newly covers less than this fraction of the ground truth delivered nothing."""


def episode(scene, gt: np.ndarray, strategy: str, occupancy: str, start: int, steps: int) -> dict:
    """One episode: per step the first move's promised gain and the coverage its frame added."""
    rig = simulator_for(scene)
    spec = session_spec_for(scene, EpisodeConfig(strategy=strategy, start=start, occupancy=occupancy), rig.sensor)
    state = SessionState("promised", spec, torch.device("cpu"), STRATEGIES[spec.strategy], create_occupancy(spec.planner))
    tracker = CoverageTracker(gt, scene.spec.coverage_epsilon)
    space, pose, report = spec.action_space, scene.spec.start_pose(start), None
    promised, delivered, coverage = [], [], []
    for step in range(steps + 1):
        depth = rig.sensor.render(pose)
        state.integrate(ObserveRequest(seq=step, depth=depth, pose=pose, last_move=report))
        coverage.append(tracker.update(depth_to_points(depth, rig.sensor.intrinsics, pose, scene.spec.sensor_range)))
        if step > 0:
            delivered.append(coverage[-1] - coverage[-2])
        if step == steps:
            break
        plan = state.plan(spec.params)
        promised.append(float(plan.gains[0]) if plan.gains else 0.0)
        target = execute_action(space, pose, plan.actions[0]) if plan.actions else None
        moved = target is not None and rig.robot.try_move(pose, target)
        travelled = None if moved or target is None else rig.robot.free_fraction(pose[:3, 3], target[:3, 3])
        report = None if target is None else MoveReport(outcome="made" if moved else "refused",
                                                        target=np.asarray(plan.poses[0])[:3, 3].tolist(),
                                                        travelled=travelled)
        if moved:
            pose = target
    promised_a, delivered_a = np.asarray(promised), np.asarray(delivered)
    meaningful = promised_a >= 0.1 * max(float(np.median(promised_a)), 1e-9)
    empty = meaningful & (delivered_a < EMPTY_COVERAGE)
    rho = spearmanr(promised_a, delivered_a).statistic if np.ptp(promised_a) > 0 else float("nan")
    return {"occupancy": occupancy, "rho": float(rho), "empty_promises": float(empty.mean()),
            "auc": float(np.mean(coverage)), "final_coverage": float(coverage[-1]),
            "promised": promised, "delivered": delivered}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="castle", help="built-in scene name or mesh file (default castle)")
    parser.add_argument("--start", type=int, default=0, help="start pose index (default 0)")
    parser.add_argument("--steps", type=int, default=100, help="moves (default 100)")
    parser.add_argument("--strategy", default="magician", choices=sorted(STRATEGIES))
    parser.add_argument("--models", nargs="+", default=["geometric", "learned"], choices=OCCUPANCY_MODELS)
    parser.add_argument("--json", help="also write the per-step values to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    scene = load_scene(args.scene)
    gt = visible_surface(scene, progress=False)
    rows = [episode(scene, gt, args.strategy, model, args.start, args.steps) for model in args.models]
    print(f"{scene.name} start {args.start}, {args.strategy}, {args.steps} moves")
    print("| occupancy | rho(promised, delivered) | empty promises | AUC | final coverage |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['occupancy']} | {r['rho']:.3f} | {r['empty_promises']:.2f} | {r['auc']:.3f} | {r['final_coverage']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"scene": scene.name, "start": args.start, "strategy": args.strategy, "rows": rows}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
