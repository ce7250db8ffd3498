"""Request and reply bodies of every procedure (DESIGN §4-5), validated at both ends.

Every request carries ``protocol_version``; the daemon refuses one that differs from its own.
Models forbid unknown fields so that a misspelt option is an error, not a silent default.
"""

from __future__ import annotations

import copy
import math
from enum import Enum
from typing import Annotated, Any, Optional

import numpy as np
from pydantic import BaseModel, Field, create_model, field_validator, model_validator

from .action_space import ActionSpace
from .codec import WIRE_TYPE_ERRORS, describe_wire_value
from .errors import ErrorBody, ErrorCode
from .geometry import Box, Intrinsics, NDArray
from .observe import ObserveReply, ObserveRequest
from .wire import MAX_TOKEN_LENGTH, Reply, Request, SessionRequest, WireModel

MAX_SENSOR_RANGE = 10_000.0
"""Longest sensor range accepted, metres: beyond any depth camera or lidar (a 1e300 range made the
frontier reach and the carving loops meaningless)."""

MAX_CLEARANCE = 1_000.0
"""Largest collision radius accepted, metres: larger than any scene, so every move would be blocked."""

PLANNING_SCALE = 0.125
"""Default planning resolution relative to the sensor's."""

STRATEGY_NAMES = ("random", "scone", "greedy", "fisher", "frontier", "magician")
"""The strategies every planner serves, in the order tables list them (DESIGN §7, supplementary Tables 6-7)."""

OCCUPANCY_MODELS = ("geometric", "shell_fill", "learned")
"""The occupancy models a session may choose (``PlannerOptions.occupancy``)."""

DEFAULT_OCCUPANCY_WEIGHTS = "unet_v2"
"""Weights a ``learned`` session gets unless it names others (``PlannerOptions.occupancy_weights``):
``unet_v2`` imagines the surface as a sheet and predicts never-seen points within 8 cells of seen
ones; ``unet_v1`` (also shipped) imagined solids in the seen space only."""

DEFAULT_SENSOR_INTRINSICS = Intrinsics.from_vertical_fov(456, 256, 60.0)
"""The simulator's depth camera: 456x256 pixels, 60 degrees vertical field of view."""


# ---------------------------------------------------------------- sessions


class PlanParams(WireModel):
    """Search parameters; per session, and overridable per plan call."""

    beam_width: int = Field(default=10, ge=1, le=256, description="N_b: beams kept after each depth")
    horizon: int = Field(default=10, ge=1, le=200, description="N_d: look-ahead steps of a trajectory")
    execute_steps: int = Field(default=1, ge=1, le=200, description="N_f: steps the robot should execute before replanning")
    discount: Optional[float] = Field(
        default=None, gt=0.0, le=1.0,
        description="gamma: a trajectory scores sum_i gamma^(i-1) G(c_i); default: the robot's (ROBOT_DISCOUNT; "
        "MODEL_DISCOUNT where it depends on the occupancy model: 0.85 for a drone with 'learned'), "
        "0.7 on a drone grid, where 1 (the paper's plain sum) lets replanning postpone the best view step after "
        "step (castle start 1, 30 steps: AUC 0.14 at 1, 0.25 at 0.9, 0.35 at 0.7, 0.32 at 0.5), and 1.0 for a "
        "planar robot, whose 30-degree turns make a view a few steps away weigh too little under 0.7 (indoor "
        "floors: AUC +0.018 and 30 % less idle rotation at 1.0)",
    )
    explored_fraction: float = Field(
        default=0.02, ge=0.0, le=1.0,
        description="status 'explored' once the best accumulated gain falls below this fraction of the first plan's",
    )
    deadline_s: float = Field(
        default=60.0, gt=0.0, le=3600.0,
        description="time budget of one plan call, seconds: past it the search stops and the plan returns the best "
        "trajectory found so far with status 'deadline'",
    )
    trap_steps: int = Field(
        default=8, ge=0, le=1000,
        description="a robot that has not translated for this many frames (or that has nothing to gain over the whole "
        "horizon although it could move) is trapped: the plan leads it to the nearest reachable pose that sees "
        "unexplored space, at a position not visited yet if it had only turned (status 'escape'); 0 turns trap "
        "detection off",
    )
    stall_steps: int = Field(
        default=4, ge=0, le=1000,
        description="the one-step strategies (greedy, scone, random) are also trapped when this many frames in a row "
        "added almost nothing to the map (under 0.5 % of a frame's points): each of their moves is chosen for the "
        "next frame, so frames that show nothing mean the gain is wrong there (greedy on indoor_hard turned in place "
        "without gain on 36 % of its steps); the plan is then its best move that translates (status 'escape'; random: "
        "a random one), the frontier path only if none is free; 0 turns this test off (trap_steps 0 turns every "
        "trap test off)",
    )
    gain_stall_plans: int = Field(
        default=5, ge=0, le=1000,
        description="a look-ahead strategy (magician) with an occupancy model other than 'geometric' whose last this "
        "many plans in a row found a best accumulated gain under 0.1 x the first plan's plans for the rest of the "
        "episode with the geometric shell added (the larger of the two occupancies): a model that imagines little "
        "where it has no evidence leaves the horizon empty while the scene is far from covered; 0 turns this off",
    )

    def merged(self, **overrides: Any) -> "PlanParams":
        """These parameters with ``overrides`` (``None`` values ignored), validated again; raises
        pydantic's ``ValidationError`` when the combination is invalid."""
        changes = {k: v for k, v in overrides.items() if v is not None}
        return PlanParams.model_validate({**self.model_dump(), **changes}) if changes else self

    @model_validator(mode="after")
    def _execute_within_horizon(self) -> "PlanParams":
        if self.execute_steps > self.horizon:
            raise ValueError(f"execute_steps ({self.execute_steps}) cannot exceed horizon ({self.horizon})")
        return self


