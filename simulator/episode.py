"""One closed-loop exploration episode: the simulator plays the robot, the planner daemon plans.

Per step the robot captures a depth frame, sends it with its pose over the client SDK, asks for a
plan, and executes the first ``execute_steps`` moves that the true mesh allows. Coverage is measured
here, on the simulator side, against the visible-surface ground truth; the planner never sees it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from magician.client import PlannerClient
from magician.schemas import PlannerOptions, PlanParams, PlanStatus, SessionSpec, depth_to_points

from .metrics import CoverageTracker, auc, final_coverage
from .robot import Robot
from .scenes import Scene
from .sensor import DepthSensor, RayCaster


@dataclass
class EpisodeConfig:
    steps: int = 100
    start: int = 0
    strategy: str = "magician"
    seed: int = 0
    horizon: Optional[int] = None
    beam_width: Optional[int] = None
    execute_steps: Optional[int] = None
    plan_timeout: float = 120.0
    observe_timeout: float = 30.0
    planning_scale: Optional[float] = None  # planning resolution relative to the sensor's (default 1/8)
    proxy_density: Optional[float] = None  # proxy points relative to the planner's default


@dataclass
class EpisodeResult:
    scene: str
    scene_hash: str
    strategy: str
    start: int
    seed: int
    steps: int
    coverage: list[float]
    auc: float
    final_coverage: float
    poses: list[list[list[float]]]
    actions: list[str]
    refused_moves: int
    plan_statuses: list[str]
    plan_times_s: list[float]
    observe_times_s: list[float]
    wall_time_s: float
    n_gt_points: int
    extra: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "EpisodeResult":
        return cls(**json.loads(Path(path).read_text()))


def session_spec_for(scene: Scene, config: EpisodeConfig, sensor: DepthSensor) -> SessionSpec:
    """The session the simulator opens: bounds and action space from the scene spec, our sensor."""
    defaults = PlanParams()
    horizon = config.horizon or defaults.horizon
    params = PlanParams(
        beam_width=config.beam_width or defaults.beam_width,
        horizon=horizon,
        execute_steps=min(config.execute_steps or defaults.execute_steps, horizon),
    )
    return SessionSpec(
        bounds=scene.spec.bounds,
        action_space=scene.spec.action_space(),
        sensor_intrinsics=sensor.intrinsics,
        sensor_range=scene.spec.sensor_range,
        strategy=config.strategy,
        params=params,
        seed=config.seed,
        planning_intrinsics=None if config.planning_scale is None else sensor.intrinsics.scaled(config.planning_scale),
        planner=PlannerOptions(proxy_density=config.proxy_density or 1.0),
        label=f"{scene.name} start {config.start} {config.strategy}",
    )


def run_episode(
    client: PlannerClient,
    scene: Scene,
    gt_points: np.ndarray,
    config: EpisodeConfig,
    progress: bool = True,
) -> EpisodeResult:
    """Explore ``scene`` for ``config.steps`` moves from start pose ``config.start``."""
    from tqdm import tqdm

    t_begin = time.perf_counter()
    spec = scene.spec
    caster = RayCaster(scene.mesh)  # one BVH shared by the sensor and the robot's safety layer
    sensor = DepthSensor(scene.mesh, max_range=spec.sensor_range, caster=caster)
    robot = Robot(scene.mesh, clearance=spec.robot_clearance, caster=caster)
    tracker = CoverageTracker(gt_points, spec.coverage_epsilon)
    session_spec = session_spec_for(scene, config, sensor)

    pose = spec.start_pose(config.start)
    poses, actions, statuses = [pose], [], []
    plan_times, observe_times = [], []

    with client.create_session(session_spec) as session:

        def capture() -> float:
            depth = sensor.render(pose)
            t0 = time.perf_counter()
            session.observe(depth, pose, timeout=config.observe_timeout)
            observe_times.append(time.perf_counter() - t0)
            return tracker.update(depth_to_points(depth, sensor.intrinsics, pose, spec.sensor_range))

        coverage = [capture()]
        bar = tqdm(total=config.steps, desc=f"{scene.name}/{config.strategy}/start{config.start}",
                   disable=not progress, unit="step", leave=False)
        while len(coverage) <= config.steps:
            t0 = time.perf_counter()
            plan = session.plan(timeout=config.plan_timeout)
            plan_times.append(time.perf_counter() - t0)
            statuses.append(plan.status.value)
            if plan.status is not PlanStatus.OK or len(plan.actions) == 0:
                # Nothing to execute: the robot holds still; the budget still runs out.
                coverage.append(coverage[-1])
                poses.append(pose)
                actions.append(f"hold:{plan.status.value}")
                bar.update(1)
                continue
            for target, action in list(zip(plan.poses, plan.actions))[: plan.execute_steps]:
                if len(coverage) > config.steps:
                    break
                if robot.try_move(pose, target):
                    pose = np.asarray(target)
                    actions.append(action)
                    coverage.append(capture())
                else:
                    # A real robot keeps sensing where it stands; the new frame also tells the
                    # planner that the move was refused.
                    actions.append(f"refused:{action}")
                    coverage.append(capture())
                poses.append(pose)
                bar.update(1)
                if actions[-1].startswith("refused:"):
                    break  # the rest of the plan started from a pose we did not reach: replan
            bar.set_postfix(coverage=f"{coverage[-1]:.3f}")
        bar.close()

    return EpisodeResult(
        scene=scene.name,
        scene_hash=scene.hash,
        strategy=config.strategy,
        start=config.start,
        seed=config.seed,
        steps=config.steps,
        coverage=[float(c) for c in coverage],
        auc=auc(coverage),
        final_coverage=final_coverage(coverage),
        poses=[np.asarray(p).tolist() for p in poses],
        actions=actions,
        refused_moves=robot.refused_moves,
        plan_statuses=statuses,
        plan_times_s=plan_times,
        observe_times_s=observe_times,
        wall_time_s=time.perf_counter() - t_begin,
        n_gt_points=int(len(gt_points)),
    )
