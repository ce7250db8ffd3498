"""``learned``: the 3-D U-Net over the feature grid, loaded from a weights file.

A weights file is a plain ``torch.save`` of ``{"state_dict": ..., "metadata": ...}`` holding only
tensors and plain values, loaded with ``weights_only=True`` (no pickled code runs). The metadata
says which features the network was trained on (``feature_version``, ``channels``), its widths and
the temperature and bias fitted on validation data (Platt scaling: training balanced the
classes, so the bias restores the true frequencies); a file for another feature layout is refused.
"""

from __future__ import annotations

import copy
import functools
import logging
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch

from magician.schemas import DEFAULT_OCCUPANCY_WEIGHTS

from ..proxies import ProxyPoints
from .base import ObservedFrame, OccupancyBase
from .features import CHANNELS, FEATURE_VERSION, FeatureGrid
from .network import OccupancyUNet

log = logging.getLogger("magician.service")

SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = DEFAULT_OCCUPANCY_WEIGHTS
"""Weights a ``learned`` session gets unless it names others (the wire contract's default)."""


class WeightsError(ValueError):
    """A weights file that cannot serve: missing, unreadable, or for other features."""


@dataclass(frozen=True, eq=False)
class LearnedWeights:
    """A loaded network (eval mode, shared read-only by every session that uses it)."""

    name: str
    network: OccupancyUNet
    temperature: float
    bias: float
    unseen_reach: int  # cells: never-seen points this close to a seen one are predicted too (0: none)
    metadata: dict[str, Any]
    _copies: dict[str, OccupancyUNet] = field(default_factory=dict, repr=False)

    def network_on(self, device: torch.device | str) -> OccupancyUNet:
        """The network on ``device`` (one copy per device, made on first use)."""
        key = str(torch.device(device))
        if key == "cpu":
            return self.network
        if key not in self._copies:
            self._copies[key] = copy.deepcopy(self.network).to(key)
        return self._copies[key]


def save_weights(path: str | Path, network: OccupancyUNet, temperature: float, unseen_reach: int = 0,
                 extra: dict[str, Any] | None = None) -> None:
    """Write ``network`` with the metadata :func:`load_weights` checks."""
    metadata = {
        "feature_version": FEATURE_VERSION, "channels": list(CHANNELS), "widths": list(network.widths),
        "temperature": float(temperature), "predict_unseen": unseen_reach > 0, "unseen_reach": int(unseen_reach),
        **(extra or {}),
    }
    state = {k: v.detach().cpu().clone() for k, v in network.state_dict().items()}
    torch.save({"state_dict": state, "metadata": metadata}, Path(path))


