"""Occupancy quality on held-out snapshots, per model and per band of the query set."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

from magician.service.occupancy import OccupancyModel
from magician.service.occupancy.base import seen_uncarved

from .metrics import scores
from .snapshots import Snapshot

BANDS = ("all", "observed", "occluded", "never_seen")
"""all = the query set (seen, uncarved); observed = its points on the observed surface; occluded =
the rest of it; never_seen = points no frame had in view (the rules give them 0.5)."""


class OracleOccupancy:
    """The labels themselves (0.02 / 0.98): the ceiling of the table."""

    name = "oracle"

    def __init__(self, labels: np.ndarray):
        self.labels = labels

    def predict(self, proxies) -> torch.Tensor:
        return torch.as_tensor(np.where(self.labels, 0.98, 0.02), dtype=torch.float32)


def band_masks(proxies) -> dict[str, np.ndarray]:
    seen = (proxies.n_in_frustum > 0).numpy()
    query = seen_uncarved(proxies).numpy()
    observed = proxies.observed.numpy()
    return {"all": query, "observed": query & observed, "occluded": query & ~observed, "never_seen": ~seen}


def quality_table(snapshots: Sequence[Snapshot], models: Mapping[str, OccupancyModel], target: str = "solid") -> dict:
    """{model: {band: scores}} pooled over ``snapshots`` against the ``target`` labels (the oracle
    is added automatically)."""
    from .dataset import snapshot_labels

    pooled: dict[str, dict[str, tuple[list, list]]] = {}
    for snapshot in snapshots:
        proxies = snapshot.proxies()
        masks = band_masks(proxies)
        truth = snapshot_labels(snapshot, target)
        for name, model in {**models, "oracle": OracleOccupancy(truth)}.items():
            p = model.predict(proxies).numpy()
            for band, mask in masks.items():
                probs, labels = pooled.setdefault(name, {}).setdefault(band, ([], []))
                probs.append(p[mask])
                labels.append(truth[mask])
    return {name: {band: scores(np.concatenate(p), np.concatenate(y)) for band, (p, y) in bands.items()}
            for name, bands in pooled.items()}


def quality_markdown(table: dict) -> str:
    lines = ["| model | band | n | positive | AUROC | AP | Brier | ECE |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name, bands in table.items():
        for band in BANDS:
            s = bands.get(band)
            if s is None:
                continue
            lines.append(f"| {name} | {band} | {s['n']} | {s['positive']:.3f} | {s['auroc']:.3f} | {s['ap']:.3f} | "
                         f"{s['brier']:.3f} | {s['ece']:.3f} |")
    return "\n".join(lines)
