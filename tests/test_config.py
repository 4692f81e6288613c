"""trainer/config.py: one description of a training run, whichever way it is written.

The same values given as hinted-train settings, as an experiment's model row and read back
from a checkpoint make one equal ``TrainConfig``; a checkpoint written before the config was
this model (the dataclasses' layout and names) still loads, and resumes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from orchestration.experiment.config import ExperimentConfig
from protocols import Batch, BatchHeader, Camera, SampleInfo
from protocols.settings import load
from trainer.config import GROUPS, DataSource, RunFields, TrainConfig, upgrade
from trainer.data.stream import LocalSource
from trainer.nets.checkpoint import model_from_checkpoint
from trainer.settings import TrainerSettings
from trainer.train import Trainer

CAM = Camera(width=32, height=32)


def batch(i: int, n: int = 8) -> Batch:
    rng = np.random.default_rng(i)
    poses = np.column_stack(
        [rng.uniform(0, 4000, (n, 2)), rng.uniform(300, 400, n), rng.uniform(-3, 3, n)]
    )
    header = BatchHeader(
        region="r", replica="t", sequence=i, batch_size=n, camera=CAM,
        image_shape=(n, CAM.height, CAM.width, 3),
        samples=tuple(SampleInfo(scene_id="s", seed=k) for k in range(n)),
    )  # fmt: skip
    return Batch(header, rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8), poses)


# one run: the values differ from every default, so that a dropped setting shows
VALUES: dict[str, Any] = {
    "kind": "hinted_embedding", "backbone": "small", "lr": 3e-4, "precision": "float32",
    "seed": 4, "steps": 3, "eval_every": 0, "whitening_poses": 1000, "checkpoint_every": 3,
    "log_every": 3, "tol": 2e-3, "max_iter": 7, "hint_sigma": (1.0, 1.0, 0.5, 0.5, 0.5),
    "hint_mixture": (0.5, 1.0), "hint_self": 0.25, "hint_self_steps": 2,
    "eval_count": 24, "eval_seed": 9, "generators": 1, "timeout": 45.0, "hidden": (24, 12),
}  # fmt: skip


def test_settings_an_experiment_row_and_a_checkpoint_make_one_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for k in list(os.environ):
        if k.startswith("HINTED_TRAINER_"):
            monkeypatch.delenv(k)
    from_settings = load(TrainerSettings, **VALUES).run_config()

    row_keys = (
        "kind",
        "hint_sigma",
        "hint_mixture",
        "hint_self",
        "hint_self_steps",
        "lr",
        "hidden",
    )
    experiment = ExperimentConfig.model_validate(
        {
            "name": "x",
            "backbone": VALUES["backbone"],
            "precision": VALUES["precision"],
            "eval_every": 0,
            "whitening_poses": 1000,
            "tol": VALUES["tol"],
            "max_iter": VALUES["max_iter"],
            "eval_count": VALUES["eval_count"],
            "eval_seed": VALUES["eval_seed"],
            "generators": VALUES["generators"],
            "timeout": VALUES["timeout"],
            "models": [{"label": "row", **{k: VALUES[k] for k in row_keys}}],
        }
    )
    from_row = experiment.run_config(experiment.models[0], seed=4, steps=3)

    Trainer(from_settings, LocalSource(batch), tmp_path / "run").train()
    _, from_checkpoint, _ = model_from_checkpoint(tmp_path / "run" / "checkpoint.pt")

    assert from_settings == from_row == from_checkpoint
    for name, v in VALUES.items():  # each value, by its one name, where it belongs
        assert from_settings.flat()[name] == v, name
    assert from_settings.model.kind == "hinted_embedding"


def _old_layout(cfg: TrainConfig) -> dict[str, Any]:
    """``cfg`` as checkpoints stored it before issue 24 (dataclasses.asdict, older names)."""
    return {
        "model": {"kind": cfg.model.kind, "backbone": cfg.model.backbone,
                  "pretrained": cfg.model.pretrained, "hidden": cfg.model.hidden},
        "steps": cfg.steps, "max_minutes": cfg.max_minutes, "lr": cfg.lr, "seed": cfg.seed,
        "loss_in_whitened": cfg.loss_whitened,
        "hint_noise": {"sigma": cfg.hint_noise.hint_sigma, "mixture": cfg.hint_noise.hint_mixture},
        "self_hints": {"fraction": cfg.self_hints.hint_self, "steps": cfg.self_hints.hint_self_steps},
        "augment": cfg.augment, "whitening_poses": cfg.whitening_poses,
        "eval_every": cfg.eval_every, "checkpoint_every": cfg.checkpoint_every,
        "log_every": cfg.log_every,
        "refine": {"tol": cfg.refine.tol, "max_iter": cfg.refine.max_iter,
                   "start": cfg.refine.start, "n_hints": cfg.refine.hints,
                   "choose": cfg.refine.choose, "informed_sigma_m": cfg.refine.informed_sigma,
                   "informed_heading_deg": cfg.refine.informed_heading,
                   "bounds": cfg.refine.uniform_bounds, "altitude": cfg.refine.uniform_altitude},
        "max_bad_steps": cfg.max_bad_steps, "precision": cfg.precision,
    }  # fmt: skip


def test_a_checkpoint_of_the_older_layout_loads_and_resumes(tmp_path: Path) -> None:
    # the older layout had no data source: the values of everything else
    older = {k: v for k, v in VALUES.items() if k not in DataSource.model_fields}
    cfg = TrainConfig.from_flat({**older, "hints": 3, "informed_sigma": 120.0})
    Trainer(cfg, LocalSource(batch), tmp_path / "run").train()
    path = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    state["config"] = _old_layout(cfg)
    torch.save(state, path)
    assert model_from_checkpoint(path)[1] == cfg  # every old name upgraded to its value
    resumed = Trainer(cfg.model_copy(update={"steps": 4}), LocalSource(batch), tmp_path / "run")
    assert resumed.step == 3
    resumed.train()
    assert torch.load(path, weights_only=True)["config"]["refine"]["hints"] == 3  # today's layout
    # and older still: before self_hints and precision existed, they take their defaults
    old = _old_layout(cfg)
    del old["self_hints"], old["precision"]
    again = TrainConfig.model_validate(upgrade(old))
    assert again.self_hints.hint_self == 0.0 and again.precision == "auto"


def test_every_run_field_is_a_trainer_setting_of_the_same_name() -> None:
    """So adding a training setting is one field in trainer/config.py: hinted-train, the
    environment and the experiment's rows all read it by that name."""
    names = set(RunFields.model_fields)
    for group in GROUPS.values():
        names |= set(group.model_fields)
    names -= {"pose"}  # what the model predicts: the data's (--dataset), not a setting
    assert {"stream_address", "timeout", "curve_keys"} <= names  # the data source too
    assert names <= set(TrainerSettings.model_fields), names - set(TrainerSettings.model_fields)
    for name in names:  # one default and one description: the config's
        owner = next(
            g for g in (RunFields, *GROUPS.values()) if name in g.model_fields
        ).model_fields[name]
        mine = TrainerSettings.model_fields[name]
        assert (mine.default, mine.description) == (owner.default, owner.description), name


