"""The experiment's config (``experiments/*.yaml``) and which configs may share one table."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocols import Split, first_error
from protocols.defaults import FIX_NAME, HINTED_KINDS, TRIVIAL_NAME, HintedKind, ModelKind
from trainer.config import (
    Backbone,
    Choose,
    Head,
    HintNoise,
    Precision,
    RefineConfig,
    SelfHints,
    TrainConfig,
)
from trainer.errors import TrainerError

TRIVIAL = TRIVIAL_NAME
FIX = FIX_NAME
# (row set, first hint, scenes): the test scenes twice, and held-out poses of the training scenes,
# which tells "learned nothing" from "learned the training dates only"
STARTS = ("uninformed", "informed", "uninformed-train")


def informed_start(sigma: float) -> str:
    """The row set of an informed start with a fix ``sigma`` metres off (``informed_more``)."""
    return f"informed-{sigma:g}m"


def fix_sigma(start: str) -> float | None:
    """The fix error of an ``informed_more`` row set's name, or None for another row set."""
    if start.startswith("informed-") and start.endswith("m"):
        try:
            return float(start[len("informed-") : -1])
        except ValueError:
            return None
    return None


def cloudy_start(cover: tuple[float, float], train: bool = False) -> str:
    """The row set of a cloudy evaluation set (``cloudy``): the clear set's samples, each
    under synthetic clouds of a cover drawn from ``cover`` (fractions)."""
    base = "uninformed-train" if train else "uninformed"
    return f"{base}-clouds-{100 * cover[0]:g}-{100 * cover[1]:g}%"


def cloud_cover(start: str) -> tuple[float, float] | None:
    """The cover range of a cloudy row set's name, or None for another row set."""
    _, sep, rest = start.partition("-clouds-")
    if not sep or not rest.endswith("%"):
        return None
    try:
        low, high = (float(v) / 100 for v in rest[:-1].split("-"))
    except ValueError:
        return None
    return low, high


def on_training_dates(start: str) -> bool:
    """Whether a row set's samples are the training dates' held-out poses."""
    return start.split("-clouds-")[0].endswith("-train")


CONSENSUS: tuple[Choose, ...] = ("consensus",)


class ModelSpec(HintNoise, SelfHints, Head):
    """A table row: a model's kind and its own settings (``trainer/config.py``'s fields by
    their one names, ``hint_sigma``, ``hint_self``, ...); ``lr`` and ``precision`` unset are
    the experiment's."""

    label: str = Field(description="the table row")
    kind: ModelKind
    lr: float | None = Field(None, gt=0)
    precision: Precision | None = None


class DatasetSection(BaseModel):
    """``dataset:``: posed images instead of the generators (``hinted-train --dataset``,
    ``trainer/data/posed.py``): the train split trains every row, the test split is the test set."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(description="cambridge:PATH, sevenscenes:PATH or folder:PATH")
    batch_size: int = Field(64, ge=1)
    image_size: int = Field(224, ge=8, description="the square crop, px")
    resize: int | None = Field(None, ge=8, description="the shorter side before the crop, px")
    workers: int = Field(2, ge=0, description="processes decoding the images")
    train_eval_count: int = Field(
        500, ge=1, description="training-split images evaluated (its table and curves)"
    )
    counts: dict[Split, int] | None = Field(
        None,
        description="the images each split should hold (the paper's counts): a split that "
        "holds another number is named in a warning, a partial download being the usual cause",
    )

    def train_settings(self) -> dict[str, Any]:
        """The section by the trainer's names (``trainer/config.py`` DataSource)."""
        return {
            "dataset": self.path, "batch_size": self.batch_size, "image_size": self.image_size,
            "resize": self.resize, "dataset_workers": self.workers,
        }  # fmt: skip


# the error columns a reference row may give, by pose kind (trainer/infer/evaluate.py)
REFERENCE_KEYS = {"lateral_m", "heading_deg", "altitude_m", "position_m", "orientation_deg"}


class Reference(BaseModel):
    """A row of published numbers shown beside the measured ones, labelled as such: never
    measured here, never part of predictions.csv."""

    model_config = ConfigDict(extra="forbid")

    label: str = Field(description="the table row, e.g. 'PoseNet2 (the paper's)'")
    source: str = Field(description="where the numbers are from (paper, table)")
    median: dict[str, float] = Field(description="median errors by column key")
    steps: int | None = Field(None, ge=1, description="the training steps it reports")

    @model_validator(mode="after")
    def _keys(self) -> Reference:
        unknown = sorted(set(self.median) - REFERENCE_KEYS)
        if unknown or not self.median:
            raise ValueError(
                f"reference {self.label!r}: median keys {unknown or '(none)'}: give some of "
                f"{', '.join(sorted(REFERENCE_KEYS))}"
            )
        return self


