"""The trainer's settings: defaults < ``--config FILE`` < ``HINTED_TRAINER_*`` environment < flags.

One class for ``hinted-train`` and ``hinted-eval`` (each command's ``--help`` lists the
settings it reads), so ``docker-compose.yml`` lists variables rather than flags. No torch
here: ``--help`` and a bad value answer before torch is imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from protocols.settings import listish
from trainer.config import (
    BACKBONES,
    Architecture,
    Backbone,
    Choose,
    DataSource,
    Head,
    HintNoise,
    Kind,
    Precision,
    RefineConfig,
    RunFields,
    SelfHints,
    Start,
    TrainConfig,
)

ENV_PREFIX = "HINTED_TRAINER_"
__all__ = ["BACKBONES", "Backbone", "Choose", "Precision", "Start", "TrainerSettings"]


class TrainerSettings(
    BaseSettings, RunFields, Kind, Architecture, Head, HintNoise, SelfHints, RefineConfig,
    DataSource,
):  # fmt: skip
    """The run's settings are ``trainer/config.py``'s fields, inherited (one default and
    description each); the rest say where the run lives and how this process runs it."""

    # older names still read, as a flag, a variable or a config file's key (protocols.settings)
    RENAMED: ClassVar[dict[str, str]] = {"model": "kind"}

    # empty variables count as unset, so a compose file can list every one as ${X:-}
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        extra="forbid",
        validate_default=True,
        env_ignore_empty=True,
        frozen=False,
    )

    # the run
    out: Path | None = Field(None, description="run folder: checkpoint, log, results")
    weights: Path | None = Field(None, description="backbone state_dict file")
    init: Path | None = Field(
        None,
        description="start from this checkpoint's weights, whitening and s values (fine-tuning: "
        "an aerial run's checkpoint, then --dataset folder:PATH); its model settings must be "
        "this run's; the step and optimizer start afresh. Ignored when OUT holds a checkpoint",
    )
    tensorboard: bool = Field(
        False,
        description="also log to OUT/tensorboard: losses, s values, rates, evaluation medians "
        "and crops with their predicted footprints (pip install tensorboard)",
    )
    threads: int | None = Field(
        None,
        ge=1,
        description="torch's threads (hinted-train's steps, hinted-eval's passes); unset: "
        "torch's default, one per core (with local generators on the same 2 cores, 1 thread and "
        "2 trained alike here: benchmarks/README.md)",
    )
    change: Annotated[tuple[str, ...], NoDecode] = Field(
        (),
        description="settings a resumed run may change from its checkpoint's (lr, hint_sigma, "
        "...), applied and logged; others differing are refused",
    )
    device: str | None = Field(None, description="unset: cuda where there is one, else cpu")

    @field_validator("change", mode="before")
    @classmethod
    def _more_lists(cls, v: Any) -> Any:
        return listish(v)

    def run_config(self) -> TrainConfig:
        """The training run these settings describe (each field by its name)."""
        return TrainConfig.from_flat(dict(self))

    def refine_config(self) -> RefineConfig:
        return RefineConfig.model_validate({k: getattr(self, k) for k in RefineConfig.model_fields})


# what each command reads
RUN_FIELDS = (
    "out", "kind", "backbone", "pretrained", "hidden", "weights", "init", "steps", "max_minutes",
    "lr", "seed",
    "loss_whitened", "hint_sigma", "hint_mixture", "hint_flip", "hint_self", "hint_self_steps",
    "augment",
    "precision", "threads", "eval_every", "checkpoint_every", "tensorboard",
    "log_every", "whitening_poses", "change", "max_bad_steps", "replica_timeout",
)  # fmt: skip
DATA_FIELDS = (
    "stream_address", "eval_address", "eval_count", "eval_seed", "generators", "generator_arg",
    "timeout", "max_frame_mib", "curve_keys", "dataset", "batch_size", "image_size", "resize",
    "dataset_workers",
)  # fmt: skip
REFINE_FIELDS = (
    "start", "tol", "max_iter", "hints", "choose", "uniform_bounds", "uniform_altitude",
    "informed_sigma", "informed_heading", "device",
)  # fmt: skip