ROBOT_DISCOUNT: dict[str, float] = {"drone_grid": 0.7, "planar": 1.0}
"""The discount a session gets when its spec does not give one, by action-space kind (see
:attr:`PlanParams.discount`), unless ``MODEL_DISCOUNT`` names its occupancy model too."""

MODEL_DISCOUNT: dict[tuple[str, str], float] = {("drone_grid", "learned"): 0.85}
"""Robot defaults that depend on the occupancy model. A drone with the learned model, which
imagines surfaces a few cells into unseen space, plans better when the gain a few steps ahead
weighs more: over the default suite's 30 outdoor runs (2026-12-23) magician with ``unet_v2`` at
0.85 beat greedy by +0.035 AUC against +0.024 at 0.7, while the geometric model, whose far gain is
largely phantom, lost 0.013 at 0.85. Planar robots keep 1.0 (0.85 indoors: -0.035)."""


def default_discount(kind: str, occupancy: str = "geometric") -> float:
    """The discount a session of action-space ``kind`` and ``occupancy`` model gets by default."""
    return MODEL_DISCOUNT.get((kind, occupancy), ROBOT_DISCOUNT.get(kind, 0.7))


class PlannerOptions(WireModel):
    """Knobs of the planner core that are fixed for a session."""

    proxy_density: float = Field(
        default=1.0, gt=0.0, le=64.0, description="proxy points relative to the planner's default count (Table 9 sweeps 0.5-4)"
    )
    collision_radius: Optional[float] = Field(
        default=None, gt=0.0, le=MAX_CLEARANCE,
        description="clearance of planned moves from mapped obstacles, metres; default: the proxy spacing",
    )
    occupancy: str = Field(
        default="geometric", description=f"occupancy model of the proxy points: one of {', '.join(OCCUPANCY_MODELS)}"
    )
    occupancy_weights: Optional[str] = Field(
        default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$",
        description="name of the weights of a 'learned' model, among those the planner ships or was given with "
        "--occupancy-weights; default: the shipped ones. A name, never a path: a peer cannot make the daemon read files",
    )

    @field_validator("occupancy")
    @classmethod
    def _known_occupancy(cls, name: str) -> str:
        if name not in OCCUPANCY_MODELS:
            raise ValueError(f"unknown occupancy model {name!r}; expected one of {', '.join(OCCUPANCY_MODELS)}")
        return name

    @model_validator(mode="after")
    def _weights_for_learned(self) -> "PlannerOptions":
        if self.occupancy_weights is not None and self.occupancy != "learned":
            raise ValueError(f"occupancy_weights applies to the 'learned' model only, not {self.occupancy!r}")
        return self


