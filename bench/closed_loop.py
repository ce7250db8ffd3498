"""Closed-loop quality and speed over real Zenoh: strategies x start poses on the built-in scene,
plus planner variants (2x planning resolution, 2x proxy density). A script, not a test.

    python bench/closed_loop.py --steps 100 --starts 0 1 2
    python bench/closed_loop.py --strategies magician --variants default res2x density2x

It starts one daemon on a free loopback port, runs every episode through the client SDK, appends
one JSON line per finished episode to ``--out`` (finished episodes are skipped when re-run), and
prints a table of AUC, final coverage and timings per strategy / variant (mean and std over starts).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from magician.client import PlannerClient
from magician.simulator.demo import free_loopback_port, start_daemon, stop_daemon
from magician.simulator.episode import EpisodeConfig, run_episode
from magician.simulator.ground_truth import visible_surface
from magician.simulator.scenes import load_scene

VARIANTS = {"default": {}, "res2x": {"planning_scale": 0.25}, "density2x": {"proxy_density": 2.0}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="castle")
    parser.add_argument("--strategies", nargs="+", default=["magician", "greedy", "frontier", "random"])
    parser.add_argument("--variants", nargs="+", default=["default"], choices=sorted(VARIANTS))
    parser.add_argument("--starts", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default="runs/bench/closed_loop.jsonl")
    parser.add_argument("--report-only", action="store_true", help="print the table and plot of finished runs, run nothing")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.report_only:
        summarize(load(out), args.steps)
        print(f"wrote {plot_curves(load(out), args.steps, out.with_suffix('.png'))}")
        return 0

    out.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["strategy"], r["variant"], r["start"], r["steps"]) for r in load(out)}
    scene = load_scene(args.scene)
    gt = visible_surface(scene, progress=False)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    daemon = start_daemon(endpoint, "bench", args.device, out.with_suffix(".service.log"))
    try:
        with PlannerClient(connect=endpoint, planner="bench") as client:
            client.wait_until_ready(timeout=60)
            for variant in args.variants:
                for strategy in args.strategies:
                    if variant != "default" and strategy not in ("magician", "greedy"):
                        continue  # the variants change the Imagined-Gaussian gain only
                    for start in args.starts:
                        if (strategy, variant, start, args.steps) in done:
                            continue
                        config = EpisodeConfig(steps=args.steps, start=start, strategy=strategy, seed=args.seed,
                                               plan_timeout=300.0, **VARIANTS[variant])
                        t0 = time.perf_counter()
                        result = run_episode(client, scene, gt, config, progress=False)
                        row = {**asdict(result), "variant": variant, "end_to_end_s": time.perf_counter() - t0}
                        row.pop("poses")
                        with out.open("a") as f:
                            f.write(json.dumps(row) + "\n")
                        print(f"{strategy:9s} {variant:9s} start {start}: AUC {result.auc:.3f} final "
                              f"{result.final_coverage:.3f} plan p50 {1000 * np.median(result.plan_times_s):.0f} ms "
                              f"episode {row['end_to_end_s']:.0f} s refused {result.refused_moves}", flush=True)
    finally:
        stop_daemon(daemon)
    summarize(load(out), args.steps)
    print(f"wrote {plot_curves(load(out), args.steps, out.with_suffix('.png'))}")
    return 0


def load(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def summarize(rows: list[dict], steps: int) -> None:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["steps"] == steps:
            groups.setdefault((r["variant"], r["strategy"]), []).append(r)
    print("\n| variant | strategy | starts | AUC mean ± std | final coverage mean ± std | plan p50 ms | episode s | refused |")
    print("|---|---|---|---|---|---|---|---|")
    for (variant, strategy), rs in sorted(groups.items()):
        auc = np.array([r["auc"] for r in rs])
        fin = np.array([r["final_coverage"] for r in rs])
        plan = np.median(np.concatenate([r["plan_times_s"] for r in rs])) * 1000
        wall = np.mean([r["end_to_end_s"] for r in rs])
        refused = sum(r["refused_moves"] for r in rs)
        print(f"| {variant} | {strategy} | {len(rs)} | {auc.mean():.3f} ± {auc.std():.3f} | "
              f"{fin.mean():.3f} ± {fin.std():.3f} | {plan:.0f} | {wall:.0f} | {refused} |")


def plot_curves(rows: list[dict], steps: int, path: Path) -> Path:
    """Mean coverage curve per (variant, strategy) over the starts, with a +-1 std band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple, list[np.ndarray]] = {}
    for r in rows:
        if r["steps"] == steps:
            groups.setdefault((r["variant"], r["strategy"]), []).append(np.asarray(r["coverage"]))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (variant, strategy), curves in sorted(groups.items()):
        c = np.stack(curves)
        mean, std = c.mean(0), c.std(0)
        label = strategy if variant == "default" else f"{strategy} ({variant})"
        line, = ax.plot(mean, label=f"{label}, n={len(curves)}", linestyle="-" if variant == "default" else "--")
        ax.fill_between(np.arange(len(mean)), mean - std, mean + std, color=line.get_color(), alpha=0.15)
    ax.set(xlabel="step", ylabel="coverage", ylim=(0, 1.02), xlim=(0, steps), title="closed loop on the built-in scene")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
