"""``hinted-experiment``: the paper's aerial experiment, in miniature or at full scale.

  hinted-experiment run experiments/synthetic.yaml --out runs/exp-synthetic
  hinted-experiment sweep experiments/synthetic.yaml --out runs/sweep-synthetic
  hinted-experiment table runs/exp-synthetic            # recompute from the predictions
  hinted-experiment merge runs/all runs/seed-0 runs/seed-1  # one table from several runs

``run`` trains every model of the config (PoseNet2, Hinted Embedding, Hinted
Residual, the capacity control and any tuned rows) for the same number of steps
with the same seeds, each fed by the same local generators (restarted per seed,
so each seed has its own training stream), and evaluates each on one fixed set
of the region's test scenes: from an uninformed first hint (a unit normal draw,
refined until it converges) and from an informed one (a position fix with
``informed_sigma_m`` metres and ``informed_heading_deg`` degrees of error). It
writes ``config.yaml``, ``runs.json`` (steps, times), ``predictions.csv`` (every
sample's truth, prediction, errors and iterations), ``table.md``, the training
logs (median error against training steps) and plots. ``table`` recomputes the
tables from ``predictions.csv`` and ``runs.json`` alone. ``sweep`` trains one
model kind at each training-hint noise scale (and a mixture), the paper's
hint-scale figure. A rerun resumes from the checkpoints in ``--out``; a run
with other ``--seeds`` (or ``--models``) into the same ``--out`` adds them to the
results already there, and ``merge`` joins runs made in separate folders (or on
separate machines) into one table, after checking that they share the config and
the evaluation samples.

A model whose mean median lateral error is not below ``BEATS`` times the mean
pose's is marked "not trained" in the table rather than reported as a result.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gzip
import json
import logging
import math
import re
import socket
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocols import Split
from trainer.cli import spawn_generators, stop
from trainer.data import StreamSource, request_eval_set
from trainer.errors import TrainerError
from trainer.evaluate import EvalResult, errors, evaluate, plot, trivial_baseline
from trainer.hints import HintNoise, RefineConfig
from trainer.models import ModelConfig
from trainer.train import TrainConfig, Trainer

log = logging.getLogger("hinted.experiment")
BEATS = 0.75  # "clearly beats the mean pose": at most this fraction of its lateral error
TRIVIAL = "mean pose (trivial)"
FIX = "the position fix itself (no network)"
# (row set, first hint, scenes): the test scenes twice, and held-out poses of the training scenes,
# which tells "learned nothing" from "learned the training dates only"
STARTS = ("uninformed", "informed", "uninformed-train")
CSV_FIELDS = ["seed", "model", "start", "index", "scene", "x", "y", "altitude", "yaw",
              "pred_x", "pred_y", "pred_altitude", "pred_cos", "pred_sin",
              "lateral_m", "heading_deg", "altitude_m", "iterations"]  # fmt: skip


class ModelSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str = Field(description="the table row")
    kind: Literal["posenet2", "hinted_embedding", "hinted_residual", "posenet2_deep"]
    hint_sigma: tuple[float, float, float, float, float] = (0.2, 0.2, 0.2, 0.5, 0.5)
    hint_mixture: tuple[float, ...] | None = None
    lr: float | None = None


class ExperimentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    description: str = ""
    generator: dict[str, Any] = Field(
        default_factory=dict, description="hinted-generator settings (tiles, region, altitude...)"
    )
    generators: int = Field(2, ge=1)
    backbone: str = "small"
    pretrained: bool = False
    steps: int = Field(2000, ge=1)
    lr: float = 1e-4
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], min_length=1)
    eval_count: int = Field(500, ge=1)
    eval_seed: int = 12345
    eval_every: int = Field(500, ge=0, description="training steps between convergence evals")
    max_iter: int = Field(30, ge=1)
    tol: float = 1e-3
    informed_sigma_m: float = 300.0
    informed_heading_deg: float = 30.0
    device: str | None = None
    timeout_s: float = 600.0
    whitening_poses: int = Field(10_000, ge=1000)
    models: list[ModelSpec] = Field(min_length=1)
    sweep_kind: Literal["hinted_embedding", "hinted_residual"] = "hinted_residual"
    sweep_scales: list[float] = Field(default_factory=lambda: [0.05, 0.1, 0.2, 0.5, 1.0])
    sweep_mixture: tuple[float, ...] = (0.05, 0.2, 1.0)
    sweep_steps: int | None = None


def load_config(path: Path) -> ExperimentConfig:
    if not path.is_file():
        raise TrainerError(f"{path}: no such experiment config (see experiments/)")
    try:
        return ExperimentConfig.model_validate(yaml.safe_load(path.read_text()) or {})
    except (yaml.YAMLError, ValidationError) as e:
        raise TrainerError(f"{path}: not a valid experiment config:\n{e}") from None


def slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")


def generator_flags(settings: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for k, v in settings.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, list | tuple):
            out += [flag, *map(str, v)]
        elif isinstance(v, bool):
            out.append(flag if v else "--no-" + k.replace("_", "-"))
        else:
            out.append(f"{flag}={v}")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- running -------------------------------------------------------------------------------


class Runner:
    def __init__(self, cfg: ExperimentConfig, out: Path) -> None:
        self.cfg, self.out = cfg, out
        self.device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
        out.mkdir(parents=True, exist_ok=True)
        port = _free_port()
        self.stream, self.reply = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{_free_port()}"

    def eval_set(self, split: Split = Split.test) -> tuple[torch.Tensor, np.ndarray, list[str]]:
        """One fixed set of samples for every model and seed (cached in --out).

        On the training scenes the poses are drawn from another seed than any training
        sample's, so they are held out (poses of the training dates, not their images).
        """
        path = self.out / ("eval_set.npz" if split == Split.test else f"eval_set_{split.value}.npz")
        if path.exists():
            z = np.load(path)
            return torch.from_numpy(z["images"]), z["poses"], [str(s) for s in z["scenes"]]
        b = request_eval_set(
            self.reply,
            self.cfg.eval_seed,
            self.cfg.eval_count,
            timeout_s=self.cfg.timeout_s,
            split=split,
        )
        images, poses = np.array(b.images), np.array(b.poses)
        scenes = [s.scene_id for s in b.header.samples]
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, images=images, poses=poses, scenes=np.array(scenes))
        tmp.replace(path)
        return torch.from_numpy(images), poses, scenes

    def train(
        self, spec: ModelSpec, seed: int, steps: int, run_dir: Path, eval_set: Any, held_out: Any
    ) -> dict[str, Any]:
        cfg = TrainConfig(
            model=ModelConfig(
                kind=spec.kind, backbone=self.cfg.backbone, pretrained=self.cfg.pretrained
            ),
            steps=steps,
            lr=spec.lr or self.cfg.lr,
            seed=seed,
            hint_noise=HintNoise(spec.hint_sigma, spec.hint_mixture),
            eval_every=self.cfg.eval_every,
            whitening_poses=self.cfg.whitening_poses,
            checkpoint_every=max(1, min(1000, steps)),
            log_every=max(1, min(100, steps, self.cfg.eval_every or steps)),
            refine=RefineConfig(tol=self.cfg.tol, max_iter=self.cfg.max_iter),
        )
        source = StreamSource(self.stream, timeout_s=self.cfg.timeout_s)
        try:
            trainer = Trainer(
                cfg,
                source,
                run_dir,
                eval_set=eval_set,
                more_evals={"train": held_out},
                device=self.device,
            )
            before, t = trainer.step, time.perf_counter()
            trainer.train()
            wall = time.perf_counter() - t
        finally:
            source.close()
        stats_path = run_dir / "train_stats.json"
        old = json.loads(stats_path.read_text()) if stats_path.exists() else {"train_wall_s": 0.0}
        stats = {
            "steps": trainer.step,
            "train_wall_s": old["train_wall_s"] + (wall if trainer.step > before else 0.0),
            "convergence": read_convergence(run_dir / "train_log.csv"),
        }
        stats_path.write_text(json.dumps(stats))
        self.model = trainer.model
        return stats

    def refine_cfg(self, start: str) -> RefineConfig:
        return RefineConfig(
            tol=self.cfg.tol,
            max_iter=self.cfg.max_iter,
            start="informed" if start == "informed" else "normal",
            informed_sigma_m=self.cfg.informed_sigma_m,
            informed_heading_deg=self.cfg.informed_heading_deg,
        )

    def run(self, specs: list[ModelSpec], seeds: list[int], steps: int) -> dict[str, Any]:
        path = self.out / "config.yaml"
        cfg = self.cfg
        if path.is_file():  # results (and checkpoints) of another config must not mix in
            try:
                cfg = compatible_configs([(path, _read_config(path)), (Path("this run"), cfg)])
            except TrainerError as e:
                raise TrainerError(f"--out {self.out} holds results of other settings: {e}") from e
        write_config(path, cfg)
        # earlier seeds or models in this --out stay; read now, so that a broken folder fails
        # before the training rather than after it
        parts = []
        if (self.out / "runs.json").is_file():
            earlier = _with_curves(self.out, _read_runs(self.out))
            parts.append((self.out, read_csv(self.out / "predictions.csv"), earlier))
        runs: dict[str, Any] = {"models": [s.label for s in specs], "seeds": {}}
        rows: list[dict[str, Any]] = []
        flags = generator_flags(self.cfg.generator)
        for seed in seeds:
            procs = spawn_generators(
                self.cfg.generators, self.stream, self.reply, [*flags, f"--seed={seed}"]
            )
            try:
                images, poses, scenes = self.eval_set()
                held_out = self.eval_set(Split.train)
                per_seed: dict[str, Any] = {}
                for spec in specs:
                    run_dir = self.out / "runs" / f"seed-{seed}" / slug(spec.label)
                    print(
                        f"hinted-experiment: seed {seed}, {spec.label}: training {steps} steps",
                        file=sys.stderr,
                        flush=True,
                    )
                    stats = self.train(spec, seed, steps, run_dir, (images, poses), held_out[:2])
                    if spec is specs[0]:
                        trivial = trivial_baseline(self.model.whitening.cpu(), poses)
                        rows += self._rows(seed, TRIVIAL, "uninformed", trivial, scenes, None)
                        rows += self._rows(seed, TRIVIAL, "informed", trivial, scenes, None)
                        t_train = trivial_baseline(self.model.whitening.cpu(), held_out[1])
                        rows += self._rows(
                            seed, TRIVIAL, "uninformed-train", t_train, held_out[2], None
                        )
                    for start in STARTS:
                        imgs, ps, scn = (
                            held_out if start.endswith("-train") else (images, poses, scenes)
                        )
                        r = evaluate(
                            self.model,
                            imgs,
                            ps,
                            self.refine_cfg(start),
                            name=spec.label,
                            device=self.device,
                            seed=seed,
                        )
                        rows += self._rows(seed, spec.label, start, r, scn, r.iterations)
                        if start == "informed" and spec is specs[0]:  # what the hint alone gives
                            fix = dataclasses.replace(
                                r, predictions=r.first, errors=errors(r.first, r.truth)
                            )
                            rows += self._rows(seed, FIX, start, fix, scenes, None)
                        stats[f"eval_wall_s_{start}"] = r.wall_s
                        stats[f"per_iteration_{start}"] = r.per_iteration
                    per_seed[spec.label] = stats
                runs["seeds"][str(seed)] = per_seed
            finally:
                stop(procs)
        parts.append((self.out, rows, runs))
        rows, runs = merge_results(parts, [m.label for m in cfg.models], replace=True)
        write_results(self.out, cfg, rows, runs)
        return runs

    @staticmethod
    def _rows(
        seed: int,
        model: str,
        start: str,
        r: EvalResult,
        scenes: list[str],
        iters: np.ndarray | None,
    ) -> list[dict[str, Any]]:
        out = []
        for i in range(len(r.truth)):
            t, p = r.truth[i], r.predictions[i]
            out.append({
                "seed": seed, "model": model, "start": start, "index": i, "scene": scenes[i % len(scenes)],
                "x": t[0], "y": t[1], "altitude": t[2], "yaw": t[3],
                "pred_x": p[0], "pred_y": p[1], "pred_altitude": p[2], "pred_cos": p[3], "pred_sin": p[4],
                "lateral_m": r.errors["lateral_m"][i], "heading_deg": r.errors["heading_deg"][i],
                "altitude_m": r.errors["altitude_m"][i], "iterations": 0 if iters is None else int(iters[i]),
            })  # fmt: skip
        return out

    def sweep(self, seeds: list[int], steps: int) -> str:
        self.run(sweep_specs(self.cfg), seeds, steps)
        return (self.out / "table.md").read_text()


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


def read_convergence(log_path: Path) -> list[list[float]]:
    """[step, lateral, heading, altitude on the test scenes, then the same three on held-out
    poses of the training scenes (NaN where not logged)] at each convergence eval of a log."""
    if not log_path.is_file():
        return []
    cols = [f"eval_{k}" for k in KEYS] + [f"eval_train_{k}" for k in KEYS]
    with log_path.open(newline="") as fh:
        return [
            [float(r["step"]), *(float(r.get(c) or "nan") for c in cols)]
            for r in csv.DictReader(fh)
            if r.get("eval_lateral_m")
        ]


def _with_curves(folder: Path, runs: dict[str, Any]) -> dict[str, Any]:
    """Convergence curves into runs.json from the training logs of a run written before they
    were kept there (the logs stay behind in the source folder)."""
    for seed, per_model in runs["seeds"].items():
        for label, stats in per_model.items():
            if "convergence" not in stats:
                log_path = folder / "runs" / f"seed-{seed}" / slug(label) / "train_log.csv"
                if curve := read_convergence(log_path):
                    stats["convergence"] = curve
    return runs


# -- results: merging, writing -----------------------------------------------------------

# a config's fields that may differ between runs joined into one table
MAY_DIFFER = {"seeds", "models", "description"}


def write_config(path: Path, cfg: ExperimentConfig) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    tmp.replace(path)


def _read_config(path: Path) -> ExperimentConfig:
    try:
        return ExperimentConfig.model_validate(yaml.safe_load(path.read_text()))
    except (OSError, yaml.YAMLError, ValidationError) as e:
        raise TrainerError(f"{path}: not a readable experiment config ({e})") from e


def _read_runs(folder: Path) -> dict[str, Any]:
    path = folder / "runs.json"
    try:
        runs = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise TrainerError(f"{path}: not readable ({e}); run hinted-experiment run first") from e
    if not isinstance(runs, dict) or not {"models", "seeds"} <= runs.keys():
        raise TrainerError(f"{path}: not a hinted-experiment runs.json (no models and seeds)")
    return runs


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


def _truth(r: dict[str, Any]) -> tuple[Any, ...]:
    return (*(float(r[k]) for k in ("x", "y", "altitude", "yaw")), str(r["scene"]))


def merge_results(
    parts: list[tuple[Path, list[dict[str, Any]], dict[str, Any]]],
    order: list[str],
    *,
    replace: bool,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Join the rows and runs of several runs (``(where, rows, runs)``, earliest first).

    Every part must have evaluated the same samples (the same truth at each row index of
    each row set), or the medians would not be comparable. A (seed, model) in several
    parts: with ``replace``, the later part's evaluation wins (a rerun into the same
    folder); without, it is an error for a trained model, and the first part's mean pose
    and fix rows are kept (they differ only by each run's whitening sample).
    """
    truth: dict[tuple[str, int], tuple[Any, ...]] = {}
    owner: dict[tuple[str, str], int] = {}
    for i, (where, rows, _) in enumerate(parts):
        for r in rows:
            key = (str(r["start"]), int(r["index"]))
            t = _truth(r)
            ref = truth.setdefault(key, t)
            if ref[4] != t[4] or not np.allclose(ref[:4], t[:4], rtol=1e-9, atol=1e-6):
                raise TrainerError(
                    f"{where}: its {key[0]} sample {key[1]} is not the one the other runs "
                    "evaluated (another eval_seed, eval_count or scene set?): runs on different "
                    "samples cannot share one table"
                )
        for seed_model in {(str(r["seed"]), str(r["model"])) for r in rows}:
            if seed_model in owner and not replace:
                if seed_model[1] in (TRIVIAL, FIX):
                    continue
                raise TrainerError(
                    f"{where}: seed {seed_model[0]} of {seed_model[1]!r} is also in "
                    f"{parts[owner[seed_model]][0]}; keep one of the two runs"
                )
            owner[seed_model] = i
    merged = [
        r for i, (_, rows, _) in enumerate(parts) for r in rows
        if owner[(str(r["seed"]), str(r["model"]))] == i
    ]  # fmt: skip
    seeds: dict[str, dict[str, Any]] = {}
    labels: list[str] = []
    for _, _, runs in parts:
        labels += [m for m in runs["models"] if m not in labels]
        for seed, per_model in runs["seeds"].items():
            for model, stats in per_model.items():
                if replace or model not in seeds.get(seed, {}):
                    seeds.setdefault(seed, {})[model] = stats
    labels.sort(key=lambda m: order.index(m) if m in order else len(order))
    merged.sort(key=lambda r: (int(r["seed"]), str(r["start"]), int(r["index"])))
    return merged, {
        "models": labels,
        "seeds": dict(sorted(seeds.items(), key=lambda kv: int(kv[0]))),
    }


