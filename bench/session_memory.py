"""What sessions really cost in memory, next to ``service/budget.py``'s estimate: one row per proxy
density and occupancy model, measured in-process on the built-in castle. A script that measures and
prints, not a test.

    python bench/session_memory.py                               # densities 0.5 1 4 16, geometric and learned
    python bench/session_memory.py --densities 64 --steps 4      # the largest, briefly
    python bench/session_memory.py --method front_to_back        # the tensor compositor (as on CUDA)

Each row runs in a fresh process (so one row's allocator state cannot hide another's growth): the
session is created after torch, the renderer's kernels and the occupancy weights are loaded, then
closes the loop for ``--steps`` observe + plan steps (Embree sensor, the robot's safety layer), then
fills the surface map to a frame short of its cap (``MAX_MAP_POINTS``) with a slab of points at the
bottom of the bounds, below every camera, takes two more steps (their frames merge into the nearly
full map), fills it to the cap and takes one more: the estimate's worst case, which a short episode
never reaches.

Measured: before every call into the session the C allocator returns its free memory to the system
(``malloc_trim``) and the kernel's peak-RSS mark is reset (``/proc/self/clear_refs``); the call's
peak (VmHWM) minus the RSS before the session was created is its growth. "peak" is the largest over
all calls, "resident" the RSS growth after the last one, "tensors" the bytes of the tensor storages
the session's proxies, map and occupancy model hold then. ratio = estimate / measured peak: the
estimate must stay at or above 1 and should not pass ~2.5.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import subprocess
import sys
import time

# As the daemon (service/cli.py): one OpenMP thread for torch, set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from magician.schemas import ObserveRequest, PlannerOptions, PlanStatus  # noqa: E402
from magician.service import frontier  # noqa: E402
from magician.service import budget  # noqa: E402
from magician.service.occupancy import create_occupancy  # noqa: E402
from magician.service.proxies import proxy_count  # noqa: E402
from magician.service.render import warm_up_renderer  # noqa: E402
from magician.service.session_state import MAX_MAP_POINTS, MAX_POINTS_PER_VOXEL, SessionState  # noqa: E402
from magician.service.strategies import STRATEGIES  # noqa: E402
from magician.simulator.episode import EpisodeConfig, session_spec_for  # noqa: E402
from magician.simulator.rig import simulator_for  # noqa: E402
from magician.simulator.scenes import load_scene  # noqa: E402

_libc = ctypes.CDLL(None)


class PeakMeter:
    """Peak resident-set growth of the calls it wraps, over a baseline taken at construction."""

    def __init__(self):
        if not hasattr(_libc, "malloc_trim"):
            raise SystemExit("session_memory: needs glibc (malloc_trim) and Linux /proc")
        self.baseline = self.settled_rss()
        self.peak = 0
        self.peak_call = ""
        self.working: dict[str, int] = {}  # per kind of call: its largest peak over the RSS before it

    @staticmethod
    def settled_rss() -> int:
        _libc.malloc_trim(0)
        return budget.process_rss_bytes()

    def call(self, name: str, fn, *args, **kwargs):
        before = self.settled_rss()
        with open("/proc/self/clear_refs", "w") as f:  # resets VmHWM to the current RSS
            f.write("5")
        result = fn(*args, **kwargs)
        peak = _vm_hwm()
        if peak - self.baseline > self.peak:
            self.peak, self.peak_call = peak - self.baseline, name
        kind = name.split()[0]
        self.working[kind] = max(self.working.get(kind, 0), peak - before)
        return result


def _vm_hwm() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def fill_map(state: SessionState, meter: PeakMeter, target: int, seed: int = 0) -> int:
    """Add a slab of points at the bottom of the bounds until the map holds ``target`` points: every
    voxel of the slab gets MAX_POINTS_PER_VOXEL jittered points, in batches of a sensor frame's
    pixels (what one observe adds at most). Returns the calls made."""
    batch = state.spec.sensor_intrinsics.width * state.spec.sensor_intrinsics.height
    bounds, v = state.spec.bounds, state.map.voxel_size
    lo, extent = np.asarray(bounds.min), np.asarray(bounds.extent)
    nx, ny = (max(1, int(e // v)) for e in extent[:2])
    layers = math.ceil(MAX_MAP_POINTS / (MAX_POINTS_PER_VOXEL * nx * ny)) + 1  # a slab that holds a full map
    rng = np.random.default_rng(seed)  # a second fill (another seed) passes the full layers, then fills on
    calls, layer = 0, 0
    while len(state.map) < target and layer < layers + 8:
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        cells = np.stack([ix.ravel(), iy.ravel(), np.full(ix.size, layer)], 1).astype(np.float64)
        cells = np.repeat(cells, MAX_POINTS_PER_VOXEL, 0)
        points = (lo + (cells + rng.uniform(0.05, 0.95, cells.shape)) * v).astype(np.float32)
        for first in range(0, len(points), batch):
            if len(state.map) >= target:
                break
            chunk = points[first:first + min(batch, target - len(state.map))]
            meter.call("fill map", state.map.add, torch.from_numpy(chunk).to(state.device))
            calls += 1
        layer += 1
    return calls


def measure_one(density: float, occupancy: str, strategy: str, steps: int, method: str | None,
                scene_name: str) -> dict:
    """One row: a session's measured peak, resident growth and tensor bytes, and its estimate."""
    device = torch.device("cpu")
    scene = load_scene(scene_name)
    rig = simulator_for(scene)
    warm_up_renderer(device)
    largest_pairs = 0
    count_in_view = frontier.count_in_view

    def counted(points, poses, *args):  # the frontier search's largest call, (poses x points)
        nonlocal largest_pairs
        largest_pairs = max(largest_pairs, len(points) * len(poses))
        return count_in_view(points, poses, *args)

    frontier.count_in_view = counted
    if method is not None:
        import magician.service.render.dispatch as render_dispatch

        render_dispatch.resolve_method = lambda device: method  # what the daemon runs on CUDA, here on the CPU
    spec = session_spec_for(scene, EpisodeConfig(strategy=strategy, start=0), rig.sensor)
    spec = spec.model_copy(update={"planner": PlannerOptions(proxy_density=density, occupancy=occupancy)})
    occupancy_model = create_occupancy(spec.planner)  # the weights load once per daemon, before any session
    estimate = budget.estimate_session(spec, device)
    plan_estimate = budget.estimate_plan(spec, spec.params, device, method)
    estimate_total = estimate.resident + max(plan_estimate, estimate.observe)
    no_escape = budget.estimate_plan(spec, spec.params.merged(trap_steps=0), device, method)

    meter = PeakMeter()
    t0 = time.perf_counter()
    state = meter.call("create", SessionState, "bench", spec, device, STRATEGIES[spec.strategy], occupancy_model)
    pose = scene.spec.start_pose(0)
    max_gaussians = escapes = seq = 0

    def step(label: str) -> None:
        nonlocal pose, max_gaussians, seq, escapes
        depth = rig.sensor.render(pose)
        meter.call(f"observe {label}", state.integrate, ObserveRequest(seq=seq, depth=depth, pose=pose))
        seq += 1
        plan = meter.call(f"plan {label}", state.plan, spec.params)
        max_gaussians = max(max_gaussians, plan.stats.n_gaussians)
        escapes += plan.status == PlanStatus.ESCAPE
        if plan.actions and rig.robot.try_move(pose, plan.poses[0]):
            pose = plan.poses[0]

    for k in range(steps):
        step(str(k))
    before_fill = len(state.map)
    # Up to a frame short of the cap, so the next frames merge into an almost full map; then full.
    fill_map(state, meter, MAX_MAP_POINTS - spec.sensor_intrinsics.width * spec.sensor_intrinsics.height)
    for k in range(2):
        step(f"nearly full map {k}")
    fill_map(state, meter, MAX_MAP_POINTS, seed=1)
    step("full map")
    resident = meter.settled_rss() - meter.baseline
    n = proxy_count(density)
    return {
        "density": density, "occupancy": occupancy, "strategy": strategy, "method": method or "auto",
        "proxies": n, "steps": steps, "map_before_fill": before_fill, "map_points": len(state.map),
        "gaussian_fraction": max_gaussians / n, "seconds": time.perf_counter() - t0,
        "peak": meter.peak, "peak_call": meter.peak_call, "resident": resident,
        "plan_working": meter.working.get("plan", 0), "observe_working": max(meter.working.get("observe", 0),
                                                                             meter.working.get("fill", 0)),
        "tensors_proxies": budget.tensor_bytes(state.proxies, state.occupancy),
        "tensors_map": budget.tensor_bytes(state.map),
        "estimate": estimate_total, "estimate_proxies": estimate.proxies, "estimate_map": estimate.map,
        "estimate_plan": plan_estimate, "estimate_observe": estimate.observe, "escapes": escapes,
        "estimate_without_escape": estimate.resident + max(no_escape, estimate.observe),
        "frontier_pairs": largest_pairs, "estimate_frontier_pairs": budget.frontier_pairs(spec),
    }