OLDER_NAMES = {
    "informed_sigma_m": "informed_sigma",
    "informed_heading_deg": "informed_heading",
    "timeout_s": "timeout",
}


class ExperimentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    description: str = ""
    generator: dict[str, Any] = Field(
        default_factory=dict, description="hinted-generator settings (tiles, region, altitude...)"
    )
    generators: int = Field(2, ge=1)
    dataset: DatasetSection | None = None
    # published numbers, shown in the table of the test set's uninformed start
    reference: list[Reference] = Field(default_factory=list)
    backbone: Backbone = "small"
    pretrained: bool = False
    # the training step's arithmetic (hinted-train --precision): auto is bfloat16 where the
    # hardware does it natively, float32 elsewhere (trainer/nets/precision.py)
    precision: Precision = "auto"
    steps: int = Field(2000, ge=1)
    lr: float = 1e-4
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], min_length=1)
    eval_count: int = Field(500, ge=1)
    eval_seed: int = 12345
    train_eval_seed: int | None = Field(
        None,
        description="the seed of the training dates' held-out poses; unset: eval_seed + 1, "
        "poses apart from the test set's (a results folder from before issue 36 drew them "
        "with eval_seed itself: the test set's poses on the training dates, and reads so)",
    )
    eval_every: int = Field(500, ge=0, description="training steps between convergence evals")
    max_iter: int = Field(30, ge=1)
    tol: float = RefineConfig.model_fields["tol"].default
    informed_sigma: float = RefineConfig.model_fields["informed_sigma"].default
    informed_heading: float = RefineConfig.model_fields["informed_heading"].default
    # more informed starts, one row set each (informed-SIGMAm), with fixes this many metres
    # off (a prior as a fraction of a many-valued region's copy spacing, say)
    informed_more: list[float] = Field(default_factory=list)
    # at least this many many-valued test samples (issue 36): where the test set holds fewer,
    # it is drawn on (its seeds onward), keeping only the many-valued samples, until it holds
    # this many; those extra samples are in the many-valued tables (modes.md, intervals,
    # the mode fit) only, the all-sample tables keep the first eval_count (0: none drawn)
    ambiguous_count: int = Field(0, ge=0, le=100_000)
    # cloudy row sets (issue 42): the test set and the training dates' held-out set again, the
    # same samples each under synthetic clouds of a cover drawn from each range (fractions,
    # e.g. [0, 0.1]); the render server draws them, never the training stream's looks
    cloudy: list[tuple[float, float]] = Field(default_factory=list)
    device: str | None = None
    timeout: float = Field(600.0, gt=0, description="seconds without data before giving up")
    whitening_poses: int = Field(10_000, ge=1000)
    # multi-hint inference (hinted-eval --hints K --choose RULE): every hinted row is also
    # evaluated from K first hints per image, one answer by each rule, as rows of their own
    # (multi_label); 0: not. On the uninformed starts (an informed first hint is one fix),
    # but for the prior rule: on the informed starts, its K hints drawn around one fix an
    # image, whose likelihood weighs the hypotheses
    multi_hints: int = Field(0, ge=0, le=256)
    multi_choose: list[Choose] = Field(default_factory=lambda: list(CONSENSUS), min_length=1)
    models: list[ModelSpec] = Field(min_length=1)
    sweep_kind: HintedKind = "hinted_residual"
    sweep_scales: list[float] = Field(default_factory=lambda: [0.05, 0.1, 0.2, 0.5, 1.0])
    sweep_mixture: tuple[float, ...] = (0.05, 0.2, 1.0)
    sweep_steps: int | None = None

    def run_config(
        self,
        spec: ModelSpec,
        seed: int,
        steps: int,
        *,
        target: int | None = None,
        minutes: float | None = None,
        data: dict[str, Any] | None = None,
    ) -> TrainConfig:
        """The training run of a row: the experiment's settings for every row, then the
        row's own, each by its one name (``trainer/config.py``). ``steps`` is the row's
        budget, ``target`` the step this piece stops at (``--until-step``), ``minutes`` the
        piece's time left, ``data`` where the runner's batches come from (its addresses)."""
        flat: dict[str, Any] = {
            "backbone": self.backbone, "pretrained": self.pretrained, "lr": self.lr,
            "precision": self.precision, "seed": seed, "steps": target or steps,
            "max_minutes": minutes, "eval_every": self.eval_every,
            "whitening_poses": self.whitening_poses,
            "checkpoint_every": max(1, min(1000, steps)),
            "log_every": max(1, min(100, steps, self.eval_every or steps)),
            "tol": self.tol, "max_iter": self.max_iter,
            "eval_count": self.eval_count, "eval_seed": self.eval_seed,
            "generators": 0 if self.dataset else self.generators, "timeout": self.timeout,
            **(self.dataset.train_settings() if self.dataset else {}), **(data or {}),
            **spec.model_dump(exclude={"label"}, exclude_none=True),
        }  # fmt: skip
        return TrainConfig.from_flat(flat)

    @model_validator(mode="before")
    @classmethod
    def _older_names(cls, v: Any) -> Any:
        """A config (or a results folder's config.yaml) written with the names these settings
        had before they took the trainer's: ``informed_sigma_m``, ``informed_heading_deg``,
        ``timeout_s``."""
        if isinstance(v, dict):
            v = dict(v)
            for old, new in OLDER_NAMES.items():
                if old in v and new not in v:
                    v[new] = v.pop(old)
        return v

    @model_validator(mode="after")
    def _one_source(self) -> ExperimentConfig:
        if self.dataset is not None and self.generator:
            raise ValueError(
                "generator and dataset: give one (posed images need no generator; its "
                f"settings {sorted(self.generator)} would be ignored)"
            )
        if self.train_eval_seed is None:  # the training dates' poses apart from the test's
            self.train_eval_seed = self.eval_seed + 1
        return self


