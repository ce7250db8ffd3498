"""What every occupancy model shares: the prior, the fixed output rules, and the per-session cache.

A model is bound to one session's :class:`~magician.service.proxies.ProxyPoints`. The session calls
:meth:`OccupancyBase.observe` after each integrated frame (with what the frame changed) and the
strategies call :meth:`OccupancyBase.predict` once per plan: the prediction is recomputed only when
a frame has arrived since the last one, so a model may cost tens of milliseconds without slowing
replanning on the same frame.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Protocol, runtime_checkable

import numpy as np
import torch

from ..proxies import FrameUpdate, ProxyPoints

PRIOR_OCCUPANCY = 0.5
"""Occupancy of a point nothing is known about (official ``proxy_proba`` initial value)."""


class ObservedFrame(NamedTuple):
    """One integrated frame as an occupancy model sees it."""

    update: FrameUpdate  # what ProxyPoints.integrate changed
    swept: torch.Tensor  # [P] bool: newly swept by the robot's body on the way to this frame
    pose: np.ndarray  # [4, 4] camera-to-world of the frame

    def changed(self) -> torch.Tensor:
        """[P] bool: points whose state this frame may have changed."""
        return self.update.in_frustum | self.update.surface_changed | self.swept


@runtime_checkable
class OccupancyModel(Protocol):
    """Predicts the occupancy of every proxy point of a session.

    ``predict`` returns a [P] float32 tensor in [0, 1] on the proxies' device, indexed like
    ``proxies.positions``; callers must not modify it (it may be the cached prediction).
    """

    name: str
    drops_hidden: bool

    def observe(self, proxies: ProxyPoints, frame: ObservedFrame) -> None: ...

    def predict(self, proxies: ProxyPoints) -> torch.Tensor: ...

    def reset(self) -> None: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict, proxies: ProxyPoints) -> None: ...


def seen_uncarved(proxies: ProxyPoints) -> torch.Tensor:
    """[P] bool: the points a model predicts (and is judged on): in view at least once, not carved,
    not swept. Every other point's occupancy is fixed by :func:`apply_rules`."""
    return (proxies.n_in_frustum > 0) & ~proxies.carved


def near_seen(proxies: ProxyPoints, reach: int) -> torch.Tensor:
    """[P] bool: points never in view within ``reach`` lattice cells (Chebyshev) of one that was."""
    grown = (proxies.n_in_frustum > 0).reshape(1, 1, *proxies.lattice_shape).to(torch.float32)
    for axis in range(3):  # a cube's max is three 1-D maxes: 10x cheaper than one 3-D pool at reach 4
        kernel = [1, 1, 1]
        kernel[axis] = 2 * reach + 1
        padding = [k // 2 for k in kernel]
        grown = torch.nn.functional.max_pool3d(grown, kernel, stride=1, padding=padding)
    return (grown > 0).reshape(-1) & (proxies.n_in_frustum == 0)


def predicted(proxies: ProxyPoints, unseen_reach: int = 0) -> torch.Tensor:
    """[P] bool: the points whose occupancy a model decides: the seen, uncarved ones, plus with
    ``unseen_reach`` > 0 the uncarved points never in view within that many cells of a seen one."""
    mask = seen_uncarved(proxies)
    if unseen_reach > 0:
        mask = mask | (near_seen(proxies, unseen_reach) & ~proxies.carved)
    return mask


def apply_rules(raw: torch.Tensor, proxies: ProxyPoints, unseen_reach: int = 0) -> torch.Tensor:
    """The rules every model obeys, whatever ``raw`` [P] says: carved or swept points are free (0);
    points never in view keep the prior 0.5 (so they give no Gaussian), except, with
    ``unseen_reach`` > 0, those within that many cells of a seen point (:func:`predicted`); the
    rest is clamped into [0, 1]."""
    occupancy = raw.to(torch.float32).clamp(0.0, 1.0)
    occupancy = torch.where(predicted(proxies, unseen_reach), occupancy, torch.full_like(occupancy, PRIOR_OCCUPANCY))
    return torch.where(proxies.carved, torch.zeros_like(occupancy), occupancy)


class OccupancyBase:
    """Caching and binding shared by the models; a subclass implements :meth:`raw`.

    The first :meth:`observe` binds the model to that session's proxies. ``predict`` on the bound
    proxies returns the cached prediction until the next frame; on any other proxies (a replay, a
    test) it computes from scratch and caches nothing.
    """

    name = "base"
    unseen_reach = 0
    """Cells beyond the seen points within which the model predicts never-seen points (0: none)."""
    drops_hidden = True
    """Whether the plan leaves out Gaussians hidden inside an occupied volume (``build_gaussians``)."""

    def __init__(self) -> None:
        self._bound: Optional[ProxyPoints] = None
        self._cache: Optional[torch.Tensor] = None

    def observe(self, proxies: ProxyPoints, frame: ObservedFrame) -> None:
        if self._bound is not proxies:
            self._bound = proxies
            self.rebuild(proxies)
        else:
            self.update(proxies, frame)
        self._cache = None

    def reset(self) -> None:
        self._bound = None
        self._cache = None

    def forget_prediction(self) -> None:
        """Drop the cached prediction, so the next plan pays for it as after a new frame (what a
        latency benchmark that replans on one frame must time)."""
        self._cache = None

    def state_dict(self) -> dict:
        """What the model learnt of its session: whether it is bound (it has seen a frame since the
        last reset) plus a subclass's :meth:`extra_state`. The cached prediction is not saved: it
        is recomputed, identically, from the proxies."""
        return {"name": self.name, "bound": self._bound is not None, **self.extra_state()}

    def load_state_dict(self, state: dict, proxies: ProxyPoints) -> None:
        """Take :meth:`state_dict`'s state, bound (if it was) to ``proxies``: the session's own, with
        their state already loaded."""
        if state["name"] != self.name:
            raise ValueError(f"occupancy state is of model {state['name']!r}; this model is {self.name!r}")
        self.reset()
        if state["bound"]:
            self.load_extra_state(state, proxies)
            self._bound = proxies

    # Hooks.
    def extra_state(self) -> dict:
        """A subclass's per-session state (tensors on the CPU, plain values)."""
        return {}

    def load_extra_state(self, state: dict, proxies: ProxyPoints) -> None:
        """Restore :meth:`extra_state` (called only for a bound model)."""

    def predict(self, proxies: ProxyPoints) -> torch.Tensor:
        if proxies is self._bound and self._cache is not None:
            return self._cache
        occupancy = apply_rules(self.raw(proxies), proxies, self.unseen_reach)
        if proxies is self._bound:
            self._cache = occupancy
        return occupancy

    def rebuild(self, proxies: ProxyPoints) -> None:
        """Recompute any per-point state from ``proxies`` (the first frame, or after a reset)."""

    def update(self, proxies: ProxyPoints, frame: ObservedFrame) -> None:
        """Bring any per-point state up to date with one frame (only where it changed)."""

    def raw(self, proxies: ProxyPoints) -> torch.Tensor:
        """[P] occupancy before :func:`apply_rules`."""
        raise NotImplementedError
