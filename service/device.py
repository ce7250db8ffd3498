"""Choice of the torch device the planner core runs on."""

from __future__ import annotations

import torch

DEVICE_CHOICES = ("cpu", "cuda", "auto")


class DeviceUnavailable(RuntimeError):
    """The requested device cannot be used on this machine."""


def resolve_device(name: str) -> torch.device:
    """``cpu``, ``cuda`` or ``auto`` (CUDA when available, else CPU) as a :class:`torch.device`.

    Raises :class:`DeviceUnavailable` for ``cuda`` without a usable GPU and ``ValueError`` for an
    unknown name.
    """
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise DeviceUnavailable(
                "--device cuda requested but torch.cuda.is_available() is False "
                "(CPU-only torch build or no GPU); use --device cpu or auto"
            )
        return torch.device("cuda")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    raise ValueError(f"unknown device {name!r}; expected one of {', '.join(DEVICE_CHOICES)}")
