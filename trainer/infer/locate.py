"""Localize a user's own frame: decode it, shape it like the training images, refine a pose.

What the input is taken to be (the README's "Localize your own frame" says the same):
- a nadir (straight-down) RGB frame, 8 bits per channel, of the region the checkpoint was
  trained on, north-up or any heading;
- taken with the training camera's horizontal field of view, unless the caller gives its
  own (``hfov_deg``): the network reads a ground footprint, so a wider lens at the same
  place means a lower altitude, and the altitude is rescaled to the caller's lens;
- centre-cropped to the training camera's aspect ratio, then resized to its pixels with an
  area filter (a box over each output pixel, like the generator's exact filter) when it
  shrinks, bilinear when it grows.

A hinted model answers from several first hints (``hints``, drawn as at evaluation):
the refined answers are grouped into hypotheses as ``hinted-eval --choose consensus``
groups them (``trainer.infer.hints.hypotheses``: answers within ``CONSENSUS_RADIUS`` whitened
units agree), each with its support (the fraction of first hints that ended there); the
best-supported is the answer. PoseNet2 has one answer.

With a position fix (``Fix``: a drifting GPS, the last known place), the first hints are
drawn around it (its position, ``sigma_m`` metres off in each of x and y; altitude and
heading as an uninformed start draws them), and the hypotheses are weighed as
``hinted-eval --choose prior`` weighs them: support times the fix's likelihood of the
hypothesis's position. Where look-alike places make several answers, this is the drone
asking which of them it is over; each hypothesis says how far it lies from the fix. A fix
outside the region the model learned (the span of its training positions) is refused.
"""

from __future__ import annotations

import io
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import torch

from protocols import Camera, Pose, footprint_corners, wrap_angle
from trainer.errors import (
    CheckpointError,
    FixError,
    ImageError,
    ImageTooLargeError,
    NotAnImageError,
)
from trainer.infer.hints import Prior, RefineConfig, first_hints, hypotheses, refine
from trainer.nets.checkpoint import load_checkpoint, model_from_checkpoint
from trainer.nets.models import PoseNet
from trainer.nets.whitening import targets

if TYPE_CHECKING:
    from PIL import Image

MAX_IMAGE_BYTES = 64 * 2**20
MAX_IMAGE_PIXELS = 64_000_000  # 8,000 x 8,000: decoding one holds 256 MB (PIL keeps 4 B a pixel)


def _open(data: bytes, name: str) -> Image.Image:
    """The image's header, checked (bytes, format, pixels, mode) before any pixel is decoded."""
    from PIL import Image, UnidentifiedImageError

    if len(data) > MAX_IMAGE_BYTES:
        raise ImageTooLargeError(
            f"{name}: {len(data) / 2**20:.0f} MiB is above the limit of "
            f"{MAX_IMAGE_BYTES / 2**20:.0f} MiB; give a smaller frame (it is resized anyway)"
        )
    if not data:
        raise NotAnImageError(f"{name}: empty; give a PNG or JPEG camera frame")
    try:
        img = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as e:  # the header claims far more pixels than ours
        raise ImageTooLargeError(
            f"{name}: its header claims far more pixels than allowed, above the limit of "
            f"{MAX_IMAGE_PIXELS:,} ({e}); downscale the frame first (it is resized anyway)"
        ) from e
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise NotAnImageError(
            f"{name}: not an image this reader knows ({type(e).__name__}); give a PNG or JPEG "
            "RGB camera frame"
        ) from e
    w, h = img.size
    if w < 1 or h < 1 or w * h > MAX_IMAGE_PIXELS:
        raise ImageTooLargeError(
            f"{name}: {w} x {h} pixels is above the limit of {MAX_IMAGE_PIXELS:,}; downscale "
            "the frame first (it is resized to the model's input anyway)"
        )
    if img.mode not in ("RGB", "P"):  # a palette of colours is still an RGB picture
        bands = len(img.getbands())
        raise ImageError(
            f"{name}: {bands} channel{'s' * (bands != 1)} ({img.mode}); the models take 8-bit "
            "RGB frames: convert it to RGB (drop the alpha channel, or stack a grey band "
            "three times only if the camera really was grey)"
        )
    return img


