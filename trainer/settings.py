"""The trainer's settings: defaults < ``--config FILE`` < ``HINTED_TRAINER_*`` environment < flags.

One class for ``hinted-train`` and ``hinted-eval`` (each command's ``--help`` lists the
settings it reads), so ``docker-compose.yml`` lists variables rather than flags. No torch
here: ``--help`` and a bad value answer before torch is imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from protocols.defaults import HINT_SIGMA, REPLY_ADDRESS, STREAM_ADDRESS, ModelKind
from protocols.settings import listish

ENV_PREFIX = "HINTED_TRAINER_"
BACKBONES = ("googlenet", "resnet18", "resnet34", "resnet50", "small")
Backbone = Literal["googlenet", "resnet18", "resnet34", "resnet50", "small"]
Start = Literal["normal", "mean", "uniform", "informed"]
Choose = Literal["consensus", "residual", "mean"]
Precision = Literal["auto", "float32", "bfloat16"]


class TrainerSettings(BaseSettings):
    # empty variables count as unset, so a compose file can list every one as ${X:-}
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, extra="forbid", validate_default=True, env_ignore_empty=True
    )

    # the run
    out: Path | None = Field(None, description="run folder: checkpoint, log, results")
    model: ModelKind = "hinted_residual"
    backbone: Backbone = "googlenet"
    pretrained: bool = Field(False, description="ImageNet weights through torchvision")
    weights: Path | None = Field(None, description="backbone state_dict file")
    steps: int = Field(1000, ge=1)
    max_minutes: float | None = Field(None, gt=0, description="also stop after this wall time")
    lr: float = Field(1e-4, gt=0)
    seed: int = Field(0, ge=0)
    loss_whitened: bool = Field(False, description="loss in whitened units, not metres")
    hint_sigma: Annotated[tuple[float, float, float, float, float], NoDecode] = Field(
        HINT_SIGMA, description="training hint noise, whitened x y z cos sin"
    )
    hint_mixture: Annotated[tuple[float, ...] | None, NoDecode] = Field(
        None, description="noise scales to mix"
    )
    augment: bool = Field(False, description="photometric augmentation")
    tensorboard: bool = Field(
        False,
        description="also log to OUT/tensorboard: losses, s values, rates, evaluation medians "
        "and crops with their predicted footprints (pip install tensorboard)",
    )
    hint_self: float = Field(
        0.0,
        ge=0,
        le=1,
        description="inference-matched hints: this fraction of each batch is hinted with the "
        "network's own answer after 0..--hint-self-steps refinement steps from a first hint "
        "drawn as --start draws it (0: the paper's noisy-truth hints only)",
    )
    hint_self_steps: int = Field(3, ge=0, le=50, description="most refinement steps (K)")
    precision: Precision = Field(
        "auto",
        description="the training step's arithmetic: auto is a bfloat16 autocast where the GPU "
        "or CPU does it natively (AMX or AVX512-BF16; checked once and logged), float32 "
        "elsewhere; bfloat16 where it is emulated warns with its measured cost (the head's last "
        "layer, the loss and evaluation stay float32 either way)",
    )
    threads: int | None = Field(
        None,
        ge=1,
        description="torch's threads (hinted-train's steps, hinted-eval's passes); unset: "
        "torch's default, one per core (with local generators on the same 2 cores, 1 thread and "
        "2 trained alike here: benchmarks/README.md)",
    )
    eval_every: int = Field(500, ge=0, description="steps between convergence evals; 0: none")
    checkpoint_every: int = Field(500, ge=1)
    log_every: int = Field(50, ge=1)
    whitening_poses: int = Field(10_000, ge=1)
    change: Annotated[tuple[str, ...], NoDecode] = Field(
        (),
        description="settings a resumed run may change from its checkpoint's (lr, hint_sigma, "
        "...), applied and logged; others differing are refused",
    )
    max_bad_steps: int = Field(
        10, ge=1, description="non-finite losses in a row before training stops"
    )
    replica_timeout: float = Field(
        60.0, gt=0, description="warn when a replica has sent nothing for this many seconds"
    )
    # where the data comes from
    stream_address: str = Field(STREAM_ADDRESS, description="bound PULL address")
    eval_address: str = Field(REPLY_ADDRESS, description="a generator's render server")
    eval_count: int = Field(2000, ge=0)
    eval_seed: int = Field(12345, ge=0)
    generators: int = Field(0, ge=0, description="start this many local generator processes")
    generator_arg: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="passed to each local hinted-generator run"
    )
    timeout: float = Field(300.0, gt=0, description="seconds without data before giving up")
    max_frame_mib: float = Field(
        256.0, gt=0, description="largest frame part accepted, MiB; a larger one drops its sender"
    )
    curve_keys: Path | None = Field(
        None,
        description="CURVE key folder (hinted-farm keys DIR: DIR/trainer); only generators "
        "whose public key is in its peers folder get in; unset: off. Local --generators need "
        "--generator-arg=--curve-keys=DIR/generator",
    )
    # refinement at query time
    start: Start = Field("normal", description="the first hint")
    tol: float = Field(1e-3, gt=0, description="whitened units")
    max_iter: int = Field(50, ge=1)
    hints: int = Field(1, ge=1, le=1024, description="independent first hints per image")
    choose: Choose | None = Field(
        None,
        description="with --hints K > 1: one answer per image, the mean of the largest "
        "cluster of answers (consensus), the most fixed point (residual) or the mean; "
        "unset: one row per hint",
    )
    uniform_bounds: Annotated[tuple[float, float, float, float] | None, NoDecode] = Field(
        None, description="for --start uniform: the region's left bottom right top, metres"
    )
    uniform_altitude: Annotated[tuple[float, float] | None, NoDecode] = Field(
        None, description="for --start uniform: min and max metres"
    )
    informed_sigma: float = Field(
        300.0, ge=0, description="for --start informed: position error, metres"
    )
    informed_heading: float = Field(
        30.0, ge=0, description="for --start informed: heading error, degrees"
    )
    device: str | None = Field(None, description="unset: cuda where there is one, else cpu")

    @field_validator(
        "hint_sigma",
        "hint_mixture",
        "generator_arg",
        "change",
        "uniform_bounds",
        "uniform_altitude",
        mode="before",
    )
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return listish(v)

    @field_validator("curve_keys", mode="before")
    @classmethod
    def _no_keys(cls, v: Any) -> Any:
        return None if v in ("", ".") else v

    @model_validator(mode="after")
    def _uniform_needs_bounds(self) -> TrainerSettings:
        if self.start == "uniform" and (self.uniform_bounds is None or not self.uniform_altitude):
            raise ValueError("--start uniform needs --uniform-bounds and --uniform-altitude")
        return self


# what each command reads
RUN_FIELDS = (
    "out", "model", "backbone", "pretrained", "weights", "steps", "max_minutes", "lr", "seed",
    "loss_whitened", "hint_sigma", "hint_mixture", "hint_self", "hint_self_steps", "augment",
    "precision", "threads", "eval_every", "checkpoint_every", "tensorboard",
    "log_every", "whitening_poses", "change", "max_bad_steps", "replica_timeout",
)  # fmt: skip
DATA_FIELDS = (
    "stream_address", "eval_address", "eval_count", "eval_seed", "generators", "generator_arg",
    "timeout", "max_frame_mib", "curve_keys",
)  # fmt: skip
REFINE_FIELDS = (
    "start", "tol", "max_iter", "hints", "choose", "uniform_bounds", "uniform_altitude",
    "informed_sigma", "informed_heading", "device",
)  # fmt: skip
