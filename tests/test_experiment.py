"""hinted-experiment end to end at a tiny budget; the table recomputes from the predictions."""

from __future__ import annotations

import csv
import gzip
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from orchestration.experiment.cli import main, merge
from orchestration.experiment.config import load_config, slug
from trainer.errors import TrainerError

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "name": "tiny",
    "generator": {
        "synthetic_size": 512,
        "altitude": [300, 400],
        "width": 32,
        "height": 32,
        "batch_size": 16,
    },
    "generators": 1,
    "backbone": "small",
    "steps": 24,
    "seeds": [0, 1],
    "eval_count": 24,
    "eval_every": 12,
    "max_iter": 5,
    "whitening_poses": 1000,
    "timeout_s": 300,
    "models": [
        {"label": "PoseNet2", "kind": "posenet2"},
        {"label": "Hinted Residual", "kind": "hinted_residual"},
    ],
}


@pytest.mark.slow
def test_tiny_experiment_end_to_end_and_its_table_recomputes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "out"
    # one seed, then another into the same --out: the second adds to the first
    assert main(["run", str(cfg), "--out", str(out), "--seeds", "0"]) == 0
    assert "over 1 seed(s) (0)" in (out / "table.md").read_text()
    # the folder records the filter its crops were rendered with (the default, named none)
    assert yaml.safe_load((out / "config.yaml").read_text())["generator"]["filter"] == "ladder"
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(out), "--seeds", "1", "--models", "PoseNet2"]) == 0
    partial = (out / "table.md").read_text()
    assert "over 2 seed(s) (0, 1)" in partial
    assert next(x for x in partial.splitlines() if x.startswith("| Hinted Residual |")).endswith(
        "seed(s) 0 only |"
    )
    assert main(["run", str(cfg), "--out", str(out), "--seeds", "1"]) == 0
    printed = capsys.readouterr().out
    table = (out / "table.md").read_text()
    assert table in printed or table.strip() in printed
    for name in (
        "uninformed first hint",
        "informed first hint",
        "| mean pose (trivial) |",
        "| PoseNet2 |",
        "| Hinted Residual |",
    ):
        assert name in table
    assert "over 2 seed(s) (0, 1)" in table
    with (out / "predictions.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert (
        len(rows) == 2 * (3 * 3 + 1) * 24
    )  # seeds x ((models + mean pose) x row sets + the fix) x samples
    assert {r["start"] for r in rows} == {"uninformed", "informed", "uninformed-train"}
    # the mean pose is one pose, the mean of the held-out training-date poses, for every seed
    # and row set (not a model's whitening: it would move with the rows and seeds trained)
    held = np.load(out / "eval_set_train.npz")["poses"]
    means = {
        tuple(float(r[k]) for k in ("pred_x", "pred_y", "pred_altitude"))
        for r in rows
        if r["model"] == "mean pose (trivial)"
    }
    assert len(means) == 1 and np.allclose(next(iter(means)), held[:, :3].mean(axis=0), atol=0.5)
    assert "Training scenes (held-out poses of the training dates)" in table
    for plot in (
        "error_distributions.png",
        "median_vs_iteration.png",
        "convergence.png",
        "footprints.jpg",
    ):
        assert (out / plot).stat().st_size > 1000, plot
    # the diagnosis of the folder: the hinted row's hint following, every row's headings
    assert main(["diagnose", str(out), "--count", "24"]) == 0
    diagnosis = (out / "diagnosis.md").read_text()
    assert "hinted-residual (hinted_residual, step 24)" in diagnosis
    assert "posenet2 (" not in diagnosis  # no hint to follow
    assert "d answer / d hint" in diagnosis and "| PoseNet2 |" in diagnosis
    assert main(["diagnose", str(tmp_path / "nothing")]) == 1
    # every row checked against the map, beside the matcher, on the same samples
    args = ["verify", str(out), "--count", "6", "--tune", "4", "--match-count", "2"]
    assert main([*args, "--scores", "ncc,gradient"]) == 0
    verified = (out / "verify.md").read_text()
    for row in (
        "| matcher (NCC, 5 altitudes x 36 headings, whole map) |",
        "| seed-0/posenet2 (posenet2) |",
        "| seed-0/posenet2 (posenet2) + refine |",
        "| seed-1/hinted-residual (hinted_residual) + verify |",
        "| seed-1/hinted-residual (hinted_residual) + verify + refine |",
    ):
        assert row in verified, row
    assert "## The first 2 samples, beside the matcher" in verified
    assert "## All 6 samples" in verified
    with gzip.open(out / "verify_predictions.csv.gz", "rt") as fh:
        answers = list(csv.DictReader(fh))
    assert len(answers) == 2 * (2 + 3) * 6 + 2  # seeds x (PoseNet2 rows + hinted rows) + matcher
    hinted = [a for a in answers if a["row"].endswith("+ verify")]
    assert all(json.loads(a["hypotheses"]) and a["score"] for a in hinted)
    assert main([*args, "--scores", "sift"]) == 1  # an unknown score, in one line
    # the tables recompute from the predictions and verify.json alone, and --check holds them
    assert main(["verify", str(out), "--check"]) == 0
    (out / "verify.md").write_text(verified.replace("| 2 |", "| 3 |", 1) + "x")
    assert main(["verify", str(out), "--check"]) == 1
    assert main(["verify", str(tmp_path / "nothing"), "--table"]) == 1
    assert json.loads((out / "verify.json").read_text())["matcher"] == 2
    assert (out / "config.yaml").is_file() and (out / "runs.json").is_file()
    log = (out / "runs" / "seed-1" / "hinted-residual" / "train_log.csv").read_text()
    header = log.splitlines()[0]
    assert "eval_lateral_m" in header and len(log.splitlines()) >= 3
    assert "eval_train_lateral_m" in header  # the convergence on held-out training poses too
    curve = json.loads((out / "runs.json").read_text())["seeds"]["1"]["PoseNet2"]["convergence"]
    assert [len(p) for p in curve] == [7, 7] and all(p[4] > 0 for p in curve)
    # the table from the per-sample predictions alone equals the one written
    assert main(["table", str(out), "--check"]) == 0
    (out / "table.md").write_text(table.replace("| PoseNet2 |", "| PoseNet-2 |"))
    assert main(["table", str(out), "--check"]) == 1
    # --write puts the recomputed table back and draws the plots again from the results
    (out / "convergence.png").unlink()
    assert main(["table", str(out), "--write"]) == 0
    assert (out / "table.md").read_text() == table
    assert (out / "convergence.png").stat().st_size > 1000
    check_merge(tmp_path, out, table, rows)


