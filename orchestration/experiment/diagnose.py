"""``hinted-experiment diagnose OUT``: how far each hinted network follows its hint, per
axis, and what the crops tell of the heading (issue 36's diagnosis of the low setup).

For every hinted model whose checkpoint is in ``OUT/runs/seed-*/`` and the evaluation set
in ``OUT/eval_set.npz`` (the test scenes' crops and true poses):

- **Hint following.** The hint is the truth moved along one axis only (position by r
  metres in a random direction, altitude by dz, heading by an angle), fed once (no
  refinement). The answer's error on that axis, and how much of the hint's offset it kept
  (the median of the answer's move, from its answer to the true hint, projected on the
  hint's offset, over the offset: 1 is a network that passes its hint through, 0 one that
  ignores it).
- **d answer / d hint**, per axis, in pose units (metres per metre, radians per radian),
  at the true pose as hint and at a unit-normal whitened hint (the uninformed first hint):
  the diagonal of the Jacobian through the whitening (a Hinted Residual's includes its
  own identity: 1 is pass-through).
- **Heading** from ``predictions.csv``, every row uninformed: the histogram of heading
  errors in 15 degree bins (a pile at 90 or 180 degrees is the field lattice's symmetry,
  a flat spread is nothing learned) and the median heading error by altitude band.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from protocols import heading_error_deg, to_targets, wrap_angles
from protocols.predictions import predictions_file, read_rows
from trainer.errors import TrainerError
from trainer.nets.checkpoint import model_from_checkpoint
from trainer.nets.models import PoseNet

POSITION_M = (0.0, 250.0, 500.0, 1000.0, 2000.0, 4000.0)
ALTITUDE_M = (0.0, 125.0, 250.0, 500.0)
HEADING_DEG = (0.0, 15.0, 30.0, 60.0, 90.0, 180.0)
BIN_DEG = 15


def _embed(model: PoseNet, images: npt.NDArray[np.uint8], batch: int = 100) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat(
            [
                model.embed(torch.from_numpy(images[i : i + batch]))
                for i in range(0, len(images), batch)
            ]
        )


def _answer(model: PoseNet, emb: torch.Tensor, hint_t: npt.NDArray[np.float64]) -> Any:
    """(N, 4) poses answered once from hints given as (N, 5) targets."""
    w = model.whitening
    with torch.no_grad():
        hint_w = w.whiten(torch.from_numpy(hint_t)).float()
        return w.to_poses(model.predict(emb, hint_w))


def follow(
    model: PoseNet, emb: torch.Tensor, poses: npt.NDArray[np.float64], seed: int = 0
) -> dict[str, list[tuple[float, float, float]]]:
    """Per axis: (hint offset, the answer's median error on that axis, the median fraction
    of the offset it kept)."""
    rng = np.random.default_rng(seed)
    n = len(poses)
    out: dict[str, list[tuple[float, float, float]]] = {
        "position": [],
        "altitude": [],
        "heading": [],
    }
    angle = rng.uniform(0, 2 * math.pi, n)
    sign = rng.choice([-1.0, 1.0], n)
    base = _answer(model, emb, to_targets(poses))  # its answer to the true pose as hint
    for r in POSITION_M:
        d = np.stack([np.cos(angle), np.sin(angle)], axis=1) * r
        hint = poses.copy()
        hint[:, :2] += d
        got = _answer(model, emb, to_targets(hint))
        moved = ((got[:, :2] - base[:, :2]) * d).sum(axis=1)
        kept = moved / (r * r) if r else np.zeros(n)
        err = np.linalg.norm(got[:, :2] - poses[:, :2], axis=1)
        out["position"].append((r, float(np.median(err)), float(np.median(kept))))
    for dz in ALTITUDE_M:
        hint = poses.copy()
        hint[:, 2] += sign * dz
        got = _answer(model, emb, to_targets(hint))
        kept = (got[:, 2] - base[:, 2]) * sign / dz if dz else np.zeros(n)
        err = np.abs(got[:, 2] - poses[:, 2])
        out["altitude"].append((dz, float(np.median(err)), float(np.median(kept))))
    for deg in HEADING_DEG:
        a = math.radians(deg)
        hint = poses.copy()
        hint[:, 3] = wrap_angles(poses[:, 3] + sign * a)
        got = _answer(model, emb, to_targets(hint))
        off = wrap_angles(got[:, 3] - base[:, 3])
        # at 180 degrees the side is ambiguous: the kept fraction is the unsigned one
        kept = (np.abs(off) if deg == 180 else off * sign) / a if deg else np.zeros(n)
        err = heading_error_deg(got[:, 3], poses[:, 3])
        out["heading"].append((deg, float(np.median(err)), float(np.median(kept))))
    return out


def jacobian(
    model: PoseNet, emb: torch.Tensor, poses: npt.NDArray[np.float64], hint_w: torch.Tensor
) -> dict[str, float]:
    """The median over samples of d answer / d hint per axis, in pose units, at ``hint_w``
    (whitened hints): position (the mean of dx/dx and dy/dy), altitude (dz/dz) and heading
    (the answer's heading change for the hint's, along the unit circle at the true heading)."""
    w = model.whitening
    hint = hint_w.clone().float().requires_grad_(True)
    with torch.enable_grad():
        out = model.predict(emb, hint)
        rows = [
            torch.autograd.grad(out[:, k].sum(), hint, retain_graph=k < out.shape[1] - 1)[0]
            for k in range(out.shape[1])
        ]
    jw = torch.stack(rows, dim=1).double()  # (N, out, hint), whitened
    jt = w.w_inv @ jw @ w.w  # d target out / d target hint: out_t = W^-1 out_w, h_w = W h_t
    yaw = torch.from_numpy(poses[:, 3])
    tangent = torch.stack([-torch.sin(yaw), torch.cos(yaw)], dim=1)  # d(cos, sin) / d yaw
    cs = jt[:, 3:5, 3:5]
    heading = torch.einsum("ni,nij,nj->n", tangent, cs, tangent)
    return {
        "position": float(torch.median((jt[:, 0, 0] + jt[:, 1, 1]) / 2)),
        "altitude": float(torch.median(jt[:, 2, 2])),
        "heading": float(torch.median(heading)),
    }


def heading_rows(out: Path, bands: int = 4) -> dict[str, dict[str, Any]]:
    """Per model label, uninformed on the test scenes: the heading-error histogram (counts
    in ``BIN_DEG`` bins from 0 to 180) and the median heading error by altitude band (the
    range of the samples' altitudes cut into ``bands`` equal bands)."""
    path = predictions_file(out)
    if path is None:
        raise TrainerError(f"{out}: no predictions.csv; run hinted-experiment run first")
    rows = [r for r in read_rows(path) if r["start"] == "uninformed"]
    if not rows:
        raise TrainerError(f"{path}: no uninformed rows")
    alt = np.array([float(r["altitude"]) for r in rows])
    edges = np.linspace(alt.min(), alt.max(), bands + 1)
    got: dict[str, dict[str, Any]] = {}
    for label in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == label]
        h = np.array([float(r["heading_deg"]) for r in mine])
        a = np.array([float(r["altitude"]) for r in mine])
        hist, _ = np.histogram(h, bins=np.arange(0, 180 + BIN_DEG, BIN_DEG))
        by_band = []
        for lo, hi in itertools.pairwise(edges):
            inside = (a >= lo) & (a <= hi)
            by_band.append((lo, hi, float(np.median(h[inside])) if inside.any() else math.nan))
        got[label] = {"hist": hist.tolist(), "bands": by_band, "median": float(np.median(h))}
    return got


