"""Running the experiment: local generators per seed (or a posed-image dataset), every model
trained and evaluated on the same fixed samples, the results joined with what the --out
already holds."""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orchestration.errors import PieceDone
from orchestration.experiment.config import (
    FIX,
    STARTS,
    TRIVIAL,
    DatasetSection,
    ExperimentConfig,
    ModelSpec,
    cloud_cover,
    cloudy_start,
    compatible_configs,
    fix_sigma,
    informed_start,
    multi_labels,
    on_training_dates,
    read_config,
    slug,
    sweep_specs,
    with_filter,
    write_config,
)
from orchestration.experiment.results import (
    OVERVIEW,
    merge_results,
    read_convergence,
    read_runs,
    with_curves,
    write_overview,
    write_results,
)
from orchestration.processes import any_exited, free_port, generator_flags, spawn_generators, stop
from protocols import Split
from trainer.config import RefineConfig
from trainer.data.posed import PosedSet, PosedSource
from trainer.data.stream import StreamSource, request_eval_set, request_overview
from trainer.errors import Interrupted, TrainerError
from trainer.infer.evaluate import (
    EvalResult,
    evaluate,
    fix_result,
    mean_target,
    trivial_baseline,
)
from trainer.infer.modes import add_mode_columns
from trainer.infer.predictions import predictions_in, read_predictions, rows_of
from trainer.train import Trainer

EvalSet = tuple[torch.Tensor, np.ndarray, list[str]]  # images, poses, scene ids

log = logging.getLogger("hinted.experiment")
MAX_AMBIGUOUS_DRAWN = 200_000  # samples drawn beyond the test set for ambiguous_count, at most


def check_count(d: DatasetSection, split: Split, n: int) -> bool:
    """Whether ``split`` holds the images the config's ``counts`` say; a warning where not."""
    want = (d.counts or {}).get(split)
    if want is None or want == n:
        return True
    log.warning(
        "dataset %s: its %s split holds %d images where %d are expected (the config's "
        "counts, the paper's); a partial download or another version of the dataset is the "
        "usual cause, and its results will not compare with the paper's",
        d.path, split.value, n, want,
    )  # fmt: skip
    return False


