"""Hints: noisy ground truth for training, and iterative refinement at query time.

Training: hint = whitened ground truth + Gaussian noise, sigma 0.2 on x, y, z and
0.5 on cos, sin (whitened units), optionally as a mixture of scales so that
training also sees the far-off hints an uninformed start produces.

Inference: the first hint is drawn from a unit normal in whitened space (or the
whitened mean, or uniform within the region, or an informed fix such as a
noisy GPS position); each prediction is fed back as the next hint until, per
sample, the change falls under a tolerance or the iteration budget is spent.
The image embedding is computed once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from protocols.defaults import HINT_SIGMA
from trainer.models import PoseNet
from trainer.settings import Start
from trainer.whitening import POSE_DIM, Whitening, targets


@dataclass(frozen=True)
class HintNoise:
    sigma: tuple[float, float, float, float, float] = HINT_SIGMA
    mixture: tuple[float, ...] | None = None  # scales; each sample draws one uniformly

    def sample(self, target_w: Tensor, gen: torch.Generator) -> Tensor:
        b = target_w.shape[0]
        sigma = torch.tensor(self.sigma, dtype=target_w.dtype, device=target_w.device)
        noise = (
            torch.randn(b, POSE_DIM, generator=gen, dtype=target_w.dtype).to(target_w.device)
            * sigma
        )
        if self.mixture:
            scales = torch.tensor(self.mixture, dtype=target_w.dtype)
            pick = torch.randint(len(self.mixture), (b,), generator=gen)
            noise = noise * scales[pick].to(target_w.device)[:, None]
        return target_w + noise


@dataclass(frozen=True)
class RefineConfig:
    tol: float = 1e-3  # whitened units
    max_iter: int = 50
    start: Start = "normal"
    n_hints: int = 1  # independent first hints per image (the distributional variant)
    informed_sigma_m: float = 300.0  # for start="informed": a position fix this far off ...
    informed_heading_deg: float = 30.0  # ... and a heading this far off (standard deviations)
    bounds: tuple[float, float, float, float] | None = (
        None  # (left, bottom, right, top), for "uniform"
    )
    altitude: tuple[float, float] | None = None  # for "uniform"


def first_hints(
    cfg: RefineConfig,
    whitening: Whitening,
    n: int,
    gen: torch.Generator,
    poses: Tensor | None = None,
) -> Tensor:
    """(n, 5) whitened first hints."""
    if cfg.start == "normal":
        return torch.randn(n, POSE_DIM, generator=gen, dtype=torch.float64)
    if cfg.start == "mean":
        return torch.zeros(n, POSE_DIM, dtype=torch.float64)
    if cfg.start == "uniform":
        if cfg.bounds is None or cfg.altitude is None:
            raise ValueError("a uniform first hint needs the region's bounds and altitude range")
        u = torch.rand(n, 4, generator=gen, dtype=torch.float64)
        left, bottom, right, top = cfg.bounds
        p = torch.stack(
            [
                left + (right - left) * u[:, 0],
                bottom + (top - bottom) * u[:, 1],
                cfg.altitude[0] + (cfg.altitude[1] - cfg.altitude[0]) * u[:, 2],
                -math.pi + 2 * math.pi * u[:, 3],
            ],
            dim=1,
        )
        return whitening.whiten(targets(p))
    if poses is None:
        raise ValueError("an informed first hint needs the true poses to perturb")
    e = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    p = poses.double().clone()
    p[:, 0] += cfg.informed_sigma_m * e[:, 0]
    p[:, 1] += cfg.informed_sigma_m * e[:, 1]
    p[:, 3] += math.radians(cfg.informed_heading_deg) * e[:, 2]
    return whitening.whiten(targets(p))


@dataclass
class Refinement:
    trajectory: Tensor  # (T + 1, B, 5) whitened: iteration 0 is the first hint
    iterations: Tensor  # (B,) iterations each sample ran before converging

    @property
    def final(self) -> Tensor:
        return self.trajectory[-1]


@torch.no_grad()
def refine(
    model: PoseNet, emb: Tensor, hint0: Tensor, tol: float = 1e-3, max_iter: int = 50
) -> Refinement:
    """Feed predictions back as hints from ``hint0`` (B, 5), reusing the embedding (B, D).

    Converged samples are carried forward unchanged, so every row of the
    trajectory holds a full set of current estimates.
    """
    h = hint0.to(emb.device, torch.float32)
    traj = [h]
    done = torch.zeros(h.shape[0], dtype=torch.bool, device=h.device)
    iters = torch.zeros(h.shape[0], dtype=torch.long, device=h.device)
    if not model.cfg.hinted:
        p = model.predict(emb).float()
        return Refinement(torch.stack([h, p]), iters + 1)
    for _ in range(max_iter):
        new = model.predict(emb, h).float()
        new = torch.where(done[:, None], h, new)
        step = (new - h).norm(dim=1)
        iters += (~done).long()
        done |= step < tol
        h = new
        traj.append(h)
        if bool(done.all()):
            break
    return Refinement(torch.stack(traj), iters)
