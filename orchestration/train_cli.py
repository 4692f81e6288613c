"""``hinted-train`` and ``hinted-eval``.

A single-machine run starts its own generator processes (``--generators N``):
they connect to the trainer's stream and serve the evaluation set from the test
scenes. On a farm, generators are started elsewhere and connect to
``--stream-address``; the evaluation set comes from ``--eval-address``.

Settings come from the defaults, then ``--config FILE`` (YAML or JSON), then
``HINTED_TRAINER_*`` environment variables, then flags. Several GPUs (or CPU
processes): ``torchrun --nproc_per_node N -m orchestration.train_cli ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from orchestration.errors import OrchestrationError
from orchestration.processes import (
    exited,
    spawn_generators,
    spawn_render_server,
    stop,
    stop_signals,
)
from protocols import Camera
from protocols.settings import SettingsError, add_setting_flags, flags_of, load
from trainer.settings import DATA_FIELDS, REFINE_FIELDS, RUN_FIELDS, TrainerSettings

if TYPE_CHECKING:  # torch loads only once the command line is known to be good
    import numpy as np
    import torch

    from trainer.data.posed import PosedSet

log = logging.getLogger("hinted.trainer")
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


@contextlib.contextmanager
def log_file(path: Path) -> Iterator[None]:
    """Every log record at INFO and above also goes into ``path`` (appended) while inside."""
    root = logging.getLogger()
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    handler.setLevel(logging.INFO)
    level = root.level
    root.addHandler(handler)
    root.setLevel(min(level, logging.INFO) if level != logging.NOTSET else logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        handler.close()


def _parser(prog: str, description: str, fields: tuple[str, ...]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", type=Path, default=None, help="YAML or JSON trainer settings")
    add_setting_flags(
        p,
        TrainerSettings,
        only=fields,
        append=("generator_arg", "change"),
        aliases={"kind": ["--model"]},  # its older name (TrainerSettings.RENAMED)
    )
    return p


def settings_from(
    p: argparse.ArgumentParser, argv: list[str] | None
) -> tuple[TrainerSettings, argparse.Namespace]:
    """Parse ``argv`` into settings; a bad value is one line and exit status 2."""
    args = p.parse_args(argv)
    try:
        return load(TrainerSettings, args.config, **flags_of(args, TrainerSettings)), args
    except SettingsError as e:
        p.exit(2, f"{p.prog}: {e}\n")


def _curve(s: TrainerSettings) -> Any:
    from protocols.curve import CurveError, load_keys
    from trainer.errors import TrainerError

    if s.curve_keys is None:
        return None
    try:
        return load_keys(s.curve_keys)
    except CurveError as e:
        raise TrainerError(str(e)) from None


def eval_set(
    s: TrainerSettings, procs: list[subprocess.Popen[bytes]] | None = None
) -> tuple[torch.Tensor, np.ndarray, list[str], Camera, list[tuple[tuple[float, float], ...]]]:
    """The seeded evaluation set from the render server: images, poses, scene ids, the
    camera and each sample's modes (where a look-alike place repeats its image; () for one).
    With the local generator ``procs`` that serve it, their exit ends the wait at once."""
    import numpy as np
    import torch

    from trainer.data.stream import request_eval_set

    gone = exited(procs[:1], "the local render server") if procs else None
    b = request_eval_set(
        s.eval_address, s.eval_seed, s.eval_count, timeout_s=s.timeout, curve=_curve(s), gone=gone
    )
    scenes = [x.scene_id for x in b.header.samples]
    modes = [x.modes for x in b.header.samples]
    images = torch.from_numpy(np.array(b.images))
    return images, np.array(b.poses), scenes, b.header.camera, modes


def posed_train(s: TrainerSettings, rank: int, world: int) -> tuple[Any, Any]:
    """The ``--dataset``'s training source for this rank, and its evaluation set (the test
    split, ``--eval-count`` of it drawn with ``--eval-seed``) or None."""
    from protocols import Split
    from trainer.data.posed import PosedSource, has_test_split, preprocess_for, read_dataset

    assert s.dataset is not None
    train = read_dataset(s.dataset, Split.train)
    _check_start(s, train.kind)
    if s.generators:
        log.warning("--generators %d is ignored: --dataset %s is the data", s.generators, s.dataset)
    source = PosedSource(
        train, s.batch_size, preprocess_for(train, s.image_size, s.resize, train=True),
        seed=s.seed, workers=s.dataset_workers, rank=rank, world=world,
    )  # fmt: skip
    evals = None
    if s.eval_count > 0 and rank == 0:
        if has_test_split(s.dataset):
            images, poses, _ = posed_eval(s)
            evals = (images, poses)
        else:
            log.warning("%s has no test split: no evaluation during or after training", s.dataset)
    return source, evals


def _check_start(s: TrainerSettings, kind: str) -> None:
    from trainer.errors import TrainerError

    if kind == "6dof" and s.start not in ("normal", "mean"):
        raise TrainerError(
            f"--start {s.start} draws first hints from aerial poses; a 6-DoF set ({s.dataset}) "
            "starts from normal (the paper's) or mean"
        )


def posed_test(s: TrainerSettings) -> PosedSet:
    """The ``--dataset``'s test split: ``--eval-count`` of it, drawn with ``--eval-seed``."""
    from protocols import Split
    from trainer.data.posed import read_dataset

    assert s.dataset is not None
    test = read_dataset(s.dataset, Split.test).sample(s.eval_count, s.eval_seed)
    _check_start(s, test.kind)
    return test


