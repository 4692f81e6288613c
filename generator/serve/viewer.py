"""The browser viewer (``GET /viewer``): a scene's overview with a footprint to drag and
rotate beside its live crop, a seeded batch's footprints, a run's predictions, and a drop
zone for ``hinted-locate serve``.

The page is one static HTML file (``static/viewer.html``: plain HTML and JavaScript, no
build step, nothing fetched from elsewhere). What it needs beyond the preview's own
endpoints is here: the camera and altitude range (``/viewer/config``), poses drawn as the
generator draws them (``/poses/random``), and the run folders under ``--runs`` with their
per-sample predictions (``/runs``, ``/runs/{name}/predictions``), read with the standard
library: the generator imports nothing of the trainer.

A 6-DoF run (posed images: ``predictions_6dof.csv``, with the image index and thumbnails of
protocols/posed_images.py) has a page of its own, ``/viewer/6dof?run=NAME``: its cameras in
plan and elevation, true and predicted, each with its optical axis; a hinted row's
refinement path; the per-image errors, sortable; an image beside its nearest training
image. Its rows come from ``/runs/{name}/posed``, its thumbnails from
``/runs/{name}/thumbs/{split}/{key}.jpg`` (files of the run folder, named by number only).

A damaged run file (cut, corrupt, binary, a missing column, refinement paths of another
shape, or more than ``MAX_RUN_FILE_BYTES`` of text) is the run's state, not a server fault:
its requests answer 409 with the reason, naming the file relative to ``--runs`` (never a
server path); ``/runs`` lists the run with that reason and the viewer greys it; the server
logs one line per damaged file, once (again only when the file changes).
"""

from __future__ import annotations

import csv
import functools
import logging
import math
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import FastAPI, Query
from fastapi import Path as Path_
from fastapi.responses import FileResponse, HTMLResponse
from pydantic import BaseModel, Field

from generator.errors import RunDataError, UnknownRunError
from generator.render.camera import PoseSampler
from generator.scenes.regions import Region
from generator.serve.batches import eval_seeds
from protocols import Camera
from protocols.posed_images import NAME as IMAGE_INDEX
from protocols.posed_images import read_index, thumb_path
from protocols.predictions import (
    FIELDS,
    FIELDS_6DOF,
    NAME_6DOF,
    TRAJECTORIES,
    predictions_file,
    read_rows,
    read_trajectories,
)

log = logging.getLogger("hinted.viewer")

MAX_POSES = 512  # footprints per /poses/random request
MAX_ROWS = 2000  # predictions per /runs/{name}/predictions request
RUN_DEPTH = 3  # how deep under --runs a run folder may sit
MAX_RUN_FILE_BYTES = 256 * 2**20  # a run file's text (a .gz file's once decompressed)


class RunInfo(BaseModel):
    """A run folder under ``--runs`` and what is wrong with its files, if anything."""

    name: str = Field(description="its path under --runs, with /")
    kind: str = Field(
        "aerial", description="aerial (predictions.csv) or 6dof (predictions_6dof.csv)"
    )
    damaged: str | None = Field(
        None, description="why a file of the run cannot be read (None: both read)"
    )
    predictions: bool = Field(description="whether its predictions can be drawn")


def run_folders(root: Path | None) -> dict[str, Path]:
    """Run name (its path under ``root``, with /) to folder, for every folder holding
    predictions (aerial or 6-DoF), at most ``RUN_DEPTH`` levels down. Names come only from
    this listing, so a request can name no folder outside ``root``."""
    if root is None or not root.is_dir():
        return {}
    found: dict[str, Path] = {}
    frontier = [root]
    for _ in range(RUN_DEPTH + 1):
        nxt = []
        for folder in frontier:
            if predictions_file(folder) or predictions_file(folder, NAME_6DOF):
                found[folder.relative_to(root).as_posix() or "."] = folder
            try:
                nxt += sorted(p for p in folder.iterdir() if p.is_dir() and not p.is_symlink())
            except OSError:
                continue
        frontier = nxt
    return found


def _relative(text: str, root: Path) -> str:
    """``text`` with the paths under ``root`` written relative to it: no server path
    leaves the server."""
    for prefix in {str(root), str(root.resolve())}:
        text = text.replace(prefix + "/", "").replace(prefix, "--runs")
    return text


