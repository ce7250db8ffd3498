"""The state of one planning session, owned by one object.

A session is one exploration of one scene by one robot (DESIGN §5). ``integrate`` computes a frame's
contribution completely before it changes anything, so a failing frame leaves the session as it was.
``plan`` hands the session's strategy a read-only view and applies the update it returns, so a
failing plan changes nothing either.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from magician.schemas import (
    ErrorCode,
    MoveReport,
    ObserveReply,
    ObserveRequest,
    PlanParams,
    PlanResult,
    SessionSpec,
    check_depth_shape,
    depth_to_points,
)

from .collision import Refusal
from .errors import ServiceError
from .gaussians import build_gaussians
from .occupancy import GeometricOccupancy, ObservedFrame, OccupancyModel
from .point_cloud import cloud_frame
from .proxies import DepthView, ProxyPoints, proxy_count
from .session_view import PlanOutcome, PlanUpdate, SessionView, StopSignal, Strategy
from .surface_map import SurfaceMap
from .traps import added_nothing

MAX_POINTS_PER_VOXEL = 4
MAX_MAP_POINTS = 4_000_000
"""Cap of a session's surface map (48 MB of float32 points); further points are dropped."""
MAX_REMEMBERED_SEQS = 65_536
"""Sequence numbers remembered for retry detection. A retry of a frame more than this many frames
old would be integrated again; clients retry within seconds, so this never happens in practice."""


@dataclass(frozen=True)
class _MoveNews:
    """What one frame says of the move tried since the previous frame."""

    refusal: Refusal | None
    translated: bool


