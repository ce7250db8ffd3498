"""Pieces every strategy's reply shares: the action-space state of a pose, the poses visited, and
the PlanResult."""

from __future__ import annotations

from typing import TYPE_CHECKING, Hashable

import numpy as np

from magician.schemas import ActionSpace, Beam, DroneGridSpace, PlanParams, PlanResult, PlanStats, PlanStatus, snap_to_space

from .search import state_key

if TYPE_CHECKING:
    from .session_state import SessionState


def max_move_length(space: ActionSpace) -> float:
    """The longest translation one action of ``space`` makes, metres."""
    if isinstance(space, DroneGridSpace):
        return float(np.max(space.step))
    return float(space.step)


def visited_keys(space: ActionSpace, poses) -> set[Hashable]:
    """:func:`~magician.service.search.state_key` of every camera-to-world pose in ``poses``."""
    return {state_key(space, snap_to_space(space, pose)) for pose in poses}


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