def _text_size(path: Path, cap: int) -> int:
    """The bytes of text in ``path`` (decompressed, for a .gz), counted up to ``cap + 1``."""
    if path.suffix != ".gz":
        return path.stat().st_size
    z, n = zlib.decompressobj(wbits=31), 0  # gzip; members past the first are not counted
    with path.open("rb") as fh:
        while n <= cap and (chunk := fh.read(2**20)):
            n += len(z.decompress(chunk, cap + 1 - n))
            while z.unconsumed_tail and n <= cap:
                n += len(z.decompress(z.unconsumed_tail, cap + 1 - n))
    return n


def _check_size(path: Path) -> None:
    n = _text_size(path, MAX_RUN_FILE_BYTES)
    if n > MAX_RUN_FILE_BYTES:
        raise ValueError(
            f"{path}: more than {MAX_RUN_FILE_BYTES >> 20} MiB of text, above what the viewer reads"
        )


@dataclass(frozen=True)
class _Verdict:
    kind: str  # aerial or 6dof
    predictions: str | None  # why the predictions cannot be read
    trajectories: str | None  # why the refinement paths cannot be read
    images: str | None = None  # why a 6-DoF run's image index cannot be read


_verdicts: dict[tuple[str, int, int], str | None] = {}  # (file, mtime, size) -> problem


def _file_problem(path: Path, read: Any, root: Path) -> str | None:
    """Why ``read(path)`` fails (relative to ``root``), or None; judged once while the file
    stays as it is, and a damaged file logged once."""
    try:
        st = path.stat()
    except OSError:
        return None  # gone or not there: nothing to read, nothing damaged
    key = (str(path), st.st_mtime_ns, st.st_size)
    if key not in _verdicts:
        try:
            _check_size(path)
            read(path)
            problem = None
        except (OSError, csv.Error, ValueError, zlib.error, EOFError) as e:
            name, problem = _relative(str(path), root), _relative(str(e), root)
            if name not in problem:  # a decompressor's message names no file
                problem = f"{name}: {problem}"
            log.warning("a run file is damaged: %s", problem)
        if len(_verdicts) > 4096:  # files of long-gone runs
            _verdicts.clear()
        _verdicts[key] = problem
    return _verdicts[key]


def run_kind(folder: Path) -> str:
    """``6dof`` for a folder of 6-DoF predictions alone, else ``aerial``."""
    six = predictions_file(folder, NAME_6DOF) is not None
    return "6dof" if six and predictions_file(folder) is None else "aerial"


def run_verdict(root: Path, folder: Path) -> _Verdict:
    """What is wrong with ``folder``'s predictions, refinement paths and (a 6-DoF run's)
    image index."""
    trajectories = _file_problem(folder / TRAJECTORIES, lambda p: read_trajectories(p.parent), root)
    preds = predictions_file(folder)
    if run_kind(folder) == "6dof" and (six := predictions_file(folder, NAME_6DOF)) is not None:
        return _Verdict(
            "6dof",
            _file_problem(six, lambda p: predictions_rows(p, FIELDS_6DOF), root),
            trajectories,
            _file_problem(folder / IMAGE_INDEX, lambda p: read_index(p.parent), root),
        )
    return _Verdict(
        "aerial",
        None if preds is None else _file_problem(preds, predictions_rows, root),
        trajectories,
    )


@functools.lru_cache(maxsize=4)
def _rows(
    path: str, mtime_ns: int, size: int, fields: tuple[str, ...]
) -> tuple[dict[str, str], ...]:
    """A predictions file's rows, parsed once while it stays as it is (its modification time
    and size are the key: a run rewritten in place is read again; a bad file is not kept)."""
    return tuple(read_rows(Path(path), list(fields)))


def predictions_rows(path: Path, fields: list[str] | None = None) -> tuple[dict[str, str], ...]:
    """``read_rows`` of ``path`` (the aerial columns, or ``fields``), from the cache of the
    last few files the viewer read: a long run's file of tens of thousands of rows is parsed
    once, not at every request."""
    st = path.stat()
    return _rows(str(path), st.st_mtime_ns, st.st_size, tuple(fields or FIELDS))