def print_table(rows: list[dict]) -> None:
    mb = lambda n: f"{n / 1e6:.0f}"  # noqa: E731
    head = ("density", "occupancy", "strategy", "method", "proxies", "G/P", "peak MB (call)", "resident MB",
            "tensors MB prox+occ / map", "plan MB meas / est", "observe MB meas / est",
            "estimate MB prox + map + work", "est. total MB", "ratio", "escapes", "ratio w/o escape",
            "frontier pairs meas / est")
    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        if "error" in r:
            print(f"| {r['density']:g} | {r['occupancy']} | {r['strategy']} | {r['method']} | failed: {r['error']} |")
            continue
        work = max(r["estimate_plan"], r["estimate_observe"])
        cells = (f"{r['density']:g}", r["occupancy"], r["strategy"], r["method"], f"{r['proxies']:,}", f"{r['gaussian_fraction']:.2f}",
                 f"{mb(r['peak'])} ({r['peak_call']})", mb(r["resident"]),
                 f"{mb(r['tensors_proxies'])} / {mb(r['tensors_map'])}",
                 f"{mb(r['plan_working'])} / {mb(r['estimate_plan'])}",
                 f"{mb(r['observe_working'])} / {mb(r['estimate_observe'])}",
                 f"{mb(r['estimate_proxies'])} + {mb(r['estimate_map'])} + {mb(work)}", mb(r["estimate"]),
                 f"{r['estimate'] / max(r['peak'], 1):.2f}", str(r["escapes"]),
                 f"{r['estimate_without_escape'] / max(r['peak'], 1):.2f}",
                 f"{r['frontier_pairs']:,} / {r['estimate_frontier_pairs']:,}" if r["frontier_pairs"] else "-")
        print("| " + " | ".join(cells) + " |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--densities", type=float, nargs="+", default=[0.5, 1.0, 4.0, 16.0])
    parser.add_argument("--occupancy", nargs="+", default=["geometric", "learned"])
    parser.add_argument("--strategy", default="magician")
    parser.add_argument("--steps", type=int, default=20, help="closed-loop steps before the map is filled")
    parser.add_argument("--method", default=None, choices=("compiled", "front_to_back"),
                        help="force the renderer's compositor (default: what the CPU runs)")
    parser.add_argument("--scene", default="castle")
    parser.add_argument("--out", default="runs/bench/session_memory.json")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # a child: one row, JSON on stdout
    args = parser.parse_args(argv)

    if args.one:
        row = measure_one(args.densities[0], args.occupancy[0], args.strategy, args.steps, args.method, args.scene)
        print("ROW " + json.dumps(row))
        return 0
    rows = []
    for density in args.densities:
        for occupancy in args.occupancy:
            command = [sys.executable, __file__, "--one", "--densities", str(density), "--occupancy", occupancy,
                       "--strategy", args.strategy, "--steps", str(args.steps), "--scene", args.scene]
            if args.method:
                command += ["--method", args.method]
            done = subprocess.run(command, capture_output=True, text=True)
            lines = [line for line in done.stdout.splitlines() if line.startswith("ROW ")]
            if done.returncode or not lines:
                tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
                rows.append({"density": density, "occupancy": occupancy, "strategy": args.strategy,
                             "method": args.method or "auto", "error": tail[0][:120]})
            else:
                rows.append(json.loads(lines[0][4:]))
                r = rows[-1]
                print(f"density {density:g} {occupancy}: peak {r['peak'] / 1e6:.0f} MB ({r['peak_call']}), estimate "
                      f"{r['estimate'] / 1e6:.0f} MB, ratio {r['estimate'] / max(r['peak'], 1):.2f} "
                      f"({r['seconds']:.0f} s)", flush=True)
    out = os.path.abspath(args.out)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(rows, f, indent=2)
    print_table(rows)
    print(f"wrote {args.out}")
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
