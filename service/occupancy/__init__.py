"""Occupancy of the proxy points, ``σ̂(x | C_t) ∈ [0, 1]`` (DESIGN §6.3), one model per session.

Every model follows the same rules (:func:`~.base.apply_rules`): carved and swept points are free
(0), points never in view keep the prior 0.5, and only seen, uncarved points get a model-specific
value. The Imagined Gaussians keep the points with occupancy strictly above 0.5, so the prior
itself never becomes a Gaussian. A session chooses its model by name (``PlannerOptions.occupancy``):

- ``geometric``: a thin shell around the observed surface (:mod:`.geometric`);
- ``shell_fill``: a thick shell behind it plus solid columns under roofs (:mod:`.shell_fill`);
- ``learned``: a 3-D U-Net over the lattice's feature grid (:mod:`.learned`), from shipped weights.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from magician.schemas import OCCUPANCY_MODELS, PlannerOptions

from .base import PRIOR_OCCUPANCY, ObservedFrame, OccupancyBase, OccupancyModel, apply_rules
from .geometric import GeometricOccupancy
from .learned import DEFAULT_WEIGHTS, LearnedOccupancy, WeightsError, load_weights, save_weights, shared_weights
from .shell_fill import ShellFillOccupancy, ShellFillParameters

OccupancyFactory = Callable[[PlannerOptions, Sequence[Path]], OccupancyModel]

OCCUPANCY_REGISTRY: dict[str, OccupancyFactory] = {
    "geometric": lambda options, dirs: GeometricOccupancy(),
    "shell_fill": lambda options, dirs: ShellFillOccupancy(),
    "learned": lambda options, dirs: LearnedOccupancy(shared_weights(options.occupancy_weights or DEFAULT_WEIGHTS, dirs)),
}
"""Model name → factory(options, extra weights folders); one for each of ``OCCUPANCY_MODELS``."""
assert tuple(OCCUPANCY_REGISTRY) == OCCUPANCY_MODELS


def create_occupancy(options: PlannerOptions, weights_dirs: Sequence[str | Path] = ()) -> OccupancyModel:
    """A fresh model for one session; raises :class:`WeightsError` when its weights cannot serve."""
    return OCCUPANCY_REGISTRY[options.occupancy](options, [Path(d) for d in weights_dirs])


__all__ = [
    "DEFAULT_WEIGHTS", "OCCUPANCY_REGISTRY", "PRIOR_OCCUPANCY", "GeometricOccupancy", "LearnedOccupancy",
    "ObservedFrame", "OccupancyBase", "OccupancyModel", "ShellFillOccupancy", "ShellFillParameters", "WeightsError",
    "apply_rules", "create_occupancy", "load_weights", "save_weights", "shared_weights",
]
