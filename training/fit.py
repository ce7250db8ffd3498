"""Fitting: the U-Net on the training samples (resumable), its temperature on validation samples,
and the ``shell_fill`` constants on the training snapshots."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from magician.service.occupancy import ShellFillParameters, save_weights
from magician.service.occupancy.base import seen_uncarved
from magician.service.occupancy.features import CHANNELS
from magician.service.occupancy.network import OccupancyUNet
from magician.service.occupancy.shell_fill import under_a_roof

from .dataset import Sample, augment, balanced_bce, random_crop
from .snapshots import Snapshot


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2500
    batch: int = 2
    crop: int = 24
    lr: float = 2e-3
    seed: int = 0
    widths: tuple[int, int, int] = (16, 32, 64)
    checkpoint_every: int = 100


def _checkpoint(path: Path, net, optimizer, step: int, rng: np.random.Generator, losses: list[float]) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": net.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                "rng": json.dumps(rng.bit_generator.state), "losses": losses}, tmp)
    tmp.replace(path)


def train_network(samples: Sequence[Sample], config: TrainConfig, checkpoint: Path | None = None,
                  progress: bool = True) -> tuple[OccupancyUNet, list[float]]:
    """Adam with a cosine schedule on class-balanced BCE over random crops; resumes from
    ``checkpoint`` when it exists, so an interrupted run continues where it stopped."""
    from tqdm import tqdm

    torch.manual_seed(config.seed)
    net = OccupancyUNet(len(CHANNELS), config.widths)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    step, losses = 0, []
    if checkpoint is not None and checkpoint.is_file():
        state = torch.load(checkpoint, weights_only=True)
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, losses = int(state["step"]), list(state["losses"])
        rng.bit_generator.state = json.loads(state["rng"])
    useful = [s for s in samples if bool(s.query.any())]
    bar = tqdm(total=config.steps, initial=step, desc="training", unit="step", disable=not progress)
    net.train()
    while step < config.steps:
        for group in optimizer.param_groups:
            group["lr"] = config.lr * 0.5 * (1.0 + math.cos(math.pi * step / config.steps))
        optimizer.zero_grad()
        total = 0.0
        for _ in range(config.batch):
            sample = useful[int(rng.integers(len(useful)))]
            f, y, q = augment(*random_crop(sample, config.crop, rng), rng)
            loss = balanced_bce(net(f[None])[0], y, q) / config.batch
            loss.backward()
            total += float(loss.detach())
        optimizer.step()
        step += 1
        losses.append(total)
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
        if checkpoint is not None and (step % config.checkpoint_every == 0 or step == config.steps):
            _checkpoint(checkpoint, net, optimizer, step, rng, losses)
    bar.close()
    net.eval()
    return net, losses


def query_logits(net: OccupancyUNet, samples: Sequence[Sample]) -> tuple[torch.Tensor, torch.Tensor]:
    """Logits and labels of every query cell of ``samples`` (whole volumes)."""
    logits, labels = [], []
    with torch.inference_mode():
        for s in samples:
            out = net(s.features.float()[None])[0]
            logits.append(out[s.query])
            labels.append(s.labels[s.query])
    return torch.cat(logits), torch.cat(labels).float()


def fit_temperature(net: OccupancyUNet, samples: Sequence[Sample]) -> tuple[float, float]:
    """(temperature, bias) minimising the plain (unbalanced) BCE of ``sigmoid(logit / T + b)`` on the
    validation samples: training balanced the classes, so the bias moves the probabilities back
    to the true frequencies and the temperature fixes their spread."""
    logits, labels = query_logits(net, samples)
    log_t = torch.zeros((), requires_grad=True)
    bias = torch.zeros((), requires_grad=True)
    optimizer = torch.optim.LBFGS([log_t, bias], lr=0.5, max_iter=100)

    def closure():
        optimizer.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits / log_t.exp() + bias, labels)
        loss.backward()
        return loss

    optimizer.step(closure)
    return float(log_t.detach().exp()), float(bias.detach())


def fit_shell_fill(snapshots: Sequence[Snapshot], factors: Sequence[float] = (0.5, 1, 1.5, 2, 3, 4, 6, 8)):
    """The ``shell_fill`` constants of highest likelihood on the query cells of ``snapshots``: for
    each thickness the probabilities are the label frequencies of the groups (their maximum-
    likelihood values), and the thickness with the best mean log-likelihood wins."""
    groups = []
    for snapshot in snapshots:
        proxies = snapshot.proxies()
        query = seen_uncarved(proxies).numpy()
        occlusion = (proxies.occlusion_depth / proxies.spacing).numpy()[query]
        column = under_a_roof(proxies).numpy()[query]
        groups.append((occlusion, column, snapshot.labels[query]))
    occlusion = np.concatenate([g[0] for g in groups])
    column = np.concatenate([g[1] for g in groups])
    labels = np.concatenate([g[2] for g in groups]).astype(np.float64)
    results = []
    for factor in factors:
        shell = occlusion <= factor
        masks = {"p_shell": shell, "p_column": ~shell & column, "p_rest": ~shell & ~column}
        probs = {k: float(np.clip(labels[m].mean(), 1e-3, 1 - 1e-3)) if m.any() else 0.5 for k, m in masks.items()}
        p = np.select([masks["p_shell"], masks["p_column"]], [probs["p_shell"], probs["p_column"]], probs["p_rest"])
        ll = float(np.mean(labels * np.log(p) + (1 - labels) * np.log(1 - p)))
        results.append((ll, factor, probs))
    ll, factor, probs = max(results, key=lambda r: r[0])
    return ShellFillParameters(thickness_factor=float(factor), **probs), [
        {"thickness_factor": f, "log_likelihood": l, **p} for l, f, p in results]


def write_weights(path: Path, net: OccupancyUNet, temperature: float, bias: float, info: dict,
                  unseen_reach: int = 0) -> None:
    save_weights(path, net, temperature, unseen_reach, extra={"bias": bias, **info})