def load_config(path: Path) -> ExperimentConfig:
    if not path.is_file():
        raise TrainerError(f"{path}: no such experiment config (see experiments/)")
    try:
        return ExperimentConfig.model_validate(yaml.safe_load(path.read_text()) or {})
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0]
        raise TrainerError(f"{path}: not a valid experiment config: not YAML ({first})") from None
    except ValidationError as e:
        raise TrainerError(
            f"{path}: not a valid experiment config: {first_error(e, 'the file')}"
        ) from None


# generator settings the experiment sets itself, per run (its ports and its seeds)
SET_BY_THE_EXPERIMENT = ("stream_address", "stream_bind", "reply_address", "seed", "replica_id")


def check_generator(cfg: ExperimentConfig, path: Path) -> None:
    """The ``generator:`` section, checked by the generator's own settings model before any
    generator starts: an unknown key, a wrong value or a key the experiment sets itself is
    one line naming the file and the key. (Where the generator is not installed this does
    nothing: starting the generators says which extra to install.)"""
    from protocols.extras import missing

    if missing(("generator",)) is not None:
        return
    from generator.settings import RUN_FIELDS, GeneratorSettings

    known = set(RUN_FIELDS)
    for key in cfg.generator:
        if key in SET_BY_THE_EXPERIMENT:
            raise TrainerError(
                f"{path}: generator.{key}: set by the experiment itself (its local ports and "
                "its seeds); remove it"
            )
        if key not in known:
            close = sorted(known, key=lambda k: _distance(k, key))[0]
            raise TrainerError(
                f"{path}: generator.{key}: hinted-generator run has no such setting (did you "
                f"mean {close}?)"
            )
    try:
        GeneratorSettings.model_validate(cfg.generator)
    except ValidationError as e:
        raise TrainerError(f"{path}: generator.{first_error(e, 'generator')}") from None


def _distance(a: str, b: str) -> int:
    """Levenshtein distance: the setting a misspelt key most likely meant."""
    row = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, cb in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (ca != cb))
    return row[-1]


def slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")


def sweep_specs(c: ExperimentConfig) -> list[ModelSpec]:
    """The sweep's rows: one per training-hint noise scale, then the mixture of scales."""
    specs = [
        ModelSpec(
            label=f"{c.sweep_kind} sigma {s:g}", kind=c.sweep_kind, hint_sigma=(s, s, s, s, s)
        )
        for s in c.sweep_scales
    ]
    specs.append(
        ModelSpec(
            label=f"{c.sweep_kind} mixture {'/'.join(f'{s:g}' for s in c.sweep_mixture)}",
            kind=c.sweep_kind,
            hint_sigma=(1.0, 1.0, 1.0, 1.0, 1.0),
            hint_mixture=c.sweep_mixture,
        )
    )
    return specs