def _load(img: Image.Image, name: str) -> Image.Image:
    """The decoded RGB pixels, or an error naming ``name`` for truncated or corrupt data."""
    try:
        img.load()
        return img.convert("RGB") if img.mode == "P" else img
    except (OSError, ValueError, SyntaxError) as e:  # PIL's truncated or corrupt data
        raise ImageError(
            f"{name}: truncated or corrupt image data ({e}); send the whole file"
        ) from e


def _crop_box(w: int, h: int, camera: Camera) -> tuple[int, int, int, int]:
    """The centred box of a w x h image with the camera's aspect ratio."""
    aspect = camera.width / camera.height
    if w / h > aspect:  # too wide: keep the middle columns
        cw = max(1, round(h * aspect))
        return (w - cw) // 2, 0, (w - cw) // 2 + cw, h
    if w / h < aspect:
        ch = max(1, round(w / aspect))
        return 0, (h - ch) // 2, w, (h - ch) // 2 + ch
    return 0, 0, w, h


def _fit(img: Image.Image, camera: Camera) -> npt.NDArray[np.uint8]:
    """Centre-crop to the camera's aspect, resize to its pixels: a box filter (each output
    pixel the mean of the input pixels under it) when it shrinks, bilinear when it grows.
    PIL works on the 8-bit pixels: no float copy of a large frame is ever made."""
    from PIL import Image

    box = _crop_box(*img.size, camera)
    size = (camera.width, camera.height)
    shrinks = box[2] - box[0] >= size[0] and box[3] - box[1] >= size[1]
    if box == (0, 0, *img.size) and img.size == size:
        out = img
    else:
        out = img.resize(
            size, Image.Resampling.BOX if shrinks else Image.Resampling.BILINEAR, box=box
        )
    return np.array(out, dtype=np.uint8)  # a writable copy of the small result


def decode_frame(
    data: bytes, name: str, camera: Camera
) -> tuple[npt.NDArray[np.uint8], tuple[int, int]]:
    """An encoded frame, decoded and fitted to ``camera``: ((camera.height, camera.width, 3)
    uint8 RGB, the frame's own (height, width)). The pixels are checked against
    ``MAX_IMAGE_PIXELS`` from the header before a byte is decoded; a JPEG is decoded at a
    reduced size where the camera needs no more (PIL's draft mode: 1/2 to 1/8 in the decoder
    itself); the decoded frame (4 bytes a pixel) is held only until it is fitted, in 8 bits.
    Concurrent callers each hold their own: ``POST /localize`` decodes on one thread."""
    img = _open(data, name)
    w, h = img.size
    if img.format == "JPEG":
        left, top, right, bottom = _crop_box(w, h, camera)
        scale = max(camera.width / (right - left), camera.height / (bottom - top))
        if scale < 1:  # the decoder keeps at least this much of each side
            img.draft("RGB", (math.ceil(w * scale), math.ceil(h * scale)))
    return _fit(_load(img, name), camera), (h, w)


def fit_to_camera(image: npt.NDArray[np.uint8], camera: Camera) -> npt.NDArray[np.uint8]:
    """Centre-crop an (H, W, 3) uint8 frame to the camera's aspect ratio, then resize it to
    its pixels (as ``decode_frame`` does)."""
    from PIL import Image

    if image.shape[:2] == (camera.height, camera.width):
        return np.require(image, requirements=["C", "W"])  # a copy only where read-only
    return _fit(Image.fromarray(np.ascontiguousarray(image), "RGB"), camera)


@dataclass(frozen=True)
class Fix:
    """Where the caller thinks the camera is: x and y in the region's CRS (metres), and how
    far off that may be (one standard deviation, metres, in each of x and y)."""

    x: float
    y: float
    sigma_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.x) and math.isfinite(self.y)):
            raise FixError(f"a fix at ({self.x}, {self.y}) is no position; give finite metres")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise FixError(
                f"a fix's uncertainty of {self.sigma_m} m; give how far off it may be, in "
                "metres (above 0)"
            )


# how far from the training positions' mean a fix may lie, in their standard deviations
# (Mahalanobis, x and y): a uniform square region's corners are at sqrt(6) = 2.45
FIX_REACH = 2.75


@dataclass(frozen=True)
class Hypothesis:
    pose: Pose
    support: float  # the fraction of first hints whose refinement ended here
    iterations: float  # mean refinement iterations of those hints
    distance_m: float | None = None  # from the fix, where one was given
    weight: float | None = None  # the prior rule's: support times the fix's likelihood


