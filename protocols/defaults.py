"""Defaults that more than one process must agree on, written down once.

Both sides import these; neither restates them. The paper's values where it has one.
"""

from __future__ import annotations

from typing import Literal, get_args

STREAM_ADDRESS = "tcp://127.0.0.1:5555"
"""Where the trainer binds its PULL socket and generators connect (rank r adds r to the port)."""
REPLY_ADDRESS = "tcp://127.0.0.1:5554"
"""Where a generator's render server binds (below the stream port, so ranks never collide)."""
PREVIEW_PORT = 8000

ModelKind = Literal["posenet2", "hinted_embedding", "hinted_residual", "posenet2_deep"]
MODEL_KINDS: tuple[ModelKind, ...] = get_args(ModelKind)
HintedKind = Literal["hinted_embedding", "hinted_residual"]
HINTED_KINDS: tuple[HintedKind, ...] = get_args(HintedKind)

HINT_SIGMA: tuple[float, float, float, float, float] = (0.2, 0.2, 0.2, 0.5, 0.5)
"""Training hint noise in whitened units: x, y, z, cos yaw, sin yaw (the paper's)."""

ALTITUDE_RANGE: tuple[float, float] = (2000.0, 3000.0)
"""The paper's default training altitudes, metres."""
HFOV_DEG = 100.0
HFOV_RANGE: tuple[float, float] = (1.0, 170.0)
"""The fields of view a camera may have, degrees (outside it footprints vanish or explode)."""

# the name of the mean-pose row in hinted-eval's and hinted-experiment's results
TRIVIAL_NAME = "mean pose (trivial)"
# the row of an informed evaluation's first hints themselves: what a network must beat
FIX_NAME = "the position fix itself (no network)"
