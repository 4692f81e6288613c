"""What a training run is, described once: a frozen, nested pydantic model.

``TrainConfig`` holds the model, the hint noise, the inference-matched self-hints, the
refinement at query time, the run's optimisation and arithmetic, and its data source. Each setting is one
field here, with its default and description, and one name everywhere:

- ``hinted-train`` and ``HINTED_TRAINER_*`` (``trainer/settings.py``): ``TrainerSettings``
  inherits these fields, so a flag is ``--`` and the name (``--hint-sigma``), a variable
  ``HINTED_TRAINER_`` and the name;
- an experiment's YAML (``orchestration/experiment/config.py``): a model row is any of these
  fields, over the experiment's own;
- the checkpoint: ``model_dump`` is what it stores, ``model_validate`` what reads it back
  (``upgrade`` first turns a checkpoint written before this model into its layout).

The model's kind is ``kind`` everywhere (``--kind``, ``HINTED_TRAINER_KIND``, ``kind:`` in a
row); its older name on the command line, ``--model`` and ``HINTED_TRAINER_MODEL``, is still
read (``TrainerSettings.RENAMED``).

No torch here: ``--help`` and a bad value answer before torch is imported.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import NoDecode  # env lists as "a,b", not JSON (TrainerSettings)

from protocols.defaults import HINT_SIGMA, HINTED_KINDS, REPLY_ADDRESS, STREAM_ADDRESS, ModelKind
from protocols.settings import listish

BACKBONES = ("googlenet", "resnet18", "resnet34", "resnet50", "small")
Backbone = Literal["googlenet", "resnet18", "resnet34", "resnet50", "small"]
Start = Literal["normal", "mean", "uniform", "informed"]
Choose = Literal["consensus", "residual", "mean", "prior"]
Precision = Literal["auto", "float32", "bfloat16"]
Sigma = tuple[float, float, float, float, float]


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Architecture(Frozen):
    """The network's body: what ``--backbone`` and ``--pretrained`` set."""

    backbone: Backbone = Field("googlenet", description="the CNN that embeds the image")
    pretrained: bool = Field(False, description="ImageNet weights through torchvision")


class Kind(Frozen):
    kind: ModelKind = Field(
        "hinted_residual",
        description="which model: posenet2 (one 2048 hidden layer), posenet2_deep (with the "
        "hinted head's 1024/2048/1024), hinted_embedding (the hint beside the embedding), "
        "hinted_residual (the hint also added to the output)",
    )