def _split(src: Path, dst: Path, rows: list[dict[str, str]], seed: str) -> None:
    """A copy of ``src`` holding one seed, as a run of that seed alone would have written."""
    dst.mkdir()
    (dst / "config.yaml").write_text((src / "config.yaml").read_text())
    runs = json.loads((src / "runs.json").read_text())
    runs["seeds"] = {seed: runs["seeds"][seed]}
    if seed == "0":  # as written before runs.json kept the curves: only the training logs have them
        for label, stats in runs["seeds"][seed].items():
            if stats.pop("convergence", None):
                log = src / "runs" / "seed-0" / slug(label) / "train_log.csv"
                (dst / log.relative_to(src)).parent.mkdir(parents=True)
                shutil.copy(log, dst / log.relative_to(src))
    (dst / "runs.json").write_text(json.dumps(runs))
    with (dst / "predictions.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(r for r in rows if r["seed"] == seed)


def check_merge(tmp_path: Path, out: Path, table: str, rows: list[dict[str, str]]) -> None:
    a, b = tmp_path / "seed-0", tmp_path / "seed-1"
    _split(out, a, rows, "0")
    _split(out, b, rows, "1")
    merged = tmp_path / "merged"
    assert main(["merge", str(merged), str(a), str(b)]) == 0
    assert (merged / "table.md").read_text() == table
    assert main(["table", str(merged), "--check"]) == 0
    # the curves travel in runs.json, also those read from a source's training logs
    assert (merged / "convergence.png").stat().st_size > 1000
    curves = json.loads((merged / "runs.json").read_text())["seeds"]
    assert all(curves[seed]["Hinted Residual"]["convergence"] for seed in ("0", "1"))
    # the same seed twice is refused, and nothing is written
    before = (merged / "predictions.csv").read_bytes()
    assert main(["merge", str(merged), str(b)]) == 1
    assert (merged / "predictions.csv").read_bytes() == before
    # other samples, or another config, are refused with the folder named
    other = tmp_path / "other"
    _split(out, other, [r | {"x": str(float(r["x"]) + 5)} for r in rows], "1")
    with pytest.raises(TrainerError, match=r"other: its \w+ sample 0 is not the one"):
        merge(tmp_path / "m2", [a, other])
    cfg = yaml.safe_load((b / "config.yaml").read_text())
    (b / "config.yaml").write_text(yaml.safe_dump({**cfg, "steps": 99}))
    with pytest.raises(TrainerError, match=r"seed-1: its config differs .* in steps"):
        merge(tmp_path / "m3", [a, b])
    assert not (tmp_path / "m2").exists() and not (tmp_path / "m3").exists()


def test_configs_in_the_repository_are_valid(tmp_path: Path) -> None:
    from orchestration.experiment.config import check_generator, read_config

    for path in sorted((ROOT / "experiments").glob("*.yaml")):
        cfg = load_config(path)
        check_generator(cfg, path)  # the generator: section, by the generator's own settings
        # the long runs, the precision check and the OSCD self-hint sweeps (issue 13) keep the
        # baseline and the hinted rows that compete with it; the synthetic sweep compares
        # Hinted Residual rows only (its PoseNet2 is synthetic.yaml's), and so does the
        # half-turn remedy (its PoseNet2 is diagnosis-low's, lookalikes-low's or
        # lookalikes-high's, at the same steps and seed)
        kinds = {"hinted_residual"}
        if path.stem not in (
            "synthetic-selfhint",
            "diagnosis-flip",
            "flip-low",
            "flip-high",
            "prior-high",
        ):
            kinds.add("posenet2")
        # the many-valued experiment (issue 26), its diagnosis (issue 36) and the dates and skies
        # (issue 42: PoseNet2 and the best hinted row) set PoseNet2 against Hinted Residual rows
        if not path.stem.endswith(
            ("-long", "-selfhint", "-precision")
        ) and not path.stem.startswith(("lookalikes", "diagnosis", "flip", "looks", "prior")):
            kinds.add("hinted_embedding")
        assert {m.kind for m in cfg.models} >= kinds, path.name
        # a committed results folder's config names the filter its crops were rendered with,
        # and its experiment the same one: a rerun renders as the results did (issue 37)
        done = ROOT / "results" / cfg.name / "config.yaml"
        if done.is_file():
            recorded = yaml.safe_load(done.read_text())["generator"].get("filter")
            assert recorded in ("fast", "exact", "ladder"), (path.name, recorded)
            assert cfg.generator.get("filter") == recorded, path.name
            # and the training dates' poses as its results drew them (issue 36)
            assert read_config(done).train_eval_seed == cfg.train_eval_seed, path.name
    paper = load_config(ROOT / "experiments" / "paper.yaml")
    assert (paper.backbone, paper.steps, paper.generator["width"]) == ("googlenet", 500_000, 224)
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmodels: [{label: a, kind: nope}]\n")
    with pytest.raises(
        TrainerError, match=r"not a valid experiment config: models\.0\.kind: Input should be"
    ) as e:
        load_config(bad)
    assert "\n" not in str(e.value)  # one line, not pydantic's dump
    assert main(["run", str(tmp_path / "missing.yaml")]) == 1


@pytest.mark.slow
def test_tiny_sweep_trains_each_hint_scale_and_a_mixture(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                **TINY,
                "seeds": [0],
                "sweep_scales": [0.1, 1.0],
                "sweep_mixture": [0.1, 1.0],
                "sweep_steps": 12,
            }
        )
    )
    out = tmp_path / "sweep"
    assert main(["sweep", str(cfg), "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    for row in (
        "| hinted_residual sigma 0.1 |",
        "| hinted_residual sigma 1 |",
        "| hinted_residual mixture 0.1/1 |",
    ):
        assert row in table
    assert (out / "hint_scale.png").stat().st_size > 1000
    assert main(["table", str(out), "--check"]) == 0


def test_a_run_refuses_an_out_folder_of_other_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "out"
    out.mkdir()
    (out / "config.yaml").write_text(yaml.safe_dump({**TINY, "eval_count": 99}))
    # refused before any generator starts, with the setting named
    assert main(["run", str(cfg), "--out", str(out)]) == 1
    assert "differs from" in capsys.readouterr().err
    # a folder written before configs recorded a filter was rendered with exact, then the
    # default: a run under today's default (ladder) is refused, not mixed into its table
    (out / "config.yaml").write_text(yaml.safe_dump(TINY))
    assert main(["run", str(cfg), "--out", str(out)]) == 1
    assert "in generator" in capsys.readouterr().err
    # --steps is part of the settings: another budget is another folder
    recorded = {**TINY, "generator": {**TINY["generator"], "filter": "ladder"}}
    (out / "config.yaml").write_text(yaml.safe_dump(recorded))
    assert main(["run", str(cfg), "--out", str(out), "--steps", "7"]) == 1
    assert "in steps" in capsys.readouterr().err
    assert main(["run", str(cfg), "--out", str(out), "--steps", "0"]) == 1
    assert "at least one step" in capsys.readouterr().err
    assert not (out / "runs.json").exists()


@pytest.mark.slow
def test_a_long_run_goes_in_pieces_that_resume(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """--until-step pauses every model at that step (exit 3, checkpoints written, no table);
    the same command without it goes on from there, one curve from step 0 to the end."""
    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    tiny = {**TINY, "seeds": [0], "models": TINY["models"][:1]}
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny))
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--until-step", "10"]) == 3
    assert "paused at step 10 of 24" in capsys.readouterr().err
    log = out / "runs" / "seed-0" / slug("PoseNet2") / "train_log.csv"
    with log.open() as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [10]
    assert not (out / "table.md").exists()
    assert main(["run", str(cfg), "--out", str(out), "--until-step", "0"]) == 1  # a bad limit
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    with log.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [10, 12, 24]
    assert all(r["eval_lateral_m"] for r in rows)  # the convergence curve runs across pieces
    runs = json.loads((out / "runs.json").read_text())
    stats = runs["seeds"]["0"]["PoseNet2"]
    assert stats["steps"] == 24 and [c[0] for c in stats["convergence"]] == [10, 12, 24]
    assert "| PoseNet2 |" in (out / "table.md").read_text()