class SessionSpec(WireModel):
    """Everything fixed when a session is created."""

    bounds: Box = Field(description="axis-aligned box of the scene to reconstruct, world metres")
    action_space: ActionSpace
    sensor_intrinsics: Intrinsics = Field(
        default=DEFAULT_SENSOR_INTRINSICS, description="intrinsics of observed frames unless a frame gives its own"
    )
    planning_intrinsics: Optional[Intrinsics] = Field(
        default=None, description="intrinsics of planning renders; default: the sensor's at 1/8 resolution"
    )
    sensor_range: float = Field(default=40.0, gt=0.0, le=MAX_SENSOR_RANGE, description="depth beyond this is ignored, metres")
    strategy: str = Field(default="magician", min_length=1, max_length=64, description=f"one of {', '.join(STRATEGY_NAMES)}")
    params: PlanParams = Field(default_factory=PlanParams)
    seed: int = Field(default=0, ge=0, lt=2**63)
    planner: PlannerOptions = Field(default_factory=PlannerOptions)
    map_voxel_size: Optional[float] = Field(
        default=None, gt=0.0, description="surface-map voxel edge, metres; default: mean bounds extent / 256"
    )
    label: str = Field(default="", max_length=256, description="free text shown by list_sessions")

    @model_validator(mode="after")
    def _robot_discount(self) -> "SessionSpec":
        # Resolved here, once: a session's params are always complete, so plans and the journal
        # never depend on a default that could change between versions.
        if self.params.discount is None:
            self.params = self.params.merged(discount=default_discount(self.action_space.kind, self.planner.occupancy))
        return self

    @model_validator(mode="after")
    def _cameras_reach_the_bounds(self) -> "SessionSpec":
        lo, hi = self.action_space.camera_span()
        gap = np.maximum(0.0, np.maximum(np.asarray(self.bounds.min) - hi, lo - np.asarray(self.bounds.max)))
        distance = float(np.linalg.norm(gap))
        if distance > self.sensor_range:
            raise ValueError(f"the action space's camera positions are {distance:g} m from the bounds at the nearest, "
                             f"beyond sensor_range ({self.sensor_range:g} m): no frame could observe the scene")
        return self

    @property
    def planning_camera(self) -> Intrinsics:
        # 1/8 (57x32 for the default sensor): a pixel then spans ~0.7 m at 20 m, about one proxy
        # spacing, and the planner renders 2.4x faster than at 1/4 (bench/plan_latency.py).
        return self.planning_intrinsics or self.sensor_intrinsics.scaled(PLANNING_SCALE)

    @property
    def voxel_size(self) -> float:
        return self.map_voxel_size or float(np.mean(self.bounds.extent)) / 256.0


class SessionInfo(WireModel):
    session_id: str
    strategy: str
    label: str
    n_frames: int
    n_plans: int
    created_at: float = Field(description="UNIX time, seconds")


class HealthRequest(Request):
    pass


class HealthReply(Reply):
    status: str = "ok"
    planner: str
    version: str
    device: str
    n_sessions: int
    uptime_s: float
    strategies: list[str]
    boot_id: str = Field(default="", description="random id of this run of the daemon: it changes when the planner restarts")
    zenoh_id: str = Field(default="", description="the daemon's Zenoh session id (the replier id of its replies)")


class MetricsRequest(Request):
    pass


class MetricsReply(Reply):
    """Load and budgets of a planner, for schedulers (``PlannerPool``) and monitoring."""

    planner: str
    boot_id: str
    uptime_s: float
    n_sessions: int
    max_sessions: int
    queued_requests: int = Field(description="requests accepted and waiting for a worker")
    queued_bytes: int = Field(description="payload bytes of the queued requests")
    running: int = Field(description="requests being computed now")
    memory_budget_bytes: int
    memory_reserved_bytes: int = Field(description="sum of the open sessions' estimated costs")
    rss_bytes: int
    served: dict[str, int] = Field(default_factory=dict, description="requests answered since start, per procedure")
    refused: dict[str, int] = Field(default_factory=dict, description="requests refused since start, per error code")
    state_dir: Optional[str] = None


class SchemaRequest(Request):
    pass


class SchemaReply(Reply):
    """JSON Schema of every procedure's request and reply (the same files as docs/schema/)."""

    schemas: dict[str, Any]


