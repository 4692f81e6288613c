"""A checkpoint read back: its state checked, its run config upgraded, its model rebuilt.

``Trainer`` writes checkpoints (trainer/train.py); everything that reads one (resuming,
``hinted-eval``, ``hinted-locate``, the experiments' diagnosis) reads it here, so that
inference never imports the training loop.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from protocols import first_error
from trainer.config import TrainConfig, upgrade
from trainer.errors import CheckpointError
from trainer.nets.models import PoseNet
from trainer.nets.whitening import Whitening

CHECKPOINT = "checkpoint.pt"


def from_dict(d: Any, source: str = "the config") -> TrainConfig:
    """The ``TrainConfig`` of a checkpoint's ``config``, by ``model_validate``: one written
    before the config was this model is upgraded first (``trainer.config.upgrade``), a
    setting added since takes its default (the value that run trained with), and one this
    version does not know, or a malformed entry, is a ``CheckpointError`` naming ``source``."""
    if not isinstance(d, dict):
        raise CheckpointError(f"{source} is {type(d).__name__}, not a mapping of settings")
    try:
        return TrainConfig.model_validate(upgrade(d))
    except ValidationError as e:
        unknown = sorted(
            ".".join(map(str, err["loc"])) for err in e.errors() if err["type"] == "extra_forbidden"
        )
        if unknown:
            raise CheckpointError(
                f"{source} has settings this version does not know: {', '.join(unknown)}; it "
                "was written by a newer hinted-networks: upgrade it to read this checkpoint"
            ) from None
        raise CheckpointError(f"{source} is malformed ({first_error(e, 'the config')})") from None


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        # tensors, numbers, strings and containers only: nothing in a checkpoint runs code
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({e}); train again or restore a backup"
        ) from e
    if not isinstance(state, dict) or state.get("format") != 1:
        raise CheckpointError(f"{path}: not a hinted-train checkpoint")
    return state


def model_from_checkpoint(
    path: Path, device: str = "cpu", state: dict[str, Any] | None = None
) -> tuple[PoseNet, TrainConfig, int]:
    """The model of a checkpoint (``state``: the checkpoint already loaded, not read again)."""
    state = load_checkpoint(path) if state is None else state
    cfg = from_dict(state["config"], f"{path}'s config")
    model = PoseNet(cfg.model, Whitening(cfg.model.pose))
    model.load_state_dict(state["model"])
    return model.to(device).eval(), cfg, int(state["step"])
