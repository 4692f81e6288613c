"""hinted-experiment diagnose: the measures of how far a network follows its hint hold on
networks whose answer is known: one that passes its hint through (the Hinted Residual with
its head's last layer zeroed: the answer is the hint) and one that ignores it (a Hinted
Embedding whose last layer is zeroed: the answer is the whitened mean, whatever the hint)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orchestration.experiment.diagnose import follow, jacobian
from protocols import to_targets
from trainer.config import ModelConfig
from trainer.nets.models import PoseNet
from trainer.nets.whitening import Whitening


def _model(kind: str) -> tuple[PoseNet, np.ndarray]:
    rng = np.random.default_rng(0)
    n = 10_000
    poses = np.stack(
        [
            rng.uniform(480_000, 490_000, n),
            rng.uniform(5_050_000, 5_060_000, n),
            rng.uniform(1000, 2000, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )
    model = PoseNet(
        ModelConfig(kind=kind, backbone="small", hidden=(8,)),  # type: ignore[arg-type]
        Whitening.fit(poses),
    )
    with torch.no_grad():
        model.head[-1].weight.zero_()
        model.head[-1].bias.zero_()
    return model.eval(), poses[:64]


def test_a_network_that_passes_its_hint_through_keeps_all_of_every_offset() -> None:
    model, poses = _model("hinted_residual")
    emb = torch.zeros(len(poses), model.emb_dim)
    got = follow(model, emb, poses)
    for axis in ("position", "altitude"):
        for offset, error, kept in got[axis][1:]:
            assert error == pytest.approx(offset, rel=1e-3) and kept == pytest.approx(1, abs=1e-3)
    for offset, error, kept in got["heading"][1:]:
        assert error == pytest.approx(offset, abs=0.01) and kept == pytest.approx(1, abs=1e-3)
    truth = model.whitening.whiten(torch.from_numpy(to_targets(poses))).float()
    for hint in (truth, torch.randn(len(poses), 5, generator=torch.Generator().manual_seed(1))):
        j = jacobian(model, emb, poses, hint)
        assert j == pytest.approx({"position": 1.0, "altitude": 1.0, "heading": 1.0}, abs=1e-4)


def test_a_network_that_ignores_its_hint_keeps_none_of_it() -> None:
    model, poses = _model("hinted_embedding")
    emb = torch.zeros(len(poses), model.emb_dim)
    got = follow(model, emb, poses)
    for axis in ("position", "altitude"):
        errors = {e for _, e, _ in got[axis]}
        assert max(errors) - min(errors) < 1e-6 * max(errors)  # the answer does not move
        assert all(abs(kept) < 1e-3 for _, _, kept in got[axis])
    truth = model.whitening.whiten(torch.from_numpy(to_targets(poses))).float()
    j = jacobian(model, emb, poses, truth)
    assert j == pytest.approx({"position": 0.0, "altitude": 0.0, "heading": 0.0}, abs=1e-6)
