"""Hints: noisy ground truth for training, and iterative refinement at query time.

Training: hint = whitened ground truth + Gaussian noise, sigma 0.2 on x, y, z and
0.5 on cos, sin (whitened units), optionally as a mixture of scales so that
training also sees the far-off hints an uninformed start produces.

Inference-matched training hints (``SelfHints``, off by default): for a fraction of
each batch the hint is instead the network's own answer, refined without gradient
for k steps (k uniform in 0..K) from a first hint drawn as at inference, plus the
usual noise: training then sees the far-off and self-made hints inference meets.

Inference: the first hint is drawn from a unit normal in whitened space (or the
whitened mean, or uniform within the region, or an informed fix such as a
noisy GPS position); each prediction is fed back as the next hint until, per
sample, the change falls under a tolerance or the iteration budget is spent.
The image embedding is computed once. With several first hints per image,
``choose`` turns their answers into one by a rule (``consensus``, ``residual``,
``mean``) and keeps the distinct hypotheses.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import get_args

import torch
from torch import Tensor

from trainer.config import Choose, HintNoise, RefineConfig, SelfHints
from trainer.nets.models import PoseNet
from trainer.nets.whitening import POSE_DIM, Whitening, targets, unit_quaternions


def hint_sigma(noise: HintNoise, dim: int) -> tuple[float, ...]:
    """The noise of each whitened axis: ``hint_sigma`` as given (x y z cos sin) for aerial
    poses; for 6-DoF ones (x y z qw qx qy qz) the position takes the first three and each
    quaternion axis the mean of the last two (0.3 everywhere, the paper's terrestrial
    setting, is ``--hint-sigma 0.3 0.3 0.3 0.3 0.3``)."""
    s = tuple(noise.hint_sigma)
    if dim == POSE_DIM:
        return s
    return (*s[:3], *([(s[3] + s[4]) / 2] * (dim - 3)))


def noisy_hints(noise: HintNoise, target_w: Tensor, gen: torch.Generator) -> Tensor:
    """Training hints: ``target_w`` (B, 5), whitened, plus the noise (a scale drawn per
    sample from ``hint_mixture`` where it is set)."""
    b, dim = target_w.shape
    sigma = torch.tensor(hint_sigma(noise, dim), dtype=target_w.dtype, device=target_w.device)
    draw = torch.randn(b, dim, generator=gen, dtype=target_w.dtype).to(target_w.device)
    draw = draw * sigma
    if noise.hint_mixture:
        scales = torch.tensor(noise.hint_mixture, dtype=target_w.dtype)
        pick = torch.randint(len(noise.hint_mixture), (b,), generator=gen)
        draw = draw * scales[pick].to(target_w.device)[:, None]
    return target_w + draw


def hint_targets(noise: HintNoise, truth: Tensor, gen: torch.Generator) -> Tensor:
    """The (B, 5) poses the training hints are drawn around, unwhitened (x y z cos sin): the
    truth, with the heading of a ``hint_flip`` fraction turned a half turn. A lattice of
    fields looks the same turned a half turn, and a network trained on hints near the truth
    learns to take that choice from the hint (issue 36's diagnosis: uninformed, its headings
    fall near the truth and near its opposite in equal parts); a flipped hint is wrong by
    exactly that half turn, so only the image can set it right."""
    if noise.hint_flip <= 0:
        return truth
    if truth.shape[1] != POSE_DIM:
        raise ValueError("hint_flip turns an aerial heading; 6-DoF poses have none: set it to 0")
    flip = torch.rand(truth.shape[0], generator=gen) < noise.hint_flip
    out = truth.clone()
    out[flip.to(truth.device), 3:] *= -1
    return out


@dataclass(frozen=True)
class SelfHintPlan:
    """What one step's self-hints need, drawn before the forward pass."""

    mask: Tensor  # (B,) bool: which samples get a self-made hint
    start: Tensor  # (M, 5) whitened first hints of those samples
    steps: Tensor  # (M,) refinement steps each takes, 0..K
    noise: Tensor  # (M, 5) the training noise added after


def plan_self_hints(
    cfg: SelfHints,
    refine_cfg: RefineConfig,
    whitening: Whitening,
    poses: Tensor,
    noise: HintNoise,
    gen: torch.Generator,
) -> SelfHintPlan | None:
    """Draw which samples of a batch get a self-made hint, and their first hints."""
    if cfg.hint_self <= 0:
        return None
    b = poses.shape[0]
    mask = torch.rand(b, generator=gen) < cfg.hint_self
    m = int(mask.sum())
    if m == 0:
        return None
    start = first_hints(refine_cfg, whitening, m, gen, poses.cpu()[mask]).float()
    steps = torch.randint(0, cfg.hint_self_steps + 1, (m,), generator=gen)
    zeros = torch.zeros(m, whitening.dim, dtype=torch.float32)
    return SelfHintPlan(mask, start, steps, noisy_hints(noise, zeros, gen))