class Head(Frozen):
    """The regression head after the embedding: what ``--hidden`` sets."""

    hidden: Annotated[tuple[int, ...] | None, NoDecode] = Field(
        None,
        description="the head's hidden layer widths, e.g. 1024 2048 1024; unset: the "
        "paper's for the kind (PoseNet2 2048, the others 1024/2048/1024)",
    )

    @field_validator("hidden", mode="before")
    @classmethod
    def _list(cls, v: Any) -> Any:
        return listish(v)

    @field_validator("hidden")
    @classmethod
    def _widths(cls, v: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if v is not None and (len(v) > 16 or any(w < 1 or w > 65536 for w in v)):
            raise ValueError(f"hidden {list(v)}: give at most 16 widths from 1 to 65536")
        return v


class ModelConfig(Kind, Architecture, Head):
    pose: Literal["aerial", "6dof"] = Field(
        "aerial",
        description="what the model predicts: aerial poses (x, y, altitude, heading as cos, "
        "sin) or 6-DoF ones (x, y, z and a unit quaternion); set from the data (--dataset)",
    )

    @property
    def hinted(self) -> bool:
        return self.kind in HINTED_KINDS

    def head_hidden(self) -> tuple[int, ...]:
        if self.hidden is not None:
            return self.hidden
        return (2048,) if self.kind == "posenet2" else (1024, 2048, 1024)


class HintNoise(Frozen):
    """Training hints: the truth plus Gaussian noise in the whitened pose space."""

    hint_sigma: Annotated[Sigma, NoDecode] = Field(
        HINT_SIGMA, description="training hint noise, whitened x y z cos sin"
    )
    hint_mixture: Annotated[tuple[float, ...] | None, NoDecode] = Field(
        None, description="noise scales to mix (each sample draws one)"
    )
    hint_flip: float = Field(
        0.0,
        ge=0,
        le=1,
        description="this fraction of training hints has its heading turned a half turn "
        "before the noise, so that the hint cannot settle what the image leaves open between "
        "a heading and its opposite (aerial poses; 0: the paper's hints)",
    )

    @field_validator("hint_sigma", "hint_mixture", mode="before")
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return listish(v)


class SelfHints(Frozen):
    """Inference-matched training hints; ``hint_self`` 0 is the paper's setting."""

    hint_self: float = Field(
        0.0,
        ge=0,
        le=1,
        description="inference-matched hints: this fraction of each batch is hinted with the "
        "network's own answer after 0..--hint-self-steps refinement steps from a first hint "
        "drawn as --start draws it (0: the paper's noisy-truth hints only)",
    )
    hint_self_steps: int = Field(3, ge=0, le=50, description="most refinement steps (K)")


class RefineConfig(Frozen):
    """Refinement at query time: the first hint, and when to stop feeding answers back."""

    start: Start = Field("normal", description="the first hint")
    tol: float = Field(
        1e-3, ge=0, description="whitened units: stop when a hint moves less (0: never early)"
    )
    max_iter: int = Field(50, ge=1)
    hints: int = Field(1, ge=1, le=1024, description="independent first hints per image")
    choose: Choose | None = Field(
        None,
        description="with --hints K > 1: one answer per image, the mean of the largest "
        "cluster of answers (consensus), the most fixed point (residual), the mean, or, "
        "from a position fix (--start informed), the cluster its support and the fix's "
        "likelihood weigh most (prior: the K first hints drawn around one fix an image); "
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

    @field_validator("uniform_bounds", "uniform_altitude", mode="before")
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return listish(v)

    @model_validator(mode="after")
    def _uniform_needs_bounds(self) -> RefineConfig:
        if self.start == "uniform" and (self.uniform_bounds is None or not self.uniform_altitude):
            raise ValueError("--start uniform needs --uniform-bounds and --uniform-altitude")
        if self.choose == "prior" and self.start != "informed":
            raise ValueError(
                "--choose prior weighs the hypotheses by a position fix: give --start informed "
                "(the fix drawn --informed-sigma metres off the truth)"
            )
        return self


class RunFields(Frozen):
    """The run's budget, optimisation and arithmetic."""

    steps: int = Field(1000, ge=1)
    max_minutes: float | None = Field(
        None, gt=0, description="also stop (and checkpoint) after this wall time"
    )
    lr: float = Field(1e-4, gt=0, description="Adam's learning rate")
    seed: int = Field(0, ge=0)
    loss_whitened: bool = Field(False, description="loss in whitened units, not metres")
    augment: bool = Field(
        False, description="photometric augmentation (brightness, contrast, colour, haze)"
    )
    whitening_poses: int = Field(10_000, ge=1, description="training poses the whitening fits")
    eval_every: int = Field(500, ge=0, description="steps between convergence evals; 0: none")
    checkpoint_every: int = Field(500, ge=1)
    log_every: int = Field(50, ge=1)
    max_bad_steps: int = Field(
        10, ge=1, description="non-finite losses in a row before training stops"
    )
    precision: Precision = Field(
        "auto",
        description="the training step's arithmetic: auto is a bfloat16 autocast where the GPU "
        "or CPU does it natively (AMX or AVX512-BF16; checked once and logged), float32 "
        "elsewhere; bfloat16 where it is emulated warns with its measured cost (the head's last "
        "layer, the loss and evaluation stay float32 either way)",
    )


class DataSource(Frozen):
    """Where a run's batches and evaluation set come from. Recorded with the run (so a
    checkpoint says what it trained on), never a reason to refuse a resume: a run may move."""

    stream_address: str = Field(STREAM_ADDRESS, description="bound PULL address")
    eval_address: str = Field(REPLY_ADDRESS, description="a generator's render server")
    eval_count: int = Field(2000, ge=0)
    eval_seed: int = Field(12345, ge=0)
    generators: int = Field(0, ge=0, description="start this many local generator processes")
    generator_arg: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="passed to each local hinted-generator run"
    )
    timeout: float = Field(300.0, gt=0, description="seconds without data before giving up")
    replica_timeout: float = Field(
        60.0, gt=0, description="warn when a replica has sent nothing for this many seconds"
    )
    max_frame_mib: float = Field(
        256.0, gt=0, description="largest frame part accepted, MiB; a larger one drops its sender"
    )
    curve_keys: Path | None = Field(
        None,
        description="CURVE key folder (hinted-farm keys DIR: DIR/trainer); only generators "
        "whose public key is in its peers folder get in; unset: off. Local --generators need "
        "--generator-arg=--curve-keys=DIR/generator",
    )

    dataset: str | None = Field(
        None,
        description="posed images instead of the stream (trainer/data/posed.py): cambridge:PATH, "
        "sevenscenes:PATH or folder:PATH (train.csv, test.csv); the train split trains, the "
        "test split is the evaluation set. Aerial poses (x, y, altitude, yaw) or 6-DoF ones "
        "(position and quaternion): the model predicts the data's kind",
    )
    batch_size: int = Field(64, ge=1, description="images a step from --dataset")
    image_size: int = Field(224, ge=8, description="the square crop of a --dataset image, px")
    resize: int | None = Field(
        None,
        ge=8,
        description="a --dataset image's shorter side before the crop, px; unset: the crop's "
        "size for aerial frames (whose pose is the centre's), 8/7 of it for 6-DoF (PoseNet's "
        "256 for 224, cropped at random when training)",
    )
    dataset_workers: int = Field(2, ge=0, description="processes decoding --dataset images")

    @field_validator("generator_arg", mode="before")
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return listish(v)

    @field_validator("curve_keys", mode="before")
    @classmethod
    def _no_keys(cls, v: Any) -> Any:
        return None if v in ("", ".") else v


GROUPS: dict[str, type[Frozen]] = {
    "model": ModelConfig,
    "hint_noise": HintNoise,
    "self_hints": SelfHints,
    "refine": RefineConfig,
    "data": DataSource,
}


class TrainConfig(RunFields):
    """One training run: the flat ``RunFields`` and a group per part."""

    model: ModelConfig = Field(default_factory=ModelConfig)
    hint_noise: HintNoise = Field(default_factory=HintNoise)
    self_hints: SelfHints = Field(default_factory=SelfHints)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    data: DataSource = Field(default_factory=DataSource)

    @model_validator(mode="after")
    def _flip_needs_heading(self) -> TrainConfig:
        if self.hint_noise.hint_flip > 0 and self.model.pose != "aerial":
            raise ValueError(
                f"hint_flip {self.hint_noise.hint_flip}: it turns an aerial heading, and "
                f"{self.model.pose} poses have none; set it to 0"
            )
        return self

    @classmethod
    def from_flat(cls, values: Mapping[str, Any]) -> TrainConfig:
        """The run of flat settings (``TrainerSettings``'s, an experiment row's): each field
        by its name, into its group. Names of no field are ignored."""
        flat = dict(values)
        top = {k: flat[k] for k in RunFields.model_fields if k in flat}
        groups = {
            name: group.model_validate({k: flat[k] for k in group.model_fields if k in flat})
            for name, group in GROUPS.items()
        }
        return cls.model_validate({**top, **groups})

    def flat(self) -> dict[str, Any]:
        """Every setting by its one name (``model`` the kind's group as a whole)."""
        out = {k: getattr(self, k) for k in RunFields.model_fields}
        for name in GROUPS:
            out.update(dict(getattr(self, name)))
        return out


# a checkpoint written before TrainConfig was this model (dataclasses, before issue 24) named
# some settings otherwise; ``upgrade`` renames them
OLD_NAMES = {
    "loss_in_whitened": ("", "loss_whitened"),
    "hint_noise.sigma": ("hint_noise", "hint_sigma"),
    "hint_noise.mixture": ("hint_noise", "hint_mixture"),
    "self_hints.fraction": ("self_hints", "hint_self"),
    "self_hints.steps": ("self_hints", "hint_self_steps"),
    "refine.n_hints": ("refine", "hints"),
    "refine.informed_sigma_m": ("refine", "informed_sigma"),
    "refine.informed_heading_deg": ("refine", "informed_heading"),
    "refine.bounds": ("refine", "uniform_bounds"),
    "refine.altitude": ("refine", "uniform_altitude"),
}


def upgrade(d: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's config in today's layout: the old names renamed (``OLD_NAMES``), the
    rest as it is (a setting added since takes its default when validated)."""
    out: dict[str, Any] = {k: dict(v) if isinstance(v, Mapping) else v for k, v in d.items()}
    for old, (group, new) in OLD_NAMES.items():
        where, _, key = old.rpartition(".")
        holder = out.get(where) if where else out
        if isinstance(holder, dict) and key in holder:
            value = holder.pop(key)
            target = out.setdefault(group, {}) if group else out
            if isinstance(target, dict):
                target.setdefault(new, value)
    return out