def write_results(
    out: Path, cfg: ExperimentConfig, rows: list[dict[str, Any]], runs: dict[str, Any]
) -> str:
    """predictions, runs.json, table.md (rendered from what was written) and the plots."""
    gz = out / "predictions.csv.gz"
    plain = out / "predictions.csv"
    # keep the folder's format: gzip where the predictions were committed compressed
    path = gz if gz.is_file() and not plain.is_file() else plain
    write_csv(path, rows)
    (gz if path == plain else plain).unlink(missing_ok=True)
    tmp = out / "runs.json.tmp"
    tmp.write_text(json.dumps(runs, indent=1))
    tmp.replace(out / "runs.json")
    text = recompute(out)
    (out / "table.md").write_text(text)
    print(text)
    draw_plots(out, cfg, rows, runs)
    return text


def results_from_rows(
    rows: list[dict[str, Any]], runs: dict[str, Any], start: str = "uninformed"
) -> tuple[list[EvalResult], list[str], str]:
    """The EvalResults of the lowest seed (the plots' seed), rebuilt from the predictions."""
    rows = [r for r in rows if r["start"] == start]
    if not rows:
        return [], [], ""
    seed = min({str(r["seed"]) for r in rows}, key=int)
    by_model: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if str(r["seed"]) == seed:
            by_model[str(r["model"])].append(r)
    results, scenes = [], []
    for model in [TRIVIAL, *runs["models"]]:
        group = sorted(by_model.get(model, []), key=lambda r: int(r["index"]))
        if not group:
            continue

        def col(*keys: str, group: list[dict[str, Any]] = group) -> np.ndarray:
            return np.array([[float(r[k]) for k in keys] for r in group])

        e = {k: col(k)[:, 0] for k in KEYS}
        median = {k: float(np.median(v)) for k, v in e.items()}
        stats = runs["seeds"].get(seed, {}).get(model, {})
        iters = col("iterations")[:, 0].astype(np.int64)
        results.append(
            EvalResult(
                model,
                median,
                stats.get(f"per_iteration_{start}") or [median],
                float(iters.mean()),
                float(stats.get(f"eval_wall_s_{start}", 0.0)),
                col("pred_x", "pred_y", "pred_altitude", "pred_cos", "pred_sin"),
                col("x", "y", "altitude", "yaw"),
                e,
                iters,
            )
        )
        scenes = [str(r["scene"]) for r in group]
    return results, scenes, seed


