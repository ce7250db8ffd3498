"""Diagnostic: how many of the robot's translations each occupancy model's Imagined Gaussians block
(the collision checker treats their centres as obstacles), on the same frames. A script that
measures and prints, not a test.

    python bench/occupancy_obstacles.py --scene indoor_simple --steps 20

Runs one in-process greedy episode with the geometric model and, at every step, counts the free
translations from the current pose under each model's Gaussians (and under the map alone).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from magician.schemas import OCCUPANCY_MODELS, ObserveRequest, PlannerOptions  # noqa: E402
from magician.service.gaussians import build_gaussians  # noqa: E402
from magician.service.occupancy import create_occupancy  # noqa: E402
from magician.service.pipeline import collision_checker  # noqa: E402
from magician.service.session_state import SessionState  # noqa: E402
from magician.service.strategies import STRATEGIES  # noqa: E402
from magician.service.traps import root_exits  # noqa: E402
from magician.simulator.episode import EpisodeConfig, execute_action, session_spec_for  # noqa: E402
from magician.simulator.rig import simulator_for  # noqa: E402
from magician.simulator.scenes import load_scene  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="indoor_simple")
    parser.add_argument("--start", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args(argv)
    scene = load_scene(args.scene)
    rig = simulator_for(scene)
    spec = session_spec_for(scene, EpisodeConfig(strategy="greedy", start=args.start), rig.sensor)
    state = SessionState("diag", spec, torch.device("cpu"), STRATEGIES["greedy"])
    models = {name: create_occupancy(PlannerOptions(occupancy=name)) for name in OCCUPANCY_MODELS}
    pose = scene.spec.start_pose(args.start)
    counts = {name: [] for name in ("map only", *OCCUPANCY_MODELS)}
    gaussians_n = {name: [] for name in OCCUPANCY_MODELS}
    for step in range(args.steps):
        state.integrate(ObserveRequest(seq=step, depth=rig.sensor.render(pose), pose=pose))
        view = state.view()
        counts["map only"].append(root_exits(view, collision_checker(view)).n_free)
        for name, model in models.items():
            g = build_gaussians(state.proxies, model.predict(state.proxies), drop_hidden=model.drops_hidden)
            gaussians_n[name].append(len(g))
            counts[name].append(root_exits(view, collision_checker(view, g)).n_free)
        plan = state.plan(spec.params)
        if plan.actions:
            target = execute_action(spec.action_space, pose, plan.actions[0])
            if target is not None and rig.robot.try_move(pose, target):
                pose = target
    n_moves = root_exits(state.view(), collision_checker(state.view())).n_moves
    print(f"{scene.name} start {args.start}, {args.steps} greedy steps (geometric), {n_moves} translations per pose")
    print("| obstacles | mean free translations | steps with none free | mean Gaussians |")
    print("|---|---:|---:|---:|")
    for name, free in counts.items():
        g = f"{np.mean(gaussians_n[name]):.0f}" if name in gaussians_n else "–"
        print(f"| {name} | {np.mean(free):.2f} | {sum(f == 0 for f in free)} | {g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
