"""Snapshots of a session's proxy state along simulated episodes, with their labels.

An episode runs the planner core in process (no daemon): the simulator renders the depth at the
robot's true pose, the session integrates it, the snapshot steps copy the proxies' state, and the
strategy's first move is executed through the robot's safety layer. A snapshot holds enough to
rebuild the :class:`ProxyPoints` exactly, so every occupancy model (and every later feature
version) can be evaluated on the same data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from magician.schemas import ObserveRequest, PlannerOptions, SessionSpec, depth_to_points
from magician.service.occupancy import OccupancyModel
from magician.service.proxies import VIEW_AZIMUTH_BINS, VIEW_ELEVATION_BINS, ProxyPoints, proxy_count
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.episode import execute_action
from magician.simulator.metrics import CoverageTracker
from magician.simulator.rig import simulator_for

from .scenes import LabelledScene

TRAINING_STEPS = (0, 1, 2, 4, 8, 16, 32, 64)
EVALUATION_STEPS = (1, 5, 10, 25, 50)
_STATE = ("n_in_frustum", "n_behind", "surface_distance", "swept", "occlusion_depth")


@dataclass
class Snapshot:
    """The proxies' state at one step of one episode, and the true occupancy of every proxy."""

    bounds: np.ndarray  # [2, 3] min, max
    count: int
    seed: int
    state: dict[str, np.ndarray]  # the _STATE arrays and view_hist (bit-packed)
    labels: np.ndarray  # [P] bool
    meta: dict = field(default_factory=dict)  # scene, kind, strategy, step, density, robot
    true_distance: np.ndarray | None = None  # [P] float16 spacings to the true surface, capped (older files: None)
    visible_distance: np.ndarray | None = None  # [P] float16 spacings to the visible surface, capped (older: None)

    def sheet_labels(self) -> np.ndarray:
        """[P] bool: within ``LABEL_BAND_FACTOR`` spacings of the true surface (the surface as a
        sheet, without the solid inside it), for models trained to imagine surfaces."""
        from .scenes import LABEL_BAND_FACTOR

        if self.true_distance is None:
            raise ValueError("this snapshot was written without true-surface distances (before sheet labels "
                             "existed): regenerate the data stage")
        # float16 distances: the tolerance keeps the band's edge, the solid labels its exact cut
        return self.labels & (self.true_distance.astype(np.float32) <= np.float32(LABEL_BAND_FACTOR) + 1e-3)

    def visible_labels(self) -> np.ndarray:
        """[P] bool: within ``LABEL_BAND_FACTOR`` spacings of the *visible* surface. The sheet
        without the faces no camera can see (inside a wall, under a building): a model that
        imagines those holds Gaussians that no view ever observes, and a look-ahead planner then
        chases their gain for good (the bridge's plateaus, issue 11)."""
        from .scenes import LABEL_BAND_FACTOR

        if self.visible_distance is None:
            raise ValueError("this snapshot was written without visible-surface distances: run the 'labels' "
                             "stage (magician-train-occupancy labels --out DIR) or regenerate the data")
        return self.visible_distance.astype(np.float32) <= np.float32(LABEL_BAND_FACTOR) + 1e-3

    def proxies(self, device: str = "cpu") -> ProxyPoints:
        """The :class:`ProxyPoints` exactly as they were."""
        from magician.schemas import Box

        proxies = ProxyPoints.create(Box(min=self.bounds[0], max=self.bounds[1]), self.count, self.seed, device)
        for name in _STATE:
            setattr(proxies, name, torch.as_tensor(self.state[name]).to(device))
        proxies.n_in_frustum = proxies.n_in_frustum.to(torch.int32)
        proxies.n_behind = proxies.n_behind.to(torch.int32)
        proxies.ever_in_view = proxies.n_in_frustum > 0
        bits = np.unpackbits(self.state["view_hist"], axis=1)[:, : VIEW_ELEVATION_BINS * VIEW_AZIMUTH_BINS]
        proxies.view_hist = torch.as_tensor(bits.astype(bool)).reshape(len(proxies), VIEW_ELEVATION_BINS,
                                                                        VIEW_AZIMUTH_BINS).to(device)
        return proxies


def capture(proxies: ProxyPoints, truth: tuple[np.ndarray, np.ndarray], meta: dict, count: int, seed: int,
            visible_distance: np.ndarray | None = None) -> Snapshot:
    state = {name: getattr(proxies, name).cpu().numpy().copy() for name in _STATE}
    state["n_in_frustum"] = state["n_in_frustum"].astype(np.int16)
    state["n_behind"] = state["n_behind"].astype(np.int16)
    state["view_hist"] = np.packbits(proxies.view_hist.flatten(1).cpu().numpy(), axis=1)
    bounds = np.array([proxies.bounds.min, proxies.bounds.max], dtype=np.float64)
    labels, distance = truth
    return Snapshot(bounds, count, seed, state, labels.copy(), dict(meta), distance.astype(np.float16),
                    None if visible_distance is None else visible_distance.astype(np.float16))


