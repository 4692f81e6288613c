"""A located frame checked against the map, in process: the network's hypotheses
(``trainer.infer.locate``), the generator's renderer, the comparison
(``trainer.infer.verify``), and the classic matcher beside them (``generator.match.ncc``).

``MapCheck`` holds the map (the scene the model was trained on) and answers three ways:

- ``network``: the network's own answer (the best-supported hypothesis);
- ``verify``: the hypothesis whose rendered view matches the frame best, then a local
  render-and-compare search from it (``refine``, on by default), in a window the network's
  learned uncertainty sets; its score, calibrated, says whether to trust it;
- ``match``: the matcher over the whole map (or a fix's window), no network.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import numpy.typing as npt

from generator.match.ncc import NCCMatcher
from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.render.rungs import prepare_rungs
from generator.scenes.cache import PreparedScene
from orchestration.answers import answer
from orchestration.errors import OrchestrationError
from protocols import Camera, Pose, footprint_corners
from trainer.infer.locate import Fix, Location, Locator
from trainer.infer.verify import (
    SCORES,
    Calibration,
    Score,
    Search,
    footprint_m,
    refine_pose,
    verify,
)

Method = Literal["network", "verify", "match"]


@dataclass(frozen=True)
class Checked:
    """One frame's answer by one method, with what it cost."""

    pose: Pose
    start: Pose  # what the check began from: the chosen hypothesis as the network proposed it
    score: float | None  # the view's similarity to the frame (None: the network alone)
    confidence: float | None  # the calibrated score: P(within the calibration's near_m)
    found: bool | None  # the score at or above the calibration's threshold
    hypothesis: int | None  # which of the network's hypotheses verification kept
    scores: tuple[float, ...]  # each hypothesis's score, in the network's order
    renders: int  # views drawn
    seconds: float  # the method's own time (the network's answer not counted for verify)


class MapCheck:
    """The map of one scene, ready to check answers against; ``render`` is the generator's
    context the model was trained with (its camera, altitudes and filter)."""

    def __init__(
        self,
        scene: PreparedScene,
        render: RenderContext,
        score: Score = "gradient",
        calibration: Calibration | None = None,
        refine: bool = True,
        search: Search | None = None,
        reach: float = 2.0,
    ) -> None:
        self.scene, self.camera = scene, render.camera
        prepare_rungs(scene, render)  # the ladder's rungs for these altitudes, built once
        self.renderer = Renderer(scene, render)
        self.altitude_range = render.altitude_range
        self.score: Score = score
        self.calibration = calibration
        self.refine = refine
        self.search = search
        self.reach = reach  # the search window, in the network's mean errors (Search.of_model)
        self._matcher: NCCMatcher | None = None

    def with_score(
        self, score: Score, calibration: Calibration | None = None, reach: float | None = None
    ) -> MapCheck:
        """The same map (one renderer, one matcher) under another score, calibration and
        reach (the search window in the network's mean errors)."""
        c = copy.copy(self)
        c.score, c.calibration = score, calibration
        c.reach = self.reach if reach is None else reach
        return c

    @property
    def matcher(self) -> NCCMatcher:
        """The classic matcher over this map (its turned canvases made on first use)."""
        if self._matcher is None:
            self._matcher = NCCMatcher(self.scene, self.camera, self.altitude_range)
        return self._matcher

    def _calibrated(self, score: float) -> tuple[float | None, bool | None]:
        if self.calibration is None:
            return None, None
        return float(self.calibration.confidence(score)), bool(self.calibration.found(score))

    def window(self, s_x: float, s_q: float, pose: Pose) -> Search:
        """The refinement's search window: this check's own, or the network's uncertainty's."""
        if self.search is not None:
            return self.search
        return Search.of_model(
            s_x, s_q, footprint_m(self.camera, pose.altitude), wide=True, reach=self.reach
        )

    def verified(
        self,
        image: npt.NDArray[np.uint8],
        candidates: list[Pose],
        s_x: float,
        s_q: float,
        refine: bool | None = None,
    ) -> Checked:
        """The best of ``candidates`` against ``image`` (the camera's own pixels), each
        searched in the window of the network's uncertainty; where ``refine`` (default: the
        check's) the answer is where the winner's search ended, else the winner as proposed."""
        t0 = time.perf_counter()
        windows = [self.window(s_x, s_q, c) for c in candidates]
        best = verify(
            image, candidates, self.renderer.draw, self.camera, windows, self.score,
            self.renderer.draw_wide,
        )  # fmt: skip
        refine = self.refine if refine is None else refine
        pose = best.pose if refine else best.start
        confidence, found = self._calibrated(best.score)
        return Checked(
            pose, best.start, best.score, confidence, found, best.index, best.scores,
            best.renders, time.perf_counter() - t0,
        )  # fmt: skip

    def refined(self, image: npt.NDArray[np.uint8], start: Pose, s_x: float, s_q: float) -> Checked:
        """A render-and-compare search from one answer (PoseNet2's: ``+ refine``)."""
        t0 = time.perf_counter()
        r = refine_pose(
            image, start, self.renderer.draw, self.camera, self.window(s_x, s_q, start),
            self.score, self.renderer.draw_wide,
        )  # fmt: skip
        confidence, found = self._calibrated(r.score)
        return Checked(
            r.pose, start, r.score, confidence, found, 0, (r.score,), r.renders,
            time.perf_counter() - t0,
        )  # fmt: skip

    def located(
        self,
        image: npt.NDArray[np.uint8],
        location: Location,
        s_x: float,
        s_q: float,
        hfov_deg: float | None = None,
    ) -> Checked:
        """``verified`` over every hypothesis of a ``Locator``'s answer; ``image`` is the frame
        fitted to the training camera, ``hfov_deg`` its own lens where the answer's
        altitudes were given for it (the check's pose is then for that lens too)."""
        scale = lens_scale(self.camera, hfov_deg)
        candidates = [
            Pose(x=h.pose.x, y=h.pose.y, altitude=h.pose.altitude / scale, yaw=h.pose.yaw)
            for h in location.hypotheses
        ]
        c = self.verified(image, candidates, s_x, s_q)
        p = c.pose
        return replace(c, pose=Pose(x=p.x, y=p.y, altitude=p.altitude * scale, yaw=p.yaw))

    def matched(self, image: npt.NDArray[np.uint8], fix: Fix | None = None) -> Checked:
        """The matcher's answer: over the whole map, or within three of the fix's standard
        deviations of it."""
        t0 = time.perf_counter()
        near = None if fix is None else (fix.x, fix.y, 3.0 * fix.sigma_m)
        m = self.matcher.match(image, near)
        confidence, found = None, None
        return Checked(
            m.pose, m.pose, m.score, confidence, found, None, (), m.templates,
            time.perf_counter() - t0,
        )  # fmt: skip


