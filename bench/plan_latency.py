"""Planner-core latency on the built-in scene: plan() and observe() after 10, 50 and 90 closed-loop
steps, distinct poses rendered per plan, renders per second, and the naive / optimised time ratio
measured side by side in the same run. A script that measures and prints, not a test.

    python bench/plan_latency.py                      # CPU, defaults
    python bench/plan_latency.py --device cuda        # on a GPU box
    python bench/plan_latency.py --planning-scale 0.25 --proxy-density 2
    python bench/plan_latency.py --strategies fisher scone --no-naive   # other strategies, same states

Runs in-process on the planner core (no Zenoh), closing the loop with the Embree simulator.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

# As the daemon (service/cli.py): one OpenMP thread for torch, set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from magician.schemas import OCCUPANCY_MODELS, ObserveRequest, PlannerOptions  # noqa: E402
from magician.service.device import resolve_device  # noqa: E402
from magician.service.naive_planner import naive_plan  # noqa: E402
from magician.service.occupancy import create_occupancy  # noqa: E402
from magician.service.session_state import SessionState  # noqa: E402
from magician.service.shell_fallback import fallen_back  # noqa: E402
from magician.service.strategies import STRATEGIES  # noqa: E402
from magician.simulator.episode import EpisodeConfig, session_spec_for  # noqa: E402
from magician.simulator.rig import simulator_for  # noqa: E402
from magician.simulator.scenes import load_scene  # noqa: E402


def percentile(values, q) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default: %(default)s)")
    parser.add_argument("--scene", default="castle")
    parser.add_argument("--start", type=int, default=0)
    parser.add_argument("--checkpoints", type=int, nargs="+", default=[10, 50, 90])
    parser.add_argument("--repeats", type=int, default=7, help="plan() calls timed at each checkpoint")
    parser.add_argument("--planning-scale", type=float, default=None, help="planning resolution / sensor resolution")
    parser.add_argument("--proxy-density", type=float, default=1.0)
    parser.add_argument("--occupancy", default="geometric", choices=OCCUPANCY_MODELS,
                        help="occupancy model of the session (default: %(default)s)")
    parser.add_argument("--occupancy-weights", default=None, help="weights name of a learned model (default: shipped)")
    parser.add_argument("--no-naive", action="store_true", help="skip the naive reference (slow)")
    parser.add_argument("--strategies", nargs="+", default=[], choices=sorted(STRATEGIES), metavar="NAME",
                        help="also time these strategies on the same session states, interleaved with magician's "
                        "plans (the episode itself is magician's); their p50 is reported with its ratio to magician's")
    parser.add_argument("--out", default="runs/bench/plan_latency.json")
    args = parser.parse_args(argv)

    try:
        device = resolve_device(args.device)
    except (RuntimeError, ValueError) as exc:
        print(f"plan_latency: {exc}", file=sys.stderr)
        return 2
    scene = load_scene(args.scene)
    rig = simulator_for(scene)
    sensor, robot = rig.sensor, rig.robot
    spec = session_spec_for(scene, EpisodeConfig(strategy="magician", start=args.start), sensor)
    options = PlannerOptions(proxy_density=args.proxy_density, occupancy=args.occupancy,
                             occupancy_weights=args.occupancy_weights)
    updates = {"planner": options}
    if args.planning_scale is not None:
        updates["planning_intrinsics"] = spec.sensor_intrinsics.scaled(args.planning_scale)
    spec = spec.model_copy(update=updates)
    state = SessionState("bench", spec, device, STRATEGIES[spec.strategy], create_occupancy(options))
    params = spec.params
    camera = spec.planning_camera
    print(f"device {device} ({torch.get_num_threads()} threads), scene {scene.name}, {len(state.proxies)} proxies "
          f"(spacing {state.proxies.spacing:.2f} m), planning {camera.width}x{camera.height}, "
          f"N_b={params.beam_width} N_d={params.horizon}, occupancy {args.occupancy}", flush=True)

    pose = scene.spec.start_pose(args.start)
    frames, observe_s, rows = [], [], []
    for step in range(max(args.checkpoints) + 1):
        depth = sensor.render(pose)
        t0 = time.perf_counter()
        state.integrate(ObserveRequest(seq=step, depth=depth, pose=pose))
        if device.type == "cuda":
            torch.cuda.synchronize()
        observe_s.append(time.perf_counter() - t0)
        frames.append((depth, pose))
        if step in args.checkpoints:
            rows.append(measure(state, frames, params, step, args.repeats, not args.no_naive, args.strategies))
            print(format_row(rows[-1]), flush=True)
            for name, other in rows[-1].get("strategies", {}).items():
                print(f"          {name}: plan p50 {1000 * other['plan_p50_s']:.0f} ms, p95 "
                      f"{1000 * other['plan_p95_s']:.0f} ms, {other['over_magician']:.2f}x magician's", flush=True)
        plan = state.plan(params)
        if plan.actions and robot.try_move(pose, plan.poses[0]):
            pose = plan.poses[0]

    report = {
        "device": str(device), "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__, "scene": scene.name, "proxies": len(state.proxies),
        "planning_resolution": [camera.width, camera.height], "beam_width": params.beam_width, "horizon": params.horizon,
        "observe_p50_ms": 1000 * percentile(observe_s[1:], 50), "observe_p95_ms": 1000 * percentile(observe_s[1:], 95),
        "checkpoints": rows,
    }
    print_table(report)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return 0


def measure(state, frames, params, step, repeats, with_naive, others=()) -> dict:
    times, plans, shell_times, shell_plans = [], [], [], []
    other_times = {name: [] for name in others if STRATEGIES[name] is not state.strategy}
    # A learned session's plan once it has fallen back on the geometric shell (shell_fallback.py),
    # timed on the same state beside the plain one.
    shell_view = (dataclasses.replace(state.view(), plans_without_gain=params.gain_stall_plans)
                  if state.occupancy.name != "geometric" and params.gain_stall_plans else None)
    for _ in range(repeats):
        state.occupancy.forget_prediction()  # every plan of an episode follows a new frame: time the prediction too
        t0 = time.perf_counter()
        plans.append(state.strategy(state.view(), params, False).result)  # measured, not applied to the episode
        times.append(time.perf_counter() - t0)
        if shell_view is not None:
            state.occupancy.forget_prediction()
            t0 = time.perf_counter()
            shell_plans.append(state.strategy(shell_view, params, False).result)
            shell_times.append(time.perf_counter() - t0)
        for name, spent in other_times.items():  # interleaved: a load change on shared cores hits all alike
            state.occupancy.forget_prediction()
            t0 = time.perf_counter()
            STRATEGIES[name](state.view(), params, False)
            spent.append(time.perf_counter() - t0)
    plan = plans[-1]
    row = {
        "step": step, "plan_p50_s": percentile(times, 50), "plan_p95_s": percentile(times, 95),
        "poses_rendered": plan.stats.n_poses_rendered, "candidates": plan.stats.n_candidates,
        "gaussians": plan.stats.n_gaussians, "stages_s": plan.stats.stage_times_s,
        "renders_per_s": plan.stats.n_poses_rendered / max(plan.stats.stage_times_s["render"], 1e-9),
        "ms_per_distinct_pose": 1000 * percentile(times, 50) / max(plan.stats.n_poses_rendered, 1),
        "fallen_back": fallen_back(state.view(), params),
    }
    if shell_times:
        row |= {"shell_plan_p50_s": percentile(shell_times, 50), "shell_plan_p95_s": percentile(shell_times, 95),
                "shell_gaussians": shell_plans[-1].stats.n_gaussians}
    if other_times:
        row["strategies"] = {name: {"plan_p50_s": percentile(t, 50), "plan_p95_s": percentile(t, 95),
                                    "over_magician": percentile(t, 50) / percentile(times, 50)}
                             for name, t in other_times.items()}
    if with_naive and state.spec.planner.occupancy == "geometric":  # the naive reference knows the geometric model only
        t0 = time.perf_counter()
        actions, gains, _, renders = naive_plan(state, frames, params)
        row["naive_s"] = time.perf_counter() - t0
        row["naive_renders"] = renders
        row["naive_over_optimised"] = row["naive_s"] / row["plan_p50_s"]
        row["same_answer"] = actions == plan.actions and bool(np.allclose(gains, plan.gains, rtol=1e-4, atol=1e-3))
    return row


def format_row(r: dict) -> str:
    naive = f", naive {r['naive_s']:.2f} s ({r['naive_over_optimised']:.1f}x, same answer: {r['same_answer']})" if "naive_s" in r else ""
    shell = (f"; with the shell added (fallback{' on' if r['fallen_back'] else ' off'} here): p50 "
             f"{1000 * r['shell_plan_p50_s']:.0f} ms, {r['shell_gaussians']} Gaussians" if "shell_plan_p50_s" in r else "")
    return (f"step {r['step']:3d}: plan p50 {1000 * r['plan_p50_s']:.0f} ms, p95 {1000 * r['plan_p95_s']:.0f} ms, "
            f"occupancy {1000 * r['stages_s'].get('occupancy', 0.0):.0f} ms, {r['poses_rendered']} poses, "
            f"{r['gaussians']} Gaussians, {r['ms_per_distinct_pose']:.2f} ms/pose{naive}{shell}")


def print_table(report: dict) -> None:
    head = ("step", "plan p50 ms", "plan p95 ms", "occupancy ms", "poses", "ms/pose", "renders/s", "Gaussians", "naive s",
            "naive/opt", "same")
    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in report["checkpoints"]:
        cells = (r["step"], f"{1000 * r['plan_p50_s']:.0f}", f"{1000 * r['plan_p95_s']:.0f}",
                 f"{1000 * r['stages_s'].get('occupancy', 0.0):.0f}", r["poses_rendered"],
                 f"{r['ms_per_distinct_pose']:.2f}", f"{r['renders_per_s']:.0f}", r["gaussians"],
                 f"{r.get('naive_s', float('nan')):.2f}", f"{r.get('naive_over_optimised', float('nan')):.1f}",
                 r.get("same_answer", "-"))
        print("| " + " | ".join(str(c) for c in cells) + " |")
    first, last = report["checkpoints"][0], report["checkpoints"][-1]
    print(f"\nobserve() p50 {report['observe_p50_ms']:.0f} ms (p95 {report['observe_p95_ms']:.0f} ms) per "
          f"456x256 frame; plan after {last['step']} / after {first['step']} steps: "
          f"{last['plan_p50_s'] / first['plan_p50_s']:.2f}x")


if __name__ == "__main__":
    sys.exit(main())
