"""``magician-train-occupancy``: generate snapshots, fit ``shell_fill``, train the U-Net, evaluate.

Every stage is seeded and resumable: episodes already written are skipped, training continues
from its checkpoint. ``all`` runs the whole recipe into one folder.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one torch thread per process: shared cores thrash with more

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Sequence  # noqa: E402

import numpy as np  # noqa: E402

from magician.schemas import DEFAULT_OCCUPANCY_WEIGHTS  # noqa: E402


@dataclass(frozen=True)
class EpisodePlan:
    """One episode of the data: the scene (generator, seed, yaw, scale), the driver, the density."""

    split: str
    kind: str
    seed: int
    strategy: str
    density: float
    yaw: float
    scale: float
    steps: tuple[int, ...]
    weights: str | None = None  # the driver imagines with these learned weights (a second round); None: geometric
    mesh: str | None = None  # a mesh file instead of a generator (the held-out meshes; kind is its stem)

    @property
    def filename(self) -> str:
        driver = self.strategy if self.weights is None else f"{self.strategy}-{Path(self.weights).stem}"
        return f"{self.kind}_{self.seed}_{driver}_{self.density:.2f}.npz"


DRIVERS = ("random", "frontier", "greedy")


def _jitter(rng: np.random.Generator, kind: str) -> dict:
    """An episode's proxy density (0.5-2x, log-uniform), yaw and scale (less on indoor floors)."""
    indoor = kind.startswith("indoor")
    return {"density": float(round(math.exp(rng.uniform(math.log(0.5), math.log(2.0))), 2)),
            "yaw": float(rng.uniform(0, 2 * math.pi)),
            "scale": float(rng.uniform(0.9, 1.1) if indoor else rng.uniform(0.8, 1.25))}


def training_plan(seed: int, per_kind: int, val_per_kind: int) -> list[EpisodePlan]:
    from .scenes import TRAINING_SEED_BASE, training_kinds
    from .snapshots import TRAINING_STEPS

    rng = np.random.default_rng(seed)
    plans = []
    for k, kind in enumerate(training_kinds()):
        for i in range(per_kind + val_per_kind):
            split = "train" if i < per_kind else "val"
            plans.append(EpisodePlan(split, kind, TRAINING_SEED_BASE + 100 * k + i, DRIVERS[(k + i) % len(DRIVERS)],
                                     **_jitter(rng, kind), steps=TRAINING_STEPS))
    return plans


SECOND_ROUND_SEED_OFFSET = 50
"""Second-round episodes take seeds 50.. within each generator's block of 100: disjoint from the first's."""


def second_round_plan(seed: int, per_kind: int, weights: Path) -> list[EpisodePlan]:
    """Training episodes driven by magician imagining with ``weights`` (issue 11 §4's second round):
    the look-ahead leads the robot to states the first round's drivers rarely reach (far behind
    the first surfaces, along imagined ones), and those are the states the model is used in."""
    from .scenes import TRAINING_SEED_BASE, training_kinds
    from .snapshots import TRAINING_STEPS

    rng = np.random.default_rng([seed, 2])
    plans = []
    for k, kind in enumerate(training_kinds()):
        for i in range(per_kind):
            plans.append(EpisodePlan("train", kind, TRAINING_SEED_BASE + 100 * k + SECOND_ROUND_SEED_OFFSET + i,
                                     "magician", **_jitter(rng, kind), steps=TRAINING_STEPS,
                                     weights=str(Path(weights).resolve())))
    return plans


def evaluation_plan() -> list[EpisodePlan]:
    """Benchmark-seed scenes (seed 0, as ``magician-bench`` builds them), greedy, density 1."""
    from magician.simulator.scenes.library import PROCEDURAL_SCENES

    from .snapshots import EVALUATION_STEPS

    return [EpisodePlan("eval", kind, 0, "greedy", 1.0, 0.0, 1.0, EVALUATION_STEPS) for kind in PROCEDURAL_SCENES]


MESH_SPLIT = "meshes"
"""Where the episodes on mesh files go: scored apart from the procedural eval split (quality_meshes.md,
ranking_meshes.md), since they answer another question: does the model carry over to meshes no
generator made?"""


