"""Snapshots as training tensors: the feature volume, the labels and the query mask, with the
lattice symmetries as augmentation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from magician.service.occupancy.base import predicted
from magician.service.occupancy.features import CHANNELS, point_features

from .snapshots import Snapshot

VX, VY = CHANNELS.index("view_x"), CHANNELS.index("view_y")


@dataclass
class Sample:
    """One snapshot as volumes over its lattice (float16 features to keep hundreds in memory)."""

    features: torch.Tensor  # [C, X, Y, Z] float16
    labels: torch.Tensor  # [X, Y, Z] bool
    query: torch.Tensor  # [X, Y, Z] bool
    meta: dict


TARGETS = ("solid", "sheet", "visible")
"""What a model learns to call occupied: ``solid``, the inside of the true solids plus the band
around their surface (``Snapshot.labels``); ``sheet``, only that band (``Snapshot.sheet_labels``),
as the oracle of ``bench/imagination_oracle.py`` imagines it; ``visible``, the band around the
surface some allowed camera can see (``Snapshot.visible_labels``), which leaves out the faces no
view can ever observe."""


def snapshot_labels(snapshot: Snapshot, target: str = "solid") -> np.ndarray:
    if target not in TARGETS:
        raise ValueError(f"unknown label target {target!r}; expected one of {', '.join(TARGETS)}")
    return {"solid": lambda: snapshot.labels, "sheet": snapshot.sheet_labels, "visible": snapshot.visible_labels}[target]()


def to_sample(snapshot: Snapshot, target: str = "solid", unseen_reach: int = 0) -> Sample:
    """The snapshot as volumes; the query set is what a model with ``unseen_reach`` predicts."""
    proxies = snapshot.proxies()
    shape = proxies.lattice_shape
    features = point_features(proxies).t().reshape(len(CHANNELS), *shape)
    query = predicted(proxies, unseen_reach).reshape(shape)
    labels = torch.as_tensor(snapshot_labels(snapshot, target)).reshape(shape)
    return Sample(features.to(torch.float16), labels, query, snapshot.meta)


def augment(features: torch.Tensor, labels: torch.Tensor, query: torch.Tensor, rng: np.random.Generator):
    """A random element of the lattice's 8 symmetries about Z (swap X and Y, flip X, flip Y), with
    the view-direction channels transformed to match: the 90-degree rotations and mirrors."""
    if rng.random() < 0.5:  # transpose X <-> Y: the direction's x and y swap
        features, labels, query = features.transpose(1, 2), labels.transpose(0, 1), query.transpose(0, 1)
        features = features[[VY if c == VX else VX if c == VY else c for c in range(features.shape[0])]]
    for axis, channel in ((0, VX), (1, VY)):
        if rng.random() < 0.5:
            features, labels, query = features.flip(axis + 1), labels.flip(axis), query.flip(axis)
            features = features.clone()
            features[channel] = -features[channel]
    return features, labels, query


def random_crop(sample: Sample, size: int, rng: np.random.Generator):
    """A crop of at most ``size`` cells a side that holds query cells (when any exist)."""
    f, y, q = sample.features, sample.labels, sample.query
    shape = np.array(y.shape)
    edge = np.minimum(shape, size)
    cells = q.nonzero()
    if len(cells):
        centre = cells[int(rng.integers(len(cells)))].numpy()
        low = np.clip(centre - edge // 2, 0, shape - edge)
    else:
        low = np.array([int(rng.integers(0, s - e + 1)) for s, e in zip(shape, edge)])
    sl = tuple(slice(int(a), int(a + e)) for a, e in zip(low, edge))
    return f[(slice(None), *sl)].float(), y[sl], q[sl]


def balanced_bce(logits: torch.Tensor, labels: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Masked binary cross-entropy over the query cells, positives and negatives weighted equally."""
    mask = query.float()
    target = labels.float()
    n = mask.sum().clamp_min(1.0)
    pos = (target * mask).sum()
    w_pos = 0.5 * n / pos.clamp_min(1.0)
    w_neg = 0.5 * n / (n - pos).clamp_min(1.0)
    weight = mask * torch.where(target > 0, w_pos, w_neg)
    loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="sum")
    return loss / n


def samples_of(snapshots: Sequence[Snapshot], target: str = "solid", unseen_reach: int = 0) -> list[Sample]:
    return [to_sample(s, target, unseen_reach) for s in snapshots]