@pytest.mark.slow
def test_hinted_rows_are_also_evaluated_from_several_hints_by_each_rule(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """multi_hints K: each hinted row gets one row per rule of multi_choose, on the uninformed
    starts, with the hypotheses kept per image; PoseNet2 (no hint) gets none."""
    from trainer.infer.predictions import read_predictions

    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    tiny = {
        **TINY,
        "seeds": [0],
        "steps": 12,
        "multi_hints": 6,
        "multi_choose": ["consensus", "residual"],
    }
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny))
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    runs = json.loads((out / "runs.json").read_text())
    multi = ["Hinted Residual, 6 hints, consensus", "Hinted Residual, 6 hints, residual"]
    assert runs["models"] == ["PoseNet2", "Hinted Residual", *multi]
    assert runs["seeds"]["0"][multi[0]]["steps"] == 12
    table = (out / "table.md").read_text()
    for label in multi:
        assert table.count(f"| {label} |") == 2  # the test scenes and the training ones
    rows = [r for r in read_predictions(out / "predictions.csv") if r["model"] == multi[0]]
    assert {r["start"] for r in rows} == {"uninformed", "uninformed-train"}
    assert len(rows) == 2 * tiny["eval_count"]
    assert all(1 <= int(r["hypotheses"]) <= 6 for r in rows)
    with pytest.raises(TrainerError, match="multi_choose"):
        bad = tmp_path / "bad.yaml"
        bad.write_text(yaml.safe_dump({**tiny, "multi_choose": ["vote"]}))
        load_config(bad)