def mesh_evaluation_plan(meshes: Sequence[str | Path]) -> list[EpisodePlan]:
    """The evaluation episodes (greedy, density 1, start 0) on mesh files, loaded as magician-bench loads them."""
    from .snapshots import EVALUATION_STEPS

    return [EpisodePlan(MESH_SPLIT, Path(m).stem, 0, "greedy", 1.0, 0.0, 1.0, EVALUATION_STEPS, mesh=str(Path(m).resolve()))
            for m in meshes]


def run_plan(plan: EpisodePlan, out: Path) -> str:
    """One episode into ``OUT/<split>/<file>`` (skipped when there); returns its scene kind."""
    import torch

    from magician.service.occupancy import LearnedOccupancy, load_weights
    from magician.simulator.ground_truth import visible_surface

    from .scenes import labelled_mesh, labelled_scene
    from .snapshots import run_episode, save_snapshots

    torch.set_num_threads(1)
    target = out / plan.split / plan.filename
    if target.is_file():  # another process did it meanwhile
        return plan.kind
    target.parent.mkdir(parents=True, exist_ok=True)
    labelled = labelled_mesh(plan.mesh) if plan.mesh else labelled_scene(plan.kind, plan.seed, plan.yaw, plan.scale)
    scored = plan.split in ("eval", MESH_SPLIT)
    gt = visible_surface(labelled.scene, progress=False) if scored else None  # for the gain ranking
    occupancy = None if plan.weights is None else LearnedOccupancy(load_weights(Path(plan.weights)))
    snapshots = run_episode(labelled, plan.strategy, plan.density, plan.seed, steps=plan.steps, gt_points=gt,
                            occupancy=occupancy)
    for s in snapshots:
        s.meta.update(yaw=plan.yaw, scale=plan.scale, split=plan.split, **({"mesh": plan.mesh} if plan.mesh else {}))
    save_snapshots(target, snapshots)
    return plan.kind


def generate(plans: Sequence[EpisodePlan], out: Path, progress: bool = True, shard: tuple[int, int] = (0, 1),
             jobs: int = 1) -> None:
    """Run the episodes of ``plans`` not yet on disk, in ``jobs`` worker processes (one torch
    thread each); ``shard`` (i, n) takes every n-th from the i-th, so n separate commands can
    share the work too (each episode is one file, written atomically)."""
    from tqdm import tqdm

    index, count = shard
    todo = [p for k, p in enumerate(plans) if k % count == index and not (out / p.split / p.filename).is_file()]
    # One episode of every generator before the second of any: a run stopped early still covers them all.
    todo.sort(key=lambda p: p.seed % 100)
    with tqdm(total=len(todo), desc="episodes", unit="episode", disable=not progress) as bar:
        for kind in _each(run_plan, [(plan, out) for plan in todo], jobs):
            bar.set_postfix(scene=kind)
            bar.update(1)


def _each(fn, calls: Sequence[tuple], jobs: int):
    """``fn(*call)`` for every call, yielding the results: in order in this process when ``jobs`` <= 1,
    else as they finish in ``jobs`` worker processes."""
    if jobs <= 1:
        for call in calls:
            yield fn(*call)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn, not fork: a forked child inherits torch's thread pools and Embree state mid-use.
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        for done in as_completed([pool.submit(fn, *call) for call in calls]):
            yield done.result()


def add_visible_distances(path: Path) -> str:
    """Give the snapshots of one episode file written before visible-surface labels existed their
    ``visible_distance`` (rebuilding the scene from their metadata); returns the file's name."""
    import torch

    from .scenes import labelled_from_meta
    from .snapshots import has_visible_distances, load_snapshots, save_snapshots

    torch.set_num_threads(1)
    if has_visible_distances(path):
        return path.name
    snapshots = load_snapshots(path)
    first = snapshots[0]
    labelled = labelled_from_meta(first.meta, first.seed)
    proxies = first.proxies()  # one lattice per episode: every snapshot of the file shares it
    visible = labelled.visible_distance(proxies.positions.numpy(), proxies.spacing).astype(np.float16)
    for s in snapshots:
        s.visible_distance = visible
    save_snapshots(path.resolve(), snapshots)  # through a link, into the file it names
    return path.name


