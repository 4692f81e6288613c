"""Pose targets and their PCA whitening.

A pose (x, y, altitude, yaw) becomes the 5-vector target (x, y, z, cos yaw, sin yaw)
(``protocols.to_targets``; ``targets`` here is its torch twin, ``Whitening.to_poses`` the
way back from a network's whitened output).
Whitening is PCA fitted in float64 in three blocks, (x, y) jointly, z, and
(cos, sin) jointly, so that each block has zero mean and identity covariance.
The networks work in whitened coordinates; predictions are de-whitened before
the loss (in metres) and at query time. The whitening is saved with the model.
"""

from __future__ import annotations

import copy
from typing import Literal

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from protocols import from_targets, to_targets

BLOCKS = ((0, 1), (2,), (3, 4))
POSE_DIM = 5
MIN_POSES = 10_000
# 6-DoF poses (trainer/data/posed.py: x, y, z and a unit quaternion w, x, y, z with its first
# non-zero component positive) are their own targets, whitened as (x, y, z) and the quaternion
BLOCKS_6DOF = ((0, 1, 2), (3, 4, 5, 6))
POSE_DIM_6DOF = 7
PoseKind = Literal["aerial", "6dof"]
DIMS: dict[str, int] = {"aerial": POSE_DIM, "6dof": POSE_DIM_6DOF}


def pose_kind(poses: npt.ArrayLike | Tensor) -> PoseKind:
    """``aerial`` for (N, 4) poses, ``6dof`` for (N, 7); ValueError for any other width."""
    width = poses.shape[-1] if isinstance(poses, Tensor) else np.shape(poses)[-1]
    if width == 4:
        return "aerial"
    if width == 7:
        return "6dof"
    raise ValueError(f"poses of {width} values: aerial poses have 4, 6-DoF poses 7")


def targets(poses: Tensor) -> Tensor:
    """(N, 4) poses (x, y, altitude, yaw) to (N, 5) targets (x, y, z, cos, sin); (N, 7) 6-DoF
    poses are their own targets."""
    if poses.shape[-1] == POSE_DIM_6DOF:
        return poses
    return torch.cat([poses[:, :3], torch.cos(poses[:, 3:4]), torch.sin(poses[:, 3:4])], dim=1)


