"""The training loop: lean and linear, with exact resume.

Adam (lr 1e-4), the paper's hint noise, periodic evaluation, a CSV log and
atomic checkpoints that carry everything needed to resume and to evaluate:
model config and weights, whitening, loss s-values, optimizer state, step, RNG
states, the data source's position and the full run config.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import random
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from protocols import Augmentation, Camera
from trainer.board import log_crops, log_row, open_board
from trainer.config import DataSource, RefineConfig, TrainConfig
from trainer.data.stream import BatchSource, TrainBatch, collect_poses
from trainer.errors import CheckpointError, DivergedError, Interrupted, TrainerError
from trainer.infer.evaluate import KEYS, KEYS_6DOF, EvalResult, evaluate
from trainer.infer.hints import SelfHintPlan, hint_targets, noisy_hints, plan_self_hints, self_hints
from trainer.nets.checkpoint import CHECKPOINT, from_dict, load_checkpoint
from trainer.nets.loss import PoseLoss
from trainer.nets.models import PoseNet
from trainer.nets.precision import use_bfloat16
from trainer.nets.whitening import Whitening, targets

log = logging.getLogger("hinted.train")


# What a resumed run may change without saying so: budgets, bookkeeping, the refinement at
# query time and where the data comes from. Anything else (the learning rate, the hint noise, the seed, ...) must be
# named in ``allow_changes``, by its one name (``lr``, ``hint_sigma``).
RESUMABLE = {"steps", "max_minutes", "eval_every", "checkpoint_every", "log_every",
             "whitening_poses", "max_bad_steps", *RefineConfig.model_fields,
             *DataSource.model_fields}  # fmt: skip
IMPLAUSIBLE = 100.0
"""Training poses whose whitened target lies farther than this from the mean (in standard
deviations of the whitening's training poses) are refused as implausible: no pose of the
region is within a factor ten of it, and one such value poisons the loss."""


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """What a checkpoint stores of the run: ``TrainConfig``'s fields as JSON values."""
    return cfg.model_dump(mode="json")


def augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric changes a season or an atmosphere makes, on [-1, 1] images (B, 3, H, W)."""
    b = x.shape[0]

    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return (lo + (hi - lo) * torch.rand(b, *shape, generator=gen)).to(x.device)

    x = x * u(0.7, 1.3, 1, 1, 1) + u(-0.2, 0.2, 1, 1, 1)  # contrast, brightness
    x = x * u(0.9, 1.1, 3, 1, 1)  # colour balance
    haze = u(0.0, 0.3, 1, 1, 1)
    x = x * (1 - haze) + 0.6 * haze  # a bright, flat veil
    return x.clamp(-1, 1)


class Objective(nn.Module):
    """Model and loss in one module, so that DistributedDataParallel syncs the s-values too."""

    def __init__(self, model: PoseNet, loss: PoseLoss) -> None:
        super().__init__()
        self.model = model
        self.loss = loss

    def forward(
        self,
        x: torch.Tensor,
        hint: torch.Tensor | None,
        poses: torch.Tensor,
        plan: SelfHintPlan | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        emb = self.model.backbone(x)  # (B, D)
        if plan is not None and hint is not None:  # the embedding is reused for those passes
            hint = hint.clone()
            hint[plan.mask.to(hint.device)] = self_hints(self.model, emb, plan).to(hint.dtype)
        pred_w = self.model.predict(emb, hint).float()  # (B, 5) whitened
        # metres around UTM offsets need float64: no reduced precision in the loss
        with torch.autocast(x.device.type, enabled=False):
            return self.loss(pred_w, poses, self.model.whitening)


def make_optimizer(params: list[nn.Parameter], lr: float, fused: bool = True) -> torch.optim.Adam:
    """Adam, fused where this PyTorch has it for the parameters' device (one kernel for all
    tensors, where the per-tensor loop spent a share of each step: chosen by
    benchmarks/trainer_bench.py's step rates). The state
    is the same either way, so checkpoints resume under both."""
    if fused:
        try:
            return torch.optim.Adam(params, lr=lr, fused=True)
        except (RuntimeError, ValueError):  # a device or dtype without the fused kernel
            pass
    return torch.optim.Adam(params, lr=lr)


def _flag(flag: bool) -> torch.Tensor:
    """``flag`` as a one-element tensor where the process group's backend reduces it."""
    device = (
        torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu"
    )
    return torch.tensor([1.0 if flag else 0.0], device=device)


def _agree(flag: bool) -> bool:
    """Rank 0's decision, on every rank (a no-op without torch.distributed)."""
    if not _distributed():
        return flag
    t = _flag(flag)
    dist.broadcast(t, src=0)
    return bool(t.item())


def _everyone(ok: bool) -> bool:
    """Whether ``ok`` holds on every rank (a no-op without torch.distributed)."""
    if not _distributed():
        return ok
    t = _flag(ok)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def _changes(
    old: dict[str, Any], new: dict[str, Any], allowed: tuple[str, ...], path: Path
) -> dict[str, tuple[Any, Any]]:
    """The settings a resumed run changes; refused unless each is resumable or allowed."""
    diff = {
        k: (old.get(k), new.get(k)) for k in new.keys() | old.keys() if old.get(k) != new.get(k)
    }
    refused = sorted(k for k in diff if k not in RESUMABLE and k not in allowed)
    if refused:
        shown = ", ".join(f"{k} (checkpoint {diff[k][0]!r}, now {diff[k][1]!r})" for k in refused)
        raise CheckpointError(
            f"{path} was trained with other settings: {shown}; rerun with the checkpoint's "
            f"settings, or name each change to apply (--change {' --change '.join(refused)})"
        )
    return {k: v for k, v in diff.items() if k not in RESUMABLE}


def rank() -> int:
    return dist.get_rank() if _distributed() else 0


class Trainer:
    def __init__(
        self,
        cfg: TrainConfig,
        source: BatchSource,
        out_dir: Path,
        *,
        eval_set: tuple[torch.Tensor, np.ndarray] | None = None,
        more_evals: dict[str, tuple[torch.Tensor, np.ndarray]] | None = None,
        device: str | None = None,
        weights_file: Path | None = None,
        allow_changes: tuple[str, ...] = (),
        tensorboard: Path | None = None,
        init: Path | None = None,
    ) -> None:
        """``eval_set`` is evaluated every ``cfg.eval_every`` steps into the log's ``eval_*``
        columns; each of ``more_evals`` (for example held-out poses of the training scenes)
        beside it, into ``eval_NAME_*`` columns. A checkpoint in ``out_dir`` is resumed only
        with the config it was written with, but for ``RESUMABLE`` settings and those named
        in ``allow_changes``, which are applied (the optimizer's learning rate included).
        Without one, ``init`` (a checkpoint of the same model) gives the starting weights,
        whitening, s values, camera and CRS: fine-tuning; the step and optimizer start afresh."""
        self.cfg = cfg
        self.source = source
        self.out = out_dir
        self.eval_set = eval_set
        self.more_evals = dict(more_evals or {})
        self.tensorboard = tensorboard  # a TensorBoard log folder (trainer/board.py), or None
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / CHECKPOINT
        torch.manual_seed(cfg.seed)
        random.seed(cfg.seed)
        self.hint_gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.aug_gen = torch.Generator().manual_seed(cfg.seed + 2)
        self.step = 0
        self.skipped: Counter[str] = Counter()  # batches or steps not trained on, by reason
        self.camera: Camera | None = None  # the first trained batch's; saved with checkpoints
        self.crs: str | None = None  # the CRS of the poses, where the frames say (localization)
        # the batches trained by the augmentation their generator drew looks from ("": none),
        # saved with checkpoints: a checkpoint says what its crops went through
        self.looks: dict[str, int] = {}
        self._bad_in_a_row = 0
        self._saved_step = -1
        self._stop = threading.Event()
        self._changed: dict[str, tuple[Any, Any]] = {}
        start: dict[str, Any] | None = None  # the --init checkpoint
        if self.ckpt_path.exists():
            state = load_checkpoint(self.ckpt_path)
            # through from_dict: a setting added since the checkpoint was written compares at
            # its default, the value that run trained with
            before = from_dict(state["config"], f"{self.ckpt_path}'s config")
            if before.model != cfg.model:
                raise CheckpointError(
                    f"{self.ckpt_path} holds a {dict(before.model)} model, not "
                    f"{dict(cfg.model)}; use another --out folder or the same model settings"
                )
            # compared by each setting's one name, as --change names them
            old, new = before.flat(), cfg.flat()
            self._changed = _changes(old, new, allow_changes, self.ckpt_path)
            whitening = Whitening(cfg.model.pose)
            self._saved_step = int(state["step"])
        elif init is not None:
            state = None
            start = load_checkpoint(init)
            before = from_dict(start["config"], f"{init}'s config")
            if before.model != cfg.model:
                raise CheckpointError(
                    f"--init {init} holds a {dict(before.model)} model, not {dict(cfg.model)}; "
                    "give this run the same model settings"
                )
            whitening = Whitening(cfg.model.pose)  # the checkpoint's, with its weights below
        else:
            state = None
            try:
                # a finite set (posed images) gives all its poses, however few
                poses = collect_poses(source, cfg.whitening_poses)
                used = min(cfg.whitening_poses, len(poses))
                log.info("fitting the whitening on %d training poses", used)
                whitening = Whitening.fit(poses, used)
            except ValueError as e:
                raise TrainerError(f"cannot fit the whitening: {e}") from None
            if whitening.kind != cfg.model.pose:
                raise TrainerError(
                    f"the training poses are {whitening.kind} poses and the model predicts "
                    f"{cfg.model.pose} ones; give the model the data's pose kind"
                )
        self.model = PoseNet(cfg.model, whitening, weights_file).to(self.device)
        if self.device.type == "cuda":
            self.model = self.model.to(memory_format=torch.channels_last)
        self.bf16 = use_bfloat16(cfg.precision, self.device)
        self.loss = PoseLoss(self.model.whitening, in_metres=not cfg.loss_whitened).to(self.device)
        self.opt = make_optimizer([*self.model.parameters(), *self.loss.parameters()], cfg.lr)
        self.objective = Objective(self.model, self.loss)
        self.net: nn.Module = self.objective
        if start is not None:
            self.model.load_state_dict(start["model"])
            self.loss.load_state_dict(start["loss"])
            self.crs = start.get("crs") or None
            if start.get("camera"):
                self.camera = Camera.model_validate(start["camera"])
            log.info(
                "starting from %s (its step %d): weights, whitening and s values; the step "
                "and the optimizer start afresh", init, int(start["step"]),
            )  # fmt: skip
        if _distributed():
            # parameters and buffers (whitening, s-values) are broadcast from rank 0 here
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = DistributedDataParallel(self.objective, device_ids=ids)
            self.hint_gen.manual_seed(cfg.seed + 1 + 1000 * rank())  # each rank its own hint noise
            self.aug_gen.manual_seed(cfg.seed + 2 + 1000 * rank())
        if state is not None:
            self._restore(state)

    # -- checkpoints -----------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        return {
            "format": 1,
            "step": self.step,
            "config": to_dict(self.cfg),
            "model": self.model.state_dict(),
            "loss": self.loss.state_dict(),
            "optimizer": self.opt.state_dict(),
            "rng": {
                "torch": torch.get_rng_state(),
                "python": random.getstate(),
                "hint": self.hint_gen.get_state(),
                "augment": self.aug_gen.get_state(),
            },
            "source": self.source.state_dict(),
            # the camera of the training images: evaluation, footprints and a resumed stream
            # (which accepts this camera only) need it
            "camera": self.camera.model_dump() if self.camera is not None else None,
            "crs": self.crs,
            "looks": [
                {"augmentation": json.loads(k) if k else None, "batches": n}
                for k, n in self.looks.items()
            ],
        }

    def finite(self) -> bool:
        """Whether every weight, buffer and s-value is finite (what may be saved)."""
        tensors = [*self.model.state_dict().values(), *self.loss.state_dict().values()]
        return all(bool(torch.isfinite(t).all()) for t in tensors if t.is_floating_point())

    def save(self) -> Path:
        if rank() != 0:
            return self.ckpt_path  # one writer; every rank holds the same weights
        if not self.finite():
            raise CheckpointError(
                f"the weights at step {self.step} are not finite; {self.ckpt_path} keeps the "
                f"last good checkpoint (step {self._saved_step})"
            )
        tmp = self.ckpt_path.with_suffix(f".tmp-{os.getpid()}")
        torch.save(self.state(), tmp)
        os.replace(tmp, self.ckpt_path)  # a kill mid-write never leaves a half checkpoint
        self._saved_step = self.step
        return self.ckpt_path

    def _restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.loss.load_state_dict(state["loss"])
        self.opt.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        random.setstate(rng["python"])
        self.hint_gen.set_state(rng["hint"])
        self.aug_gen.set_state(rng["augment"])
        self.source.load_state_dict(state["source"])
        self.crs = state.get("crs") or None
        self.looks = {  # a checkpoint from before looks were recorded: none recorded
            (
                Augmentation.model_validate(e["augmentation"]).model_dump_json()
                if e["augmentation"]
                else ""
            ): int(e["batches"])
            for e in state.get("looks", [])
        }
        if state.get("camera"):
            self.camera = Camera.model_validate(state["camera"])
            use = getattr(self.source, "use_camera", None)
            served = getattr(self.source, "camera", None)
            if served is not None and served != self.camera:
                raise CheckpointError(
                    f"{self.ckpt_path} was trained on a {self.camera.width} x "
                    f"{self.camera.height} px, {self.camera.hfov_deg:g} degree camera; the "
                    f"generators serve {served.width} x {served.height} px, "
                    f"{served.hfov_deg:g} degrees: give them the checkpoint's camera, or use "
                    "another --out folder"
                )
            if use is not None and served is None:
                use(self.camera, f"the checkpoint {self.ckpt_path}")  # a stream: only this one
        log.info("resumed from %s at step %d", self.ckpt_path, self.step)
        if "lr" in self._changed:
            for group in self.opt.param_groups:
                group["lr"] = self.cfg.lr
        for name, (old, new) in self._changed.items():
            log.info("resumed with %s changed from %s to %s", name, old, new)

    def request_stop(self) -> None:
        """Stop after the current step, with a checkpoint (a signal handler's call)."""
        self._stop.set()
        interrupt = getattr(self.source, "interrupt", None)
        if interrupt is not None:
            interrupt()

    # -- one step ----------------------------------------------------------------------------

    def plausible(self, poses: torch.Tensor) -> bool:
        """Whether every pose of a batch lies within ``IMPLAUSIBLE`` whitened units (one host
        synchronisation: a non-finite value counts as infinitely far)."""
        z = self.model.whitening.whiten(targets(poses.double())).abs()
        far = torch.where(torch.isfinite(z), z, torch.full_like(z, math.inf)).max()
        return float(far) <= IMPLAUSIBLE

    def _progress(self, deadline: float) -> str:
        """'step 350/2000', or for a run limited by minutes 'step 350, 1.2 of 3 min'."""
        if not self.cfg.max_minutes:
            return f"step {self.step}/{self.cfg.steps}"
        spent = self.cfg.max_minutes - max(0.0, deadline - time.monotonic()) / 60
        return f"step {self.step}, {spent:.1f} of {self.cfg.max_minutes:.3g} min"

    def train_step(self, b: TrainBatch) -> dict[str, torch.Tensor] | None:
        """One optimizer step on a batch; None when the batch or its loss is refused (counted
        in ``skipped``: ``implausible`` poses, another ``camera``, a ``non-finite-loss``, or
        under DDP ``another-rank``'s refusal), and no step is taken.
        The figures come back as 0-d tensors, read (a host synchronisation) only when the
        loop logs them."""
        model, w = self.model, self.model.whitening
        model.train()
        if b.camera is not None:
            if self.camera is None:
                self.camera = b.camera
            elif b.camera != self.camera:  # a source that does not check (LocalSource)
                self.skipped["camera"] += 1
                return None
        images = b.images.to(self.device, non_blocking=True)
        poses = b.poses.to(self.device, non_blocking=True)
        # (a refusal before the forward pass is this rank's alone: under DDP it trains on its
        # next batch, and every rank still makes the same collective calls a step)
        if not self.plausible(poses):
            self.skipped["implausible"] += 1
            log.warning(
                "skipped a batch with poses over %g standard deviations from the training "
                "poses' mean (%d so far)", IMPLAUSIBLE, self.skipped["implausible"],
            )  # fmt: skip
            return None
        if self.crs is None and b.crs:
            self.crs = b.crs
        look = b.augmentation.model_dump_json() if b.augmentation is not None else ""
        self.looks[look] = self.looks.get(look, 0) + 1
        hint, plan = None, None
        if model.cfg.hinted:
            around = hint_targets(self.cfg.hint_noise, targets(poses.double()), self.hint_gen)
            target_w = w.whiten(around).float()  # (B, 5)
            hint = noisy_hints(self.cfg.hint_noise, target_w.cpu(), self.hint_gen).to(self.device)
            if self.cfg.self_hints.hint_self > 0:
                plan = plan_self_hints(
                    self.cfg.self_hints,
                    self.cfg.refine,
                    w.on_cpu(),
                    poses.cpu(),
                    self.cfg.hint_noise,
                    self.hint_gen,
                )
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            x = model.normalize(images)
            if self.cfg.augment:
                x = augment(x, self.aug_gen)
            if self.device.type == "cuda":
                x = x.contiguous(memory_format=torch.channels_last)
            loss, parts = self.net(x, hint, poses, plan)
        self.opt.zero_grad(set_to_none=True)
        finite = bool(torch.isfinite(loss))
        # no step: the weights stay as they were. Under DDP every rank skips when one does:
        # the forward pass made its collective calls, and a rank that skipped the backward
        # pass alone would pair its next step's calls with the others' all-reduce
        if not _everyone(finite):
            self.skipped["non-finite-loss" if not finite else "another-rank"] += 1
            self._bad_in_a_row += 1
            log.warning("skipped a step with a non-finite loss (%d in a row)", self._bad_in_a_row)
            if self._bad_in_a_row >= self.cfg.max_bad_steps:
                raise DivergedError(
                    f"{self._bad_in_a_row} steps in a row had a non-finite loss at step "
                    f"{self.step}; stopped, keeping the last good checkpoint in {self.ckpt_path} "
                    f"(step {self._saved_step}); try a lower --lr"
                )
            return None
        self._bad_in_a_row = 0
        loss.backward()
        self.opt.step()
        return {
            "loss": loss.detach(),
            **parts,
            "s_x": self.loss.s_x.detach().clone(),
            "s_z": self.loss.s_z.detach().clone(),
            "s_q": self.loss.s_q.detach().clone(),
        }

    def run_eval(self, which: tuple[torch.Tensor, np.ndarray] | None = None) -> EvalResult | None:
        """The eval set (or ``which``), refined as ``cfg.refine`` says."""
        which = self.eval_set if which is None else which
        if which is None:
            return None
        images, poses = which
        r = evaluate(
            self.model, images, poses, self.cfg.refine, name=self.cfg.model.kind, device=self.device
        )
        self.model.train()
        return r

    def train(self) -> list[dict[str, float]]:
        """Train to ``cfg.steps``; returns the logged rows (rank 0 logs, evaluates and saves)."""
        main = rank() == 0
        # before anything is opened: a missing tensorboard package is a one-line error
        board = open_board(self.tensorboard) if main and self.tensorboard else None
        fields = ["step", "loss", "l_x", "l_z", "l_q", "s_x", "s_z", "s_q", "images_per_s", "wait_fraction",
                  "eval_lateral_m", "eval_heading_deg", "eval_altitude_m"]  # fmt: skip
        keys = KEYS_6DOF if self.cfg.model.pose == "6dof" else KEYS
        if keys is KEYS_6DOF:  # the terrestrial medians (position, orientation)
            fields[-3:] = [f"eval_{k}" for k in keys]
        fields += [f"eval_{name}_{k}" for name in self.more_evals for k in keys]
        log_path = self.out / "train_log.csv"
        fh = log_path.open("a", newline="") if main else open(os.devnull, "w")  # noqa: SIM115
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if main and fh.tell() == 0:
            writer.writeheader()
        # a bar on a terminal; on a log file, one line per log interval. A run limited by
        # minutes fills its bar with seconds (its step cap is a formality), and both kinds show
        # the step, images/s and loss beside it
        minutes = self.cfg.max_minutes
        bar = tqdm(
            total=round(60 * minutes) if minutes else self.cfg.steps,
            initial=0 if minutes else self.step,
            unit="s" if minutes else "step",
            disable=not (main and sys.stderr.isatty()),
            desc=self.cfg.model.kind,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}"
            if minutes
            else None,
        )
        t_start, stats = time.monotonic(), ""
        rows: list[dict[str, float]] = []
        t_last, wait, seen = time.perf_counter(), 0.0, 0
        deadline = t_start + 60 * minutes if minutes else math.inf
        try:
            while self.step < self.cfg.steps:
                try:
                    b = self.source.next()
                except Interrupted:
                    break
                wait += b.wait_s
                seen += len(b.poses)
                got = self.train_step(b)
                if got is None:
                    continue
                m = got
                self.step += 1
                # one reading of the clock for the bar and the deadline: a bar read a moment
                # before the deadline passed would end short of full
                now = time.monotonic()
                if minutes:
                    seconds = bar.total if now > deadline else int(now - t_start)
                    bar.update(max(0, min(bar.total, seconds) - bar.n))
                    if self.step == 1 or self.step % 10 == 0:
                        bar.set_postfix_str(f"step {self.step}{stats}", refresh=False)
                else:
                    bar.update(1)
                # every rank must stop at the same step: rank 0's clock (and signals) decide
                stopping = self._stop.is_set() or now > deadline  # inf without a budget
                out_of_time = (
                    _agree(stopping) if (self.cfg.max_minutes or _distributed()) else stopping
                )
                last = self.step == self.cfg.steps or out_of_time
                if self.step % self.cfg.log_every == 0 or last:
                    dt = time.perf_counter() - t_last
                    row: dict[str, float] = {
                        "step": self.step,
                        **{k: float(v) for k, v in m.items()},
                        "images_per_s": seen / dt,
                        "wait_fraction": wait / dt,
                    }
                    if (
                        main
                        and self.cfg.eval_every
                        and (self.step % self.cfg.eval_every == 0 or last)
                    ):
                        r = self.run_eval()
                        if r is not None:
                            row.update({f"eval_{k}": v for k, v in r.median.items()})
                            if board is not None and self.camera is not None and self.eval_set:
                                log_crops(
                                    board,
                                    self.eval_set[0].numpy(),
                                    r.truth,
                                    r.predictions,
                                    self.camera,
                                    self.step,
                                )
                        for name, held_out in self.more_evals.items():
                            if (r := self.run_eval(held_out)) is not None:
                                row.update({f"eval_{name}_{k}": v for k, v in r.median.items()})
                    writer.writerow(row)
                    fh.flush()
                    if board is not None:
                        log_row(board, row, self.step)
                        board.flush()
                    rows.append(row)
                    evals = "".join(
                        f", {k[5:]} {v:.3g}"
                        for k, v in row.items()
                        if k.startswith("eval_") and not math.isnan(v)
                    )
                    stats = f", {row['images_per_s']:.0f} images/s, loss {row['loss']:.4g}{evals}"
                    bar.set_postfix_str(f"step {self.step}{stats}")
                    if main and bar.disable:
                        msg = " ".join(
                            f"{k}={v:.4g}"
                            for k, v in row.items()
                            if k != "step" and not math.isnan(v)
                        )
                        # a log record, not a print: the run's log file keeps it, and a
                        # terminal set to warnings only (hinted-farm) stays short
                        log.info("[%s] %s %s", self.cfg.model.kind, self._progress(deadline), msg)
                    t_last, wait, seen = time.perf_counter(), 0.0, 0
                if self.step % self.cfg.checkpoint_every == 0 or last:
                    self.save()
                if out_of_time:
                    break
        finally:
            bar.close()
            fh.close()
            if board is not None:
                board.close()
            # every way out after a trained step keeps it: a data timeout, a signal, an error
            if self.step > self._saved_step and self.step > 0:
                try:
                    self.save()
                except CheckpointError as e:
                    log.error("%s", e)
            if self._stop.is_set() and main:
                log.warning("stopped: %s holds step %d", self.ckpt_path, self._saved_step)
        return rows