def stage_labels(out: Path, progress: bool, jobs: int = 1) -> None:
    """``add_visible_distances`` over every episode file of OUT that lacks them."""
    from tqdm import tqdm

    from .snapshots import has_visible_distances

    files = [f for split in ("train", "val", "eval", MESH_SPLIT) for f in sorted((out / split).glob("*.npz"))
             if not has_visible_distances(f)]
    with tqdm(total=len(files), desc="labels", unit="episode", disable=not progress) as bar:
        for name in _each(add_visible_distances, [(f,) for f in files], jobs):
            bar.set_postfix(file=name)
            bar.update(1)


def load_split(out: Path, split: str):
    from .snapshots import load_snapshots

    files = sorted((out / split).glob("*.npz"))
    if not files:
        raise SystemExit(f"magician-train-occupancy: no snapshots in {out / split}; run the 'data' stage first")
    return [s for f in files for s in load_snapshots(f)]


def stage_fit_shell(out: Path) -> dict:
    from .fit import fit_shell_fill

    parameters, sweep = fit_shell_fill(load_split(out, "train"))
    result = {"parameters": asdict(parameters), "sweep": sweep}
    (out / "shell_fill.json").write_text(json.dumps(result, indent=1))
    print(f"shell_fill: {asdict(parameters)}")
    return result


def stage_train(out: Path, steps: int, seed: int, progress: bool, crop: int = 24, target: str = "sheet",
                unseen_reach: int = 8, into: Path | None = None) -> Path:
    """Train on OUT's train split, calibrate on its val split; checkpoint and weights go to ``into``
    (default OUT)."""
    import torch

    from .dataset import samples_of
    from .fit import TrainConfig, fit_temperature, train_network, write_weights

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    train = samples_of(load_split(out, "train"), target, unseen_reach)
    val = samples_of(load_split(out, "val"), target, unseen_reach)
    config = TrainConfig(steps=steps, seed=seed, crop=crop)
    into = into or out
    into.mkdir(parents=True, exist_ok=True)
    net, losses = train_network(train, config, checkpoint=into / "checkpoint.pt", progress=progress)
    temperature, bias = fit_temperature(net, val)
    path = into / "weights.pt"
    write_weights(path, net, temperature, bias, {
        "train_steps": steps, "crop": crop, "seed": seed, "train_samples": len(train), "val_samples": len(val),
        "final_loss": float(np.mean(losses[-100:])), "lattice": "jittered proxy lattice, C order (x, y, z)",
        "target": target, "second_round_episodes": sum("_magician-" in f.name for f in (out / "train").glob("*.npz"))},
        unseen_reach)
    print(f"trained {steps} steps in {time.perf_counter() - t0:.0f} s: loss {losses[0]:.3f} -> "
          f"{np.mean(losses[-100:]):.3f}; temperature {temperature:.3f}, bias {bias:.3f}; wrote {path}")
    return path


def evaluation_models(out: Path, weights: Path | None) -> dict:
    """geometric, shell_fill (fitted constants when OUT/shell_fill.json exists) and learned (when
    weights exist)."""
    from magician.service.occupancy import GeometricOccupancy, LearnedOccupancy, ShellFillOccupancy, ShellFillParameters
    from magician.service.occupancy import load_weights

    models = {"geometric": GeometricOccupancy()}
    fitted = out / "shell_fill.json"
    models["shell_fill"] = ShellFillOccupancy(
        ShellFillParameters(**json.loads(fitted.read_text())["parameters"]) if fitted.is_file() else None)
    weights = weights or (out / "weights.pt" if (out / "weights.pt").is_file() else None)
    if weights is not None:
        models["learned"] = LearnedOccupancy(load_weights(weights))
    return models


def scored_splits(out: Path) -> list[tuple[str, str]]:
    """(split, output suffix) of the splits the evaluate and rank stages score: the procedural eval
    split, and the mesh files' when the data stage ran with ``--meshes``."""
    return [("eval", "")] + ([(MESH_SPLIT, "_meshes")] if any((out / MESH_SPLIT).glob("*.npz")) else [])


def _write_table(out: Path, stem: str, split: str, table, markdown) -> None:
    """OUT/<stem>.json and OUT/<stem>.md, and the markdown on stdout under the split's name."""
    (out / f"{stem}.json").write_text(json.dumps(table, indent=1))
    text = markdown(table)
    (out / f"{stem}.md").write_text(text + "\n")
    print(f"{split}:\n{text}")


