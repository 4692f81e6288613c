"""``hinted-experiment verify``: an experiment's rows checked against the map, beside the
classic matcher, on the same samples, with each row's time per query on one core.

For an experiment folder (its ``config.yaml``, ``eval_set.npz`` and ``runs/``'s
checkpoints), on the test set (queries from the other date, the map the training date):

- each model's own answer (PoseNet2; a hinted model's best-supported hypothesis);
- ``+ refine``: a render-and-compare search from that answer (``trainer.infer.verify``);
- a hinted model ``+ verify``: the hypothesis whose rendered view matches the query best, and
  ``+ verify + refine``;
- the matcher (``generator.match.ncc``) over the whole map, on the first ``match_count``
  samples (it costs seconds a query), and every other row again on those same samples.

The score (``ncc``, ``gradient``, ``orientation``), the search's reach (its window in the
network's mean errors, ``REACHES``) and the calibration of "not found" are chosen on a tuning
set: ``tune`` samples drawn from the test dates by the render server's own
rule from a seed of their own (``TUNE_SEED_OFFSET`` past the config's ``eval_seed``), never
the test set's. Writes ``verify.md`` and ``verify_predictions.csv.gz`` (every answer, its
score and its hypotheses with their scores).
"""

from __future__ import annotations

import csv
import gzip
import json
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from protocols import Pose, Split
from trainer.errors import TrainerError

log = logging.getLogger("hinted.verify")

TUNE_SEED_OFFSET = 7_000_001
NEAR_M, FAR_M = 100.0, 1000.0
REACHES = (2.0, 4.0)  # the search windows tried on the tuning set, in the network's mean errors
PREDICTIONS = "verify_predictions.csv.gz"


@dataclass
class Answer:
    pose: Pose
    seconds: float
    score: float | None = None
    found: bool | None = None
    hypotheses: list[dict[str, float]] | None = None


def _stats(err: npt.NDArray[np.float64]) -> dict[str, float]:
    return {
        "median": float(np.median(err)),
        "mean": float(np.mean(err)),
        "p90": float(np.percentile(err, 90)),
        "near": float(np.mean(err <= NEAR_M)),
    }


def _poses(a: npt.NDArray[np.float64]) -> list[Pose]:
    return [Pose(x=float(p[0]), y=float(p[1]), altitude=float(p[2]), yaw=float(p[3])) for p in a]