def posed_eval(
    s: TrainerSettings, test: PosedSet | None = None
) -> tuple[torch.Tensor, np.ndarray, list[str]]:
    """The ``--dataset``'s test split (``posed_test``, or ``test``): images centre-cropped,
    poses, scene ids."""
    from trainer.data.posed import load_eval_set, preprocess_for

    test = posed_test(s) if test is None else test
    pre = preprocess_for(test, s.image_size, s.resize, train=False)
    images, poses = load_eval_set(test, pre, s.dataset_workers)
    return images, poses, [test.scene] * len(test)


def footprints(
    s: TrainerSettings, out: Path, results: list[Any], scenes: list[str], camera: Camera
) -> None:
    """``out/footprints.png``: true and predicted footprints of a few samples over the test
    scene with most of them, from the render server's overview. A plot that cannot be drawn
    (no overview) is a warning, not a failed evaluation."""
    from orchestration.experiment.plots import draw_footprints
    from trainer.data.stream import request_overview
    from trainer.errors import TrainerError

    scene = max(set(scenes), key=lambda x: (scenes.count(x), x))
    try:
        overview = request_overview(s.eval_address, scene, timeout_s=60, curve=_curve(s))
    except TrainerError as e:
        log.warning("no footprint plot: %s", e)
        return
    path = draw_footprints(overview, camera, results, scenes, out / "footprints.png")
    print(f"footprints: {path}", file=sys.stderr)


def train_main(argv: list[str] | None = None) -> int:
    p = _parser("hinted-train", __doc__ or "", (*RUN_FIELDS, *DATA_FIELDS, *REFINE_FIELDS))
    s, _ = settings_from(p, argv)
    if s.out is None:
        p.exit(2, "hinted-train: --out (env HINTED_TRAINER_OUT): give the run folder\n")
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    with log_file(s.out / "train.log"):
        return _train(s)