def np_targets(poses: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``targets`` for arrays: ``protocols.to_targets`` for aerial poses, 6-DoF ones as they are."""
    p = np.asarray(poses, np.float64)
    return p.copy() if p.shape[-1] == POSE_DIM_6DOF else to_targets(p)


def unit_quaternions(q: Tensor) -> Tensor:
    """(..., 4) quaternions normalised, their first non-zero component positive (q and -q are
    one rotation; the training poses are on that side). A zero output stays zero."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    nonzero = q.abs() > 1e-9
    first = torch.argmax(nonzero.to(torch.int8), dim=-1, keepdim=True)
    sign = torch.where(torch.gather(q, -1, first) < 0, -1.0, 1.0).to(q.dtype)
    return q * sign


OUTLIER_MADS = 1000.0
"""A fitting pose farther than this many median absolute deviations from the median, in any
target, is left out of the fit (one 1e300 from a hostile peer would set the scale)."""


def plausible_rows(t: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """Rows of (N, 5) targets that are finite and within ``OUTLIER_MADS`` of the median."""
    finite: npt.NDArray[np.bool_] = np.asarray(np.isfinite(t).all(axis=1))
    if not finite.any():
        return finite
    med = np.median(t[finite], axis=0)
    mad = np.median(np.abs(t[finite] - med), axis=0)
    with np.errstate(invalid="ignore", over="ignore"):
        near = (np.abs(t - med) <= OUTLIER_MADS * mad).all(axis=1)
    return np.asarray(finite & near)


class Whitening(nn.Module):
    """t -> (t - mean) W^T, block-diagonal W; buffers, so they travel in the state dict."""

    mean: Tensor
    w: Tensor
    w_inv: Tensor

    def __init__(self, kind: PoseKind = "aerial") -> None:
        super().__init__()
        self.kind: PoseKind = kind
        dim = DIMS[kind]
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("w", torch.eye(dim, dtype=torch.float64))
        self.register_buffer("w_inv", torch.eye(dim, dtype=torch.float64))

    @property
    def dim(self) -> int:
        """The target's (and the network's output's) width: 5 aerial, 7 for 6-DoF."""
        return DIMS[self.kind]

    @classmethod
    def fit(cls, poses: npt.NDArray[np.float64], min_poses: int = MIN_POSES) -> Whitening:
        """Fit on (N, 4) aerial or (N, 7) 6-DoF training poses, N >= ``min_poses``, in
        float64."""
        if len(poses) < min_poses:
            raise ValueError(f"whitening needs at least {min_poses} poses, got {len(poses)}")
        kind = pose_kind(poses)
        t = np_targets(poses)
        keep = plausible_rows(t)
        if keep.sum() < 0.9 * len(t):
            raise ValueError(
                f"{len(t) - int(keep.sum())} of {len(t)} training poses are non-finite or "
                "implausibly far from the others; check the generators feeding this trainer"
            )
        t = t[keep]
        mean = t.mean(axis=0)
        dim = DIMS[kind]
        w = np.zeros((dim, dim))
        w_inv = np.zeros((dim, dim))
        for block in BLOCKS if kind == "aerial" else BLOCKS_6DOF:
            idx = np.array(block)
            cov = np.atleast_2d(np.cov(t[:, idx], rowvar=False))
            vals, vecs = np.linalg.eigh(cov)
            # a constant axis (a fixed altitude, say) keeps unit scale instead of dividing by zero
            vals = np.where(vals > 1e-12, vals, 1.0)
            w[np.ix_(idx, idx)] = np.diag(vals**-0.5) @ vecs.T
            w_inv[np.ix_(idx, idx)] = vecs @ np.diag(vals**0.5)
        out = cls(kind)
        out.mean.copy_(torch.from_numpy(mean))
        out.w.copy_(torch.from_numpy(w))
        out.w_inv.copy_(torch.from_numpy(w_inv))
        return out

    def on_cpu(self) -> Whitening:
        """This whitening on the CPU, leaving the model's own where it is: ``Module.cpu()``
        moves a module in place, which would take a GPU model's whitening off its device."""
        if self.mean.device.type == "cpu":
            return self
        return copy.deepcopy(self).cpu()

    def whiten(self, t: Tensor) -> Tensor:
        """(N, 5) targets to whitened (N, 5), in t's dtype."""
        return ((t.double() - self.mean) @ self.w.T).to(t.dtype)

    def dewhiten(self, w: Tensor) -> Tensor:
        """(N, 5) whitened to targets (N, 5); float64 inside, so metres keep their precision."""
        return (w.double() @ self.w_inv.T + self.mean).to(w.dtype)

    def dewhiten64(self, w: Tensor) -> Tensor:
        return w.double() @ self.w_inv.T + self.mean

    def to_poses(self, w: Tensor) -> npt.NDArray[np.float64]:
        """(N, 5) whitened outputs to (N, 4) poses (x, y, altitude, yaw), the inverse of
        ``whiten(targets(poses))``: the heading is the angle of (cos, sin), wrapped as
        ``protocols.wrap_angle`` wraps it. 6-DoF: (N, 7), the quaternion made unit and
        sign-fixed as the training poses are."""
        t = self.dewhiten64(w.detach().cpu())
        if self.kind == "6dof":
            return torch.cat([t[:, :3], unit_quaternions(t[:, 3:])], dim=1).numpy()
        return from_targets(t.numpy())

    def position_scale(self) -> tuple[float, float]:
        """The error of always predicting the mean: (planar rms metres, altitude rms metres);
        6-DoF: (rms metres in 3-D, rms of the quaternion's components)."""
        cov = self.w_inv @ self.w_inv.T
        if self.kind == "6dof":
            return float(torch.sqrt(cov[:3, :3].trace())), float(torch.sqrt(cov[3:, 3:].trace()))
        return float(torch.sqrt(cov[0, 0] + cov[1, 1])), float(torch.sqrt(cov[2, 2]))
