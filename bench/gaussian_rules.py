"""Ablation: does the way an occupancy model's prediction becomes Imagined Gaussians decide whether
its look-ahead pays? A script that measures and prints, not a planner.

With the ``learned`` model, ~51-66 % of a move's rendered gain comes from Gaussians the view sees
through others and never marks seen (``bench/gain_sources.py``): the skin that ``drop_hidden``
leaves of a filled volume is semi-transparent (opacity 0.5-0.9), so its far side shows through
its near side. Each variant below changes only how the prediction is rendered; the occupancy,
the search and the robot stay the same. Episodes run in-process (no Zenoh, as
``bench/imagination_oracle.py``), every variant on the same scenes and starts, and the table is
the paired magician - greedy and variant - shipped differences with bootstrap 95 % intervals.

    python bench/gaussian_rules.py --scenes castle statue --starts 0 1 --variants shipped keep_hidden

Variants:
- ``shipped``: as the planner does it (Gaussians at occupancy > 0.5, opacity = occupancy, the
  hidden inside a filled volume dropped);
- ``keep_hidden``: the hidden ones kept, so a volume's inside stops the rays that cross its skin;
- ``occlude_hidden``: kept, but worth nothing (novelty 0): no view can ever see them;
- ``opaque``: every Gaussian rendered with opacity 0.99 (the collision checker keeps the model's);
- ``opaque_weighted``: opaque, and a Gaussian's novelty is its occupancy (the chance it is there);
- ``geometric_near``: not a rendering rule but a hybrid occupancy: the geometric model's thin shell
  wherever it reaches (within three shell thicknesses of an observed surface), the model's own
  prediction deeper in the occluded space.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from magician.schemas import PlannerOptions  # noqa: E402
from magician.service import pipeline  # noqa: E402
from magician.service.gaussians import build_gaussians, hidden_inside  # noqa: E402
from magician.service.occupancy import PRIOR_OCCUPANCY, GeometricOccupancy, create_occupancy  # noqa: E402
from magician.simulator.ground_truth import visible_surface  # noqa: E402
from magician.simulator.scenes import load_scene  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from imagination_oracle import closed_loop  # noqa: E402
from paired_comparison import summary  # noqa: E402

VARIANTS = ("shipped", "keep_hidden", "occlude_hidden", "opaque", "opaque_weighted", "geometric_near")
_render_effects = pipeline.render_effects


def use_variant(variant: str) -> None:
    """Swap the pipeline's Gaussian construction and rendering for ``variant``'s (this process only)."""

    def build(proxies, occupancy, scale_factor=0.5, drop_hidden=False):
        if variant == "geometric_near":
            shell = GeometricOccupancy().predict(proxies)  # the prior 0.5 exactly where its shell ends
            occupancy = torch.where(shell != PRIOR_OCCUPANCY, shell, occupancy)
        if variant not in ("keep_hidden", "occlude_hidden") or not drop_hidden:
            return build_gaussians(proxies, occupancy, scale_factor, drop_hidden)
        gaussians = build_gaussians(proxies, occupancy, scale_factor, drop_hidden=False)
        if variant == "occlude_hidden":
            hidden = hidden_inside(occupancy > PRIOR_OCCUPANCY, proxies.lattice_shape)[gaussians.proxy_index]
            gaussians = replace(gaussians, novelty=torch.where(hidden, torch.zeros_like(gaussians.novelty),
                                                               gaussians.novelty))
        return gaussians

    def render(gaussians, poses, intrinsics, d_th, max_range, blocks=None):
        if variant.startswith("opaque") and len(gaussians):
            novelty = gaussians.novelty * gaussians.opacities if variant == "opaque_weighted" else gaussians.novelty
            gaussians = replace(gaussians, opacities=torch.full_like(gaussians.opacities, 0.99), novelty=novelty)
            blocks = None  # the blocks' footprint bounds depend on the opacities
        return _render_effects(gaussians, poses, intrinsics, d_th, max_range, blocks)

    pipeline.build_gaussians = build
    pipeline.render_effects = render


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["castle", "statue"])
    parser.add_argument("--starts", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--occupancy", default="learned", help="occupancy model (default: learned)")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--out", default="runs/bench/gaussian_rules.jsonl", help="rows, resumable")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    key = lambda r: (r["scene"], r["start"], r["strategy"], r["variant"], r["occupancy"], r["steps"])  # noqa: E731
    done = {key(r) for r in rows}
    for variant in args.variants:
        use_variant(variant)
        for name in args.scenes:
            scene = load_scene(name)
            gt = visible_surface(scene, progress=False)
            for start in args.starts:
                for strategy in ("magician", "greedy"):
                    row = {"scene": name, "start": start, "strategy": strategy, "variant": variant,
                           "occupancy": args.occupancy, "steps": args.steps}
                    if key(row) in done:
                        continue
                    result = closed_loop(scene, gt, strategy, start, args.steps,
                                         lambda _: create_occupancy(PlannerOptions(occupancy=args.occupancy)))
                    row.update(auc=result["auc"], final=result["final"], wall_s=result["wall_s"])
                    rows.append(row)
                    with out.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                    print(f"{variant:15s} {name} start {start} {strategy:8s}: AUC {row['auc']:.3f} "
                          f"final {row['final']:.3f} ({row['wall_s']:.0f} s)", flush=True)
    auc_of = {key(r)[:4]: r["auc"] for r in rows if r["occupancy"] == args.occupancy and r["steps"] == args.steps}
    runs = [(s, st) for s in args.scenes for st in args.starts]

    def paired(a, b):
        d = np.array([auc_of[(s, st) + a] - auc_of[(s, st) + b] for s, st in runs
                      if (s, st) + a in auc_of and (s, st) + b in auc_of])
        if not len(d):
            return "n/a"
        s = summary(d)
        return f"{s['mean']:+.3f} [{s['ci_low']:+.3f}, {s['ci_high']:+.3f}] ({s['wins']}/{s['losses']} of {s['n']})"

    print(f"\n{args.occupancy}, {len(runs)} scene-starts, {args.steps} steps; AUC differences, bootstrap 95 % interval (pairs)")
    print("| variant | magician AUC | magician - greedy | magician - shipped magician | greedy - shipped greedy |")
    print("|---|---:|---|---|---|")
    for v in args.variants:
        mags = [auc_of[(s, st, "magician", v)] for s, st in runs if (s, st, "magician", v) in auc_of]
        print(f"| {v} | {np.mean(mags):.3f} | {paired(('magician', v), ('greedy', v))} | "
              f"{paired(('magician', v), ('magician', 'shipped'))} | {paired(('greedy', v), ('greedy', 'shipped'))} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