def stage_evaluate(out: Path, weights: Path | None, target: str = "sheet") -> dict:
    """OUT/quality.{json,md} (and OUT/quality_meshes.* for the mesh files); returns the eval split's table."""
    from .quality import quality_markdown, quality_table

    tables = {}
    for split, suffix in scored_splits(out):
        tables[split] = quality_table(load_split(out, split), evaluation_models(out, weights), target)
        _write_table(out, f"quality{suffix}", split, tables[split], quality_markdown)
    return tables["eval"]


def stage_rank(out: Path, weights: Path | None) -> dict:
    """OUT/ranking.{json,md} (and OUT/ranking_meshes.* for the mesh files); returns the eval split's table."""
    from magician.simulator.ground_truth import visible_surface

    from .gain_ranking import gain_ranking, ranking_markdown
    from .scenes import labelled_from_meta

    tables = {}
    for split, suffix in scored_splits(out):
        snapshots = [s for s in load_split(out, split) if "covered" in s.state]
        scenes = {}
        for s in snapshots:
            if s.meta["scene"] not in scenes:
                labelled = labelled_from_meta(s.meta, 0)
                scenes[s.meta["scene"]] = (labelled, visible_surface(labelled.scene, progress=False))
        tables[split] = gain_ranking(snapshots, scenes, evaluation_models(out, weights))
        _write_table(out, f"ranking{suffix}", split, tables[split], ranking_markdown)
    return tables["eval"]


