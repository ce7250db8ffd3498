"""Diagnostic: how much of each occupancy model's rendered gain comes from Imagined Gaussians that the
view does not mark seen. A script that measures and prints, not a test.

    python bench/gain_sources.py --scene indoor_simple --steps 20

A view marks seen only the Gaussians it blends with transmittance above 0.5 (as the official code);
the ones behind them still add to its gain but stay novel, so every later view of them, on the
same beam or after the robot went there, counts them again. The search gives a pose seen before
no gain at all; this measures how much of the gain is of that kind for each model. Runs one
in-process greedy episode with the geometric model and, every ``--every`` steps, renders every move
from the current pose under each model's Gaussians.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from magician.schemas import OCCUPANCY_MODELS, ObserveRequest, PlannerOptions  # noqa: E402
from magician.service.gain import depth_threshold  # noqa: E402
from magician.service.gaussians import build_gaussians  # noqa: E402
from magician.service.occupancy import create_occupancy  # noqa: E402
from magician.service.pipeline import render_effects  # noqa: E402
from magician.service.session_state import SessionState  # noqa: E402
from magician.service.strategies import STRATEGIES  # noqa: E402
from magician.simulator.episode import EpisodeConfig, execute_action, session_spec_for  # noqa: E402
from magician.simulator.rig import simulator_for  # noqa: E402
from magician.simulator.scenes import load_scene  # noqa: E402


def unseen_share(state: SessionState, model, poses: np.ndarray) -> tuple[float, float, int]:
    """(mean rendered gain of ``poses``, the share of it from Gaussians each view leaves novel,
    number of novel Gaussians) under ``model``."""
    spec = state.spec
    g = build_gaussians(state.proxies, model.predict(state.proxies), drop_hidden=model.drops_hidden)
    effects = render_effects(g, poses, spec.planning_camera, depth_threshold(spec.bounds), spec.sensor_range)
    total = behind = 0.0
    for e in effects:
        gain = e.contribution * g.novelty[e.gaussians]
        total += float(gain.sum())
        behind += float(gain[~torch.isin(e.gaussians, e.seen)].sum())
    return total / len(poses), behind / total if total > 0 else 0.0, int((g.novelty > 0).sum())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="indoor_simple")
    parser.add_argument("--start", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--every", type=int, default=5, help="measure every N steps (default: 5)")
    args = parser.parse_args(argv)
    scene = load_scene(args.scene)
    rig = simulator_for(scene)
    spec = session_spec_for(scene, EpisodeConfig(strategy="greedy", start=args.start), rig.sensor)
    state = SessionState("diag", spec, torch.device("cpu"), STRATEGIES["greedy"])
    models = {name: create_occupancy(PlannerOptions(occupancy=name)) for name in OCCUPANCY_MODELS}
    space = spec.action_space
    pose = scene.spec.start_pose(args.start)
    rows = {name: [] for name in OCCUPANCY_MODELS}
    for step in range(args.steps):
        state.integrate(ObserveRequest(seq=step, depth=rig.sensor.render(pose), pose=pose))
        if step % args.every == args.every - 1:
            moves = np.stack([space.pose(s) for _, s in space.neighbours(space.snap(state.current_pose))])
            for name, model in models.items():
                rows[name].append(unseen_share(state, model, moves))
        plan = state.plan(spec.params)
        if plan.actions:
            target = execute_action(space, pose, plan.actions[0])
            if target is not None and rig.robot.try_move(pose, target):
                pose = target
    print(f"{scene.name} start {args.start}, {args.steps} greedy steps (geometric), every move measured every "
          f"{args.every} steps")
    print("| model | mean rendered gain of a move | share from Gaussians the view leaves novel | novel Gaussians |")
    print("|---|---:|---:|---:|")
    for name, values in rows.items():
        total, share, novel = np.array(values).T
        print(f"| {name} | {total.mean():.1f} | {share.mean():.3f} | {novel.mean():.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