def _checkpoints(out: Path) -> list[tuple[str, Path]]:
    found = sorted(out.glob("runs/seed-*/*/checkpoint.pt"))
    if not found:
        raise TrainerError(f"{out}: no runs/seed-*/MODEL/checkpoint.pt; run the models first")
    return [(f"{p.parent.parent.name}/{p.parent.name}", p) for p in found]


def diagnose(out: Path, count: int = 500, seed: int = 0) -> str:
    """The diagnosis of an experiment folder, as markdown."""
    if not (out / "eval_set.npz").is_file():
        raise TrainerError(f"{out}: no eval_set.npz; not a hinted-experiment --out folder")
    sets = np.load(out / "eval_set.npz", allow_pickle=False)
    images, poses = sets["images"][:count], sets["poses"][:count].astype(np.float64)
    lines = [
        f"# Diagnosis of {out.name}",
        "",
        f"{len(poses)} test-scene samples of `eval_set.npz`, altitudes "
        f"{poses[:, 2].min():.0f}-{poses[:, 2].max():.0f} m; each hint moved along one axis "
        "from the truth and fed once. `error`: the answer's median error on that axis; "
        "`kept`: the median fraction of the hint's offset the answer kept (1 passes the hint "
        "through, 0 ignores it).",
        "",
    ]
    gen = torch.Generator().manual_seed(seed)
    for name, ckpt in _checkpoints(out):
        model, _, step = model_from_checkpoint(ckpt)
        if not model.cfg.hinted:
            continue
        model.eval()
        emb = _embed(model, images)
        f = follow(model, emb, poses, seed)
        truth_w = model.whitening.whiten(torch.from_numpy(to_targets(poses))).float()
        normal_w = torch.randn(len(poses), model.whitening.dim, generator=gen)
        j_truth = jacobian(model, emb, poses, truth_w)
        j_normal = jacobian(model, emb, poses, normal_w)
        lines += [
            f"## {name} ({model.cfg.kind}, step {step})",
            "",
            "| axis | d answer / d hint at the truth | at a unit-normal hint |",
            "|---|---:|---:|",
            *(
                f"| {axis} | {j_truth[axis]:.2f} | {j_normal[axis]:.2f} |"
                for axis in ("position", "altitude", "heading")
            ),
            "",
        ]
        for axis, unit in (("position", "m"), ("altitude", "m"), ("heading", "deg")):
            lines += [
                f"| hint {axis} offset ({unit}) | error ({unit}) | kept |",
                "|---:|---:|---:|",
                *(f"| {o:g} | {e:,.1f} | {k:.2f} |" for o, e, k in f[axis]),
                "",
            ]
    heads = heading_rows(out)
    bins = [f"{b}-{b + BIN_DEG}" for b in range(0, 180, BIN_DEG)]
    lines += [
        "## Heading errors, uninformed, test scenes (counts per 15 degree bin)",
        "",
        "| row | median | " + " | ".join(bins) + " |",
        "|---|---:|" + "---:|" * len(bins),
        *(
            f"| {label} | {v['median']:.1f} | " + " | ".join(map(str, v["hist"])) + " |"
            for label, v in heads.items()
        ),
        "",
        "## Median heading error (degrees) by altitude band, uninformed",
        "",
    ]
    first = next(iter(heads.values()))["bands"]
    lines += [
        "| row | " + " | ".join(f"{lo:.0f}-{hi:.0f} m" for lo, hi, _ in first) + " |",
        "|---|" + "---:|" * len(first),
        *(
            f"| {label} | " + " | ".join(f"{m:.1f}" for _, _, m in v["bands"]) + " |"
            for label, v in heads.items()
        ),
    ]
    return "\n".join(lines) + "\n"