def next_hint(model: PoseNet, prediction: Tensor) -> Tensor:
    """A (B, D) whitened prediction made a pose again before it is fed back as the next
    hint: unchanged for aerial models; for 6-DoF ones its quaternion normalised and on the
    training poses' side. The terrestrial loss compares the normalised quaternion, so nothing
    in training bounds the predicted one's length: fed back as it is, a Hinted Residual's
    hint (its own answer plus a residual) drifts off the unit sphere, out of every hint it
    was trained on, and the refinement diverges (on a generated scene it ended far worse
    than the mean pose; tests/test_hints.py holds every fed-back hint on the sphere)."""
    w = model.whitening
    if w.kind != "6dof":
        return prediction
    t = w.dewhiten(prediction.double())
    pose = torch.cat([t[:, :3], unit_quaternions(t[:, 3:])], dim=1)
    return w.whiten(pose).to(prediction.dtype)


@torch.no_grad()
def self_hints(model: PoseNet, emb: Tensor, plan: SelfHintPlan) -> Tensor:
    """(M, 5) whitened hints: each masked sample's answer after its own number of refinement
    steps from its first hint (no gradient; the embedding given is reused for every pass),
    plus the training noise."""
    dev = emb.device
    e = emb.detach()[plan.mask.to(dev)]
    steps = plan.steps.to(dev)
    h = plan.start.to(dev)
    out = h.clone()
    for k in range(1, int(plan.steps.max()) + 1):
        h = next_hint(model, model.predict(e, h).float())
        out = torch.where((steps >= k)[:, None], h, out)
    return out + plan.noise.to(dev)


CHOOSE_RULES: tuple[str, ...] = get_args(Choose)
CONSENSUS_RADIUS = 0.25
"""Answers closer than this in whitened space (Euclidean over x, y, z, cos, sin) are one
hypothesis. A quarter of a standard deviation of the training poses: in a region 10 km
across, answers within about 700 m and a few degrees agree, while two places the network
confuses (the paper's discrete set of collapse points) stay apart."""


def first_hints(
    cfg: RefineConfig,
    whitening: Whitening,
    n: int,
    gen: torch.Generator,
    poses: Tensor | None = None,
) -> Tensor:
    """(n, 5) whitened first hints."""
    if cfg.start == "normal":
        return torch.randn(n, whitening.dim, generator=gen, dtype=torch.float64)
    if cfg.start == "mean":
        return torch.zeros(n, whitening.dim, dtype=torch.float64)
    if whitening.kind != "aerial":
        raise ValueError(
            f"a {cfg.start} first hint is drawn from aerial poses; 6-DoF models start from "
            "normal or mean"
        )
    if cfg.start == "uniform":
        if cfg.uniform_bounds is None or cfg.uniform_altitude is None:
            raise ValueError("a uniform first hint needs the region's bounds and altitude range")
        u = torch.rand(n, 4, generator=gen, dtype=torch.float64)
        left, bottom, right, top = cfg.uniform_bounds
        p = torch.stack(
            [
                left + (right - left) * u[:, 0],
                bottom + (top - bottom) * u[:, 1],
                cfg.uniform_altitude[0]
                + (cfg.uniform_altitude[1] - cfg.uniform_altitude[0]) * u[:, 2],
                -math.pi + 2 * math.pi * u[:, 3],
            ],
            dim=1,
        )
        return whitening.whiten(targets(p))
    if poses is None:
        raise ValueError("an informed first hint needs the true poses to perturb")
    return whitening.whiten(targets(draw_fix(cfg, poses, gen)))


def draw_fix(cfg: RefineConfig, poses: Tensor, gen: torch.Generator) -> Tensor:
    """(n, 4) noisy position fixes of (n, 4) poses: ``informed_sigma`` metres off in each of
    x and y, ``informed_heading`` degrees off in heading (one sd each)."""
    e = torch.randn(len(poses), 3, generator=gen, dtype=torch.float64)
    p = poses.double().clone()
    p[:, 0] += cfg.informed_sigma * e[:, 0]
    p[:, 1] += cfg.informed_sigma * e[:, 1]
    p[:, 3] += math.radians(cfg.informed_heading) * e[:, 2]
    return p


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
        new = next_hint(model, model.predict(emb, h).float())
        new = torch.where(done[:, None], h, new)
        step = (new - h).norm(dim=1)
        iters += (~done).long()
        done |= step < tol
        h = new
        traj.append(h)
        if bool(done.all()):
            break
    return Refinement(torch.stack(traj), iters)