def test_the_kind_s_older_name_is_read_in_every_layer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """``kind`` was ``--model`` and ``HINTED_TRAINER_MODEL`` on the command line: a documented
    command line, a compose file's variable and a config file of the older name still work."""
    from orchestration.train_cli import _parser, settings_from
    from protocols.settings import SettingsError

    for k in list(os.environ):
        if k.startswith("HINTED_TRAINER_"):
            monkeypatch.delenv(k)
    fields = ("kind", "backbone")
    for flag in ("--model", "--kind"):
        s, _ = settings_from(_parser("t", "", fields), [flag, "posenet2"])
        assert s.kind == "posenet2" and s.run_config().model.kind == "posenet2"
    old = tmp_path / "old.yaml"
    old.write_text("model: hinted_embedding\nbackbone: small\n")
    assert load(TrainerSettings, old).kind == "hinted_embedding"
    assert "'model' is now 'kind'" in caplog.text
    monkeypatch.setenv("HINTED_TRAINER_MODEL", "posenet2_deep")
    assert load(TrainerSettings, old).kind == "posenet2_deep"  # the environment over the file
    assert load(TrainerSettings, old, kind="posenet2").kind == "posenet2"  # a flag over both
    monkeypatch.setenv("HINTED_TRAINER_KIND", "posenet2")
    with pytest.raises(SettingsError, match="HINTED_TRAINER_MODEL and HINTED_TRAINER_KIND"):
        load(TrainerSettings)
    monkeypatch.delenv("HINTED_TRAINER_MODEL")
    assert load(TrainerSettings).kind == "posenet2"
    both = tmp_path / "both.yaml"
    both.write_text("model: posenet2\nkind: hinted_residual\n")
    with pytest.raises(SettingsError, match="both 'model' and 'kind'"):
        load(TrainerSettings, both)
    monkeypatch.setenv("HINTED_TRAINER_MODEL", "nonsense")
    monkeypatch.delenv("HINTED_TRAINER_KIND")
    with pytest.raises(SettingsError, match=r"--kind \(env HINTED_TRAINER_MODEL\).*'nonsense'"):
        load(TrainerSettings)