class SessionState:
    """Surface map, camera history, counters and the seeded random generator of one session.

    ``strategy`` plans for it (the dispatcher looks it up by ``spec.strategy``)."""

    def __init__(self, session_id: str, spec: SessionSpec, device: torch.device, strategy: Strategy,
                 occupancy: OccupancyModel | None = None):
        voxel_size = spec.voxel_size
        max_cells = float(np.max(spec.bounds.extent)) / voxel_size
        if max_cells >= 2**20:
            raise ServiceError(
                ErrorCode.INVALID_ARGUMENT,
                f"map_voxel_size {voxel_size} m is too small for bounds of extent {spec.bounds.extent.tolist()} m: "
                f"{max_cells:.0f} voxels along an axis, at most {2**20 - 1} allowed",
            )
        self.session_id = session_id
        self.spec = spec
        self.device = device
        self.strategy = strategy
        self.created_at = time.time()
        self.map = SurfaceMap(
            voxel_size, MAX_POINTS_PER_VOXEL, device, origin=spec.bounds.min, max_points=MAX_MAP_POINTS
        )
        # The proxies are seeded like everything else: the same seed gives the same lattice jitter.
        self.proxies = ProxyPoints.create(spec.bounds, proxy_count(spec.planner.proxy_density), spec.seed, device)
        self.occupancy: OccupancyModel = occupancy or GeometricOccupancy()
        self.reset()

    @property
    def collision_radius(self) -> float:
        """Clearance of planned moves from mapped obstacles, metres (default: the proxy spacing)."""
        return self.spec.planner.collision_radius or self.proxies.spacing

    def reset(self) -> None:
        """Forget every frame and plan; the random generator restarts from ``spec.seed``."""
        self.map.clear()
        self.proxies.reset()
        self.occupancy.reset()
        self.first_plan_gain: float | None = None  # reference of the 'explored' status
        self.refused_segments: list[Refusal] = []  # moves the robot did not make
        self._last_plan: tuple[np.ndarray, np.ndarray] | None = None  # (start, first target) positions
        self.frames_since_translation = 0  # trap detection: frames since the camera last translated
        self.frames_without_growth = 0  # trap detection (one-step strategies): frames in a row that added nothing
        self.plans_without_gain = 0  # the shell fallback (look-ahead strategies): plans in a row with little gain
        self.reports_move = False  # the client has said what became of a move: no more guessing
        self.camera_poses: list[np.ndarray] = []  # [4, 4] float64 camera-to-world, one per frame
        self.last_seq: int | None = None
        self._recent_seqs: set[int] = set()
        self._recent_order: deque[int] = deque()
        self.n_plans = 0
        self.rng = np.random.default_rng(self.spec.seed)

    @property
    def n_frames(self) -> int:
        return len(self.camera_poses)

    @property
    def current_pose(self) -> np.ndarray | None:
        """Camera-to-world pose of the last integrated frame, or ``None`` before any."""
        return self.camera_poses[-1] if self.camera_poses else None

    def integrate(self, request: ObserveRequest) -> ObserveReply:
        """Integrate one posed frame (a depth image, or a point cloud) into the surface map and the
        proxies.

        A ``seq`` seen before is acknowledged (``integrated=False``) without touching the state.
        """
        if request.seq in self._recent_seqs:
            return self._observe_reply(request.seq, integrated=False, n_valid=0, n_added=0)
        views, points = self._frame_views(request)
        inside = points[self.spec.bounds.contains(points)]
        move = self._learn_refused_move(request.pose, request.last_move)
        # Commit: proxies.integrate_views and map.add are each all-or-nothing, the rest cannot fail.
        inside_t = torch.from_numpy(inside).to(self.device)
        update = self.proxies.integrate_views(views, self.spec.sensor_range, inside_t)
        radius = self.collision_radius
        swept = self.proxies.sweep(*self._body_path(request.pose), radius, self.spec.action_space.body_band(radius))
        self.occupancy.observe(self.proxies, ObservedFrame(update, swept, np.asarray(request.pose, dtype=np.float64)))
        n_added = self.map.add(inside_t)
        self.frames_without_growth = self.frames_without_growth + 1 if added_nothing(n_added, len(inside)) else 0
        self.camera_poses.append(np.array(request.pose, dtype=np.float64))
        # The highest seq, not the latest: a client attaching after a restart resumes after it, and
        # frames arriving out of order must not make it resend (and the planner drop) newer ones.
        self.last_seq = request.seq if self.last_seq is None else max(self.last_seq, request.seq)
        self._remember_seq(request.seq)
        self._commit_move(move, reported=request.last_move is not None)
        return self._observe_reply(request.seq, integrated=True, n_valid=int(points.shape[0]), n_added=n_added)

    def _frame_views(self, request: ObserveRequest) -> tuple[list[DepthView], np.ndarray]:
        """The frame as posed pinhole depth views, and its world points within range [M, 3]: the
        depth image itself, or a point cloud's cube of views (:mod:`.point_cloud`)."""
        if request.points is not None:
            cloud = cloud_frame(request.points, request.pose, request.points_frame or "world", self.spec.sensor_range)
            return cloud.views, cloud.points
        intrinsics = request.intrinsics or self.spec.sensor_intrinsics
        depth = request.depth_metres()
        try:
            check_depth_shape(depth, intrinsics)
        except ValueError as exc:
            source = "the request's intrinsics" if request.intrinsics else "the session's sensor_intrinsics"
            raise ServiceError(ErrorCode.INVALID_ARGUMENT, f"depth: {exc} (from {source})") from None
        points = depth_to_points(depth, intrinsics, request.pose, max_range=self.spec.sensor_range)
        return [DepthView(depth, intrinsics, request.pose)], points

    def _body_path(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The segment the robot's body swept to reach ``pose``: from the last frame's camera centre
        when the two are at most one move (x 1.5, for pose noise) apart, else just the new centre
        (a client may stream frames that were not taken one move apart, and the path between is
        unknown)."""
        here = np.asarray(pose, dtype=np.float64)[:3, 3]
        if self.current_pose is None:
            return here, here
        before = self.current_pose[:3, 3]
        reach = 1.5 * self.spec.action_space.max_move_length
        return (before if np.linalg.norm(here - before) <= reach else here), here

    def _remember_seq(self, seq: int) -> None:
        self._recent_seqs.add(seq)
        self._recent_order.append(seq)
        if len(self._recent_order) > MAX_REMEMBERED_SEQS:
            self._recent_seqs.discard(self._recent_order.popleft())

    def _observe_reply(self, seq: int, integrated: bool, n_valid: int, n_added: int) -> ObserveReply:
        return ObserveReply(
            seq=seq,
            integrated=integrated,
            n_valid_pixels=n_valid,
            n_points_added=n_added,
            n_map_points=len(self.map),
            n_frames=self.n_frames,
        )

    def view(self, stop: StopSignal | None = None) -> SessionView:
        """What a strategy reads of this session (it needs at least one frame); ``stop`` is the
        plan's deadline and cancellation."""
        return SessionView(
            stop=stop or StopSignal(),
            spec=self.spec,
            camera_poses=tuple(self.camera_poses),
            map=self.map,
            proxies=self.proxies,
            occupancy=self.occupancy,
            refused_segments=tuple(self.refused_segments),
            collision_radius=self.collision_radius,
            first_plan_gain=self.first_plan_gain,
            n_plans=self.n_plans,
            rng_state=self.rng.bit_generator.state,
            frames_since_translation=self.frames_since_translation,
            frames_without_growth=self.frames_without_growth,
            plans_without_gain=self.plans_without_gain,
        )

    def plan(self, params: PlanParams, return_beams: bool = False, stop: StopSignal | None = None) -> PlanResult:
        """Ask the session's strategy for a trajectory from the current pose, then apply the
        strategy's update; a strategy that raises leaves the session as it was."""
        return self.plan_outcome(params, return_beams, stop).result

    def plan_outcome(self, params: PlanParams, return_beams: bool = False, stop: StopSignal | None = None) -> PlanOutcome:
        """:meth:`plan`, returning the update it applied too (for the journal)."""
        if self.current_pose is None:
            raise ServiceError(
                ErrorCode.FAILED_PRECONDITION, "plan needs at least one observe: the current pose is unknown"
            )
        outcome = self.strategy(self.view(stop), params, return_beams)
        self.apply(outcome.update)
        return outcome

    def apply(self, update: PlanUpdate) -> None:
        """The one place a plan changes the session: the generator's draws, the reference of
        'explored', the move the robot was sent (read by the next frame), the plan count."""
        if update.rng_state is not None:
            self.rng.bit_generator.state = update.rng_state
        if self.first_plan_gain is None and update.first_plan_gain is not None:
            self.first_plan_gain = update.first_plan_gain
        if update.plans_without_gain is not None:
            self.plans_without_gain = update.plans_without_gain
        self._last_plan = update.sent
        self.n_plans += 1

    def _learn_refused_move(self, pose: np.ndarray, report: MoveReport | None) -> _MoveNews:
        """What the new frame says of the move tried since the previous one (computed, not applied:
        :meth:`_commit_move` applies it once the frame is integrated).

        A client's report is believed: "refused" records the move (the one it names, else the last
        plan's first move) with the stop it describes; "made" never records one, whatever the poses
        say, so pose noise is not taken for a refusal. A client that has never reported gets the old
        guess: a new frame taken where the last plan started, although that plan's first move was a
        translation, means the safety layer refused it (or the robot chose not to go). Without this a
        deterministic planner replans the same refused move forever, since the map holds nothing
        that blocks it (the obstacle is still unseen). Only a frame counts as news: plan() retried
        without one changes nothing. The refused segment starts at the grid pose the robot plans
        from, so that the plans that follow see it blocked even when the pose it reports is noisy.
        """
        here = np.asarray(pose, dtype=np.float64)[:3, 3]
        if self.current_pose is None:
            return _MoveNews(None, translated=False)
        space = self.spec.action_space
        before = self.current_pose[:3, 3]
        start = space.camera_centre(space.snap(self.current_pose))
        moved_far = bool(np.linalg.norm(here - before) >= 0.25 * space.max_move_length)  # pose noise is not a move
        target = self._last_plan[1] if self._last_plan is not None else None
        if report is None and (self.reports_move or self._last_plan is None):
            return _MoveNews(None, translated=moved_far)
        if report is None:  # the guess, for clients that never report
            sent_start, target = self._last_plan
            length = np.linalg.norm(target - sent_start)
            refused = length > 1e-6 and np.linalg.norm(here - sent_start) < 0.25 * length
            return _MoveNews(Refusal(start, target) if refused else None, translated=moved_far)
        if report.target is not None:
            target = np.asarray(report.target, dtype=np.float64)
        if report.outcome == "made":
            translated = moved_far if target is None else bool(np.linalg.norm(target - start) > 1e-6)
            return _MoveNews(None, translated=translated)
        # Refused: not a translation, however far the (noisy) pose seems to have gone.
        if target is None or np.linalg.norm(target - start) <= 1e-6:
            return _MoveNews(None, translated=False)  # a refused turn in place, or a move the planner cannot place
        contact = None if report.contact is None else np.asarray(report.contact, dtype=np.float64)
        return _MoveNews(Refusal(start, target, report.travelled, contact), translated=False)

    def _commit_move(self, move: _MoveNews, reported: bool) -> None:
        """Apply what :meth:`_learn_refused_move` found; the last plan's move is consumed."""
        if move.refusal is not None:
            self.refused_segments.append(move.refusal)
        self.frames_since_translation = 0 if move.translated or self.n_frames <= 1 else self.frames_since_translation + 1
        self.reports_move |= reported
        self._last_plan = None

    def map_points(self, max_points: int) -> np.ndarray:
        """At most ``max_points`` map points, [M, 3] float32, evenly strided (deterministic)."""
        points = self.map.points
        if len(points) > max_points:
            index = torch.linspace(0, len(points) - 1, max_points, device=points.device).round().long()
            points = points[index]
        return points.cpu().numpy()

    def imagined_gaussians(self, max_gaussians: int) -> dict:
        """The Imagined Gaussians a plan made now would score views with, as the ``StateReply`` fields
        ``n_gaussians`` (all of them), ``gaussian_means`` [G, 3], ``gaussian_opacities`` [G],
        ``gaussian_novelty`` [G] (float32; at most ``max_gaussians``, evenly strided, deterministic)
        and ``gaussian_scale`` (metres). Before any frame there are none. The occupancy prediction it
        needs is the one the next plan reuses (cached until the next frame)."""
        occupancy = (self.occupancy.predict(self.proxies) if self.current_pose is not None
                     else torch.zeros(len(self.proxies), device=self.device))  # before any frame: none occupied
        gaussians = build_gaussians(self.proxies, occupancy, drop_hidden=self.occupancy.drops_hidden)
        total = len(gaussians)
        index = None
        if total > max_gaussians:
            index = torch.linspace(0, total - 1, max_gaussians, device=gaussians.means.device).round().long()

        def subsample(tensor: torch.Tensor) -> np.ndarray:
            return (tensor if index is None else tensor[index]).to(torch.float32).cpu().numpy()

        return {"n_gaussians": total, "gaussian_means": subsample(gaussians.means),
                "gaussian_opacities": subsample(gaussians.opacities), "gaussian_novelty": subsample(gaussians.novelty),
                "gaussian_scale": float(gaussians.scale)}

    STATE_FORMAT = 1
    """Version of :meth:`state_dict`'s layout; a snapshot of another version is refused."""

    def state_dict(self) -> dict:
        """Everything frames and plans changed, as CPU tensors and plain values (``torch.save`` with
        ``weights_only`` loads it back). What the session was created with (id, spec, strategy,
        device, the occupancy model's kind and weights) is not in it: it comes from the session's
        creation. Like torch's, it shares the tensors of a CPU session, which the next frame updates
        in place: save or copy it before the session changes."""
        return {
            "format": self.STATE_FORMAT,
            "map": self.map.state_dict(),
            "proxies": self.proxies.state_dict(),
            "occupancy": self.occupancy.state_dict(),
            "camera_poses": torch.from_numpy(np.array(self.camera_poses, dtype=np.float64).reshape(-1, 4, 4)),
            "refused_segments": [_refusal_state(r) for r in self.refused_segments],
            "last_plan": None if self._last_plan is None else [torch.from_numpy(np.array(p, dtype=np.float64))
                                                               for p in self._last_plan],
            "first_plan_gain": self.first_plan_gain,
            "frames_since_translation": self.frames_since_translation,
            "frames_without_growth": self.frames_without_growth,
            "plans_without_gain": self.plans_without_gain,
            "reports_move": self.reports_move,
            "last_seq": self.last_seq,
            "recent_seqs": torch.tensor(list(self._recent_order), dtype=torch.int64),
            "n_plans": self.n_plans,
            "rng_state": self.rng.bit_generator.state,
            "created_at": self.created_at,
        }

    def load_state_dict(self, state: dict) -> None:
        """Take the state of :meth:`state_dict` (of a session created with the same spec), onto this
        session's device. Meant for a fresh session (a restore): on error it is reset, never left
        half loaded."""
        if state.get("format") != self.STATE_FORMAT:
            raise ValueError(f"session state format {state.get('format')!r}; this planner reads {self.STATE_FORMAT}")
        try:
            self._load_state(state)
        except Exception:
            self.reset()
            raise

    def _load_state(self, state: dict) -> None:
        self.reset()
        self.map.load_state_dict(state["map"])
        self.proxies.load_state_dict(state["proxies"])
        self.occupancy.load_state_dict(state["occupancy"], self.proxies)
        self.camera_poses = [pose.numpy().copy() for pose in state["camera_poses"]]
        self.refused_segments = [_refusal_from_state(r) for r in state["refused_segments"]]
        last_plan = state["last_plan"]
        self._last_plan = None if last_plan is None else (last_plan[0].numpy().copy(), last_plan[1].numpy().copy())
        self.first_plan_gain = state["first_plan_gain"]
        self.frames_since_translation = int(state["frames_since_translation"])
        self.frames_without_growth = int(state.get("frames_without_growth", 0))  # absent from older snapshots
        self.plans_without_gain = int(state.get("plans_without_gain", 0))  # absent from older snapshots
        self.reports_move = bool(state["reports_move"])
        self.last_seq = state["last_seq"]
        self._recent_order = deque(int(s) for s in state["recent_seqs"].tolist())
        self._recent_seqs = set(self._recent_order)
        self.n_plans = int(state["n_plans"])
        self.rng.bit_generator.state = state["rng_state"]
        self.created_at = float(state["created_at"])


def _refusal_state(refusal: Refusal) -> dict:
    def tensor(v):
        return None if v is None else torch.from_numpy(np.array(v, dtype=np.float64))

    return {"start": tensor(refusal.start), "target": tensor(refusal.target),
            "travelled": None if refusal.travelled is None else float(refusal.travelled),
            "contact": tensor(refusal.contact)}


def _refusal_from_state(state: dict) -> Refusal:
    def array(v):
        return None if v is None else v.numpy().copy()

    return Refusal(array(state["start"]), array(state["target"]), state["travelled"], array(state["contact"]))
