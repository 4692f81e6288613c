"""Evaluation as in the paper: median lateral, altitude and heading errors, per refinement iteration.

Heading error is the wrapped difference in [0, 180] degrees. The trivial
baseline always predicts the mean training pose.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from protocols import from_targets, heading_error_deg, to_targets
from protocols.defaults import FIX_NAME, TRIVIAL_NAME
from trainer.infer.hints import Prior, RefineConfig, choose, draw_fix, first_hints, refine
from trainer.nets.models import PoseNet

F64 = npt.NDArray[np.float64]


KEYS_6DOF = ("position_m", "orientation_deg")


def errors(pred_t: F64, poses: F64) -> dict[str, F64]:
    """Per-sample errors of (N, 5) metric targets against (N, 4) true poses; of (N, 7) 6-DoF
    targets against (N, 7) poses, the position's in 3-D and the rotation angle between the
    quaternions (the predicted one normalised)."""
    if np.shape(pred_t)[-1] == 7:
        q = pred_t[:, 3:] / np.maximum(np.linalg.norm(pred_t[:, 3:], axis=1, keepdims=True), 1e-12)
        dot = np.abs(np.sum(q * poses[:, 3:], axis=1))
        return {
            "position_m": np.linalg.norm(pred_t[:, :3] - poses[:, :3], axis=1),
            "orientation_deg": np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0))),
        }
    pred = from_targets(pred_t)
    lateral = np.hypot(pred[:, 0] - poses[:, 0], pred[:, 1] - poses[:, 1])
    altitude = np.abs(pred[:, 2] - poses[:, 2])
    return {
        "lateral_m": lateral,
        "altitude_m": altitude,
        "heading_deg": heading_error_deg(pred[:, 3], poses[:, 3]),
    }


def medians(e: dict[str, F64]) -> dict[str, float]:
    return {k: float(np.median(v)) for k, v in e.items()}


@dataclass
class EvalResult:
    name: str
    median: dict[str, float]
    per_iteration: list[dict[str, float]]  # index 0: the first hint itself
    mean_iterations: float
    wall_s: float
    predictions: F64  # (N * hints, 5) final metric targets
    truth: F64  # (N * hints, 4) the true pose of each prediction's row
    errors: dict[str, F64] = field(default_factory=dict)
    iterations: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    first: F64 = field(default_factory=lambda: np.zeros((0, 5)))  # the first hints, metric
    # with a choice rule (cfg.choose): per image, its distinct hypotheses and the top three
    # as (metric target (5,), support)
    n_hypotheses: npt.NDArray[np.int64] | None = None
    top: list[list[tuple[F64, float]]] | None = None
    # the refinement path of the first TRAJECTORIES rows: (T + 1, M, 4) aerial poses or
    # (T + 1, M, 7) 6-DoF ones, iteration 0 the first hint (converged samples repeat their
    # answer); None with a choice rule
    trajectories: F64 | None = None
    # with a choice rule: every one of the K answers' positions, (K, N, 2) metres (what
    # the recall of the modes from all K answers is counted from, not the top three)
    answers_xy: F64 | None = None

    def predictions_xy(self) -> F64:
        """(N, 2) predicted easting and northing of aerial predictions."""
        return np.asarray(from_targets(self.predictions)[:, :2], np.float64)


TRAJECTORIES = 200  # rows whose refinement path an evaluation keeps


@torch.no_grad()
def evaluate(
    model: PoseNet,
    images: torch.Tensor,
    poses: F64,
    cfg: RefineConfig | None = None,
    *,
    name: str = "model",
    batch_size: int = 64,
    seed: int = 0,
    device: torch.device | str = "cpu",
) -> EvalResult:
    """Refine from ``cfg.start`` on every image (``cfg.hints`` first hints each). With
    ``cfg.choose`` and several hints, each image gets one answer by that rule (one row per
    image; ``per_iteration`` still follows every hint's refinement), and its hypotheses."""
    cfg = cfg or RefineConfig()
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    w = model.whitening
    t0 = time.perf_counter()
    trajs, iters = [], []
    pose_rows = []
    choosing = cfg.choose is not None and cfg.hints > 1 and model.cfg.hinted
    chosen, n_hyp, tops, chosen_iters, first0 = [], [], [], [], []
    answers: list[F64] = []  # with a choice rule: each batch's (K, B, 2) answer positions
    wc = w.on_cpu()
    for i in range(0, len(images), batch_size):
        img = images[i : i + batch_size].to(device)
        p = torch.from_numpy(poses[i : i + batch_size])
        emb = model.embed(img)  # once per image, however many iterations and hints
        finals, its = [], []
        prior = None
        around = p  # what an informed start's first hints are drawn around
        if choosing and cfg.choose == "prior":  # one fix an image; its K hints around it
            fix = draw_fix(cfg, p, gen)
            around = fix
            prior = Prior(fix[:, :2], cfg.informed_sigma, lambda m: wc.dewhiten64(m)[:, :2])
        for _ in range(cfg.hints):
            h0 = first_hints(cfg, wc, len(img), gen, around)
            r = refine(model, emb, h0.to(device), cfg.tol, cfg.max_iter)
            trajs.append(r.trajectory.cpu())
            iters.append(r.iterations.cpu())
            pose_rows.append(p.numpy())
            finals.append(r.final.cpu())
            its.append(r.iterations.cpu())
            if len(finals) == 1:
                first0.append(r.trajectory[0].cpu())
        if choosing:
            assert cfg.choose is not None
            stacked = torch.stack(finals)  # (K, B, 5)
            c = choose(model, emb, stacked, cfg.choose, prior=prior)
            if w.kind == "aerial":
                xy = wc.dewhiten64(stacked.reshape(-1, stacked.shape[-1]))[:, :2]
                answers.append(xy.reshape(stacked.shape[0], stacked.shape[1], 2).numpy())
            chosen.append(c.chosen)
            n_hyp.append(c.n_hypotheses)
            tops += c.top
            chosen_iters.append(torch.stack(its).float().mean(0).round().long())
    wall = time.perf_counter() - t0
    depth = max(t.shape[0] for t in trajs)
    # converged samples carry their estimate forward to every later iteration
    padded = [torch.cat([t, t[-1:].expand(depth - t.shape[0], -1, -1)]) for t in trajs]
    traj = torch.cat(padded, dim=1)  # (T + 1, N * hints, 5)
    all_poses = np.concatenate(pose_rows)
    per_iter = [medians(errors(wc.dewhiten64(traj[k]).numpy(), all_poses)) for k in range(depth)]
    final = wc.dewhiten64(traj[-1]).numpy()
    first = wc.dewhiten64(traj[0]).numpy()
    all_iters = torch.cat(iters)
    if not choosing:
        e = errors(final, all_poses)
        # the refinement paths of the first rows (the viewer's): aerial poses, or 6-DoF
        # positions and unit quaternions
        kept = traj[:, :TRAJECTORIES]
        flat_w = kept.reshape(-1, kept.shape[-1])
        flat = (
            wc.to_poses(flat_w) if w.kind == "6dof" else from_targets(wc.dewhiten64(flat_w).numpy())
        )
        paths = flat.reshape(kept.shape[0], kept.shape[1], flat.shape[-1])
        return EvalResult(
            name, medians(e), per_iter, float(all_iters.float().mean()), wall, final,
            all_poses, e, all_iters.numpy().astype(np.int64), first, trajectories=paths,
        )  # fmt: skip
    final = wc.dewhiten64(torch.cat(chosen)).numpy()
    e = errors(final, poses)
    return EvalResult(
        f"{name} ({cfg.hints} hints, {cfg.choose})",
        medians(e),
        per_iter,
        float(all_iters.float().mean()),
        wall,
        final,
        np.asarray(poses, np.float64),
        e,
        torch.cat(chosen_iters).numpy().astype(np.int64),
        wc.dewhiten64(torch.cat(first0)).numpy(),
        torch.cat(n_hyp).numpy().astype(np.int64),
        [[(wc.dewhiten64(h[None])[0].numpy(), sup) for h, sup in t] for t in tops],
        answers_xy=np.concatenate(answers, axis=1) if answers else None,
    )


def trivial_baseline(mean_t: F64, poses: F64) -> EvalResult:
    """Always one pose: ``mean_t``, the (5,) metric target of the training poses' mean (a
    whitening's ``mean``, or ``mean_target`` of a fixed set of training poses)."""
    mean = np.asarray(mean_t, np.float64)[None, :].repeat(len(poses), axis=0)
    e = errors(mean, poses)
    m = medians(e)
    return EvalResult(
        TRIVIAL_NAME, m, [m], 0.0, 0.0, mean, poses, e, np.zeros(len(poses), np.int64)
    )


def fix_result(r: EvalResult) -> EvalResult:
    """The first hints of ``r``, an informed evaluation, as their own row: the position fix
    itself, what a network must beat to add to it (every model of one evaluation draws the
    same fixes, from the same seed)."""
    e = errors(r.first, r.truth)
    m = medians(e)
    zeros = np.zeros(len(r.first), np.int64)
    return EvalResult(FIX_NAME, m, [m], 0.0, 0.0, r.first, r.truth, e, zeros, r.first)


def mean_target(poses: F64) -> F64:
    """The (5,) metric target of (N, 4) poses' mean: position, altitude and the mean heading
    vector (a mean heading, its length ignored: ``from_targets`` reads its angle). 6-DoF:
    the (7,) mean (its quaternion's length is ignored by the errors)."""
    p = np.asarray(poses, np.float64)
    if p.shape[-1] == 7:
        return np.asarray(p.mean(axis=0), np.float64)
    return np.asarray(to_targets(p).mean(axis=0), np.float64)


def fmt(m: dict[str, float]) -> str:
    """The paper's format: '640 m, 1.44°, 12 m' (lateral, heading, altitude); 6-DoF:
    '0.13 m, 5.96°' (position, orientation)."""
    if "position_m" in m:
        return f"{m['position_m']:.2f} m, {m['orientation_deg']:.2f}°"
    return f"{m['lateral_m']:.0f} m, {m['heading_deg']:.2f}°, {m['altitude_m']:.0f} m"


# the table's columns: (title, median key, precision, unit); the paper's aerial ones, and the
# terrestrial (6-DoF) table's
COLUMNS = (("lateral", "lateral_m", 0, " m"), ("heading", "heading_deg", 2, "°"),
           ("altitude", "altitude_m", 0, " m"))  # fmt: skip
COLUMNS_6DOF = (("position", "position_m", 3, " m"), ("orientation", "orientation_deg", 2, "°"))


def table(results: list[EvalResult]) -> str:
    """The paper's columns, aligned whatever the names' lengths."""
    name_w = max([len("model"), *(len(r.name) for r in results)])
    six = bool(results) and "position_m" in results[0].median
    cols = [(t, k, d, u, max(8, len(t) - len(u)) + len(u)) for t, k, d, u in
            (COLUMNS_6DOF if six else COLUMNS)]  # fmt: skip
    head = " ".join(f"{t:>{w}}" for t, _, _, _, w in cols)
    rows = [f"{'model':<{name_w}}  {head} {'iters':>6} {'wall s':>7}"]
    for r in results:
        cells = " ".join(f"{r.median[k]:>{w - len(u)}.{d}f}{u}" for _, k, d, u, w in cols)
        rows.append(f"{r.name:<{name_w}}  {cells} {r.mean_iterations:>6.1f} {r.wall_s:>7.1f}")
    return "\n".join(rows)


KEYS = ("lateral_m", "heading_deg", "altitude_m")


def plot(results: list[EvalResult], out_dir: Path) -> list[Path]:
    """Error distributions and median error against refinement iteration, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)

    def figure(
        name: str, draw: Callable[[Any, str, EvalResult], None], xlabel: str, log_x: bool
    ) -> Path:
        keys = tuple(results[0].errors) if results and results[0].errors else KEYS
        fig, axes = plt.subplots(1, len(keys), figsize=(4.4 * len(keys), 3.6))
        for key, ax in zip(keys, axes, strict=True):
            for r in results:
                draw(ax, key, r)
            ax.set_xlabel(xlabel.format(key=key))
            ax.set_xscale("log" if log_x else "linear")
            ax.set_yscale("linear" if log_x else "log")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path

    def cdf(ax: Any, key: str, r: EvalResult) -> None:
        v = np.sort(r.errors[key])
        ax.plot(v, np.linspace(0, 1, len(v)), label=r.name)
        ax.set_ylabel("fraction of samples")

    def per_iter(ax: Any, key: str, r: EvalResult) -> None:
        ax.plot([m[key] for m in r.per_iteration], marker=".", label=r.name)
        ax.set_ylabel(f"median {key}")

    return [
        figure("error_distributions.png", cdf, "{key}", log_x=True),
        figure(
            "median_vs_iteration.png",
            per_iter,
            "refinement iteration (0: the first hint)",
            log_x=False,
        ),
    ]