def _err(answers: list[Answer], truth: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return np.array(
        [math.hypot(a.pose.x - t[0], a.pose.y - t[1]) for a, t in zip(answers, truth, strict=True)]
    )


def _checkpoints(out: Path) -> list[tuple[str, Path]]:
    found = sorted(out.glob("runs/seed-*/*/checkpoint.pt"))
    if not found:
        raise TrainerError(f"{out}: no runs/seed-*/MODEL/checkpoint.pt; run the models first")
    return [(f"{p.parent.parent.name}/{p.parent.name}", p) for p in found]


class Evaluation:
    """The map, the test and tuning sets of one experiment folder, and the rows' answers."""

    def __init__(self, out: Path, count: int, tune: int) -> None:
        from generator.loader import open_region
        from generator.serve.batches import BatchMaker, eval_seeds
        from generator.settings import load_settings
        from orchestration.experiment.config import load_config

        cfg = load_config(out / "config.yaml")
        if not (out / "eval_set.npz").is_file():
            raise TrainerError(f"{out}: no eval_set.npz; not a hinted-experiment --out folder")
        z = np.load(out / "eval_set.npz", allow_pickle=False)
        self.out, self.cfg = out, cfg
        self.images = np.asarray(z["images"][:count])
        self.truth = np.asarray(z["poses"][:count], np.float64)
        settings = load_settings(**cfg.generator)
        region = open_region(settings)
        maps = region.split(Split.train)
        if not maps:
            raise TrainerError(f"{out}: its region has no training scene to check answers on")
        self.map = maps[0]  # the date the models learned: the map a user holds
        self.render = replace(settings.render, augmentation=None)
        maker = BatchMaker(region, self.render, split=Split.test)
        cam = self.render.camera
        self.tune_images = np.empty((tune, cam.height, cam.width, 3), np.uint8)
        self.tune_seed = cfg.eval_seed + TUNE_SEED_OFFSET
        _, tp = maker.batch(
            eval_seeds(self.tune_seed, tune), self.tune_images, replica="verify-tuning",
            sequence=0, even=True,
        )  # fmt: skip
        self.tune_truth = np.asarray(tp, np.float64)


def _network(locator: Any, images: npt.NDArray[np.uint8]) -> tuple[list[Any], list[float]]:
    out, secs = [], []
    for img in images:
        t0 = time.perf_counter()
        out.append(locator.locate(img))
        secs.append(time.perf_counter() - t0)
    return out, secs


def _hyps(loc: Any, scores: tuple[float, ...] = ()) -> list[dict[str, float]]:
    return [
        {
            "x": h.pose.x,
            "y": h.pose.y,
            "altitude": h.pose.altitude,
            "yaw": h.pose.yaw,
            "support": h.support,
            **({"score": scores[i]} if i < len(scores) else {}),
        }
        for i, h in enumerate(loc.hypotheses)
    ]


def _checked(
    check: Any,
    locator: Any,
    images: npt.NDArray[np.uint8],
    locs: list[Any],
    secs: list[float],
    hinted: bool,
) -> tuple[list[Answer], list[Answer]]:
    """Each sample's answers after the map check: a hinted model's hypotheses verified (the
    chosen one as proposed, and where its search ended), or PoseNet2's answer refined (the
    answer itself, and refined)."""
    first, refined = [], []
    for img, loc, t in zip(images, locs, secs, strict=True):
        if hinted:
            c = check.verified(img, [h.pose for h in loc.hypotheses], locator.s_x, locator.s_q)
        else:
            c = check.refined(img, loc.pose, locator.s_x, locator.s_q)
        hyps = _hyps(loc, c.scores)
        first.append(Answer(c.start, t + c.seconds, c.score, c.found, hyps))
        refined.append(Answer(c.pose, t + c.seconds, c.score, c.found, hyps))
    return first, refined


def verify_folder(
    out: Path,
    count: int = 500,
    tune: int = 100,
    match_count: int = 40,
    hints: int = 16,
    scores: tuple[str, ...] | None = None,
) -> str:
    """The verification report of an experiment folder, as markdown (and its predictions
    written beside it)."""
    import cv2
    import torch

    from orchestration.mapcheck import MapCheck, write_calibration
    from trainer.infer.locate import Locator
    from trainer.infer.verify import SCORES, Calibration, Score

    # one core for every row, the matcher's OpenCV included: times compare side by side
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    ev = Evaluation(out, count, tune)
    scores = scores or SCORES
    unknown = [s for s in scores if s not in SCORES]
    if unknown:
        raise TrainerError(f"--scores {', '.join(unknown)}: choose from {', '.join(SCORES)}")
    check = MapCheck(ev.map, ev.render)
    rows: dict[str, list[Answer]] = {}
    chosen: dict[str, Any] = {}
    for name, ckpt in _checkpoints(out):
        locator = Locator(ckpt, hints=hints)
        hinted = locator.model.cfg.hinted
        label = f"{name} ({locator.kind})"
        locs, secs = _network(locator, ev.images)
        rows[label] = [
            Answer(loc.pose, t, hypotheses=_hyps(loc)) for loc, t in zip(locs, secs, strict=True)
        ]
        # the score and calibration, on the tuning set (never the test set)
        tl, ts = _network(locator, ev.tune_images)
        best: tuple[float, float, str, float] | None = None
        for sc in scores:
            for reach in REACHES:
                c = check.with_score(cast(Score, sc), reach=reach)
                tuned = _checked(c, locator, ev.tune_images, tl, ts, hinted)[1]
                e = _err(tuned, ev.tune_truth)
                key = (float(np.mean(e <= NEAR_M)), -float(np.median(e)), sc, reach)
                if best is None or key > best:
                    best = key
                    calib = Calibration.fit(np.array([a.score for a in tuned]), e, NEAR_M, FAR_M)
        assert best is not None
        score, reach = best[2], best[3]
        c = check.with_score(cast(Score, score), calib, reach)
        chosen[label] = {"score": score, "reach": reach, "calibration": calib, "tune_near": best[0]}
        # for hinted-locate: the score and "not found" threshold beside the checkpoint
        write_calibration(
            ckpt.parent, score, calib, f"{tune} test-date samples of seed {ev.tune_seed}", reach
        )
        first, refined = _checked(c, locator, ev.images, locs, secs, hinted)
        if hinted:
            rows[f"{label} + verify"] = first
            rows[f"{label} + verify + refine"] = refined
        else:
            rows[f"{label} + refine"] = refined
        log.info("verify: %s done", label)
    m = min(match_count, len(ev.images))
    matched = []
    for img in ev.images[:m]:
        r = check.matched(img)
        matched.append(Answer(r.pose, r.seconds, r.score))
    return _report(ev, rows, matched, chosen)


MATCHER = "matcher (NCC, 5 altitudes x 36 headings, whole map)"
META = "verify.json"


def _row(name: str, err: npt.NDArray[np.float64], seconds: npt.NDArray[np.float64]) -> str:
    s = _stats(err)
    ms = 1000 * float(np.mean(seconds))
    return (
        f"| {name} | {s['median']:,.0f} | {s['mean']:,.0f} | {s['p90']:,.0f} | "
        f"{100 * s['near']:.0f} % | {ms:,.1f} |"
    )


HEAD = [
    "| row | median (m) | mean (m) | 90th pct (m) | within 100 m | time per query (ms) |",
    "|---|---:|---:|---:|---:|---:|",
]


def _report(
    ev: Evaluation,
    rows: dict[str, list[Answer]],
    matched: list[Answer],
    chosen: dict[str, Any],
) -> str:
    """Write the predictions and what the tables need beside them, then the tables from
    those files alone (``render``: ``verify --table`` recomputes them the same way)."""
    _write_predictions(ev, rows, matched)
    meta = {
        "folder": ev.out.name, "map": ev.map.id, "count": len(ev.truth),
        "tune": len(ev.tune_truth), "tune_seed": ev.tune_seed, "matcher": len(matched),
        "rows": {
            name: {"score": c["score"], "reach": c["reach"],
                   "threshold": c["calibration"].threshold}
            for name, c in chosen.items()
        },
    }  # fmt: skip
    tmp = ev.out / (META + ".tmp")
    tmp.write_text(json.dumps(meta, indent=1) + "\n")
    tmp.replace(ev.out / META)
    return render(ev.out)


def render(out: Path) -> str:
    """``verify.md`` from a folder's ``verify_predictions.csv.gz`` and ``verify.json``."""
    try:
        meta = json.loads((out / META).read_text())
        with gzip.open(out / PREDICTIONS, "rt", newline="") as fh:
            found_rows = list(csv.DictReader(fh))
    except (OSError, ValueError) as e:
        raise TrainerError(
            f"{out}: no readable {META} and {PREDICTIONS} ({e}); run hinted-experiment verify"
        ) from None
    by: dict[str, list[dict[str, str]]] = {}
    for r in found_rows:
        by.setdefault(r["row"], []).append(r)

    def col(name: str, key: str, n: int | None = None) -> npt.NDArray[np.float64]:
        return np.array([float(r[key]) for r in by[name][:n]])

    m = int(meta["matcher"])
    names = [n for n in by if n != "matcher"]
    lines = [
        f"# {meta['folder']}: answers checked against the map",
        "",
        f"Queries: the test set's first {meta['count']} samples (`eval_set.npz`, the other "
        f"date); the map: scene `{meta['map']}` (the training date). Times are per query on one "
        "core (torch and OpenCV at one thread), measured in this run side by side; a row's time "
        "includes the network's answer. Score, reach and calibration chosen on a tuning set of "
        f"{meta['tune']} test-date samples drawn from seed {meta['tune_seed']} (not the test "
        "set's).",
        "",
    ]
    if m:
        lines += [f"## The first {m} samples, beside the matcher", "", *HEAD]
        lines.append(_row(MATCHER, col("matcher", "error_m"), col("matcher", "seconds")))
        for name in names:
            lines.append(_row(name, col(name, "error_m", m), col(name, "seconds", m)))
        lines.append("")
    lines += [f"## All {meta['count']} samples", "", *HEAD]
    for name in names:
        lines.append(_row(name, col(name, "error_m"), col(name, "seconds")))
    lines += [
        "",
        "## Not found: the calibrated score's threshold (set on the tuning set)",
        "",
        "Each checked row's answers flagged 'not found' (score below the threshold) among "
        "those more than 1 km off and those within 100 m, and the answers it keeps (found): "
        "how many, and how far off.",
        "",
        "| row | score | reach | threshold | flagged of > 1 km off | flagged of within 100 m "
        "| found | found: median (m) | mean (m) | 90th pct (m) | within 100 m |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in names:
        if by[name][0]["found"] == "":
            continue
        c = meta["rows"][name.split(" + ")[0]]
        err = col(name, "error_m")
        found = np.array([r["found"] == "1" for r in by[name]])
        far, near = err > FAR_M, err <= NEAR_M
        fl_far = (
            f"{100 * float(np.mean(~found[far])):.0f} % of {int(far.sum())}"
            if far.any()
            else "none"
        )
        fl_near = (
            f"{100 * float(np.mean(~found[near])):.0f} % of {int(near.sum())}"
            if near.any()
            else "none"
        )
        kept = (
            "{median:,.0f} | {mean:,.0f} | {p90:,.0f} | {near_pct:.0f} %".format(
                **_stats(err[found]), near_pct=100 * _stats(err[found])["near"]
            )
            if found.any()
            else "| | |"
        )
        lines.append(
            f"| {name} | {c['score']} | {c['reach']:g} | {c['threshold']:.3f} | {fl_far} | "
            f"{fl_near} | {100 * float(found.mean()):.0f} % | {kept} |"
        )
    return "\n".join(lines).rstrip() + "\n"


def _write_predictions(
    ev: Evaluation, rows: dict[str, list[Answer]], matched: list[Answer]
) -> None:
    path = ev.out / PREDICTIONS
    tmp = path.with_name(path.name + ".tmp")
    fields = ["row", "index", "true_x", "true_y", "true_altitude", "true_yaw", "pred_x", "pred_y",
              "pred_altitude", "pred_yaw", "error_m", "score", "found", "seconds", "hypotheses"]  # fmt: skip
    with gzip.open(tmp, "wt", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for name, ans in [*rows.items(), ("matcher", matched)]:
            for i, a in enumerate(ans):
                t = ev.truth[i]
                w.writerow({
                    "row": name, "index": i, "true_x": f"{t[0]:.2f}", "true_y": f"{t[1]:.2f}",
                    "true_altitude": f"{t[2]:.2f}", "true_yaw": f"{t[3]:.5f}",
                    "pred_x": f"{a.pose.x:.2f}", "pred_y": f"{a.pose.y:.2f}",
                    "pred_altitude": f"{a.pose.altitude:.2f}", "pred_yaw": f"{a.pose.yaw:.5f}",
                    "error_m": f"{math.hypot(a.pose.x - t[0], a.pose.y - t[1]):.2f}",
                    "score": "" if a.score is None else f"{a.score:.5f}",
                    "found": "" if a.found is None else int(a.found),
                    "seconds": f"{a.seconds:.6f}",
                    "hypotheses": json.dumps(a.hypotheses or []),
                })  # fmt: skip
    tmp.replace(path)