def draw_plots(
    out: Path, cfg: ExperimentConfig, rows: list[dict[str, Any]], runs: dict[str, Any]
) -> None:
    """Every plot, from the written results alone (so a merged folder gets them too)."""
    results, scenes, seed = results_from_rows(rows, runs)
    try:
        if results:
            plot(results, out)
        plot_convergence(out, runs)
        sweep = sweep_specs(cfg)
        if [s.label for s in sweep] == runs["models"]:
            plot_sweep(out, cfg.sweep_scales, sweep, summarize(rows, runs))
        if results:
            draw_footprints(cfg, results, scenes, out / "footprints.jpg", title=f"seed {seed}")
    except Exception as e:  # a plot must not lose the results written above
        log.warning("a plot was skipped: %s: %s", type(e).__name__, e)


# -- tables -------------------------------------------------------------------------------


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """The per-sample predictions, gzipped when ``path`` ends in ``.gz``; atomically."""
    tmp = path.with_name(path.name + ".tmp")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(tmp, "wt", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow(
                {
                    k: (repr(float(v)) if isinstance(v, float | np.floating) else v)
                    for k, v in r.items()
                }
            )
    tmp.replace(path)


def read_csv(path: Path) -> list[dict[str, Any]]:
    """The predictions, from ``predictions.csv`` or a gzipped ``predictions.csv.gz`` beside it."""
    gz = path.with_name(path.name + ".gz")
    if not path.is_file() and gz.is_file():
        with gzip.open(gz, "rt", newline="") as fh:
            return list(csv.DictReader(fh))
    if not path.is_file():
        raise TrainerError(f"{path}: no predictions; run hinted-experiment run first")
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


KEYS = ("lateral_m", "heading_deg", "altitude_m")


def summarize(rows: list[dict[str, Any]], runs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per (start, model): medians per seed, their mean and spread, iterations, steps, times."""
    groups: dict[tuple[str, str, str], dict[str, list[float]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        g = groups[(str(r["start"]), str(r["model"]), str(r["seed"]))]
        for k in (*KEYS, "iterations"):
            g[k].append(float(r[k]))
    out: dict[str, dict[str, Any]] = {}
    for (start, model, seed), g in groups.items():
        s = out.setdefault(f"{start}|{model}", {"start": start, "model": model, "seeds": {}})
        s["seeds"][seed] = {k: float(np.median(g[k])) for k in KEYS} | {
            "iterations": float(np.mean(g["iterations"]))
        }
    for s in out.values():
        per = list(s["seeds"].values())
        for k in (*KEYS, "iterations"):
            vals = np.array([p[k] for p in per])
            s[k] = float(vals.mean())
            s[k + "_sd"] = float(vals.std(ddof=1)) if len(vals) > 1 else 0.0
        stats = [
            runs["seeds"][seed].get(s["model"], {}) for seed in s["seeds"] if seed in runs["seeds"]
        ]
        trained = bool(stats) and s["model"] not in (TRIVIAL, FIX)
        s["steps"] = int(np.mean([st["steps"] for st in stats])) if trained else 0
        s["train_wall_s"] = float(np.mean([st["train_wall_s"] for st in stats])) if trained else 0.0
    return out


def _pm(mean: float, sd: float, digits: int) -> str:
    return f"{mean:,.{digits}f} ± {sd:,.{digits}f}"


def render_tables(summary: dict[str, dict[str, Any]], runs: dict[str, Any]) -> str:
    order = [TRIVIAL, FIX, *runs["models"]]
    seeds = sorted(runs["seeds"], key=int)
    parts = []
    for start in STARTS:
        if not any(v["start"] == start for v in summary.values()):
            continue  # a run from before this row set existed
        trivial = summary.get(f"{start}|{TRIVIAL}")
        fix = summary.get(f"{start}|{FIX}")
        title = {
            "uninformed": "Test scenes, uninformed first hint (a unit normal draw), refined until it converges",
            "informed": "Test scenes, informed first hint (a noisy position fix), refined until it converges",
            "uninformed-train": "Training scenes (held-out poses of the training dates), uninformed first hint",
        }[start]
        lines = [
            f"### {title}",
            "",
            f"Mean ± standard deviation over {len(seeds)} seed(s) ({', '.join(seeds)}) of each seed's median error.",
            "",
            "| model | lateral (m) | heading (°) | altitude (m) | refinement iterations | training steps | training time (s) | note |",
            "|---|---:|---:|---:|---:|---:|---:|---|",
        ]
        for model in order:
            s = summary.get(f"{start}|{model}")
            if s is None:
                continue
            note = ""
            if model == TRIVIAL:
                note = (
                    "the mean pose, not the fix"
                    if start == "informed"
                    else "always the mean training pose"
                )
            elif model == FIX:
                note = "the first hint alone: a network must beat it to add to the fix"
            elif trivial is not None and s["lateral_m"] > BEATS * trivial["lateral_m"]:
                note = "**not trained**: does not clearly beat the mean pose"
            elif fix is not None and s["lateral_m"] >= fix["lateral_m"]:
                note = "does not improve on the fix"
            if len(s["seeds"]) < len(seeds):  # a model run for only some of the seeds
                have = ", ".join(sorted(s["seeds"], key=int))
                note = "; ".join(x for x in (note, f"seed(s) {have} only") if x)
            lines.append(
                f"| {model} | {_pm(s['lateral_m'], s['lateral_m_sd'], 0)} | {_pm(s['heading_deg'], s['heading_deg_sd'], 1)} "
                f"| {_pm(s['altitude_m'], s['altitude_m_sd'], 0)} | {s['iterations']:.1f} | {s['steps']:,} "
                f"| {s['train_wall_s']:,.0f} | {note} |"
            )
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def recompute(out: Path) -> str:
    runs_path = out / "runs.json"
    if not runs_path.is_file():
        raise TrainerError(f"{runs_path}: missing; run hinted-experiment run first")
    runs = json.loads(runs_path.read_text())
    return render_tables(summarize(read_csv(out / "predictions.csv"), runs), runs)


# -- plots -------------------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    # JPEG for the scene photographs (a fifth of the PNG), PNG for line plots
    fig.savefig(path, dpi=110, **({"pil_kwargs": {"quality": 85}} if path.suffix == ".jpg" else {}))
    _plt().close(fig)
    return path


def plot_convergence(out: Path, runs: dict[str, Any]) -> Path | None:
    """Median lateral and heading error against training steps (the paper's convergence
    figure): on the test scenes, and below on held-out poses of the training scenes where
    the logs have them; averaged over the seeds that have the curve in runs.json."""
    # the convergence columns: (lateral, heading) on the test scenes, then on the training ones
    sets = {"test scenes": (1, 2), "training scenes, held-out poses": (4, 5)}
    curves: dict[str, dict[int, list[list[float]]]] = {}
    for label in runs["models"]:
        for per_model in runs["seeds"].values():
            for p in per_model.get(label, {}).get(
                "convergence", []
            ):  # curves kept before the training-scene columns have 4 values
                p = [*p, *[math.nan] * (7 - len(p))]
                curves.setdefault(label, defaultdict(list))[int(p[0])].append(p)
    shown = [
        (name, cols)
        for name, cols in sets.items()
        if any(not math.isnan(p[cols[0]]) for c in curves.values() for ps in c.values() for p in ps)
    ]
    if not shown:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(shown), 2, figsize=(10, 3.4 * len(shown)), squeeze=False)
    for row, (name, cols) in zip(axes, shown, strict=True):
        for i, label in enumerate(runs["models"]):
            by_step = curves.get(label, {})
            steps = [s for s in sorted(by_step) if not math.isnan(by_step[s][0][cols[0]])]
            for ax, c in zip(row, cols, strict=True):
                ys = [np.nanmean([p[c] for p in by_step[s]]) for s in steps]
                ax.plot(steps, ys, marker=".", color=f"C{i % 10}", label=label)
        row[0].set_ylabel(f"median lateral error (m)\n{name}")
        row[1].set_ylabel(f"median heading error (°)\n{name}")
        for ax in row:
            ax.set_xlabel("training step")
        row[0].set_yscale("log")
    axes[0][0].legend(fontsize=7)
    return _save(fig, out / "convergence.png")


def plot_sweep(
    out: Path, scales: list[float], specs: list[ModelSpec], summary: dict[str, dict[str, Any]]
) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, k, unit in zip(axes, KEYS, ("m", "°", "m"), strict=True):
        ys = [summary[f"uninformed|{s.label}"][k] for s in specs[: len(scales)]]
        ax.plot(scales, ys, marker="o", label="single scale")
        mix = summary.get(f"uninformed|{specs[-1].label}")
        if mix is not None:
            ax.axhline(mix[k], color="C1", ls="--", label="mixture")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training hint noise scale (whitened units)")
        ax.set_ylabel(f"median {k.split('_')[0]} error ({unit})")
    axes[0].legend(fontsize=7)
    return _save(fig, out / "hint_scale.png")


def draw_footprints(
    cfg: ExperimentConfig,
    results: list[EvalResult],
    scenes: list[str],
    path: Path,
    n: int = 4,
    title: str = "",
) -> Path:
    from generator.camera import footprint_corners
    from generator.cli import open_region
    from generator.settings import load_settings
    from protocols import Pose

    settings = load_settings(**cfg.generator)
    region = open_region(settings)
    counts: dict[str, int] = defaultdict(int)
    for s in scenes:
        counts[s] += 1
    scene_id = max(counts, key=lambda k: counts[k])
    scene = region.scene(scene_id)
    d = scene.descriptor
    level = np.asarray(
        scene.levels[
            min(len(scene.levels) - 1, max(0, int(math.log2(max(d.width, d.height) / 512))))
        ]
    )
    idx = [i for i, s in enumerate(scenes) if s == scene_id][:n]
    models = [r for r in results if r.name != TRIVIAL]
    plt = _plt()
    fig, axes = plt.subplots(1, len(models), figsize=(4.2 * len(models), 4.4), squeeze=False)
    extent = (d.bounds.left, d.bounds.right, d.bounds.bottom, d.bounds.top)
    for ax, r in zip(axes[0], models, strict=True):
        ax.imshow(level, extent=extent)
        for i in idx:
            t, p = r.truth[i], r.predictions[i]
            true = footprint_corners(Pose(x=t[0], y=t[1], altitude=t[2], yaw=t[3]), settings.camera)
            yaw = math.atan2(p[4], p[3])
            pred = footprint_corners(
                Pose(x=p[0], y=p[1], altitude=max(1.0, p[2]), yaw=yaw), settings.camera
            )
            for poly, color in ((true, "lime"), (pred, "red")):
                ring = np.vstack([poly, poly[:1]])
                ax.plot(ring[:, 0], ring[:, 1], color=color, lw=1.2)
                ax.plot(poly[:2, 0], poly[:2, 1], color=color, lw=2.5)  # the heading edge
        ax.set_title(f"{r.name}, {title}\n(green: truth, red: prediction)", fontsize=8)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.tick_params(labelsize=6)
    return _save(fig, path)


# -- the command --------------------------------------------------------------------------


def merge(out: Path, sources: list[Path]) -> str:
    """Join several runs' results into ``out`` (its own results, if any, first)."""
    if not sources:
        raise TrainerError("merge: name the --out folders to join after the folder to write")
    folders = ([out] if (out / "runs.json").is_file() else []) + sources
    for f in folders:
        if not (f / "config.yaml").is_file() or not (f / "runs.json").is_file():
            raise TrainerError(f"{f}: no config.yaml and runs.json; not a hinted-experiment --out")
    cfg = compatible_configs([(f, _read_config(f / "config.yaml")) for f in folders])
    parts = [(f, read_csv(f / "predictions.csv"), _with_curves(f, _read_runs(f))) for f in folders]
    rows, runs = merge_results(parts, [m.label for m in cfg.models], replace=False)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out / "config.yaml", cfg)
    return write_results(out, cfg, rows, runs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="hinted-experiment",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", choices=["run", "sweep", "table", "merge"])
    p.add_argument(
        "target",
        type=Path,
        help="run, sweep: a config (experiments/*.yaml); table: an --out folder; "
        "merge: the folder to write (existing results there are kept)",
    )
    p.add_argument("sources", type=Path, nargs="*", help="merge: the --out folders to join")
    p.add_argument("--out", type=Path, default=None, help="default: runs/<config name>[-sweep]")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="override the config's seeds")
    p.add_argument("--models", default=None, help="comma-separated labels to run (default: all)")
    p.add_argument("--steps", type=int, default=None, help="override the training steps per model")
    p.add_argument("--check", action="store_true", help="table: fail unless table.md matches")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.command == "table":
            text = recompute(args.target)
            print(text)
            if args.check and (args.target / "table.md").read_text() != text:
                print(
                    "hinted-experiment: table.md differs from the recomputed table", file=sys.stderr
                )
                return 1
            return 0
        if args.command == "merge":
            merge(args.target, args.sources)
            return 0
        if args.sources:
            p.error(f"{args.command} takes one target; extra arguments: {args.sources}")
        cfg = load_config(args.target)
        seeds = args.seeds if args.seeds is not None else cfg.seeds
        if args.steps is not None:  # config.yaml records the budget the models trained for
            if args.steps < 1:
                raise TrainerError(f"--steps {args.steps}: train for at least one step")
            key = "sweep_steps" if args.command == "sweep" else "steps"
            cfg = cfg.model_copy(update={key: args.steps})
        if args.command == "sweep":
            out = args.out or Path("runs") / f"{cfg.name}-sweep"
            Runner(cfg, out).sweep(seeds, cfg.sweep_steps or cfg.steps)
            return 0
        specs = cfg.models
        if args.models:
            wanted = [m.strip() for m in args.models.split(",")]
            unknown = [w for w in wanted if w not in {s.label for s in specs}]
            if unknown:
                raise TrainerError(
                    f"--models: no model labelled {unknown} in {args.target}; labels: {[s.label for s in specs]}"
                )
            specs = [s for s in specs if s.label in wanted]
        out = args.out or Path("runs") / cfg.name
        Runner(cfg, out).run(specs, seeds, cfg.steps)
        return 0
    except TrainerError as e:
        print(f"hinted-experiment: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