CALIBRATION = "calibration.json"
"""Beside a checkpoint: the score and calibration ``hinted-experiment verify`` chose for it on
its tuning set, which ``hinted-locate`` then uses."""


def write_calibration(
    checkpoint_dir: Path, score: str, c: Calibration, tuned_on: str, reach: float = 2.0
) -> None:
    """``calibration.json`` beside a checkpoint, written whole (a temporary file renamed)."""
    doc = {"score": score, "a": c.a, "b": c.b, "threshold": c.threshold, "near_m": c.near_m,
           "reach": reach, "tuned_on": tuned_on}  # fmt: skip
    path = checkpoint_dir / CALIBRATION
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(path)


def read_calibration(checkpoint: Path) -> tuple[Score, Calibration, float] | None:
    """The score, calibration and reach beside ``checkpoint`` (None where there is none); a
    damaged file is an ``OrchestrationError`` naming it."""
    path = checkpoint.parent / CALIBRATION
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        score = doc["score"]
        c = Calibration(float(doc["a"]), float(doc["b"]), float(doc["threshold"]),
                        float(doc.get("near_m", 100.0)))  # fmt: skip
        reach = float(doc.get("reach", 2.0))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise OrchestrationError(
            f"{path}: not a readable calibration ({type(e).__name__}: {e}); run hinted-experiment "
            "verify again, or remove it to check answers uncalibrated"
        ) from None
    if (
        score not in SCORES
        or not all(map(math.isfinite, (c.a, c.b, c.threshold, reach)))
        or reach <= 0
    ):
        raise OrchestrationError(
            f"{path}: a score of {score!r} or a non-finite calibration; run hinted-experiment "
            "verify again, or remove it"
        )
    return cast(Score, score), c, reach


def lens_scale(camera: Camera, hfov_deg: float | None) -> float:
    """How much higher a camera of ``hfov_deg`` flies than ``camera`` to see the same ground
    (``trainer.infer.locate``'s rule)."""
    if hfov_deg is None:
        return 1.0
    return math.tan(math.radians(camera.hfov_deg) / 2) / math.tan(math.radians(hfov_deg) / 2)


def checked_answer(
    check: MapCheck,
    locator: Locator,
    image: npt.NDArray[np.uint8],
    loc: Location,
    crs: str | None,
    method: Method,
    hfov_deg: float | None = None,
) -> dict[str, Any]:
    """The JSON of a located frame checked against the map (``answers.answer``'s, its pose
    the check's, with a ``check`` member: the method, the score, the confidence and whether
    it was found, and each hypothesis's score)."""
    if method == "match":
        c = check.matched(image, loc.fix)
        scale = lens_scale(check.camera, hfov_deg)
        p = c.pose
        c = replace(c, pose=Pose(x=p.x, y=p.y, altitude=p.altitude * scale, yaw=p.yaw))
    else:
        c = check.located(image, loc, locator.s_x, locator.s_q, hfov_deg)
    fitted = Pose(
        x=c.pose.x,
        y=c.pose.y,
        altitude=c.pose.altitude / lens_scale(check.camera, hfov_deg),
        yaw=c.pose.yaw,
    )
    moved = replace(loc, pose=c.pose, corners=footprint_corners(fitted, loc.camera))
    out = answer(moved, crs)
    for h, s in zip(out["hypotheses"], c.scores, strict=False):
        h["score"] = round(s, 4) if math.isfinite(s) else None
    doc: dict[str, Any] = {"method": method, "score": round(float(c.score or 0.0), 4),
                           "renders": c.renders, "seconds": round(c.seconds, 4)}  # fmt: skip
    if c.hypothesis is not None:
        doc["hypothesis"] = c.hypothesis + 1
    if c.confidence is not None:
        doc["confidence"] = round(c.confidence, 4)
        doc["found"] = bool(c.found)
        assert check.calibration is not None
        doc["threshold"] = round(check.calibration.threshold, 4)
    else:
        doc["found"] = None  # no calibration beside the checkpoint: the score alone
    out["check"] = doc
    return out