class CreateSessionRequest(Request):
    spec: SessionSpec
    session_id: Optional[str] = Field(default=None, description="optional id chosen by the client; one is generated otherwise")


class CreateSessionReply(Reply):
    session_id: str
    spec: SessionSpec
    token: str = Field(description="the session's secret: every call to the session must carry it; keep it private")


class ListSessionsRequest(Request):
    tokens: list[Annotated[str, Field(max_length=MAX_TOKEN_LENGTH)]] = Field(
        default_factory=list, max_length=4096,
        description="tokens of the sessions the caller holds: only those sessions are listed",
    )


class ListSessionsReply(Reply):
    sessions: list[SessionInfo]
    n_hidden: int = Field(default=0, description="open sessions not listed because the caller holds no token of theirs")


# ---------------------------------------------------------------- plan


class PlanStatus(str, Enum):
    OK = "ok"
    NO_FREE_MOVE = "no_free_move"
    EXPLORED = "explored"
    ESCAPE = "escape"
    """The robot was trapped (no translation for ``trap_steps`` frames, nothing to gain within the
    horizon): the plan leads it to the nearest reachable pose elsewhere that sees unexplored space,
    and its ``execute_steps`` is the whole path (up to the horizon); a robot that had only turned,
    with no such pose at a new position, takes its best move that translates instead. A one-step
    strategy whose last ``stall_steps`` frames added nothing to the map escapes with its best move
    that translates."""
    DEADLINE = "deadline"
    """The plan ran out of its time budget (``deadline_s``): the trajectory is the best found so far."""
    CANCELLED = "cancelled"
    """A ``cancel`` call stopped the plan: the trajectory is the best found so far (possibly none)."""


def _optional_copy(model: type[BaseModel]) -> dict[str, Any]:
    """``model``'s fields as optional ones (default ``None``) with the same limits and descriptions,
    for a request that overrides some of them."""
    fields = {}
    for name, info in model.model_fields.items():
        optional = copy.copy(info)
        optional.default = None
        optional.default_factory = None
        fields[name] = (Optional[info.annotation], optional)
    return fields


class _PlanRequestBase(SessionRequest):
    return_beams: bool = False
    request_id: Optional[str] = Field(
        default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$",
        description="client-chosen id of this plan call: a retry with the id of the session's last plan gets that "
        "plan's reply again instead of a new plan (safe retries across a lost reply or a planner restart)",
    )

    def overrides(self) -> dict[str, Any]:
        """The :class:`PlanParams` fields this request sets."""
        return {k: v for k in PlanParams.model_fields if (v := getattr(self, k)) is not None}


PlanRequest = create_model(
    "PlanRequest",
    __base__=_PlanRequestBase,
    __doc__="One plan call: every :class:`PlanParams` field may be overridden for this call only.",
    __module__=__name__,
    **_optional_copy(PlanParams),
)


class PlanStats(WireModel):
    time_s: float = Field(description="wall time of the whole plan call inside the planner")
    stage_times_s: dict[str, float] = Field(default_factory=dict)
    n_poses_rendered: int = 0
    n_gaussians: int = 0
    n_candidates: int = 0
    n_rejected: int = 0


class Beam(WireModel):
    """One final beam of a search: its poses, actions and score (the discounted accumulated gain)."""

    poses: NDArray
    actions: list[str]
    gain: float


class PlanResult(Reply):
    """A trajectory of camera-to-world poses from the current pose (exclusive)."""

    status: PlanStatus = Field(strict=False)  # the value string on the wire
    reason: str
    strategy: str
    poses: NDArray = Field(description="[N, 4, 4] camera-to-world poses, float64")
    actions: list[str]
    gains: list[float] = Field(description="expected gain of each step")
    execute_steps: int
    plan_index: int
    stats: PlanStats
    beams: Optional[list[Beam]] = None

    @model_validator(mode="after")
    def _consistent(self) -> "PlanResult":
        n = len(self.actions)
        if self.poses.shape != (n, 4, 4):
            raise ValueError(f"poses shape {list(self.poses.shape)} does not match {n} actions")
        if len(self.gains) != n:
            raise ValueError(f"{len(self.gains)} gains for {n} actions")
        return self

    @property
    def total_gain(self) -> float:
        return float(math.fsum(self.gains))