def test_errors_by_altitude_band_are_medians_of_the_samples_in_each_band() -> None:
    from orchestration.experiment.tables import by_altitude

    def row(seed: int, model: str, index: int, altitude: float, err: float, modes: int) -> dict:
        return {"seed": seed, "model": model, "start": "uninformed", "index": index,
                "altitude": altitude, "lateral_m": err, "modes": modes}  # fmt: skip

    rows = []
    for seed in (0, 1):
        for i, (alt, modes) in enumerate([(1100, 3), (1500, 1), (1900, 1), (3000, 1), (6000, 1)]):
            rows.append(row(seed, "PoseNet2", i, alt, 100.0 * (i + 1) + seed * 10, modes))
    runs = {"models": ["PoseNet2"], "seeds": {"0": {}, "1": {}}}
    text = by_altitude(rows, runs, [1000, 2000, 5000])
    lines = text.splitlines()
    assert "| model | 1,000-2,000 m | 2,000-5,000 m |" in lines
    # per band: three samples (one of them many-valued), then one; 6 km lies outside both
    assert "| samples | 3 (1 many-valued) | 1 (0 many-valued) |" in lines
    # seed 0: medians 200 and 400; seed 1: 210 and 410; their means
    assert "| PoseNet2 | 205 | 405 |" in lines
    for bad in ([1000], [2000, 1000]):
        with pytest.raises(TrainerError, match=r"--by-altitude .*ascending altitudes"):
            by_altitude(rows, runs, bad)