def run_episode(labelled: LabelledScene, strategy: str, density: float, seed: int, start: int = 0,
                steps: Sequence[int] = TRAINING_STEPS, gt_points: np.ndarray | None = None,
                occupancy: OccupancyModel | None = None) -> list[Snapshot]:
    """Snapshots at ``steps`` of one in-process episode of ``strategy`` from start ``start``; the
    planner imagines with ``occupancy`` (default: geometric), so a second round of data can be
    driven by a planner that uses the first round's model and visits the states it leads to.

    With ``gt_points`` (the scene's visible surface, as the bench scores coverage) each snapshot
    also records which of them are covered (``state["covered"]``, bit-packed), for the gain ranking.
    """
    scene = labelled.scene
    rig = simulator_for(scene)
    space = scene.spec.action_space()
    spec = SessionSpec(bounds=scene.spec.bounds, action_space=space, sensor_intrinsics=rig.sensor.intrinsics,
                       sensor_range=scene.spec.sensor_range, strategy=strategy, seed=seed,
                       planner=PlannerOptions(proxy_density=density))
    state = SessionState("training", spec, torch.device("cpu"), STRATEGIES[strategy], occupancy)
    count = proxy_count(density)
    truth = labelled.truth(state.proxies.positions.numpy(), state.proxies.spacing)
    visible = labelled.visible_distance(state.proxies.positions.numpy(), state.proxies.spacing, gt_points)
    meta = {"scene": scene.name, "kind": labelled.kind, "strategy": strategy, "density": density,
            "robot": scene.spec.robot, "start": start}
    tracker = None if gt_points is None else CoverageTracker(gt_points, scene.spec.coverage_epsilon)
    pose = scene.spec.start_pose(start % scene.spec.n_starts)
    snapshots = []
    for step in range(max(steps) + 1):
        depth = rig.sensor.render(pose)
        state.integrate(ObserveRequest(seq=step, depth=depth, pose=pose))
        if tracker is not None:
            tracker.update(depth_to_points(depth, rig.sensor.intrinsics, pose, rig.sensor.max_range))
        if step in steps:
            snapshot = capture(state.proxies, truth, {**meta, "step": step}, count, seed, visible)
            snapshot.state["pose"] = np.asarray(pose, dtype=np.float64).copy()
            if tracker is not None:
                snapshot.state["covered"] = np.packbits(tracker.covered)
            snapshots.append(snapshot)
        if step == max(steps):
            break
        plan = state.plan(spec.params)
        for action in plan.actions[: plan.execute_steps]:
            target = execute_action(space, pose, action)
            if target is None or not rig.robot.try_move(pose, target):
                break
            pose = target
    return snapshots


def save_snapshots(path: Path, snapshots: Sequence[Snapshot]) -> None:
    """One compressed ``.npz`` per episode (written atomically: a crash leaves no half file)."""
    arrays: dict[str, np.ndarray] = {}
    for i, s in enumerate(snapshots):
        arrays[f"{i}/bounds"], arrays[f"{i}/labels"] = s.bounds, s.labels
        arrays[f"{i}/header"] = np.array([s.count, s.seed], dtype=np.int64)
        arrays[f"{i}/meta"] = np.array(repr(s.meta))
        if s.true_distance is not None:
            arrays[f"{i}/true_distance"] = s.true_distance
        if s.visible_distance is not None:
            arrays[f"{i}/visible_distance"] = s.visible_distance
        for name, value in s.state.items():
            arrays[f"{i}/{name}"] = value
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def has_visible_distances(path: Path) -> bool:
    """Whether every snapshot of an episode file records ``visible_distance`` (reads the file's
    index only, not its arrays)."""
    with np.load(path) as data:
        names = set(data.files)
    return all(f"{key[: -len('header')]}visible_distance" in names for key in names if key.endswith("/header"))


def load_snapshots(path: Path) -> list[Snapshot]:
    import ast

    data = np.load(path)
    n = len({key.split("/")[0] for key in data.files})
    out = []
    for i in range(n):
        state = {name: data[f"{i}/{name}"] for name in (*_STATE, "view_hist", "pose", "covered")
                 if f"{i}/{name}" in data.files}
        count, seed = (int(v) for v in data[f"{i}/header"])
        distance, visible = (data[f"{i}/{name}"] if f"{i}/{name}" in data.files else None
                             for name in ("true_distance", "visible_distance"))
        out.append(Snapshot(data[f"{i}/bounds"], count, seed, state, data[f"{i}/labels"].astype(bool),
                            ast.literal_eval(str(data[f"{i}/meta"])), distance, visible))
    return out


def start_pose_snapshots(labelled: LabelledScene, density: float, seed: int, counts: Sequence[int] = (2, 5)) -> list[Snapshot]:
    """Snapshots after integrating the frames at the scene's first ``k`` start poses, for each ``k`` in
    ``counts``: no planner chooses the views, so the set stays put when a strategy, the action space
    or the collision test changes (a random episode's snapshots moved the shipped model's occluded
    AUROC between 0.79 and 0.94 on unchanged weights as such changes landed)."""
    scene = labelled.scene
    rig = simulator_for(scene)
    spec = SessionSpec(bounds=scene.spec.bounds, action_space=scene.spec.action_space(),
                       sensor_intrinsics=rig.sensor.intrinsics, sensor_range=scene.spec.sensor_range,
                       strategy="random", seed=seed, planner=PlannerOptions(proxy_density=density))
    state = SessionState("snapshots", spec, torch.device("cpu"), STRATEGIES["random"])
    truth = labelled.truth(state.proxies.positions.numpy(), state.proxies.spacing)
    visible = labelled.visible_distance(state.proxies.positions.numpy(), state.proxies.spacing)
    meta = {"scene": scene.name, "kind": labelled.kind, "strategy": "start_poses", "density": density,
            "robot": scene.spec.robot}
    snapshots = []
    for k in range(max(counts)):
        pose = scene.spec.start_pose(k % scene.spec.n_starts)
        state.integrate(ObserveRequest(seq=k, depth=rig.sensor.render(pose), pose=pose))
        if k + 1 in counts:
            snapshots.append(capture(state.proxies, truth, {**meta, "step": k + 1}, proxy_count(density), seed, visible))
    return snapshots
