"""The PoseNet2 loss with learned homoscedastic uncertainties, aerial variant.

    L = |x - x^| exp(-s_x) + s_x + |z - z^| exp(-s_z) + s_z + |q - q^| exp(-s_q) + s_q

with Euclidean norms (gamma = 2), x the planar position, z the altitude and q
the heading as a (cos, sin) unit vector (the prediction is not normalized).
s_x, s_z, s_q are three learned scalars, not per-sample heads.

Initial values. For a fixed error e, e exp(-s) + s is smallest at s = log(e),
and Adam at lr 1e-4 moves s by about 1e-4 per step: started at 0 with errors of
thousands of metres, s would need tens of thousands of steps to reach the
balance, and a short run never weighs the terms correctly. So, with the loss in
metres, s_x and s_z start at the log of the error of the mean pose (the rms
planar and altitude spread of the training poses, from the whitening), and s_q
at log(sqrt(2)), the error of a random heading. In whitened units every error
starts near 1 and the s start at 0.

6-DoF poses (x, y, z and a unit quaternion q, trainer/data/posed.py): the paper's terrestrial
loss, |x - x^| exp(-s_x) + s_x + |q - q^/|q^|| exp(-s_q) + s_q with x in 3-D and the
predicted quaternion normalised; s_x starts at the log of the position's rms spread and s_q
at that of the quaternion's. There is no altitude term: s_z stays 0 and is not trained
(l_z is logged as 0).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from trainer.nets.whitening import Whitening, targets


class PoseLoss(nn.Module):
    def __init__(self, whitening: Whitening, in_metres: bool = True) -> None:
        super().__init__()
        self.in_metres = in_metres
        self.six = whitening.kind == "6dof"
        if in_metres and self.six:
            sx, sq = whitening.position_scale()
            init = (math.log(max(sx, 1e-3)), 0.0, math.log(max(sq, 1e-3)))
        elif in_metres:
            sx, sz = whitening.position_scale()
            init = (math.log(max(sx, 1e-3)), math.log(max(sz, 1e-3)), math.log(math.sqrt(2.0)))
        else:
            init = (0.0, 0.0, 0.0)
        self.s_x = nn.Parameter(torch.tensor(init[0]))
        self.s_z = nn.Parameter(torch.tensor(init[1]), requires_grad=not self.six)
        self.s_q = nn.Parameter(torch.tensor(init[2]))

    def errors(
        self, pred_w: Tensor, poses: Tensor, whitening: Whitening
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Per-sample (planar, altitude, heading-vector) errors, in metres or whitened units;
        6-DoF: (position in 3-D, zeros, quaternion)."""
        tgt = targets(poses.double())
        if self.six:
            return self._errors_6dof(pred_w, tgt, whitening)
        if self.in_metres:
            diff = (whitening.dewhiten64(pred_w) - tgt).to(
                pred_w.dtype
            )  # float64 around UTM offsets
        else:
            diff = pred_w - whitening.whiten(tgt).to(pred_w.dtype)
        return diff[:, :2].norm(dim=1), diff[:, 2].abs(), diff[:, 3:].norm(dim=1)

    def _errors_6dof(
        self, pred_w: Tensor, tgt: Tensor, whitening: Whitening
    ) -> tuple[Tensor, Tensor, Tensor]:
        if self.in_metres:
            pred = whitening.dewhiten64(pred_w)
            q = pred[:, 3:] / pred[:, 3:].norm(dim=1, keepdim=True).clamp_min(1e-12)
            ex = (pred[:, :3] - tgt[:, :3]).norm(dim=1)
            eq = (q - tgt[:, 3:]).norm(dim=1)
        else:
            diff = pred_w - whitening.whiten(tgt).to(pred_w.dtype)
            ex, eq = diff[:, :3].norm(dim=1), diff[:, 3:].norm(dim=1)
        ex, eq = ex.to(pred_w.dtype), eq.to(pred_w.dtype)
        return ex, torch.zeros_like(ex), eq

    def forward(
        self, pred_w: Tensor, poses: Tensor, whitening: Whitening
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The loss and its parts; the parts stay tensors (detached): reading them is a host
        synchronisation, which the training loop does at log steps only."""
        ex, ez, eq = self.errors(pred_w, poses, whitening)
        lx, lz, lq = ex.mean(), ez.mean(), eq.mean()
        if self.six:  # no altitude term
            loss = lx * torch.exp(-self.s_x) + self.s_x + lq * torch.exp(-self.s_q) + self.s_q
        else:
            loss = (
                lx * torch.exp(-self.s_x) + self.s_x
                + lz * torch.exp(-self.s_z) + self.s_z
                + lq * torch.exp(-self.s_q) + self.s_q
            )  # fmt: skip
        parts = {"l_x": lx.detach(), "l_z": lz.detach(), "l_q": lq.detach()}
        return loss, parts
