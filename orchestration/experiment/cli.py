"""``hinted-experiment``: the paper's aerial experiment, in miniature or at full scale.

  hinted-experiment run experiments/synthetic.yaml --out runs/exp-synthetic
  hinted-experiment sweep experiments/synthetic.yaml --out runs/sweep-synthetic
  hinted-experiment table runs/exp-synthetic            # recompute from the predictions
  hinted-experiment merge runs/all runs/seed-0 runs/seed-1  # one table from several runs
  hinted-experiment diagnose runs/exp-synthetic         # how far the hinted rows follow hints
  hinted-experiment intervals runs/exp-synthetic        # 95 % bootstrap intervals of the medians
  hinted-experiment modes runs/exp-lookalikes           # averaging or mode seeking, measured
  hinted-experiment average runs/terrestrial-chess runs/terrestrial-fire ...  # scenes' mean
  hinted-experiment verify runs/exp-lookalikes          # checked against the map; the matcher

``run`` trains every model of the config (PoseNet2, Hinted Embedding, Hinted
Residual, the capacity control and any tuned rows) for the same number of steps
with the same seeds, each fed by the same local generators (restarted per seed,
so each seed has its own training stream), and evaluates each on one fixed set
of the region's test scenes: from an uninformed first hint (a unit normal draw,
refined until it converges) and from an informed one (a position fix with
``informed_sigma`` metres and ``informed_heading`` degrees of error). It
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

A config with a ``dataset:`` section (posed images: ``cambridge:PATH``,
``sevenscenes:PATH`` or ``folder:PATH``, as hinted-train --dataset) trains every row
on the dataset's training split instead of the generators and evaluates it on its test
split and on a sample of its training images (6-DoF results in
``predictions_6dof.csv``); its ``reference:`` rows, published numbers, are shown
beside the measured ones and marked as not measured here
(``experiments/terrestrial-*.yaml``: the paper's terrestrial table).

A model whose mean median lateral (6-DoF: position) error is not below ``BEATS`` times
the mean pose's is marked "not trained" in the table rather than reported as a result.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

from orchestration.errors import OrchestrationError, PieceDone

PIECE_DONE = 3  # the exit status of a piece that paused with steps left


def merge(out: Path, sources: list[Path]) -> str:
    """Join several runs' results into ``out`` (its own results, if any, first)."""
    from orchestration.experiment.config import compatible_configs, read_config, write_config
    from orchestration.experiment.results import (
        OVERVIEW,
        merge_results,
        read_runs,
        with_curves,
        write_results,
    )
    from trainer.errors import TrainerError
    from trainer.infer.predictions import predictions_in, read_predictions

    if not sources:
        raise TrainerError("merge: name the --out folders to join after the folder to write")
    folders = ([out] if (out / "runs.json").is_file() else []) + sources
    for f in folders:
        if not (f / "config.yaml").is_file() or not (f / "runs.json").is_file():
            raise TrainerError(f"{f}: no config.yaml and runs.json; not a hinted-experiment --out")
    cfg = compatible_configs([(f, read_config(f / "config.yaml")) for f in folders])
    parts = [
        (f, read_predictions(predictions_in(f)), with_curves(f, read_runs(f))) for f in folders
    ]
    rows, runs = merge_results(parts, [m.label for m in cfg.models], replace=False)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out / "config.yaml", cfg)
    if not (out / OVERVIEW).is_file():  # the footprint plot's scene, from the first that has it
        for f in sources:
            if (f / OVERVIEW).is_file():
                shutil.copyfile(f / OVERVIEW, out / OVERVIEW)
                break
    return write_results(out, cfg, rows, runs)


def report(path: Path, text: str) -> None:
    """Print an analysis and write it to ``path`` whole (a temporary file renamed)."""
    print(text)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def rewrite(out: Path, text: str) -> None:
    """``table --write``: table.md (``text``, recomputed) and every plot, from the folder's
    written results alone."""
    from orchestration.experiment.config import read_config
    from orchestration.experiment.results import draw_plots, read_runs, with_curves
    from trainer.errors import TrainerError
    from trainer.infer.predictions import predictions_in, read_predictions

    if not (out / "config.yaml").is_file():
        raise TrainerError(f"{out}: no config.yaml; the plots need the config the runs used")
    tmp = out / "table.md.tmp"
    tmp.write_text(text)
    tmp.replace(out / "table.md")
    rows = read_predictions(predictions_in(out))
    draw_plots(out, read_config(out / "config.yaml"), rows, with_curves(out, read_runs(out)))


