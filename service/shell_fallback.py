"""When a model imagines too little: the look-ahead falls back on the geometric shell.

The learned occupancy imagines few surfaces where it has no evidence, so late in an episode its
Gaussians can promise almost nothing while the scene is far from covered: on laikago_chassis
(start 1) magician planned gains of ~10 pixels (its first plan: ~1500) for 30 steps while
coverage stayed at 0.68-0.70. The geometric model's shell behind every seen surface promises gain
there, much of it phantom, and that is what keeps a planner moving round the object. So once
``gain_stall_plans`` plans in a row found under :data:`GAIN_STALL_FRACTION` of the first plan's
gain, the session plans for the rest of the episode with the larger of the two occupancies: the
learned model's imagination plus the shell. Paired against the same runs without it (unet_v2,
2026-12-24): +0.005 AUC [+0.002, +0.010] over the default suite's 30 outdoor runs, +0.012 [+0.004,
+0.022] over 25 on the mesh files. A frontier escape on the same count instead gave -0.003
[-0.007, +0.002] and +0.007 [-0.005, +0.023].
"""

from __future__ import annotations

import torch

from magician.schemas import PlanParams

from .occupancy.geometric import GeometricOccupancy
from .session_view import SessionView

GAIN_STALL_FRACTION = 0.1
"""A look-ahead plan whose best accumulated gain is under this fraction of the first plan's found little."""


def _count_reached(view: SessionView, params: PlanParams) -> bool:
    return bool(params.gain_stall_plans) and view.plans_without_gain >= params.gain_stall_plans


def fallen_back(view: SessionView, params: PlanParams) -> bool:
    """Whether the session plans with the geometric shell added (the count reached ``gain_stall_plans``)."""
    return _count_reached(view, params) and view.occupancy.name != "geometric"


def fallback_note(view: SessionView, params: PlanParams, look_ahead: bool) -> str:
    """What a plan's reason adds when it was made with the shell added ("" otherwise)."""
    if not (look_ahead and fallen_back(view, params)):
        return ""
    return (f" (with the geometric shell added: {view.plans_without_gain} plans since the gain fell under "
            f"{GAIN_STALL_FRACTION:g} x the first plan's)")


def low_gain_count(view: SessionView, params: PlanParams, best_total: float, reference: float | None) -> int:
    """The session's count of low-gain plans in a row once this plan's best is ``best_total``
    (``reference``: the first plan's gain). Once it has reached ``gain_stall_plans`` it no longer
    resets: the fallback lasts for the episode (the shell's gain would end it at once, and the
    next plan would stall again)."""
    low = reference is not None and best_total < GAIN_STALL_FRACTION * reference
    return view.plans_without_gain + 1 if low or _count_reached(view, params) else 0


def planning_occupancy(view: SessionView, params: PlanParams, look_ahead: bool) -> torch.Tensor:
    """[P] the occupancy a plan builds its Gaussians from: the session's model, with the geometric
    shell added (elementwise max) once a look-ahead session has :func:`fallen_back`."""
    occupancy = view.occupancy.predict(view.proxies)
    if look_ahead and fallen_back(view, params):
        occupancy = torch.maximum(occupancy, GeometricOccupancy().predict(view.proxies))
    return occupancy
