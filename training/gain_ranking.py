"""Gain ranking: does an occupancy model's rendered gain order the first-step candidates the way
the true gain does? The cheap, low-variance link between occupancy quality and planning.

The true gain of a candidate ray-casts the mesh at the planning resolution and counts, with the
planner's depth weighting, the pixels whose surface point lies within the coverage radius of an
uncovered ground-truth point. The rendered gain is the planner's own ``G(c)`` on the model's
Imagined Gaussians.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.stats import spearmanr

from magician.schemas import DEFAULT_SENSOR_INTRINSICS, depth_to_points
from magician.schemas.messages import PLANNING_SCALE
from magician.service.gain import depth_threshold, depth_weight
from magician.service.gaussians import build_gaussians
from magician.service.occupancy import OccupancyModel
from magician.service.pipeline import render_effects
from magician.simulator.sensor import DepthSensor

from .scenes import LabelledScene
from .snapshots import Snapshot


def candidate_poses(scene, pose: np.ndarray) -> np.ndarray:
    """[B, 4, 4] poses of every move the action space offers from ``pose`` (a rotation included)."""
    space = scene.spec.action_space()
    return np.stack([space.pose(state) for _, state in space.neighbours(space.snap(pose))])


def true_gains(sensor: DepthSensor, poses: np.ndarray, gt_tree: cKDTree, covered: np.ndarray, epsilon: float,
               d_th: float) -> np.ndarray:
    intrinsics = sensor.intrinsics.scaled(PLANNING_SCALE)
    depths = sensor.render_many(poses, intrinsics)
    gains = []
    for depth, pose in zip(depths, poses):
        valid = np.isfinite(depth) & (depth > 0) & (depth <= sensor.max_range)  # depth_to_points' pixels, same order
        points = depth_to_points(depth, intrinsics, pose, sensor.max_range)
        weight = depth_weight(torch.as_tensor(depth[valid]), d_th, sensor.max_range).numpy()
        _, index = gt_tree.query(points, distance_upper_bound=epsilon)
        found = index < len(covered)
        novel = np.zeros(len(points), dtype=bool)
        novel[found] = ~covered[index[found]]
        gains.append(float(weight[novel].sum()))
    return np.asarray(gains)


def rendered_gains(proxies, model: OccupancyModel, scene, poses: np.ndarray) -> np.ndarray:
    """The planner's G(c) of each of ``poses`` on ``model``'s Imagined Gaussians of ``proxies``."""
    gaussians = build_gaussians(proxies, model.predict(proxies), drop_hidden=model.drops_hidden)
    camera = DEFAULT_SENSOR_INTRINSICS.scaled(PLANNING_SCALE)  # the simulator's sensor, as the planner sees it
    effects = render_effects(gaussians, poses, camera, depth_threshold(scene.spec.bounds), scene.spec.sensor_range)
    return np.asarray([e.gain(gaussians.novelty) for e in effects])


def gain_ranking(snapshots: Sequence[Snapshot], scenes: Mapping[str, tuple[LabelledScene, np.ndarray]],
                 models: Mapping[str, OccupancyModel]) -> dict:
    """{model: {"spearman": mean rho, "top1": fraction, "n": snapshots, "scenes": {scene: the same}}}
    over the snapshots whose candidates' true gains are not all equal; ``scenes``: scene name →
    (scene, ground-truth points)."""
    from magician.simulator.rig import simulator_for

    per_model: dict[str, list[tuple[str, float, bool]]] = {name: [] for name in models}
    rigs, trees = {}, {}
    for snapshot in snapshots:
        name = snapshot.meta["scene"]
        labelled, gt = scenes[name]
        if name not in rigs:
            rigs[name], trees[name] = simulator_for(labelled.scene), cKDTree(gt)
        poses = candidate_poses(labelled.scene, snapshot.state["pose"])
        covered = np.unpackbits(snapshot.state["covered"])[: len(gt)].astype(bool)
        truth = true_gains(rigs[name].sensor, poses, trees[name], covered, labelled.scene.spec.coverage_epsilon,
                           depth_threshold(labelled.scene.spec.bounds))
        if np.ptp(truth) == 0:
            continue
        proxies = snapshot.proxies()  # once per snapshot, shared by the models
        for model_name, model in models.items():
            rendered = rendered_gains(proxies, model, labelled.scene, poses)
            rho = 0.0 if np.ptp(rendered) == 0 else float(spearmanr(rendered, truth).statistic)
            per_model[model_name].append((name, rho, bool(truth[int(np.argmax(rendered))] == truth.max())))

    def pooled(rows):
        return {"spearman": float(np.mean([r for _, r, _ in rows])) if rows else float("nan"),
                "top1": float(np.mean([t for _, _, t in rows])) if rows else float("nan"), "n": len(rows)}

    return {name: {**pooled(rows), "scenes": {scene: pooled([r for r in rows if r[0] == scene])
                                              for scene in dict.fromkeys(r[0] for r in rows)}}
            for name, rows in per_model.items()}


def ranking_markdown(table: dict) -> str:
    """The pooled table, then Spearman rho per scene (a model can win the mean and lose a scene)."""
    lines = ["| model | Spearman rho | top-1 agreement | snapshots |", "|---|---:|---:|---:|"]
    for name, row in table.items():
        lines.append(f"| {name} | {row['spearman']:.3f} | {row['top1']:.3f} | {row['n']} |")
    scenes = list(dict.fromkeys(scene for row in table.values() for scene in row.get("scenes", {})))
    if scenes:
        lines += ["", "| scene | " + " | ".join(f"rho {name}" for name in table) + " |",
                  "|---|" + "---:|" * len(table)]
        for scene in scenes:
            cells = [table[name].get("scenes", {}).get(scene) for name in table]
            lines.append(f"| {scene} | " + " | ".join("-" if c is None else f"{c['spearman']:.3f}" for c in cells) + " |")
    return "\n".join(lines)