@dataclass
class Choice:
    """One answer per image from several refined hints, and the hypotheses they formed."""

    chosen: Tensor  # (B, 5) whitened
    n_hypotheses: Tensor  # (B,) distinct answers (clusters within CONSENSUS_RADIUS)
    top: list[list[tuple[Tensor, float]]] = field(default_factory=list)  # per image: up to 3
    # (whitened mean, support), the largest first


def hypotheses(finals: Tensor, radius: float = CONSENSUS_RADIUS) -> list[list[Tensor]]:
    """Per image, the indices of each hypothesis among its K answers: greedy clusters around
    the answer with the most neighbours within ``radius``, the largest first. ``finals``
    is (K, B, 5)."""
    out = []
    for b in range(finals.shape[1]):
        x = finals[:, b].double()
        near = torch.cdist(x, x) <= radius
        left = torch.ones(x.shape[0], dtype=torch.bool)
        groups = []
        while bool(left.any()):
            counts = (near & left[None] & left[:, None]).sum(1)
            counts[~left] = -1
            centre = int(counts.argmax())
            members = torch.nonzero(near[centre] & left).flatten()
            groups.append(members)
            left[members] = False
        out.append(groups)
    return out


@dataclass(frozen=True)
class Prior:
    """A position fix per image, what ``choose``'s ``prior`` rule weighs hypotheses by: each
    image's fix (B, 2) in metres, its uncertainty (one sd, metres, each axis), and the map
    from whitened answers (M, 5) to their (M, 2) positions in metres."""

    xy: Tensor
    sigma_m: float
    to_xy: Callable[[Tensor], Tensor]

    def weights(self, means: Tensor, support: Tensor, image: int) -> Tensor:
        """Each hypothesis's support times the fix's likelihood of its position (a Gaussian
        of ``sigma_m``), normalised to sum to 1."""
        d2 = ((self.to_xy(means) - self.xy[image]) ** 2).sum(-1)
        logw = torch.log(support) - d2 / (2 * self.sigma_m**2)
        return torch.softmax(logw, 0)


@torch.no_grad()
def choose(
    model: PoseNet,
    emb: Tensor,
    finals: Tensor,
    rule: Choose,
    radius: float = CONSENSUS_RADIUS,
    prior: Prior | None = None,
) -> Choice:
    """One answer per image from its K refined hints ``finals`` (K, B, 5):

    - ``consensus``: the mean of the largest hypothesis (ties: the one whose answers move
      least under one more pass, the most fixed);
    - ``residual``: the single answer h with the smallest |f(h) - h|, the most fixed point;
    - ``mean``: the plain average of the K answers;
    - ``prior``: the hypothesis whose support times the fix's likelihood of its position
      (``prior``) is largest: where look-alike places make several answers, the fix says
      which (its hypotheses, ``top``, in that order, each with its support).
    """
    if rule not in CHOOSE_RULES:
        raise ValueError(f"unknown rule {rule!r}; choose one of {', '.join(CHOOSE_RULES)}")
    if rule == "prior" and prior is None:
        raise ValueError("the prior rule needs a position fix per image (a Prior)")
    k, b = finals.shape[:2]
    finals = finals.float()
    flat = finals.reshape(k * b, -1).to(emb.device)
    again = model.predict(emb.repeat(k, 1), flat).float() if model.cfg.hinted else flat
    resid = (again - flat).norm(dim=1).reshape(k, b).cpu()
    finals = finals.cpu()
    groups = hypotheses(finals, radius)
    chosen = torch.empty(b, finals.shape[2])
    top: list[list[tuple[Tensor, float]]] = []
    for i, g in enumerate(groups):
        g = sorted(g, key=lambda m: (-len(m), float(resid[m, i].mean())))
        if rule == "prior":
            assert prior is not None
            means = torch.stack([finals[m, i].mean(0) for m in g])
            support = torch.tensor([len(m) / k for m in g], dtype=means.dtype)
            w = prior.weights(means, support, i)
            g = [g[j] for j in torch.argsort(w, descending=True, stable=True).tolist()]
        top.append([(finals[m, i].mean(0), len(m) / k) for m in g[:3]])
        if rule in ("consensus", "prior"):
            chosen[i] = finals[g[0], i].mean(0)
        elif rule == "residual":
            chosen[i] = finals[int(resid[:, i].argmin()), i]
        else:
            chosen[i] = finals[:, i].mean(0)
    n = torch.tensor([len(g) for g in groups])
    return Choice(chosen, n, top)