# ---------------------------------------------------------------- state / reset / close


class StateRequest(SessionRequest):
    include_points: bool = Field(default=False, description="also return (a subsample of) the surface map")
    max_points: int = Field(default=200_000, ge=1, le=5_000_000)
    include_gaussians: bool = Field(default=False, description="also return (a subsample of) the Imagined Gaussians "
                                    "a plan made now would score views with (a viewer draws them)")
    max_gaussians: int = Field(default=50_000, ge=1, le=1_000_000)


class StateReply(Reply):
    session_id: str
    spec: SessionSpec
    n_frames: int
    n_plans: int
    last_seq: Optional[int]
    n_map_points: int
    current_pose: Optional[NDArray] = None
    map_points: Optional[NDArray] = Field(default=None, description="[M, 3] float32, when requested")
    # The Imagined Gaussians, when requested: float32, at most max_gaussians of them (evenly strided).
    n_gaussians: Optional[int] = Field(default=None, description="Imagined Gaussians in all, before the subsample")
    gaussian_means: Optional[NDArray] = Field(default=None, description="[G, 3] world metres")
    gaussian_opacities: Optional[NDArray] = Field(default=None, description="[G] predicted occupancy, in (0.5, 1]")
    gaussian_novelty: Optional[NDArray] = Field(default=None, description="[G] 1 where no surface was observed yet, else 0")
    gaussian_scale: Optional[float] = Field(default=None, description="isotropic standard deviation, metres")


class ResetRequest(SessionRequest):
    pass


class ResetReply(Reply):
    session_id: str


class CloseRequest(SessionRequest):
    pass


class CloseReply(Reply):
    session_id: str
    n_frames: int


class CancelRequest(SessionRequest):
    pass


class CancelReply(Reply):
    session_id: str
    cancelled: int = Field(description="requests stopped: the running plan (it replies with status 'cancelled') "
                           "and the session's queued requests (they reply 'cancelled')")


PROCEDURES: dict[str, tuple[type[Request], type[Reply]]] = {
    "health": (HealthRequest, HealthReply),
    "metrics": (MetricsRequest, MetricsReply),
    "schema": (SchemaRequest, SchemaReply),
    "create_session": (CreateSessionRequest, CreateSessionReply),
    "list_sessions": (ListSessionsRequest, ListSessionsReply),
    "observe": (ObserveRequest, ObserveReply),
    "plan": (PlanRequest, PlanResult),
    "state": (StateRequest, StateReply),
    "reset": (ResetRequest, ResetReply),
    "close": (CloseRequest, CloseReply),
    "cancel": (CancelRequest, CancelReply),
}
"""Procedure name -> (request model, reply model)."""


def validation_error_body(exc: Any, what: str, max_listed: int = 5) -> ErrorBody:
    """The error reply for a pydantic ``ValidationError`` of ``what`` (e.g. "observe request").

    ``resource_exhausted`` when a limit was exceeded (an oversized image), else ``invalid_argument``;
    the message lists the first ``max_listed`` problems, the details all of them.
    """
    errors = error_details(exc)
    summary = "; ".join(f"{e['loc'] or '<body>'}: {e['msg'].removeprefix('Value error, ')}" for e in errors[:max_listed])
    if len(errors) > max_listed:
        summary += f"; and {len(errors) - max_listed} more"
    if any(e["type"] == "resource_exhausted" for e in errors):
        return ErrorBody(code=ErrorCode.RESOURCE_EXHAUSTED, message=f"{what} exceeds a limit: {summary}", details={"errors": errors})
    return ErrorBody(code=ErrorCode.INVALID_ARGUMENT, message=f"invalid {what}: {summary}", details={"errors": errors})


def error_details(exc: Any) -> list[dict[str, Any]]:
    """Compact, msgpack-safe list of pydantic validation errors: where, what, and the message (which
    says what was sent when the type or value was wrong: "Input should be a valid integer (got str '7')")."""
    out = []
    for err in exc.errors(include_url=False):
        msg = err["msg"]
        if err["type"] in WIRE_TYPE_ERRORS:
            msg = f"{msg} (got {describe_wire_value(err.get('input'))})"
        out.append({"loc": ".".join(str(p) for p in err["loc"]), "type": err["type"], "msg": msg})
    return out