def altitude_bands(out: Path, edges: list[float]) -> str:
    """``table --by-altitude``: the median errors by altitude band, from the predictions."""
    from orchestration.experiment.results import read_runs
    from orchestration.experiment.tables import by_altitude
    from trainer.infer.predictions import predictions_in, read_predictions

    return by_altitude(read_predictions(predictions_in(out)), read_runs(out), edges)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hinted-experiment",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, helptext in (
        ("run", "train and evaluate every model of a config, for each seed"),
        ("sweep", "train one model kind at each training-hint noise scale (and a mixture)"),
    ):
        c = sub.add_parser(name, help=helptext, description=helptext)
        c.add_argument("config", type=Path, help="an experiment config (experiments/*.yaml)")
        c.add_argument("--out", type=Path, default=None, help="default: runs/<config name>[-sweep]")
        c.add_argument(
            "--seeds", type=int, nargs="+", default=None, help="default: the config's seeds"
        )
        c.add_argument(
            "--steps", type=int, default=None, help="default: the config's steps per model"
        )
        c.add_argument(
            "--until-step",
            type=int,
            default=None,
            help="a piece of a long run: train no model past this step, then exit 3 "
            "(the same command with a later limit, or none, goes on)",
        )
        c.add_argument(
            "--max-minutes",
            type=float,
            default=None,
            help="a piece of a long run: stop training (checkpointed) after this wall time, "
            "exit 3 while steps remain",
        )
        if name == "run":
            c.add_argument(
                "--models", default=None, help="comma-separated labels to run (default: all)"
            )
    t = sub.add_parser(
        "table", help="recompute the tables from the predictions", description="Recompute the "
        "tables of an --out folder from predictions.csv and runs.json alone.",
    )  # fmt: skip
    t.add_argument("folder", type=Path, help="a hinted-experiment --out folder")
    t.add_argument(
        "--by-altitude",
        type=float,
        nargs="+",
        metavar="M",
        default=None,
        help="also print each row set's median lateral error in altitude bands between these "
        "altitudes (metres, ascending; e.g. 1000 2000 3000 5000)",
    )
    mode = t.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="fail unless table.md matches")
    mode.add_argument(
        "--write",
        action="store_true",
        help="write table.md and redraw the plots from the predictions (after a change to "
        "how the tables or plots are made)",
    )
    m = sub.add_parser(
        "merge", help="join runs made in separate folders into one table",
        description="Join runs made apart (same config but for seeds and models, same "
        "evaluation samples) into one folder; results already there are kept.",
    )  # fmt: skip
    m.add_argument("folder", type=Path, help="the folder to write")
    m.add_argument("sources", type=Path, nargs="+", help="the --out folders to join")
    d = sub.add_parser(
        "diagnose", help="how far each hinted row follows its hint, per axis, and its headings",
        description="For each hinted model checkpointed in an --out folder: the answer's "
        "error and the fraction of the hint's offset it keeps, per axis, d answer / d hint at "
        "the truth and at a unit-normal hint; for every row, the uninformed heading errors' "
        "histogram and their median by altitude band. Writes diagnosis.md in the folder.",
    )  # fmt: skip
    d.add_argument("folder", type=Path, help="a hinted-experiment --out folder (with runs/)")
    d.add_argument("--count", type=int, default=500, help="evaluation samples to use")
    iv = sub.add_parser(
        "intervals", help="95 %% bootstrap intervals of the tables' medians",
        description="For each row of an --out folder's tables, the median errors (and, on "
        "the samples with more than one mode, the many-valued table's medians and right-copy "
        "fraction) with a 95 %% percentile-bootstrap interval over the evaluation samples. "
        "Writes intervals.md in the folder.",
    )  # fmt: skip
    iv.add_argument("folder", type=Path, help="a hinted-experiment --out folder")
    iv.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    iv.add_argument("--seed", type=int, default=0, help="the resampling's seed")
    mf = sub.add_parser(
        "modes", help="averaging and mode seeking measured: answers against the copy offset",
        description="For each row of an --out folder whose scene has look-alike copies: the "
        "slope and intercept of its answers on the many-valued samples against the sample's "
        "offset inside its copy, and where each answer's own intercept falls (on a copy, at "
        "the copies' centroid, elsewhere). Writes modes.md in the folder.",
    )  # fmt: skip
    mf.add_argument("folder", type=Path, help="a hinted-experiment --out folder")
    a = sub.add_parser(
        "average", help="the mean of several scenes' medians, row by row (the paper's averages)",
        description="The mean over several experiments (one scene each) of each row's median "
        "errors on the test set from an uninformed first hint, the way the paper averages its "
        "Cambridge and 7-Scenes scenes, with each scene's medians and sample count; reference "
        "rows where every scene has one. Measured rows must be the same in every folder.",
    )  # fmt: skip
    a.add_argument("folders", type=Path, nargs="+", help="--out folders (or config folders)")
    a.add_argument("--out", type=Path, default=None, help="also write OUT/table.md")
    v = sub.add_parser(
        "verify", help="the rows checked against the map, beside the classic matcher",
        description="For an --out folder with runs/: every model's answers on the test set, "
        "then refined by render-and-compare against the training date's map, a hinted model's "
        "hypotheses verified by their rendered views (and refined), and the NCC matcher on the "
        "first --match-count samples, with each row's time per query on one core. The score "
        "and the 'not found' threshold are chosen on a tuning set of its own. Writes verify.md "
        "and verify_predictions.csv.gz in the folder.",
    )  # fmt: skip
    v.add_argument("folder", type=Path, help="a hinted-experiment --out folder (with runs/)")
    vm = v.add_mutually_exclusive_group()
    vm.add_argument(
        "--table", action="store_true",
        help="recompute verify.md from the folder's verify_predictions.csv.gz and verify.json "
        "alone (no checkpoint, no map) and print it",
    )  # fmt: skip
    vm.add_argument("--check", action="store_true", help="fail unless verify.md matches")
    v.add_argument("--count", type=int, default=500, help="test samples to use")
    v.add_argument("--tune", type=int, default=100, help="tuning samples (their own seed)")
    v.add_argument("--match-count", type=int, default=40, help="test samples for the matcher")
    v.add_argument("--hints", type=int, default=16, help="first hints per query (hinted models)")
    v.add_argument(
        "--scores", default=None,
        help="the scores to choose from on the tuning set (comma-separated; default: all)",
    )  # fmt: skip
    return p