def multi_label(label: str, hints: int, rule: str) -> str:
    """The row of a hinted model evaluated from several first hints, chosen by ``rule``."""
    return f"{label}, {hints} hints, {rule}"


def multi_labels(cfg: ExperimentConfig, spec: ModelSpec) -> list[str]:
    """The multi-hint rows of ``spec`` (none for PoseNet2, or with ``multi_hints`` below 2)."""
    if cfg.multi_hints < 2 or spec.kind not in HINTED_KINDS:
        return []
    return [multi_label(spec.label, cfg.multi_hints, rule) for rule in cfg.multi_choose]


# a config's fields that may differ between runs joined into one table
MAY_DIFFER = {"seeds", "models", "description"}


def write_config(path: Path, cfg: ExperimentConfig) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    tmp.replace(path)


def read_config(path: Path) -> ExperimentConfig:
    """A results folder's config.yaml. One written before runs recorded their filter
    (issue 37) rendered with ``exact``, the default then: it reads so, and a rerun into it
    with today's default (``ladder``) is refused rather than mixed into its table. One
    written before ``train_eval_seed`` (issue 36) drew the training dates' poses with
    ``eval_seed``, and reads so."""
    try:
        raw = yaml.safe_load(path.read_text())
        if isinstance(raw, dict) and "train_eval_seed" not in raw:  # before issue 36: the
            raw["train_eval_seed"] = raw.get("eval_seed", 12345)  # test set's poses
        cfg = ExperimentConfig.model_validate(raw)
    except (OSError, yaml.YAMLError, ValidationError) as e:
        raise TrainerError(f"{path}: not a readable experiment config ({e})") from e
    return with_filter(cfg, LEGACY_FILTER)


# what a run rendered with before its config recorded a filter: exact, the default from
# 2026-12-15 (issue 15) to issue 37; the committed folders older than that name fast
LEGACY_FILTER = "exact"


def with_filter(cfg: ExperimentConfig, default: str | None = None) -> ExperimentConfig:
    """``cfg`` with the render filter its generators use written into ``generator:`` (the
    generator's default where it names none), so a results folder records it and a rerun
    under another default is refused (``compatible_configs``). ``default`` None: the
    generator's own default (nothing is written where the generator is not installed)."""
    if cfg.dataset is not None or "filter" in cfg.generator:
        return cfg
    if default is None:
        try:
            from generator.settings import GeneratorSettings
        except ImportError:
            return cfg
        default = str(GeneratorSettings.model_fields["filter"].default)
    return cfg.model_copy(update={"generator": {**cfg.generator, "filter": default}})


def compatible_configs(configs: list[tuple[Path, ExperimentConfig]]) -> ExperimentConfig:
    """One config for runs that may be joined: the same settings but for seeds and models.

    Models with the same label must be the same model. The result is the last config with
    every model of the others added (in the last config's order, then theirs) and the union
    of the seeds.
    """
    (first_path, first), *_ = configs
    base = first.model_dump(mode="json", exclude=MAY_DIFFER)
    specs: dict[str, ModelSpec] = {}
    for path, c in configs:
        d = c.model_dump(mode="json", exclude=MAY_DIFFER)
        diff = sorted(k for k in base.keys() | d.keys() if base.get(k) != d.get(k))
        if diff:
            raise TrainerError(
                f"{path}: its config differs from {first_path}'s in {', '.join(diff)}: "
                "runs of different settings cannot share one table; use another --out"
            )
        for m in c.models:
            if m.label in specs and specs[m.label] != m:
                raise TrainerError(
                    f"{path}: model {m.label!r} is not the same model as in an earlier run "
                    f"({specs[m.label].model_dump()} against {m.model_dump()}); rename one of them"
                )
            specs.setdefault(m.label, m)
    last = configs[-1][1]
    order = [m.label for m in last.models] + [
        k for k in specs if k not in {m.label for m in last.models}
    ]
    seeds = sorted({s for _, c in configs for s in c.seeds})
    return last.model_copy(update={"models": [specs[k] for k in order], "seeds": seeds})