class Runner:
    def __init__(
        self,
        cfg: ExperimentConfig,
        out: Path,
        until_step: int | None = None,
        max_minutes: float | None = None,
    ) -> None:
        self.cfg, self.out = cfg, out
        # a piece of a long run: train no model past until_step, spend at most max_minutes
        self.until_step = until_step
        self.deadline = time.monotonic() + 60 * max_minutes if max_minutes else None
        self.device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
        out.mkdir(parents=True, exist_ok=True)
        port = free_port()
        self.stream, self.reply = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{free_port()}"
        self.stopping = threading.Event()
        self.trainer: Trainer | None = None
        self.source: StreamSource | PosedSource | None = None
        self.gone: Callable[[], str | None] | None = None  # the running generators' watch
        # a posed-image dataset: its pose kind (aerial or 6dof) and its two evaluation sets
        self.kind = "aerial"
        self.posed: dict[Split, EvalSet] = {}
        self.posed_data: dict[Split, PosedSet] = {}  # their images, for the viewer's index
        self.train_set: PosedSet | None = None
        # each evaluation sample's modes, by split (a many-valued truth: trainer/infer/modes.py)
        self.modes: dict[Split, list[tuple[tuple[float, float], ...]]] = {}
        self.cloudy: dict[str, EvalSet] = {}  # the cloudy row sets' samples (cloudy_sets)
        # the many-valued samples drawn beyond the test set (ambiguous_count), their modes
        self.extra: EvalSet | None = None
        self.extra_modes: list[tuple[tuple[float, float], ...]] = []
        if cfg.dataset is not None:
            from trainer.data.posed import has_test_split, read_dataset

            if not has_test_split(cfg.dataset.path):
                raise TrainerError(
                    f"dataset {cfg.dataset.path}: no test split to evaluate on; an experiment "
                    "needs one (its layout's test file)"
                )
            # the training split, read once (7-Scenes: a pose file an image) for every row
            self.train_set = read_dataset(cfg.dataset.path, Split.train)
            self.kind = self.train_set.kind
            check_count(cfg.dataset, Split.train, len(self.train_set))
        # the row sets: a 6-DoF set has no position fix to start from (informed is aerial)
        self.starts = tuple(s for s in STARTS if self.kind == "aerial" or s != "informed")
        if self.kind == "aerial":
            self.starts += tuple(informed_start(sigma) for sigma in cfg.informed_more)
            if cfg.dataset is None:
                self.starts += tuple(
                    cloudy_start(c, train) for c in cfg.cloudy for train in (False, True)
                )

    def watch(self) -> str | None:
        """Polled in every wait (evaluation sets, overviews, data): a signal stops the wait at
        once, and so does a local generator that exited, with its last log lines."""
        if self.stopping.is_set():
            raise Interrupted("stopped by a signal while waiting")
        return self.gone() if self.gone is not None else None

    def eval_set(
        self, split: Split = Split.test, clouds: tuple[float, float] | None = None
    ) -> tuple[torch.Tensor, np.ndarray, list[str]]:
        """One fixed set of samples for every model and seed (cached in --out).

        On the training scenes the poses are drawn from another seed than any training
        sample's, so they are held out (poses of the training dates, not their images), and
        from ``train_eval_seed``, so they are not the test set's poses either. ``clouds``: the
        same samples (the same seeds), each under clouds of a cover drawn from the range.
        """
        name = "eval_set" if split == Split.test else f"eval_set_{split.value}"
        if clouds is not None:
            name += f"_clouds-{100 * clouds[0]:g}-{100 * clouds[1]:g}"
        path = self.out / f"{name}.npz"
        if path.exists():
            z = np.load(path)
            # each sample's modes (look-alike places; none in a set cached before they were)
            modes = json.loads(str(z["modes"])) if "modes" in z else []
            self.modes[split] = [tuple(map(tuple, m)) for m in modes]
            return torch.from_numpy(z["images"]), z["poses"], [str(s) for s in z["scenes"]]
        seed = self.cfg.eval_seed if split == Split.test else self.cfg.train_eval_seed
        assert seed is not None  # set from eval_seed where the config leaves it out
        b = request_eval_set(
            self.reply,
            seed,
            self.cfg.eval_count,
            timeout_s=self.cfg.timeout,
            split=split,
            gone=self.watch,
            clouds=clouds,
        )
        images, poses = np.array(b.images), np.array(b.poses)
        scenes = [s.scene_id for s in b.header.samples]
        self.modes[split] = [s.modes for s in b.header.samples]
        tmp = path.with_name(path.stem + ".tmp.npz")
        modes = np.array(json.dumps([[list(xy) for xy in m] for m in self.modes[split]]))
        np.savez(tmp, images=images, poses=poses, scenes=np.array(scenes), modes=modes)
        tmp.replace(path)
        return torch.from_numpy(images), poses, scenes

    def posed_set(self, split: Split) -> EvalSet:
        """The dataset's ``split``: ``eval_count`` of its test images (``train_eval_count``
        of its training ones, which are seen in training, not held out) drawn with
        ``eval_seed``, all where fewer, centre-cropped."""
        if split not in self.posed:
            from trainer.data.posed import load_eval_set, preprocess_for, read_dataset

            d = self.cfg.dataset
            assert d is not None
            count = self.cfg.eval_count if split == Split.test else d.train_eval_count
            if split == Split.train and self.train_set is not None:
                whole = self.train_set
            else:
                whole = read_dataset(d.path, split)
                check_count(d, split, len(whole))
            data = whole.sample(count, self.cfg.eval_seed)
            pre = preprocess_for(data, d.image_size, d.resize, train=False)
            images, poses = load_eval_set(data, pre, d.workers)
            self.posed[split] = images, poses, [data.scene] * len(data)
            self.posed_data[split] = data
        return self.posed[split]

    def ambiguous_set(self) -> EvalSet | None:
        """The many-valued samples drawn beyond the test set until it holds
        ``ambiguous_count`` (the same seeds onward, one-valued ones left out; cached in --out),
        or None where it holds enough or none is asked for."""
        want = self.cfg.ambiguous_count - sum(len(m) > 1 for m in self.modes.get(Split.test, []))
        if self.cfg.ambiguous_count == 0 or want <= 0:
            return None
        path = self.out / "eval_set_ambiguous.npz"
        if path.exists():
            z = np.load(path)
            self.extra_modes = [tuple(map(tuple, m)) for m in json.loads(str(z["modes"]))]
            return torch.from_numpy(z["images"]), z["poses"], [str(x) for x in z["scenes"]]
        chunk, drawn = 500, self.cfg.eval_count
        images, poses, scenes = [], [], []
        modes: list[tuple[tuple[float, float], ...]] = []
        while len(modes) < want and drawn < self.cfg.eval_count + MAX_AMBIGUOUS_DRAWN:
            b = request_eval_set(
                self.reply, self.cfg.eval_seed + drawn, chunk, timeout_s=self.cfg.timeout,
                gone=self.watch,
            )  # fmt: skip
            drawn += chunk
            for i, s in enumerate(b.header.samples):
                if len(s.modes) > 1 and len(modes) < want:
                    images.append(np.array(b.images[i]))
                    poses.append(np.array(b.poses[i]))
                    scenes.append(s.scene_id)
                    modes.append(s.modes)
        if len(modes) < want:
            log.warning(
                "ambiguous_count %d: %d more many-valued samples found in %d drawn beyond the "
                "test set; the many-valued tables hold fewer", self.cfg.ambiguous_count,
                len(modes), drawn - self.cfg.eval_count,
            )  # fmt: skip
        if not modes:
            return None
        tmp = path.with_name(path.stem + ".tmp.npz")
        doc = np.array(json.dumps([[list(xy) for xy in m] for m in modes]))
        np.savez(tmp, images=np.stack(images), poses=np.stack(poses), scenes=np.array(scenes),
                 modes=doc)  # fmt: skip
        tmp.replace(path)
        self.extra_modes = modes
        return torch.from_numpy(np.stack(images)), np.stack(poses), scenes

    def extra_rows(
        self, seed: int, model: str, start: str, r: EvalResult, iters: np.ndarray | None
    ) -> list[dict[str, Any]]:
        """``_rows`` of an evaluation of the extra many-valued samples: their indexes after
        the test set's, each marked ``extra``."""
        assert self.extra is not None
        rows = self._rows(seed, model, start, r, self.extra[2], iters, self.extra_modes)
        for row in rows:
            row["index"] = int(row["index"]) + self.cfg.eval_count
            row["extra"] = 1
        return rows

    def on_extra(
        self, seed: int, label: str, start: str, refine: RefineConfig, with_fix: bool = False
    ) -> list[dict[str, Any]]:
        """The rows of the model under ``label`` on the extra many-valued samples from
        ``start`` (none where that row set takes none), and the fix's beside them."""
        if not self.with_extra(start):
            return []
        assert self.extra is not None
        rx = evaluate(
            self.model, self.extra[0], self.extra[1], refine, name=label, device=self.device,
            seed=seed,
        )  # fmt: skip
        rows = self.extra_rows(seed, label, start, rx, rx.iterations)
        if with_fix:
            rows += self.extra_rows(seed, FIX, start, fix_result(rx), None)
        return rows

    def with_extra(self, start: str) -> bool:
        """Whether a row set is evaluated on the extra many-valued samples too: the test
        scenes' clear ones."""
        return (
            self.extra is not None and not on_training_dates(start) and cloud_cover(start) is None
        )

    def cloudy_sets(self) -> dict[str, EvalSet]:
        """The cloudy row sets' samples, by row set (``cloudy``)."""
        out = {}
        for start in self.starts:
            cover = cloud_cover(start)
            if cover is not None:
                split = Split.train if on_training_dates(start) else Split.test
                out[start] = self.eval_set(split, cover)
        return out

    @contextlib.contextmanager
    def data(self, seed: int) -> Iterator[tuple[EvalSet, EvalSet]]:
        """The test set and the training scenes' set while ``seed``'s data source runs: the
        local generators of that seed (stopped after), or the dataset."""
        if self.cfg.dataset is not None:
            yield self.posed_set(Split.test), self.posed_set(Split.train)
            return
        logs = self.out / "logs" / f"seed-{seed}"
        procs = spawn_generators(
            self.cfg.generators,
            self.stream,
            self.reply,
            [*generator_flags(self.cfg.generator), f"--seed={seed}"],
            logs,
        )
        self.gone = any_exited(procs, "local generator", logs)
        try:
            test = self.eval_set()
            held_out = self.eval_set(Split.train)
            self.cloudy = self.cloudy_sets()
            self.extra = self.ambiguous_set()
            self.keep_overview(test[2])
            yield test, held_out
        finally:
            self.gone = None
            stop(procs)

    def batch_source(self, seed: int) -> tuple[StreamSource | PosedSource, dict[str, Any]]:
        """What the model trains on, and its settings: the local generators' stream, or the
        dataset's training split shuffled with ``seed``."""
        d = self.cfg.dataset
        if d is None:
            source = StreamSource(self.stream, timeout_s=self.cfg.timeout, gone=self.watch)
            return source, {"stream_address": self.stream, "eval_address": self.reply}
        from trainer.data.posed import preprocess_for

        train = self.train_set
        assert train is not None
        pre = preprocess_for(train, d.image_size, d.resize, train=True)
        return PosedSource(train, d.batch_size, pre, seed=seed, workers=d.workers), {
            "pose": train.kind
        }

    def request_stop(self) -> None:
        """Stop the model in training after its current step, with a checkpoint (a signal)."""
        self.stopping.set()
        if self.trainer is not None:
            self.trainer.request_stop()
        if self.source is not None:  # a wait for data before the trainer exists (its whitening)
            self.source.interrupt()

    def keep_overview(self, scenes: list[str]) -> None:
        """The overview of the test scene with most samples, and the evaluation camera, into
        --out (once), for the footprint plot; from the running generators' render server."""
        if (self.out / OVERVIEW).is_file():
            return
        scene = max(set(scenes), key=lambda s: (scenes.count(s), s))
        try:
            camera = request_eval_set(
                self.reply, self.cfg.eval_seed, 1, timeout_s=60, gone=self.watch
            ).header.camera
            overview = request_overview(self.reply, scene, timeout_s=60, gone=self.watch)
        except TrainerError as e:  # a plot must not stop the experiment
            log.warning("no overview of %s for the footprint plot: %s", scene, e)
            return
        write_overview(self.out, overview, camera)

    def train(
        self, spec: ModelSpec, seed: int, steps: int, run_dir: Path, eval_set: Any, held_out: Any
    ) -> dict[str, Any]:
        target = min(steps, self.until_step) if self.until_step else steps
        minutes = None
        if self.deadline is not None:
            minutes = (self.deadline - time.monotonic()) / 60
            if minutes <= 0:
                raise PieceDone(f"the piece's time is spent before {run_dir} (of {steps} steps)")
        source, data = self.batch_source(seed)
        self.source = source
        cfg = self.cfg.run_config(spec, seed, steps, target=target, minutes=minutes, data=data)
        try:
            if self.stopping.is_set():
                raise Interrupted("stopped before training")
            trainer = Trainer(
                cfg,
                source,
                run_dir,
                eval_set=eval_set,
                more_evals={"train": held_out},
                device=self.device,
            )
            self.trainer = trainer
            before, t = trainer.step, time.perf_counter()
            trainer.train()
            wall = time.perf_counter() - t
            if self.stopping.is_set():  # the checkpoint is written; a rerun resumes from it
                raise Interrupted(f"stopped at step {trainer.step} of {run_dir}")
            if trainer.step < steps:  # a piece's limit, before the config's budget
                self._record(run_dir, trainer, wall, before)
                raise PieceDone(
                    f"{run_dir}: paused at step {trainer.step} of {steps} (the piece's "
                    f"{'step' if trainer.step >= target else 'time'} limit)"
                )
        finally:
            self.trainer = self.source = None
            source.close()
        stats = self._record(run_dir, trainer, wall, before)
        self.model = trainer.model
        return stats

    @staticmethod
    def _record(run_dir: Path, trainer: Trainer, wall: float, before: int) -> dict[str, Any]:
        """The run's steps, training time (summed over pieces) and convergence curve."""
        stats_path = run_dir / "train_stats.json"
        old = json.loads(stats_path.read_text()) if stats_path.exists() else {"train_wall_s": 0.0}
        stats = {
            "steps": trainer.step,
            "train_wall_s": old["train_wall_s"] + (wall if trainer.step > before else 0.0),
            "convergence": read_convergence(run_dir / "train_log.csv"),
        }
        stats_path.write_text(json.dumps(stats))
        return stats

    def refine_cfg(self, start: str) -> RefineConfig:
        return RefineConfig(
            tol=self.cfg.tol,
            max_iter=self.cfg.max_iter,
            start="informed" if start.startswith("informed") else "normal",
            informed_sigma=fix_sigma(start) or self.cfg.informed_sigma,
            informed_heading=self.cfg.informed_heading,
        )

    def run(self, specs: list[ModelSpec], seeds: list[int], steps: int) -> dict[str, Any]:
        path = self.out / "config.yaml"
        cfg = with_filter(self.cfg)  # recorded: results say which filter drew their crops
        if path.is_file():  # results (and checkpoints) of another config must not mix in
            try:
                cfg = compatible_configs([(path, read_config(path)), (Path("this run"), cfg)])
            except TrainerError as e:
                raise TrainerError(f"--out {self.out} holds results of other settings: {e}") from e
        write_config(path, cfg)
        # earlier seeds or models in this --out stay; read now, so that a broken folder fails
        # before the training rather than after it
        parts = []
        if (self.out / "runs.json").is_file():
            earlier = with_curves(self.out, read_runs(self.out))
            parts.append((self.out, read_predictions(predictions_in(self.out)), earlier))
        labels = [label for s in specs for label in (s.label, *multi_labels(self.cfg, s))]
        runs: dict[str, Any] = {"models": labels, "seeds": {}}
        rows: list[dict[str, Any]] = []
        for seed in seeds:
            with self.data(seed) as ((images, poses, scenes), held_out):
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
                        # the mean of the held-out poses of the training dates: one fixed,
                        # seeded set, so the row is the same whichever rows or seeds ran
                        mean_t = mean_target(held_out[1])
                        trivial = trivial_baseline(mean_t, poses)
                        rows += self._rows(seed, TRIVIAL, "uninformed", trivial, scenes, None)
                        for start in self.starts:
                            if start.startswith("informed"):
                                rows += self._rows(seed, TRIVIAL, start, trivial, scenes, None)
                        t_train = trivial_baseline(mean_t, held_out[1])
                        rows += self._rows(
                            seed, TRIVIAL, "uninformed-train", t_train, held_out[2], None
                        )
                        for start, (_, c_poses, c_scenes) in self.cloudy.items():
                            t_cloudy = trivial_baseline(mean_t, c_poses)
                            rows += self._rows(seed, TRIVIAL, start, t_cloudy, c_scenes, None)
                        if self.extra is not None:
                            t_extra = trivial_baseline(mean_t, self.extra[1])
                            for start in self.starts:
                                if self.with_extra(start):
                                    rows += self.extra_rows(seed, TRIVIAL, start, t_extra, None)
                    for start in self.starts:
                        imgs, ps, scn = self.cloudy.get(start) or (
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
                        if start.startswith("informed") and spec is specs[0]:  # the hint alone
                            rows += self._rows(seed, FIX, start, fix_result(r), scenes, None)
                        rows += self.on_extra(
                            seed, spec.label, start, self.refine_cfg(start),
                            with_fix=start.startswith("informed") and spec is specs[0],
                        )  # fmt: skip
                        stats[f"eval_wall_s_{start}"] = r.wall_s
                        stats[f"per_iteration_{start}"] = r.per_iteration
                    per_seed[spec.label] = stats
                    for label, rule in zip(
                        multi_labels(self.cfg, spec), self.cfg.multi_choose, strict=False
                    ):
                        multi = {k: stats[k] for k in ("steps", "train_wall_s")}
                        # the prior rule weighs by a fix: from the informed starts only
                        multi_starts = (
                            [s for s in self.starts if s.startswith("informed")]
                            if rule == "prior"
                            else ["uninformed", "uninformed-train"]
                        )
                        for start in multi_starts:
                            imgs, ps, scn = (
                                held_out if start.endswith("-train") else (images, poses, scenes)
                            )
                            rc = self.refine_cfg(start).model_copy(
                                update={"hints": self.cfg.multi_hints, "choose": rule}
                            )
                            r = evaluate(
                                self.model, imgs, ps, rc, name=label, device=self.device, seed=seed
                            )
                            rows += self._rows(seed, label, start, r, scn, r.iterations)
                            rows += self.on_extra(seed, label, start, rc)
                            multi[f"eval_wall_s_{start}"] = r.wall_s
                        per_seed[label] = multi
                runs["seeds"][str(seed)] = per_seed
        parts.append((self.out, rows, runs))
        rows, runs = merge_results(parts, [m.label for m in cfg.models], replace=True)
        write_results(self.out, cfg, rows, runs)
        test = self.posed_data.get(Split.test)
        if self.kind == "6dof" and test is not None and self.train_set is not None:
            from trainer.data.image_index import write_image_index

            assert cfg.dataset is not None
            layout = cfg.dataset.path.partition(":")[0]
            print(f"images: {write_image_index(self.out, layout, test, self.train_set)}")
        return runs

    def _rows(
        self,
        seed: int,
        model: str,
        start: str,
        r: EvalResult,
        scenes: list[str],
        iters: np.ndarray | None,
        modes: list[tuple[tuple[float, float], ...]] | None = None,
    ) -> list[dict[str, Any]]:
        """One evaluation's prediction rows, scored against the samples' modes (``modes``, or
        the row set's split's) where the set has a many-valued truth; ``iters`` None:
        refined nothing (zeros)."""
        zeros = np.zeros(len(r.truth), np.int64)
        rows = rows_of(
            r, seed=seed, start=start, scenes=scenes, model=model,
            iterations=zeros if iters is None else iters,
        )  # fmt: skip
        # a cloudy set's samples are its clear set's, modes and all
        if modes is None:
            modes = self.modes.get(Split.train if on_training_dates(start) else Split.test, [])
        if "lateral_m" in r.errors:
            add_mode_columns(rows, r, modes)
        return rows

    def sweep(self, seeds: list[int], steps: int) -> str:
        self.run(sweep_specs(self.cfg), seeds, steps)
        return (self.out / "table.md").read_text()
