"""One closed-loop exploration episode: the simulator plays the robot, the planner daemon plans.

Per step the robot captures a depth frame, sends it with its pose over the client SDK, asks for a
plan, and executes the first ``execute_steps`` moves that the true mesh allows. Coverage is measured
here, on the simulator side, against the visible-surface ground truth; the planner never sees it.

The robot executes a plan's *actions* from its true state (as a real robot executes commands), so
with pose noise (``pose_noise_m`` / ``pose_noise_deg``, supplementary B.3) the planner plans from
the noisy pose it was told while the robot moves, senses and is scored at its true pose.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Protocol, Sequence

import numpy as np

from magician.client import PlannerClient
from magician.schemas import (ActionSpace, Intrinsics, MoveReport, PlannerOptions, PlanParams, PlanResult, SessionSpec,
                              depth_to_points)

from .metrics import CoverageTracker, auc, final_coverage
from .novel_views import NovelViews
from .pose_noise import PoseNoise
from .rig import Rig, simulator_for
from .scenes.mesh import Scene
from .sensor import DepthSensor


@dataclass
class EpisodeConfig:
    steps: int = 100
    start: int = 0
    strategy: str = "magician"
    seed: int = 0
    horizon: Optional[int] = None
    beam_width: Optional[int] = None
    execute_steps: Optional[int] = None
    explored_fraction: Optional[float] = None  # the planner's "explored" threshold (default: its own)
    plan_timeout: float = 120.0
    observe_timeout: float = 30.0
    planning_scale: Optional[float] = None  # planning resolution relative to the sensor's (default 1/8)
    proxy_density: Optional[float] = None  # proxy points relative to the planner's default
    occupancy: Optional[str] = None  # the planner's occupancy model (default: its own, 'geometric')
    occupancy_weights: Optional[str] = None  # a learned model's weights by name (default: the shipped ones)
    discount: Optional[float] = None  # gamma of the accumulated gain (default: the planner's)
    gain_stall_plans: Optional[int] = None  # PlanParams.gain_stall_plans (default: the planner's)
    pose_noise_m: float = 0.0  # sigma of the translation noise on the poses the planner receives, metres per axis
    pose_noise_deg: float = 0.0  # sigma of the rotation noise (random axis) on those poses, degrees
    return_beams: bool = False  # ask every plan for its final beams (a viewer draws them)


class EpisodeObserver(Protocol):
    """Something that watches an episode as it runs: a viewer, a recorder, a bag writer.

    ``step`` counts frames: frame 0 is the first one, before any plan; the plan of step ``k`` is
    made after frame ``k``. Observers must not change the arrays they are given.
    """

    def on_frame(self, step: int, depth: np.ndarray, pose: np.ndarray, sent_pose: np.ndarray, intrinsics: Intrinsics,
                 coverage: float, last_move: Optional[MoveReport]) -> None:
        """A frame was captured at the true ``pose`` and sent with ``sent_pose`` (noisy or not)."""

    def on_plan(self, step: int, plan: PlanResult, session) -> None:
        """The plan asked after frame ``step``; ``session`` is the SDK session (e.g. for ``state``)."""

    def close(self) -> None:
        """The episode ended (also after an error): flush and release."""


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
    horizon = config.horizon or defaults.horizon  # 0 means "the planner's", as None does
    params = defaults.merged(
        beam_width=config.beam_width or None,
        horizon=horizon,
        # more moves per plan than it looks ahead is clamped to the look-ahead, not an error
        execute_steps=min(config.execute_steps or defaults.execute_steps, horizon),
        explored_fraction=config.explored_fraction,
        discount=config.discount,
        gain_stall_plans=config.gain_stall_plans,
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
        planner=PlannerOptions(proxy_density=config.proxy_density or 1.0,
                               **({"occupancy": config.occupancy} if config.occupancy else {}),
                               **({"occupancy_weights": config.occupancy_weights} if config.occupancy_weights else {})),
        label=f"{scene.name} start {config.start} {config.strategy}",
    )


class _EpisodeLoop:
    """One running episode inside its session: the robot's true pose and what was recorded so far.

    Every frame is captured at the true pose and sent with the pose the planner is told (noisy
    or not); coverage is scored on the true one.
    """

    def __init__(self, session, rig: Rig, tracker: CoverageTracker, noise: PoseNoise, space: ActionSpace,
                 config: EpisodeConfig, pose: np.ndarray, observers: Sequence[EpisodeObserver] = ()):
        self.session, self.rig, self.tracker, self.noise, self.space, self.config = session, rig, tracker, noise, space, config
        self.observers = list(observers)
        self.pose = pose
        self.poses: list[np.ndarray] = [pose]
        self.actions: list[str] = []
        self.statuses: list[str] = []
        self.plan_times: list[float] = []
        self.observe_times: list[float] = []
        self.coverage: list[float] = []
        self.coverage.append(self.capture())

    def capture(self, last_move: Optional[MoveReport] = None) -> float:
        """Render at the true pose, send the frame (with what became of the move tried since the
        previous one), and return the coverage after it."""
        sensor, pose = self.rig.sensor, self.pose
        depth = sensor.render(pose)
        sent_pose = self.noise(pose)
        t0 = time.perf_counter()
        self.session.observe(depth, sent_pose, timeout=self.config.observe_timeout, last_move=last_move)
        self.observe_times.append(time.perf_counter() - t0)
        coverage = self.tracker.update(depth_to_points(depth, sensor.intrinsics, pose, sensor.max_range))
        step = len(self.coverage)  # the frame about to be appended
        for observer in self.observers:
            observer.on_frame(step, depth, pose, sent_pose, sensor.intrinsics, coverage, last_move)
        return coverage

    def done(self) -> bool:
        """The step budget is spent (the first frame is step 0)."""
        return len(self.coverage) > self.config.steps

    def step(self, bar) -> None:
        """One plan, and as many of its moves as the robot executes (at least one step of the budget)."""
        t0 = time.perf_counter()
        plan = self.session.plan(timeout=self.config.plan_timeout,
                                 **({"return_beams": True} if self.config.return_beams else {}))
        self.plan_times.append(time.perf_counter() - t0)
        self.statuses.append(plan.status.value)
        for observer in self.observers:
            observer.on_plan(len(self.coverage) - 1, plan, self.session)
        if len(plan.actions) == 0:
            # Nothing to execute: the robot holds still; the budget still runs out. ("explored"
            # with moves is advice that the robot may stop; the protocol spends the whole
            # budget, so the episode goes on with the plan's moves.)
            self.coverage.append(self.coverage[-1])
            self.poses.append(self.pose)
            self.actions.append(f"hold:{plan.status.value}")
            bar.update(1)
            return
        for action, planned in zip(plan.actions[: plan.execute_steps], plan.poses):
            if self.done():
                break
            moved = self._execute(action, planned)
            bar.update(1)
            if not moved:
                break  # the rest of the plan started from a pose we did not reach: replan
        bar.set_postfix(coverage=f"{self.coverage[-1]:.3f}")

    def _execute(self, action: str, planned: np.ndarray) -> bool:
        """Try one planned move from the true pose; sense where the robot stands afterwards.

        ``planned``: the pose [4, 4] the plan reaches with it, in the planner's frame (noisy poses
        included), which the report names as the move's target."""
        robot = self.rig.robot
        target = execute_action(self.space, self.pose, action)
        if target is None:
            robot.refused_moves += 1  # the action does not exist at the true pose (noise misled the plan)
        moved = target is not None and robot.try_move(self.pose, target)
        # The robot knows what its safety layer did, and says so with the next frame: the planner
        # need not guess a refusal from the poses (pose noise would fool that guess).
        travelled = None if moved or target is None else robot.free_fraction(self.pose[:3, 3], target[:3, 3])
        report = MoveReport(outcome="made" if moved else "refused", target=np.asarray(planned)[:3, 3].tolist(),
                            travelled=travelled)
        if moved:
            self.pose = target
        # A real robot keeps sensing where it stands.
        self.actions.append(action if moved else f"refused:{action}")
        self.coverage.append(self.capture(report))
        self.poses.append(self.pose)
        return moved