def _train(s: TrainerSettings) -> int:
    assert s.out is not None
    import torch
    import torch.distributed as dist

    from trainer.data.stream import StreamSource, offset_port
    from trainer.errors import Interrupted, TrainerError
    from trainer.nets.checkpoint import CHECKPOINT
    from trainer.train import Trainer

    if s.threads is not None:
        torch.set_num_threads(s.threads)
    source = None
    procs: list[subprocess.Popen[bytes]] = []
    trainer: Trainer | None = None
    got: list[int] = []

    def on_signal(signum: int) -> None:  # a checkpoint at the current step, then stop
        got.append(signum)
        if trainer is None:
            raise Interrupted(f"signal {signum} before training started")
        # no step number here: a step may be in progress (it completes and is saved) or not
        log.warning("signal %d: stopping after the step in progress, with a checkpoint", signum)
        trainer.request_stop()
        if source is not None:
            source.interrupt()

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device, stream_address = s.device, s.stream_address
    try:
        with stop_signals(on_signal):
            cfg = s.run_config()  # every setting by its one name (trainer/config.py)
            if world > 1:  # under torchrun: each rank binds its own port; generators connect to all
                local = int(os.environ.get("LOCAL_RANK", rank))
                if torch.cuda.is_available():
                    torch.cuda.set_device(local)
                    device = device or f"cuda:{local}"
                dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
                stream_address = offset_port(stream_address, rank)
            if s.dataset:  # posed images: no stream, no generators
                source, evals = posed_train(s, rank, world)
                # the model predicts the data's kind of pose: aerial, or 6-DoF
                model = cfg.model.model_copy(update={"pose": source.data.kind})
                cfg = cfg.model_copy(update={"model": model})
                trainer = Trainer(
                    cfg, source, s.out, eval_set=evals, device=device, weights_file=s.weights,
                    allow_changes=s.change, init=s.init,
                    tensorboard=s.out / "tensorboard" if s.tensorboard else None,
                )  # fmt: skip
                return _run(trainer, cfg, got, {})
            source = StreamSource(
                stream_address,
                timeout_s=s.timeout,
                replica_timeout_s=s.replica_timeout,
                curve=_curve(s),
                max_message_mib=s.max_frame_mib,
                # the run's camera is the render server's or the checkpoint's, not whoever
                # sends first: no frame is read until it is known
                hold_for_camera=(s.eval_count > 0 and rank == 0) or (s.out / CHECKPOINT).exists(),
                local_ipc=s.generators > 0,  # this host's generators over ipc, others tcp
            )
            reply = s.eval_address if rank == 0 else ""
            procs = spawn_generators(
                s.generators, source.local_endpoint, reply, s.generator_arg, log_dir=s.out / "logs"
            )
            if procs:  # with every local generator gone, no batch can come: say so at once
                source.gone = exited(procs, "the local generators")
            evals = None
            if s.eval_count > 0 and rank == 0:
                images, poses, _, camera, _ = eval_set(s, procs)
                evals = (images, poses)
                source.use_camera(camera, f"the render server's evaluation set ({s.eval_address})")
            trainer = Trainer(
                cfg,
                source,
                s.out,
                eval_set=evals,
                device=device,
                weights_file=s.weights,
                allow_changes=s.change,
                tensorboard=s.out / "tensorboard" if s.tensorboard else None,
                init=s.init,
            )
            source.accept_first_camera()  # no camera named (and none resumed): the first batch's
            return _run(trainer, cfg, got, source.rejected)
    except Interrupted as e:
        print(f"hinted-train: {e}; stopped", file=sys.stderr)
        return 128 + (got[0] if got else 2)
    except (TrainerError, OrchestrationError) as e:
        print(f"hinted-train: {e}", file=sys.stderr)
        return 1
    finally:
        stop(procs)
        if source is not None:
            source.close()
        if dist.is_initialized():
            dist.destroy_process_group()


def _run(trainer: Any, cfg: Any, got: list[int], rejected: Mapping[str, int]) -> int:
    """Train, then evaluate; OUT/train_summary.json either way. 128 + the signal when one
    stopped it (the checkpoint is saved)."""
    from trainer.infer.evaluate import fmt

    t = time.perf_counter()
    trainer.train()
    summary: dict[str, Any] = {
        "steps": trainer.step,
        "wall_s": time.perf_counter() - t,
        "rejected_frames": dict(rejected),
        "skipped_batches": dict(trainer.skipped),
    }
    if got:  # stopped by a signal: the checkpoint is written, the children stopped
        print(
            f"hinted-train: stopped by signal {got[0]} at step {trainer.step}; the "
            f"checkpoint is saved, rerun the same command to resume",
            file=sys.stderr,
        )
        (trainer.out / "train_summary.json").write_text(json.dumps(summary, indent=1))
        return 128 + got[0]
    result = trainer.run_eval()
    if result is not None:
        summary["median"] = result.median
        print(
            f"{cfg.model.kind}: {fmt(result.median)} after {result.mean_iterations:.1f} iterations"
        )
    (trainer.out / "train_summary.json").write_text(json.dumps(summary, indent=1))
    return 0


EVAL_DOC = """Evaluate checkpoints on the test scenes: the paper's table (median lateral,
heading and altitude errors) beside the mean-pose baseline, and with --out the results,
the per-sample predictions (predictions.csv, the schema hinted-experiment writes) and plots.
"""


