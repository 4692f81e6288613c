"""The browser viewer (``GET /viewer``): a scene's overview with a footprint to drag and
rotate beside its live crop, a seeded batch's footprints, a run's predictions, and a drop
zone for ``hinted-locate serve``.

The page is one static HTML file (``static/viewer.html``: plain HTML and JavaScript, no
build step, nothing fetched from elsewhere). What it needs beyond the preview's own
endpoints is here: the camera and altitude range (``/viewer/config``), poses drawn as the
generator draws them (``/poses/random``), and the run folders under ``--runs`` with their
per-sample predictions (``/runs``, ``/runs/{name}/predictions``), read with the standard
library: the generator imports nothing of the trainer.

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
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, Query
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, Field

from generator.errors import RunDataError, UnknownRunError
from generator.render.camera import PoseSampler
from generator.scenes.regions import Region
from generator.serve.batches import eval_seeds
from protocols import Camera
from protocols.predictions import TRAJECTORIES, predictions_file, read_rows, read_trajectories

log = logging.getLogger("hinted.viewer")

MAX_POSES = 512  # footprints per /poses/random request
MAX_ROWS = 2000  # predictions per /runs/{name}/predictions request
RUN_DEPTH = 3  # how deep under --runs a run folder may sit
MAX_RUN_FILE_BYTES = 256 * 2**20  # a run file's text (a .gz file's once decompressed)


class RunInfo(BaseModel):
    """A run folder under ``--runs`` and what is wrong with its files, if anything."""

    name: str = Field(description="its path under --runs, with /")
    damaged: str | None = Field(
        None, description="why a file of the run cannot be read (None: both read)"
    )
    predictions: bool = Field(description="whether its predictions can be drawn")


def run_folders(root: Path | None) -> dict[str, Path]:
    """Run name (its path under ``root``, with /) to folder, for every folder holding
    predictions, at most ``RUN_DEPTH`` levels down. Names come only from this listing, so a
    request can name no folder outside ``root``."""
    if root is None or not root.is_dir():
        return {}
    found: dict[str, Path] = {}
    frontier = [root]
    for _ in range(RUN_DEPTH + 1):
        nxt = []
        for folder in frontier:
            if predictions_file(folder) is not None:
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
    predictions: str | None  # why the predictions cannot be read
    trajectories: str | None  # why the refinement paths cannot be read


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


def run_verdict(root: Path, folder: Path) -> _Verdict:
    """What is wrong with ``folder``'s predictions and refinement paths."""
    preds = predictions_file(folder)
    return _Verdict(
        None if preds is None else _file_problem(preds, predictions_rows, root),
        _file_problem(folder / TRAJECTORIES, lambda p: read_trajectories(p.parent), root),
    )


@functools.lru_cache(maxsize=4)
def _rows(path: str, mtime_ns: int, size: int) -> tuple[dict[str, str], ...]:
    """A predictions file's rows, parsed once while it stays as it is (its modification time
    and size are the key: a run rewritten in place is read again; a bad file is not kept)."""
    return tuple(read_rows(Path(path)))


def predictions_rows(path: Path) -> tuple[dict[str, str], ...]:
    """``read_rows`` of ``path``, from the cache of the last few files the viewer read: a long
    run's file of tens of thousands of rows is parsed once, not at every request."""
    st = path.stat()
    return _rows(str(path), st.st_mtime_ns, st.st_size)


def _number(row: dict[str, str], key: str) -> float:
    v = float(row[key])
    if not math.isfinite(v):
        raise ValueError(f"{key} is {v}")
    return v


def _step(step: Any) -> list[float] | None:
    """One step of a refinement path, ``[x, y, altitude, yaw]``, or None where it is not four
    finite numbers (a damaged file's step is skipped, the others drawn)."""
    if not isinstance(step, list) or len(step) != 4:
        return None
    try:
        out = [float(v) for v in step if isinstance(v, int | float) and not isinstance(v, bool)]
    except OverflowError:  # an integer past float's range
        return None
    return out if len(out) == 4 and all(map(math.isfinite, out)) else None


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
                    damaged=v.predictions or v.trajectories,
                    predictions=v.predictions is None,
                )
            )
        return out

    page = resources.files("generator.serve").joinpath("static/viewer.html").read_text("utf-8")

    @app.get("/viewer", response_class=HTMLResponse, include_in_schema=False)
    def viewer() -> HTMLResponse:
        return HTMLResponse(page)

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
        clean = [step for step in map(_step, path) if step is not None]
        return {"run": name, "model": model, "index": index, "path": clean}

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
        if path is None or folder is None or root is None:
            raise UnknownRunError(f"no run {name!r} with predictions; see GET /runs")
        again = "write them again with hinted-eval --out or hinted-experiment"
        problem = run_verdict(root, folder).predictions
        if problem is not None:
            raise RunDataError(f"{name}: cannot read its predictions ({problem}); {again}")
        try:
            rows = predictions_rows(path)
        except (OSError, csv.Error, ValueError, zlib.error, EOFError) as e:  # changed since
            raise RunDataError(
                f"{name}: cannot read its predictions ({_relative(str(e), root)}); {again}"
            ) from None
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