def ship(weights: Path, name: str) -> Path:
    """Copy ``weights`` into the package as ``name`` with its prediction on the reference volume."""
    import torch

    from magician.service.occupancy.learned import SHIPPED_WEIGHTS_DIR, load_weights, recorded_prediction

    payload = torch.load(weights, weights_only=True)
    payload["metadata"]["recorded_prediction"] = recorded_prediction(load_weights(weights))
    target = SHIPPED_WEIGHTS_DIR / f"{name}.pt"
    torch.save(payload, target)
    print(f"shipped {weights} as {target} ({target.stat().st_size / 1e6:.1f} MB)")
    return target


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="magician-train-occupancy",
        description="Train the learned occupancy of the MAGICIAN planner on procedural scenes (CPU, one torch "
        "thread), fit the shell_fill baseline, and score every model on benchmark-seed snapshots.",
        epilog="Stages: data (episodes -> OUT/{train,val,eval}/*.npz), fit-shell (OUT/shell_fill.json), train "
        "(OUT/checkpoint.pt, OUT/weights.pt), evaluate (OUT/quality.{json,md}), rank (gain ranking of the first-step "
        "candidates, OUT/ranking.{json,md}); 'all' runs them in order. "
        "'labels' adds the visible-surface distances to episode files written without them. "
        "'ship' copies OUT/weights.pt into the package as --name, with its prediction on a fixed input.",
    )
    parser.add_argument("stage", choices=("data", "labels", "fit-shell", "train", "evaluate", "rank", "all", "ship"))
    parser.add_argument("--name", default=DEFAULT_OCCUPANCY_WEIGHTS,
                        help=f"ship stage: the weights' name in the package (default {DEFAULT_OCCUPANCY_WEIGHTS}, "
                        "the planner's default)")
    parser.add_argument("--out", type=Path, required=True, help="working folder of the run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episode plan and of training (default 0)")
    parser.add_argument("--episodes-per-kind", type=int, default=3, help="training episodes per generator (default 3)")
    parser.add_argument("--val-per-kind", type=int, default=1, help="validation episodes per generator (default 1)")
    parser.add_argument("--steps", type=int, default=2500, help="optimiser steps (default 2500)")
    parser.add_argument("--crop", type=int, default=24, help="edge of the random training crops, cells (default 24)")
    parser.add_argument("--weights", type=Path, help="weights file to evaluate (default OUT/weights.pt)")
    parser.add_argument("--target", choices=("solid", "sheet", "visible"), default="sheet",
                        help="train / evaluate: what counts as occupied: sheet (within 0.87 spacings of the true "
                        "surface), visible (within 0.87 spacings of the surface some allowed camera sees, without the "
                        "faces inside other solids) or solid (the sheet and the inside of the solids) (default sheet)")
    parser.add_argument("--unseen-reach", type=int, default=8, metavar="CELLS",
                        help="train: also predict never-seen points within CELLS lattice cells of a seen one; 0: "
                        "never-seen points keep the prior 0.5 (default 8)")
    parser.add_argument("--second-round", type=Path, metavar="WEIGHTS",
                        help="data stage: also run training episodes driven by magician imagining with WEIGHTS (the "
                        "first round's OUT/weights.pt, say), then train on both rounds")
    parser.add_argument("--second-round-per-kind", type=int, default=1, metavar="N",
                        help="second-round episodes per generator (default 1)")
    parser.add_argument("--rounds", type=int, choices=(1, 2), default=1,
                        help="all: 2 trains a first model (OUT/round1/), runs the second round's episodes with it "
                        "(as --second-round), and trains the final model on both rounds (default 1: no second round, "
                        "the recipe of unet_v2; a second round with visible labels planned worse, see the README)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="data stage: worker processes, one torch thread each (default 1; 2 on two cores)")
    parser.add_argument("--shard", default="0/1", metavar="I/N",
                        help="data stage: run every N-th episode from the I-th, to share the work between N processes")
    parser.add_argument("--meshes", nargs="+", default=[], metavar="FILE",
                        help="data stage: also run the evaluation episode on these mesh files (Z-up, metres; "
                        "loaded as magician-bench --scenes FILE loads them), into OUT/meshes/; evaluate and rank then "
                        "score them apart (quality_meshes.md, ranking_meshes.md). Never trained on")
    parser.add_argument("--split", nargs="+", choices=("train", "val", "eval", MESH_SPLIT), default=None,
                        help="data stage: only the episodes of these splits (default: all)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out, progress = args.out, not args.no_progress
    out.mkdir(parents=True, exist_ok=True)
    times = {}
    t0 = time.perf_counter()
    if args.stage in ("data", "all"):
        index, count = (int(v) for v in args.shard.split("/"))
        plans = training_plan(args.seed, args.episodes_per_kind, args.val_per_kind) + evaluation_plan()
        plans += mesh_evaluation_plan(args.meshes)
        if args.second_round is not None:
            if not args.second_round.is_file():
                raise SystemExit(f"magician-train-occupancy: --second-round {args.second_round}: no such weights file")
            plans += second_round_plan(args.seed, args.second_round_per_kind, args.second_round)
        plans = [p for p in plans if args.split is None or p.split in args.split]
        generate(plans, out, progress, shard=(index, count), jobs=args.jobs)
        times["data"] = time.perf_counter() - t0
    if args.stage == "labels":
        stage_labels(out, progress, args.jobs)
        times["labels"] = time.perf_counter() - t0
    if args.stage in ("fit-shell", "all"):
        t = time.perf_counter()
        stage_fit_shell(out)
        times["fit-shell"] = time.perf_counter() - t
    if args.stage == "all" and args.rounds == 2:  # round 1's model drives the second round's episodes
        t = time.perf_counter()
        first = stage_train(out, args.steps, args.seed, progress, args.crop, args.target, args.unseen_reach,
                            into=out / "round1")
        times["train-round1"] = time.perf_counter() - t
        t = time.perf_counter()
        generate(second_round_plan(args.seed, args.second_round_per_kind, first), out, progress, jobs=args.jobs)
        times["data-round2"] = time.perf_counter() - t
    if args.stage in ("train", "all"):
        t = time.perf_counter()
        stage_train(out, args.steps, args.seed, progress, args.crop, args.target, args.unseen_reach)
        times["train"] = time.perf_counter() - t
    if args.stage in ("evaluate", "all"):
        t = time.perf_counter()
        stage_evaluate(out, args.weights, args.target)
        times["evaluate"] = time.perf_counter() - t
    if args.stage in ("rank", "all"):
        t = time.perf_counter()
        stage_rank(out, args.weights)
        times["rank"] = time.perf_counter() - t
    if args.stage == "ship":
        ship(args.weights or out / "weights.pt", args.name)
    times["total"] = time.perf_counter() - t0
    (out / f"times_{args.stage}.json").write_text(json.dumps(times, indent=1))
    print("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
