"""The contract between a session and its strategy: what a strategy reads, what it returns.

A strategy is a function ``(view, params, return_beams) -> PlanOutcome``. It reads a
:class:`SessionView` and changes nothing; everything a plan changes in the session is in the
:class:`PlanUpdate` it returns, which the session applies in one place
(:meth:`~magician.service.session_state.SessionState.plan`). A plan is therefore a pure function of
the view, and a journal that records the updates can replay a session exactly.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from magician.schemas import PlanParams, PlanResult, PlanStatus, SessionSpec

if TYPE_CHECKING:
    from .collision import Refusal
    from .occupancy import OccupancyModel
    from .proxies import ProxyPoints
    from .surface_map import SurfaceMap

Segment = tuple[np.ndarray, np.ndarray]
"""(start, end) camera centres of a move, [3] float64 each."""


class StopSignal:
    """The deadline and the cancellation of one plan call, polled by the search between depths, so
    that a plan past its budget (or cancelled) returns the best trajectory found so far.

    ``deadline_s`` counts from :meth:`start` (the moment the plan begins computing, not when it was
    queued); ``None`` never expires. :meth:`cancel` may be called from any thread.
    """

    def __init__(self, deadline_s: float | None = None):
        self.deadline_s = deadline_s
        self._until: float | None = None
        self._cancelled = threading.Event()

    def start(self) -> "StopSignal":
        if self.deadline_s is not None and self._until is None:
            self._until = time.monotonic() + self.deadline_s
        return self

    def cancel(self) -> None:
        self._cancelled.set()

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    def status(self) -> PlanStatus | None:
        """``CANCELLED``, ``DEADLINE`` or ``None`` (go on)."""
        if self._cancelled.is_set():
            return PlanStatus.CANCELLED
        if self._until is not None and time.monotonic() >= self._until:
            return PlanStatus.DEADLINE
        return None


@dataclass(frozen=True)
class SessionView:
    """What a strategy may read of a session. The map, proxies and occupancy model are the
    session's own objects, shared to avoid copying millions of points: read them, never write."""

    spec: SessionSpec
    camera_poses: tuple[np.ndarray, ...]
    """[4, 4] camera-to-world of every integrated frame, oldest first (at least one)."""
    map: "SurfaceMap"
    proxies: "ProxyPoints"
    occupancy: "OccupancyModel"
    refused_segments: tuple["Refusal", ...]
    """Moves the robot was sent and did not make, with what it said of where it was stopped."""
    collision_radius: float
    first_plan_gain: float | None
    """Best accumulated gain of the first plan that found any: the reference of 'explored'."""
    n_plans: int
    rng_state: dict[str, Any]
    """State of the session's bit generator; :meth:`rng` gives a generator to draw from."""
    frames_since_translation: int = 0
    """Frames integrated since the robot last translated (0: the last frame came after a
    translation, or is the first): what trap detection counts."""
    frames_without_growth: int = 0
    """The last frames in a row that added almost nothing to the map (:func:`.traps.added_nothing`):
    what trap detection counts for the one-step strategies."""
    plans_without_gain: int = 0
    """The last look-ahead plans in a row whose best gain was under
    :data:`.shell_fallback.GAIN_STALL_FRACTION` of the first plan's (it stops resetting once it
    reaches ``gain_stall_plans``): what decides the fallback on the geometric shell."""
    stop: StopSignal = field(default_factory=StopSignal)
    """The plan's deadline and cancellation: long searches poll it and return what they have."""

    @property
    def current_pose(self) -> np.ndarray:
        return self.camera_poses[-1]

    def rng(self) -> np.random.Generator:
        """A new generator at the session's state: draws from it reach the session only through
        :attr:`PlanUpdate.rng_state`, so a failed plan draws nothing."""
        generator = np.random.default_rng()
        generator.bit_generator.state = self.rng_state
        return generator


@dataclass(frozen=True)
class PlanUpdate:
    """Everything a plan changes in its session (besides counting it)."""

    rng_state: dict[str, Any] | None = None
    """The bit generator's state after the plan's draws; ``None``: it drew nothing."""
    first_plan_gain: float | None = None
    """Set the reference of 'explored' (only when the session has none yet)."""
    sent: Segment | None = None
    """The first move of the trajectory, from the current camera centre: a frame that arrives still
    at its start means the robot refused it."""
    plans_without_gain: int | None = None
    """The session's new count of low-gain plans (:attr:`SessionView.plans_without_gain`);
    ``None``: unchanged (strategies that do not keep it, and searches cut short)."""


@dataclass(frozen=True)
class PlanOutcome:
    """A strategy's answer: the reply for the client and the update for the session."""

    result: PlanResult
    update: PlanUpdate


Strategy = Callable[[SessionView, PlanParams, bool], PlanOutcome]
"""``(view, params, return_beams) -> PlanOutcome``; never raises for a scene it cannot plan in,
it returns a status and a reason instead."""
