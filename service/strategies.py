"""Planning strategies (DESIGN §7), chosen per session by name.

A strategy is a function ``plan(state, params, return_beams) -> PlanResult``: it reads the session
state (current pose, surface map, seeded generator ``state.rng``), must not change anything but the
generator, and returns a trajectory of poses reachable from the current pose by the session's action
space. It never raises for a scene it cannot plan in: it returns a status and a reason instead.
Register a new strategy by adding it to :data:`STRATEGIES`.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Callable, Hashable

import numpy as np

from magician.schemas import ActionSpace, Beam, DroneGridSpace, PlanParams, PlanResult, PlanStats, PlanStatus

if TYPE_CHECKING:
    from .session_state import SessionState

Strategy = Callable[["SessionState", PlanParams, bool], PlanResult]


def snap_to_space(space: ActionSpace, T_wc: np.ndarray) -> Hashable:
    """The action-space state closest to the camera-to-world pose ``T_wc``."""
    if isinstance(space, DroneGridSpace):
        return space.nearest_index(T_wc)
    return space.state_of(T_wc)


def plan_result(
    state: "SessionState",
    params: PlanParams,
    poses: list[np.ndarray],
    actions: list[str],
    gains: list[float],
    stats: PlanStats,
    status: PlanStatus = PlanStatus.OK,
    reason: str = "",
    beams: list[Beam] | None = None,
) -> PlanResult:
    """Assemble the reply of a strategy; the fields every strategy fills the same way."""
    return PlanResult(
        status=status,
        reason=reason,
        strategy=state.spec.strategy,
        poses=np.asarray(poses, dtype=np.float64).reshape(len(poses), 4, 4),
        actions=actions,
        gains=gains,
        execute_steps=min(params.execute_steps, len(actions)),
        plan_index=state.n_plans,
        stats=stats,
        beams=beams,
    )


def plan_random(state: "SessionState", params: PlanParams, return_beams: bool = False) -> PlanResult:
    """Random walk: ``horizon`` uniformly random valid moves from the current pose.

    Gains are 0: this baseline has no gain model. The only beam is the trajectory itself.
    """
    start = time.perf_counter()
    space = state.spec.action_space
    node: Any = snap_to_space(space, state.current_pose)
    poses: list[np.ndarray] = []
    actions: list[str] = []
    n_candidates = 0
    for _ in range(params.horizon):
        moves = space.neighbours(node)
        if not moves:
            break
        n_candidates += len(moves)
        action, node = moves[int(state.rng.integers(len(moves)))]
        poses.append(space.pose(node))
        actions.append(action)
    gains = [0.0] * len(actions)
    elapsed = time.perf_counter() - start
    stats = PlanStats(time_s=elapsed, stage_times_s={"search": elapsed}, n_candidates=n_candidates)
    if not actions:
        return plan_result(
            state, params, poses, actions, gains, stats,
            status=PlanStatus.NO_FREE_MOVE,
            reason=f"the action space offers no move from {node}",
        )
    beams = [Beam(poses=np.stack(poses), actions=actions, gain=0.0)] if return_beams else None
    return plan_result(state, params, poses, actions, gains, stats, beams=beams)


STRATEGIES: dict[str, Strategy] = {
    "random": plan_random,
}
"""Strategy name -> plan function. ``magician``, ``greedy`` and ``frontier`` join in later issues."""