def split_labels(text: str, labels: list[str]) -> list[str]:
    """``--models``: comma-separated labels, where a label may itself hold commas ("Hinted
    Residual (hint noise 1, self P 0.5 K 3)"): pieces join up to the longest known label."""
    pieces = [p.strip() for p in text.split(",")]
    out, i = [], 0
    while i < len(pieces):
        for j in range(len(pieces), i, -1):  # the longest run of pieces that is a label
            if ", ".join(pieces[i:j]) in labels:
                out.append(", ".join(pieces[i:j]))
                i = j
                break
        else:  # not a label: reported as unknown, as given
            out.append(pieces[i])
            i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # torch loads only once the command line is known to be good
    from orchestration.experiment.config import check_generator, load_config
    from orchestration.experiment.tables import recompute
    from orchestration.processes import stop_signals
    from trainer.errors import Interrupted, TrainerError

    try:
        if args.command == "table":
            text = recompute(args.folder)
            print(text)
            if args.check and (args.folder / "table.md").read_text() != text:
                print(
                    "hinted-experiment: table.md differs from the recomputed table", file=sys.stderr
                )
                return 1
            if args.write:
                rewrite(args.folder, text)
            if args.by_altitude is not None:
                print(altitude_bands(args.folder, args.by_altitude))
            return 0
        if args.command == "merge":
            merge(args.folder, args.sources)
            return 0
        if args.command == "diagnose":
            from orchestration.experiment.diagnose import diagnose

            if args.count < 1:
                raise TrainerError(f"--count {args.count}: give at least one sample")
            report(args.folder / "diagnosis.md", diagnose(args.folder, args.count))
            return 0
        if args.command == "modes":
            from orchestration.experiment.modefit import mode_fit

            report(args.folder / "modes.md", mode_fit(args.folder))
            return 0
        if args.command == "average":
            from orchestration.experiment.average import average

            text = average(args.folders)
            if args.out is None:
                print(text)
            else:
                args.out.mkdir(parents=True, exist_ok=True)
                report(args.out / "table.md", text)
            return 0
        if args.command == "verify":
            from orchestration.experiment.verify import render, verify_folder

            if args.table or args.check:
                text = render(args.folder)
                print(text)
                if args.check and (args.folder / "verify.md").read_text() != text:
                    print("hinted-experiment: verify.md differs from the recomputed one",
                          file=sys.stderr)  # fmt: skip
                    return 1
                return 0

            for flag, n, low in (("--count", args.count, 1), ("--tune", args.tune, 2),
                                 ("--match-count", args.match_count, 0), ("--hints", args.hints, 1)):  # fmt: skip
                if n < low:
                    raise TrainerError(f"{flag} {n}: give at least {low}")
            scores = tuple(args.scores.split(",")) if args.scores else None
            report(
                args.folder / "verify.md",
                verify_folder(
                    args.folder, args.count, args.tune, args.match_count, args.hints, scores
                ),
            )
            return 0
        if args.command == "intervals":
            from orchestration.experiment.intervals import intervals

            report(args.folder / "intervals.md", intervals(args.folder, args.resamples, args.seed))
            return 0
        from orchestration.experiment.run import Runner  # torch, only for training

        if args.until_step is not None and args.until_step < 1:
            raise TrainerError(f"--until-step {args.until_step}: give a step of at least 1")
        if args.max_minutes is not None and args.max_minutes <= 0:
            raise TrainerError(f"--max-minutes {args.max_minutes}: give a positive wall time")

        cfg = load_config(args.config)
        check_generator(cfg, args.config)  # before any process starts
        seeds = args.seeds if args.seeds is not None else cfg.seeds
        if args.steps is not None:  # config.yaml records the budget the models trained for
            if args.steps < 1:
                raise TrainerError(f"--steps {args.steps}: train for at least one step")
            key = "sweep_steps" if args.command == "sweep" else "steps"
            cfg = cfg.model_copy(update={key: args.steps})
        if args.command == "sweep":
            runner = Runner(
                cfg,
                args.out or Path("runs") / f"{cfg.name}-sweep",
                args.until_step,
                args.max_minutes,
            )
            with stop_signals(lambda _sig: runner.request_stop()):
                runner.sweep(seeds, cfg.sweep_steps or cfg.steps)
            return 0
        specs = cfg.models
        if args.models:
            labels = [s.label for s in specs]
            wanted = split_labels(args.models, labels)
            unknown = [w for w in wanted if w not in labels]
            if unknown:
                raise TrainerError(
                    f"--models: no model labelled {unknown} in {args.config}; labels: {labels}"
                )
            specs = [s for s in specs if s.label in wanted]
        runner = Runner(cfg, args.out or Path("runs") / cfg.name, args.until_step, args.max_minutes)
        # SIGTERM, SIGINT: the model in training saves a checkpoint, the generators stop
        with stop_signals(lambda _sig: runner.request_stop()):
            runner.run(specs, seeds, cfg.steps)
        return 0
    except PieceDone as e:
        print(
            f"hinted-experiment: {e}; every checkpoint is written: rerun with a later "
            "--until-step (or none) to go on",
            file=sys.stderr,
        )
        return PIECE_DONE
    except Interrupted as e:
        print(f"hinted-experiment: {e}; rerun the same command to resume", file=sys.stderr)
        return 130
    except (TrainerError, OrchestrationError) as e:
        print(f"hinted-experiment: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