@dataclass(frozen=True)
class Location:
    name: str
    pose: Pose  # the best-supported hypothesis; altitude for the caller's lens
    hypotheses: tuple[Hypothesis, ...]  # best first
    camera: Camera  # the training camera (its footprint is the ground the frame shows)
    corners: npt.NDArray[np.float64]  # (4, 2) ground corners, the heading edge first
    input_shape: tuple[int, int]  # (height, width) of the frame as given
    fix: Fix | None = None  # what the first hints and the choice were drawn around

    @property
    def heading_deg(self) -> float:
        """Compass heading in [0, 360): 0 is grid north, 90 east."""
        return math.degrees(self.pose.yaw) % 360.0


def _mean_pose(poses: npt.NDArray[np.float64]) -> Pose:
    yaw = math.atan2(float(np.sin(poses[:, 3]).mean()), float(np.cos(poses[:, 3]).mean()))
    x, y, alt = (float(v) for v in poses[:, :3].mean(axis=0))
    return Pose(x=x, y=y, altitude=max(alt, 1e-3), yaw=wrap_angle(yaw))


class Locator:
    """A checkpoint ready to localize frames; thread-safe (one frame at a time)."""

    def __init__(
        self, checkpoint: Path, device: str = "cpu", hints: int = 16, seed: int = 0
    ) -> None:
        if hints < 1:
            raise ValueError(f"hints must be at least 1, got {hints}")
        state = load_checkpoint(checkpoint)
        pose = (state.get("config") or {}).get("model", {}).get("pose", "aerial")
        if pose != "aerial":
            raise CheckpointError(
                f"{checkpoint}: a {pose} model (position and quaternion, trained on posed "
                "images) localizes no aerial frame; evaluate it with hinted-eval --dataset"
            )
        if not state.get("camera"):
            raise CheckpointError(
                f"{checkpoint}: this checkpoint does not record its training camera (it was "
                "written before checkpoints did, or trained on posed images with no camera: "
                "--init it from a run on generated crops); train again, or resume it for a step"
            )
        self.camera = Camera.model_validate(state["camera"])
        self.crs: str | None = state.get("crs")
        self.model: PoseNet
        self.model, cfg, self.step = model_from_checkpoint(checkpoint, device, state)
        self.kind = cfg.model.kind
        # the loss's learned uncertainties (log of the mean position and heading-vector
        # errors it trained to): what sets a check against the map's search window
        loss = state.get("loss") or {}
        self.s_x = float(loss["s_x"]) if "s_x" in loss else math.log(300.0)
        self.s_q = float(loss["s_q"]) if "s_q" in loss else math.log(0.5)
        self.refine_cfg = RefineConfig(
            tol=cfg.refine.tol, max_iter=cfg.refine.max_iter, start="normal"
        )
        self.hints = hints if self.model.cfg.hinted else 1
        self.device = device
        self.seed = seed
        self._lock = threading.Lock()

    def _positions(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The training positions' mean (2,) and covariance (2, 2), from the checkpoint's
        whitening."""
        w = self.model.whitening.on_cpu()
        return w.mean[:2], (w.w_inv @ w.w_inv.T)[:2, :2]

    def span(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """About where the training positions lie: x and y, each the mean +- sqrt(3) sd (a
        uniform spread's edges), from the checkpoint's whitening."""
        mean, cov = self._positions()
        half = [math.sqrt(3.0 * float(cov[i, i])) for i in range(2)]
        return (
            (float(mean[0]) - half[0], float(mean[0]) + half[0]),
            (float(mean[1]) - half[1], float(mean[1]) + half[1]),
        )

    def altitudes(self) -> tuple[float, float]:
        """About the training altitudes' range: the mean +- sqrt(3) sd (a uniform spread's
        edges), from the checkpoint's whitening, at least 1 m."""
        w = self.model.whitening.on_cpu()
        mean = float(w.mean[2])
        half = math.sqrt(3.0 * float((w.w_inv @ w.w_inv.T)[2, 2]))
        return max(1.0, mean - half), max(1.0, mean + half)

    def check_fix(self, fix: Fix) -> None:
        """``FixError`` where ``fix`` lies outside the region the model learned."""
        mean, cov = self._positions()
        d = torch.tensor([fix.x, fix.y], dtype=torch.float64) - mean
        reach = float(torch.sqrt(d @ torch.linalg.solve(cov, d)))
        if reach > FIX_REACH:
            (x0, x1), (y0, y1) = self.span()
            raise FixError(
                f"the fix ({fix.x:.0f}, {fix.y:.0f}) lies outside the region this model "
                f"learned (its training positions span about x {x0:.0f} to {x1:.0f}, y "
                f"{y0:.0f} to {y1:.0f}, in its CRS); give a fix in the region, in its CRS"
            )

    @torch.no_grad()
    def locate(
        self,
        image: npt.NDArray[np.uint8],
        name: str = "frame",
        hfov_deg: float | None = None,
        input_shape: tuple[int, int] | None = None,
        fix: Fix | None = None,
    ) -> Location:
        """The pose of one (H, W, 3) uint8 RGB frame; ``hfov_deg`` is its lens's field of view
        when it differs from the training camera's; ``input_shape`` the frame's own (height,
        width) where ``image`` was already fitted (``decode_frame``); ``fix`` where the
        caller thinks it is (the first hints drawn around it, the hypotheses weighed by it)."""
        if fix is not None:
            self.check_fix(fix)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ImageError(
                f"{name}: expected an (H, W, 3) uint8 RGB array, got {image.dtype} {image.shape}"
            )
        if hfov_deg is not None and not 1.0 <= hfov_deg <= 170.0:
            raise ValueError(f"{name}: a field of view of {hfov_deg} degrees; give 1 to 170")
        x = torch.from_numpy(fit_to_camera(image, self.camera))[None].to(self.device)
        with self._lock:
            emb = self.model.embed(x)
            n = self.hints
            gen = torch.Generator().manual_seed(self.seed)
            wc = self.model.whitening.on_cpu()
            h0 = first_hints(self.refine_cfg, wc, n, gen)
            if fix is not None:  # around the fix; altitude and heading as uninformed
                drawn = torch.from_numpy(wc.to_poses(h0))
                e = torch.randn(n, 2, generator=gen, dtype=torch.float64)
                drawn[:, 0] = fix.x + fix.sigma_m * e[:, 0]
                drawn[:, 1] = fix.y + fix.sigma_m * e[:, 1]
                h0 = wc.whiten(targets(drawn))
            r = refine(
                self.model,
                emb.expand(n, -1),
                h0.to(self.device),
                self.refine_cfg.tol,
                self.refine_cfg.max_iter,
            )
            poses = self.model.whitening.on_cpu().to_poses(r.final.cpu())
        iters = r.iterations.cpu().numpy().astype(float)
        groups = [g.numpy() for g in hypotheses(r.final.cpu()[:, None, :])[0]]
        scale = 1.0
        if hfov_deg is not None:  # the same ground footprint under the caller's lens
            scale = math.tan(math.radians(self.camera.hfov_deg) / 2) / math.tan(
                math.radians(hfov_deg) / 2
            )
        hyps = []
        groups = sorted(groups, key=lambda g: (-len(g), float(iters[g].mean())))
        weights: list[float | None] = [None] * len(groups)
        if fix is not None:  # support times the fix's likelihood (hinted-eval --choose prior)
            xy = torch.from_numpy(np.stack([poses[g, :2].mean(axis=0) for g in groups]))
            prior = Prior(torch.tensor([[fix.x, fix.y]], dtype=torch.float64), fix.sigma_m,
                          lambda m: m)  # fmt: skip
            support = torch.tensor([len(g) / n for g in groups], dtype=torch.float64)
            w = prior.weights(xy, support, 0).tolist()
            order = sorted(range(len(groups)), key=lambda i: -w[i])
            groups, weights = [groups[i] for i in order], [w[i] for i in order]
        for g, weight in zip(groups, weights, strict=True):
            p = _mean_pose(poses[g])
            distance = math.hypot(p.x - fix.x, p.y - fix.y) if fix is not None else None
            hyps.append(Hypothesis(p, len(g) / n, float(iters[g].mean()), distance, weight))
        best = hyps[0].pose
        corners = footprint_corners(best, self.camera)  # ground: the training camera's view
        scaled = tuple(
            Hypothesis(
                Pose(x=h.pose.x, y=h.pose.y, altitude=h.pose.altitude * scale, yaw=h.pose.yaw),
                h.support,
                h.iterations,
                h.distance_m,
                h.weight,
            )
            for h in hyps
        )
        shape = input_shape or (image.shape[0], image.shape[1])
        return Location(name, scaled[0].pose, scaled, self.camera, corners, shape, fix)