def test_models_takes_labels_that_hold_commas() -> None:
    """--models is comma-separated, and a label such as "Hinted Residual (hint noise 1, self P
    0.5 K 3)" holds a comma itself: the longest known label wins; an unknown name stays as
    given, for the error that names it."""
    from orchestration.experiment.cli import split_labels

    labels = [
        "PoseNet2",
        "Hinted Residual (hint noise 1)",
        "Hinted Residual (hint noise 1, self P 0.5 K 3)",
    ]
    assert split_labels("PoseNet2,Hinted Residual (hint noise 1, self P 0.5 K 3)", labels) == [
        "PoseNet2",
        "Hinted Residual (hint noise 1, self P 0.5 K 3)",
    ]
    assert split_labels("Hinted Residual (hint noise 1), nope", labels) == [
        "Hinted Residual (hint noise 1)",
        "nope",
    ]
    code = main(["run", str(ROOT / "experiments" / "oscd-pisa-long.yaml"), "--models", "nope"])
    assert code == 1


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("backbone: resnet19\n", r"backbone: Input should be 'googlenet', .* or 'small'"),
        (
            "generator: {batch_sise: 32}\n",
            r"generator\.batch_sise: hinted-generator run has no "
            r"such setting \(did you mean batch_size\?\)",
        ),
        (
            "generator: {batch_size: many}\n",
            r"generator\.batch_size: Input should be a valid "
            "integer",
        ),
        ("generator: {altitude: [400, 300]}\n", r"generator\.altitude: .*min <= max"),
        ("generator: {seed: 3}\n", r"generator\.seed: set by the experiment itself"),
        ("steps: lots\n", r"steps: Input should be a valid integer"),
    ],
)
def test_a_bad_config_fails_in_one_line_before_any_child_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, says: str
) -> None:
    import psutil

    path = tmp_path / "bad.yaml"
    path.write_text("name: bad\n" + text + "models: [{label: a, kind: posenet2}]\n")
    out = tmp_path / "out"
    before = set(psutil.Process().children(recursive=True))
    assert main(["run", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"hinted-experiment: {path}: ") and re.search(says, err), err
    assert not out.exists() and set(psutil.Process().children(recursive=True)) <= before


def test_the_training_dates_poses_are_drawn_apart_from_the_test_poses(tmp_path: Path) -> None:
    from orchestration.experiment.config import ExperimentConfig, read_config, write_config

    row = [{"label": "P", "kind": "posenet2"}]
    cfg = ExperimentConfig.model_validate({"name": "x", "eval_seed": 7, "models": row})
    assert cfg.train_eval_seed == 8  # apart from the test set's poses
    given = {"name": "x", "train_eval_seed": 7, "models": row}
    assert ExperimentConfig.model_validate(given).train_eval_seed == 7
    # a results folder written before the setting drew them with eval_seed: it reads so, and
    # a rerun under today's default is refused rather than mixed into its table
    write_config(tmp_path / "config.yaml", cfg)
    text = (tmp_path / "config.yaml").read_text()
    (tmp_path / "config.yaml").write_text(
        "\n".join(x for x in text.splitlines() if not x.startswith("train_eval_seed")) + "\n"
    )
    assert read_config(tmp_path / "config.yaml").train_eval_seed == 7


def test_extra_many_valued_samples_prior_rows_and_cloudy_sets_go_where_they_belong(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ambiguous_count draws the test set on, keeping many-valued samples only: they are in
    the many-valued tables, never in the all-sample ones. multi_choose prior runs on the
    informed starts; cloudy row sets hold the clear sets' samples under clouds."""
    from orchestration.experiment.tables import summarize, summarize_modes
    from trainer.infer.predictions import read_predictions

    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    tiny = {
        **TINY,
        "generator": {"synthetic_size": 1024, "synthetic_lookalike_px": 400, "width": 32,
                      "height": 32, "hfov_deg": 40, "batch_size": 16, "altitude": [3000, 5000]},
        "seeds": [0], "steps": 12, "eval_count": 40, "ambiguous_count": 6,
        "informed_sigma": 1280, "multi_hints": 4, "multi_choose": ["consensus", "prior"],
        "cloudy": [[0.1, 0.3]],
    }  # fmt: skip
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny))
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    rows = read_predictions(out / "predictions.csv")
    extra = [r for r in rows if r.get("extra") == "1"]
    plain = [r for r in rows if r.get("extra") != "1"]
    assert extra and all(int(r["modes"]) > 1 and int(r["index"]) >= 40 for r in extra)
    assert {r["start"] for r in extra} == {"uninformed", "informed"}  # test scenes, clear
    n_many = len(
        {
            r["index"]
            for r in plain
            if r["start"] == "uninformed" and str(r.get("modes") or "1") not in ("", "1")
        }
    )
    n_extra = len(
        {r["index"] for r in extra if r["model"] == "PoseNet2" and r["start"] == "uninformed"}
    )
    assert n_many + n_extra >= 6
    runs = json.loads((out / "runs.json").read_text())
    summary = summarize(rows, runs)
    for key, s in summary.items():  # the all-sample medians are of the first eval_count only
        start, model = key.split("|")
        mine = [float(r["lateral_m"]) for r in plain if r["start"] == start and r["model"] == model]
        assert s["lateral_m"] == pytest.approx(float(np.median(mine))), key
    modes = summarize_modes(rows)
    assert modes["uninformed|PoseNet2"]["samples"] == n_many + n_extra
    prior = [r for r in rows if r["model"] == "Hinted Residual, 4 hints, prior"]
    assert prior and {r["start"] for r in prior} == {"informed"}
    consensus = [r for r in rows if r["model"] == "Hinted Residual, 4 hints, consensus"]
    assert {r["start"] for r in consensus} == {"uninformed", "uninformed-train"}
    cloudy = {r["start"] for r in rows if "-clouds-" in r["start"]}
    assert cloudy == {"uninformed-clouds-10-30%", "uninformed-train-clouds-10-30%"}
    clear = np.load(out / "eval_set.npz")
    clouded = np.load(out / "eval_set_clouds-10-30.npz")
    assert np.array_equal(clear["poses"], clouded["poses"])
    assert not np.array_equal(clear["images"], clouded["images"])
    table = (out / "table.md").read_text()
    assert "under synthetic clouds (10-30 % cover" in table
    assert main(["table", str(out), "--check"]) == 0


def test_a_folder_whose_training_poses_are_the_test_poses_says_so(tmp_path: Path) -> None:
    """results/oscd-pisa drew its training dates' poses with eval_seed itself (before
    train_eval_seed): its table calls them the test set's poses, not held out; the same
    folder with poses of their own seed calls them held out."""
    from orchestration.experiment.tables import TRAINING_HELD_OUT, TRAINING_SAME_POSES, recompute

    out = tmp_path / "pisa"
    shutil.copytree(ROOT / "results" / "oscd-pisa", out)
    text = recompute(out)
    assert TRAINING_SAME_POSES in text and TRAINING_HELD_OUT not in text
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    cfg["train_eval_seed"] = cfg.get("eval_seed", 12345) + 1
    (out / "config.yaml").write_text(yaml.safe_dump(cfg))
    text = recompute(out)
    assert TRAINING_HELD_OUT in text and TRAINING_SAME_POSES not in text