def load_weights(path: str | Path) -> LearnedWeights:
    """The network of a weights file; raises :class:`WeightsError` with what is wrong."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        raise WeightsError(f"cannot read occupancy weights {path.name}: {exc}") from None
    if not isinstance(payload, dict) or "state_dict" not in payload or "metadata" not in payload:
        raise WeightsError(f"{path.name} is not an occupancy weights file (expected state_dict and metadata)")
    meta = payload["metadata"]
    version = meta.get("feature_version")
    if version != FEATURE_VERSION or list(meta.get("channels", ())) != list(CHANNELS):
        raise WeightsError(
            f"{path.name} was trained on feature version {version} with channels {meta.get('channels')}; this "
            f"planner computes feature version {FEATURE_VERSION} ({', '.join(CHANNELS)}): retrain it with "
            "magician-train-occupancy"
        )
    network = OccupancyUNet(len(CHANNELS), tuple(meta["widths"]))
    try:
        network.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise WeightsError(f"{path.name}: the tensors do not fit the network its metadata describes: {exc}") from None
    network.eval()
    for p in network.parameters():
        p.requires_grad_(False)
    return LearnedWeights(path.stem, network, float(meta["temperature"]), float(meta.get("bias", 0.0)),
                          int(meta.get("unseen_reach", 0)), dict(meta))


def reference_volume() -> torch.Tensor:
    """A fixed [C, 12, 10, 8] input (seeded uniform features) on which a weights file records its
    prediction when it is shipped, so a changed network, feature order or torch can be detected."""
    generator = torch.Generator().manual_seed(20261215)
    return torch.rand((len(CHANNELS), 12, 10, 8), generator=generator)


def recorded_prediction(weights: "LearnedWeights") -> list[float]:
    """Eight probabilities of :func:`reference_volume` (a fixed stride through the volume)."""
    out = probabilities(weights, reference_volume()).reshape(-1)
    return [float(v) for v in out[:: max(1, len(out) // 8)][:8]]


def find_weights(name: str, search_dirs: Sequence[str | Path] = ()) -> Path:
    """The file of weights ``name`` (``NAME`` or ``NAME.pt``) in ``search_dirs``, then the shipped ones."""
    dirs = [Path(d) for d in search_dirs] + [SHIPPED_WEIGHTS_DIR]
    for folder in dirs:
        for candidate in (folder / name, folder / f"{name}.pt"):
            if candidate.is_file() and candidate.resolve().parent == folder.resolve():  # a name, never a path
                return candidate
    known = sorted({p.stem for folder in dirs if folder.is_dir() for p in folder.glob("*.pt")})
    raise WeightsError(f"no occupancy weights named {name!r}; this planner has: {', '.join(known) or 'none'}")


@functools.lru_cache(maxsize=8)
def _cached_weights(path: str, mtime_ns: int) -> LearnedWeights:
    return load_weights(path)


def shared_weights(name: str, search_dirs: Sequence[str | Path] = ()) -> LearnedWeights:
    """Weights by name, loaded once per file (and again if the file changes)."""
    path = find_weights(name, search_dirs)
    return _cached_weights(str(path), path.stat().st_mtime_ns)


class LearnedOccupancy(OccupancyBase):
    """Occupancy = sigmoid(U-Net logit / temperature + bias) on seen, uncarved points (fixed rules elsewhere).

    The feature grid is kept up to date per frame (only the rows a frame changed); the network runs
    once per plan, and only when a frame arrived since its last run.
    """

    name = "learned"

    def __init__(self, weights: LearnedWeights):
        super().__init__()
        self.weights = weights
        self.unseen_reach = weights.unseen_reach
        self._grid: FeatureGrid | None = None

    def rebuild(self, proxies: ProxyPoints) -> None:
        self._grid = FeatureGrid(proxies)

    def update(self, proxies: ProxyPoints, frame: ObservedFrame) -> None:
        self._grid.update(proxies, frame.changed())

    def reset(self) -> None:
        super().reset()
        self._grid = None

    def extra_state(self) -> dict:
        return {"weights": self.weights.name, "grid": None if self._grid is None else self._grid.state_dict()}

    def load_extra_state(self, state: dict, proxies: ProxyPoints) -> None:
        if state["weights"] != self.weights.name:
            log.warning("occupancy state was saved with weights %r, the model now has %r: its predictions "
                        "will differ from the saved session's", state["weights"], self.weights.name)
        if state["grid"] is None:
            raise ValueError("learned occupancy state: bound to a session but without its feature grid")
        grid = FeatureGrid.from_state_dict(state["grid"], proxies.device)
        if grid.shape != proxies.lattice_shape:
            raise ValueError(f"feature grid state is for a lattice of shape {list(grid.shape)}; "
                             f"the proxies fill {list(proxies.lattice_shape)}")
        self._grid = grid

    def raw(self, proxies: ProxyPoints) -> torch.Tensor:
        grid = self._grid if proxies is self._bound and self._grid is not None else FeatureGrid(proxies)
        return probabilities(self.weights, grid.volume().to(proxies.device)).reshape(-1)


def probabilities(weights: LearnedWeights, volume: torch.Tensor) -> torch.Tensor:
    """[X, Y, Z] calibrated occupancy of a [C, X, Y, Z] feature volume."""
    network = weights.network_on(volume.device)
    with torch.inference_mode():
        return torch.sigmoid(network(volume[None])[0] / weights.temperature + weights.bias)