def run_episode(
    client: PlannerClient,
    scene: Scene,
    gt_points: np.ndarray,
    config: EpisodeConfig,
    progress: bool = True,
    novel_views: Optional[NovelViews] = None,
    observers: Sequence[EpisodeObserver] = (),
) -> EpisodeResult:
    """Explore ``scene`` for ``config.steps`` moves from start pose ``config.start``.

    With ``novel_views`` (selected on the same ``gt_points``), ``extra["novel_view_coverage"]`` is the
    covered fraction of what those views see, at the end of the episode (supplementary B.1).
    ``observers`` see every frame and plan as the episode runs; each is closed when it ends."""
    from tqdm import tqdm

    t_begin = time.perf_counter()
    spec = scene.spec
    rig = simulator_for(scene)  # one BVH shared by the sensor and the robot's safety layer
    tracker = CoverageTracker(gt_points, spec.coverage_epsilon)
    session_spec = session_spec_for(scene, config, rig.sensor)
    # Seeded by (seed, start): reproducible, and the same for every strategy on the same start.
    noise = PoseNoise(config.pose_noise_m, config.pose_noise_deg, seed=(config.seed, config.start))

    try:
        with client.create_session(session_spec) as session:
            loop = _EpisodeLoop(session, rig, tracker, noise, session_spec.action_space, config,
                                spec.start_pose(config.start), observers)
            bar = tqdm(total=config.steps, desc=f"{scene.name}/{config.strategy}/start{config.start}",
                       disable=not progress, unit="step", leave=False)
            while not loop.done():
                loop.step(bar)
            bar.close()
    finally:
        for observer in observers:
            observer.close()

    extra = {"pose_noise_m": config.pose_noise_m, "pose_noise_deg": config.pose_noise_deg} if noise.enabled else {}
    if novel_views is not None:
        extra["novel_view_coverage"] = novel_views.coverage_of(tracker.covered)
    coverage = loop.coverage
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
        poses=[np.asarray(p).tolist() for p in loop.poses],
        actions=loop.actions,
        refused_moves=rig.robot.refused_moves,
        plan_statuses=loop.statuses,
        plan_times_s=loop.plan_times,
        observe_times_s=loop.observe_times,
        wall_time_s=time.perf_counter() - t_begin,
        n_gt_points=int(len(gt_points)),
        extra=extra,
    )


def execute_action(space: ActionSpace, T_wc: np.ndarray, action: str) -> Optional[np.ndarray]:
    """The pose [4, 4] that ``action`` reaches from the true pose ``T_wc``, or ``None`` when that
    action does not exist there (off the drone grid, forward out of the planar area).

    Without pose noise this is exactly the pose the planner planned (both sides apply the same
    action space to the same pose); with noise the planner planned from the pose it was told.
    """
    state = space.snap(T_wc)
    for label, new_state in space.neighbours(state):
        if label == action:
            return space.pose(new_state)
    return None