@functools.lru_cache(maxsize=4)
def _index(path: str, mtime_ns: int, size: int) -> dict[str, Any] | None:
    return read_index(Path(path).parent)


def image_index(folder: Path) -> dict[str, Any] | None:
    """``read_index`` of a run folder, parsed once while the file stays as it is."""
    path = folder / IMAGE_INDEX
    try:
        st = path.stat()
    except OSError:
        return None
    return _index(str(path), st.st_mtime_ns, st.st_size)


def _number(row: dict[str, str], key: str) -> float:
    v = float(row[key])
    if not math.isfinite(v):
        raise ValueError(f"{key} is {v}")
    return v


def _step(step: Any, width: int = 4) -> list[float] | None:
    """One step of a refinement path, ``[x, y, altitude, yaw]`` (``width`` 7: ``[x, y, z, qw,
    qx, qy, qz]``), or None where it is not that many finite numbers (a damaged file's step
    is skipped, the others drawn)."""
    if not isinstance(step, list) or len(step) != width:
        return None
    try:
        out = [float(v) for v in step if isinstance(v, int | float) and not isinstance(v, bool)]
    except OverflowError:  # an integer past float's range
        return None
    return out if len(out) == width and all(map(math.isfinite, out)) else None


def add_viewer(
    app: FastAPI,
    region: Region,
    camera: Camera,
    altitude_range: tuple[float, float],
    *,
    max_invalid: float = 0.0,
    runs: Path | None = None,
    localize_url: str | None = None,
    errors: dict[int | str, dict[str, object]] | None = None,
) -> None:
    """The viewer's page and endpoints on ``app``; ``errors`` documents the app's error
    bodies (its 404 and 500), which these endpoints answer with too."""
    errors = errors or {}
    run_errors: dict[int | str, dict[str, Any]] = {
        code: {**errors[base], "description": what}
        for code, base, what in (
            (404, 404, "no such run under --runs"),
            (409, 500, "the run's file is damaged: the reason, naming it relative to --runs"),
        )
        if base in errors
    }
    root = runs

    def listing() -> list[RunInfo]:
        out = []
        for name, folder in sorted(run_folders(runs).items()):
            assert root is not None
            v = run_verdict(root, folder)
            out.append(
                RunInfo(
                    name=name,
                    kind=v.kind,
                    damaged=v.predictions or v.trajectories or v.images,
                    predictions=v.predictions is None,
                )
            )
        return out

    static = resources.files("generator.serve").joinpath("static")
    page = static.joinpath("viewer.html").read_text("utf-8")
    page_6dof = static.joinpath("viewer_6dof.html").read_text("utf-8")

    @app.get("/viewer", response_class=HTMLResponse, include_in_schema=False)
    def viewer() -> HTMLResponse:
        return HTMLResponse(page)

    @app.get("/viewer/6dof", response_class=HTMLResponse, include_in_schema=False)
    def viewer_6dof() -> HTMLResponse:
        return HTMLResponse(page_6dof)

    @app.get("/viewer/config")
    def viewer_config() -> dict[str, Any]:
        """What the viewer draws with: the camera, the altitude range, the runs it can show
        and where ``hinted-locate serve`` answers (None: no drop zone)."""
        return {
            "region": region.name,
            "camera": camera.model_dump(),
            "altitude": list(altitude_range),
            "runs": [r.model_dump() for r in listing()],
            "localize_url": localize_url,
        }

    @app.get("/poses/random")
    def poses_random(
        seed: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
        count: Annotated[int, Query(ge=1, le=MAX_POSES)] = 16,
    ) -> list[dict[str, float]]:
        """``count`` valid poses drawn from ``seed`` (an evaluation set's seeds), as
        ``{x, y, altitude, yaw}``: the footprints of a seeded batch."""
        sampler = PoseSampler(
            camera, region.grid, region.validity, altitude_range, max_invalid, name=region.name
        )
        out = []
        for s in eval_seeds(seed, count):
            p = sampler.sample(np.random.default_rng(s))
            out.append({"x": p.x, "y": p.y, "altitude": p.altitude, "yaw": p.yaw})
        return out

    @app.get("/runs")
    def get_runs() -> list[RunInfo]:
        """The run folders under ``--runs`` that hold predictions, each with what is wrong
        with its files (``damaged``; None where both read)."""
        return listing()

    @app.get("/runs/{name:path}/trajectory", responses=run_errors)
    def run_trajectory(
        name: str,
        model: Annotated[str, Query(max_length=200)],
        index: Annotated[int, Query(ge=0)],
    ) -> dict[str, Any]:
        """One sample's refinement path, ``[[x, y, altitude, yaw], ...]`` from its first hint
        (empty where the run kept none for it: hinted-eval keeps the first rows' paths)."""
        folder = run_folders(runs).get(name)
        if folder is None or root is None:
            raise UnknownRunError(f"no run {name!r} with predictions; see GET /runs")
        problem = run_verdict(root, folder).trajectories
        if problem is not None:
            raise RunDataError(f"{name}: cannot read its refinement paths ({problem})")
        try:
            paths = read_trajectories(folder)
        except (OSError, ValueError) as e:  # changed since it was judged
            raise RunDataError(
                f"{name}: cannot read its refinement paths ({_relative(str(e), root)})"
            ) from None
        path = paths.get(model, {}).get(str(index), [])
        width = 7 if run_kind(folder) == "6dof" else 4
        clean = [s for s in (_step(step, width) for step in path) if s is not None]
        return {"run": name, "model": model, "index": index, "path": clean}

    def rows_of_run(
        name: str, path: Path, problem: str | None, fields: list[str] | None = None
    ) -> tuple[dict[str, str], ...]:
        """A run's prediction rows; 409 naming the run where its verdict (``problem``) or
        the file, changed since it was judged, says they cannot be read."""
        assert root is not None
        again = "write them again with hinted-eval --out or hinted-experiment"
        if problem is not None:
            raise RunDataError(f"{name}: cannot read its predictions ({problem}); {again}")
        try:
            return predictions_rows(path, fields)
        except (OSError, csv.Error, ValueError, zlib.error, EOFError) as e:  # changed since
            raise RunDataError(
                f"{name}: cannot read its predictions ({_relative(str(e), root)}); {again}"
            ) from None

    @app.get("/runs/{name:path}/predictions", responses=run_errors)
    def run_predictions(
        name: str,
        limit: Annotated[int, Query(ge=1, le=MAX_ROWS)] = 200,
        model: Annotated[str | None, Query(max_length=200)] = None,
        scene: Annotated[str | None, Query(max_length=200)] = None,
    ) -> dict[str, Any]:
        """Up to ``limit`` rows of a run's predictions (of one ``model``, on one ``scene``,
        when given), with the predicted heading as an angle, and the models and scenes the
        file holds."""
        folder = run_folders(runs).get(name)
        path = predictions_file(folder) if folder is not None else None
        if folder is not None and path is None:
            raise UnknownRunError(
                f"run {name!r} is a 6-DoF run: its rows are at /runs/{name}/posed, its page "
                f"/viewer/6dof?run={name}"
            )
        if path is None or folder is None or root is None:
            raise UnknownRunError(f"no run {name!r} with predictions; see GET /runs")
        rows = rows_of_run(name, path, run_verdict(root, folder).predictions)
        models = sorted({r["model"] for r in rows if r["model"]})
        scenes = sorted({r["scene"] for r in rows if r["scene"]})
        out = []
        for r in rows:
            if (model is not None and r["model"] != model) or (
                scene is not None and r["scene"] != scene
            ):
                continue
            try:
                out.append(
                    {
                        "model": r["model"],
                        "seed": int(r["seed"]),
                        "index": int(r["index"]),
                        "scene": r["scene"],
                        **{k: _number(r, k) for k in ("x", "y", "altitude", "yaw")},
                        "pred_x": _number(r, "pred_x"),
                        "pred_y": _number(r, "pred_y"),
                        "pred_altitude": _number(r, "pred_altitude"),
                        "pred_yaw": math.atan2(_number(r, "pred_sin"), _number(r, "pred_cos")),
                        **{k: _number(r, k) for k in ("lateral_m", "heading_deg", "altitude_m")},
                    }
                )
            except (KeyError, ValueError):
                continue  # a damaged row: skipped, the others drawn
            if len(out) >= limit:
                break
        return {"run": name, "models": models, "scenes": scenes, "rows": out}

    def six_dof_run(name: str) -> tuple[Path, Path]:
        """A 6-DoF run's folder and predictions file; 404 where ``name`` is none."""
        folder = run_folders(runs).get(name)
        path = predictions_file(folder, NAME_6DOF) if folder is not None else None
        if folder is None or path is None or root is None:
            raise UnknownRunError(f"no 6-DoF run {name!r} (predictions_6dof.csv); see GET /runs")
        if predictions_file(folder) is not None:
            raise UnknownRunError(
                f"run {name!r} holds aerial predictions; its page is /viewer, not /viewer/6dof"
            )
        return folder, path

    @app.get("/runs/{name:path}/posed", responses=run_errors)
    def run_posed(
        name: str,
        limit: Annotated[int, Query(ge=1, le=MAX_ROWS)] = 500,
        model: Annotated[str | None, Query(max_length=200)] = None,
        start: Annotated[str | None, Query(max_length=200)] = None,
    ) -> dict[str, Any]:
        """Up to ``limit`` rows of a 6-DoF run's predictions (of one ``model`` and one first
        hint, ``start``: the first of the file's where not given), the quaternions as written
        (a PoseNet2 answer's unnormalised), each test image's path, thumbnail and nearest
        training image from the run's image index, and the training cameras' positions."""
        folder, path = six_dof_run(name)
        assert root is not None
        verdict = run_verdict(root, folder)
        rows = rows_of_run(name, path, verdict.predictions, FIELDS_6DOF)
        index = None if verdict.images is not None else image_index(folder)
        models = sorted({r["model"] for r in rows if r["model"]})
        starts = list(dict.fromkeys(r["start"] for r in rows if r["start"]))
        start = start if start is not None else (starts[0] if starts else None)
        test = (index or {}).get("test", []) if start and not start.endswith("-train") else []
        train = (index or {}).get("train", {})
        out = []
        for r in rows:
            if (model is not None and r["model"] != model) or r["start"] != start:
                continue
            try:
                row: dict[str, Any] = {
                    "model": r["model"],
                    "seed": int(r["seed"]),
                    "index": int(r["index"]),
                    "scene": r["scene"],
                    "iterations": int(float(r["iterations"] or 0)),
                    **{k: _number(r, k) for k in FIELDS_6DOF[5:-1]},
                }
            except (KeyError, ValueError):
                continue  # a damaged row: skipped, the others drawn
            i = row["index"]
            if 0 <= i < len(test):
                t = test[i]
                near = train.get(str(t.get("nearest")))
                row["image"] = {"path": t["path"], "thumb": bool(t.get("thumb"))}
                if near is not None:
                    row["nearest"] = {
                        "key": int(t["nearest"]), "path": near["path"], "pose": near["pose"],
                        "thumb": bool(near.get("thumb")), "distance_m": t.get("nearest_m"),
                        "angle_deg": t.get("nearest_deg"),
                    }  # fmt: skip
            out.append(row)
            if len(out) >= limit:
                break
        return {
            "run": name,
            "models": models,
            "starts": starts,
            "start": start,
            "rows": out,
            "dataset": (index or {}).get("dataset"),
            "rotation": (index or {}).get("rotation"),
            "positions": (index or {}).get("positions", []),
            "images": verdict.images
            or (None if index is not None else "no image index: write it with hinted-eval --out"),
        }

    @app.get(
        "/runs/{name:path}/thumbs/{split}/{key}.jpg",
        responses={**run_errors, 200: {"content": {"image/jpeg": {}}}},
        response_class=FileResponse,
    )
    def run_thumb(
        name: str, split: Literal["test", "train"], key: Annotated[int, Path_(ge=0)]
    ) -> FileResponse:
        """A 6-DoF run's thumbnail of test image ``key`` or of training image ``key``
        (``split``), as its image index names them."""
        folder, _ = six_dof_run(name)
        path = thumb_path(folder, split, key)
        inside = path.resolve().is_relative_to(folder.resolve())  # no link out of the run
        if not inside or not path.is_file() or path.is_symlink():
            raise UnknownRunError(f"{name}: no thumbnail of {split} image {key}")
        return FileResponse(path, media_type="image/jpeg")
