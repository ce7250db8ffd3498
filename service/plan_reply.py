"""What every strategy's answer shares: the poses the robot has visited, and the reply with the
session update it implies."""

from __future__ import annotations

from typing import Any, Hashable, Iterable

import numpy as np

from magician.schemas import Beam, PlanParams, PlanResult, PlanStats, PlanStatus, RobotSpace

from .session_view import PlanOutcome, PlanUpdate, SessionView


def visited_keys(space: RobotSpace, poses: Iterable[np.ndarray]) -> set[Hashable]:
    """``space.state_key`` of every camera-to-world pose in ``poses``."""
    return {space.state_key(space.snap(pose)) for pose in poses}


def plan_outcome(
    view: SessionView,
    params: PlanParams,
    poses: list[np.ndarray],
    actions: list[str],
    gains: list[float],
    stats: PlanStats,
    status: PlanStatus = PlanStatus.OK,
    reason: str = "",
    beams: list[Beam] | None = None,
    rng_state: dict[str, Any] | None = None,
    first_plan_gain: float | None = None,
) -> PlanOutcome:
    """The reply of a strategy (the fields every strategy fills the same way) and its update:
    ``rng_state`` if it drew random numbers, ``first_plan_gain`` if it sets the reference, and
    the first move it sends the robot."""
    result = PlanResult(
        status=status,
        reason=reason,
        strategy=view.spec.strategy,
        poses=np.asarray(poses, dtype=np.float64).reshape(len(poses), 4, 4),
        actions=actions,
        gains=gains,
        execute_steps=min(params.execute_steps, len(actions)),
        plan_index=view.n_plans,
        stats=stats,
        beams=beams,
    )
    sent = (view.current_pose[:3, 3].copy(), result.poses[0, :3, 3].copy()) if actions else None
    return PlanOutcome(result, PlanUpdate(rng_state=rng_state, first_plan_gain=first_plan_gain, sent=sent))