def eval_main(argv: list[str] | None = None) -> int:
    p = _parser("hinted-eval", EVAL_DOC, (*DATA_FIELDS, *REFINE_FIELDS, "threads"))
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument(
        "--out", type=Path, default=None, help="write results.json, predictions and plots here"
    )
    s, args = settings_from(p, argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for path in args.checkpoints:
            if not path.is_file():
                raise OrchestrationError(
                    f"{path}: no such checkpoint; give the checkpoint.pt of a hinted-train run"
                )
        if s.eval_count < 1:
            raise OrchestrationError("--eval-count must be at least 1")
        # a local render server for the evaluation set (one is enough: the set is seeded)
        if s.generators:
            logs = args.out / "logs" if args.out else None
            procs = [spawn_render_server(s.eval_address, s.generator_arg, log_dir=logs)]
        return _evaluate(s, args.checkpoints, args.out, procs)
    except OrchestrationError as e:
        print(f"hinted-eval: {e}", file=sys.stderr)
        return 1
    finally:
        stop(procs)


def _evaluate(
    s: TrainerSettings,
    checkpoints: list[Path],
    out: Path | None,
    procs: list[subprocess.Popen[bytes]],
) -> int:
    import torch

    from protocols import Split
    from protocols.predictions import NAME_6DOF, TRAJECTORIES
    from trainer.data.image_index import write_image_index
    from trainer.data.posed import read_dataset
    from trainer.errors import TrainerError
    from trainer.infer.evaluate import evaluate, fix_result, plot, table, trivial_baseline
    from trainer.infer.modes import MODE_RADIUS_M, add_mode_columns, many_valued, mode_table
    from trainer.infer.predictions import (
        prediction_rows,
        prediction_rows_6dof,
        write_predictions,
        write_trajectories,
    )
    from trainer.nets.checkpoint import model_from_checkpoint

    if s.threads is not None:
        torch.set_num_threads(s.threads)
    try:
        camera = None  # posed images: no render server, no overview to draw footprints on
        modes: list[tuple[tuple[float, float], ...]] = []
        test = None
        if s.dataset:
            test = posed_test(s)
            images, poses, scenes = posed_eval(s, test)
        else:
            images, poses, scenes, camera, modes = eval_set(s, procs)
        device = s.device or ("cuda" if torch.cuda.is_available() else "cpu")
        refine = s.refine_config()
        results = []
        whitening = None
        for path in checkpoints:
            model, cfg, step = model_from_checkpoint(path, device)
            whitening = model.whitening
            name = f"{cfg.model.kind} ({path.parent.name}, step {step})"
            results.append(evaluate(model, images, poses, refine, name=name, device=device))
        assert whitening is not None
        if refine.start == "informed" and len(results[0].first) == len(results[0].truth):
            results.insert(0, fix_result(results[0]))  # the same fixes for every model
        results.insert(0, trivial_baseline(whitening.mean.cpu().numpy(), poses))
        print(table(results))
        if modes and many_valued(modes).any():
            print(mode_table(results, modes, radius=MODE_RADIUS_M))
        if out:
            out.mkdir(parents=True, exist_ok=True)
            doc = [
                {
                    "name": r.name,
                    "median": r.median,
                    "per_iteration": r.per_iteration,
                    "mean_iterations": r.mean_iterations,
                    "wall_s": r.wall_s,
                }
                for r in results
            ]
            (out / "results.json").write_text(json.dumps(doc, indent=1))
            common: dict[str, Any] = {"seed": s.eval_seed, "start": s.start, "scenes": scenes}
            if "lateral_m" in results[0].median:
                rows = []
                for r in results:
                    these = prediction_rows(r, **common)
                    add_mode_columns(these, r, modes)
                    rows += these
                write_predictions(out / "predictions.csv", rows)
                write_trajectories(out / TRAJECTORIES, results)
            else:  # 6-DoF: their own columns and file, and the images the viewer shows
                rows = [row for r in results for row in prediction_rows_6dof(r, **common)]
                write_predictions(out / NAME_6DOF, rows)
                write_trajectories(out / TRAJECTORIES, results)
                if test is not None and test.kind == "6dof":
                    assert s.dataset is not None
                    train = read_dataset(s.dataset, Split.train)
                    try:
                        index = write_image_index(out, s.dataset.partition(":")[0], test, train)
                        print(f"images: {index}", file=sys.stderr)
                    except OSError as e:  # the predictions are written; the viewer says so
                        log.warning("no image index for the viewer in %s: %s", out, e)
            if camera is not None:
                footprints(s, out, results, scenes, camera)
            plot(results, out)
        return 0
    except TrainerError as e:
        print(f"hinted-eval: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # torchrun --nproc_per_node N -m orchestration.train_cli ...
    raise SystemExit(train_main())
