"""A scene's ladder rungs: held with the scene, kept as files beside its cache entry, and
limited to those a service's camera and altitudes ask for.

The rungs' content is ``generator/render/ladder.py``'s. Here is where they live: each is
built once per host under the cache's lock (the other processes wait, then open it) and
published beside the scene's entry as a memory-mapped array, keyed by the entry and the
rung, so that every process of the host shares its pages. A renderer of the ladder filter
asks ``scene_rung``; a service first calls ``limit_rungs`` (or ``prepare_rungs``, which
also builds them ahead), so that a client asking many altitudes or lenses makes it build
nothing: those are drawn with the exact filter.
"""

from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from generator.render.ladder import LADDER_STEPS, LADDER_VERSION, Rung, build_rung, rungs_for
from generator.scenes.cache import PreparedScene, locked, publish, sweep_versions

if TYPE_CHECKING:
    from generator.render.context import RenderContext

log = logging.getLogger("hinted.ladder")

RUNGS_FOLDER = "rungs"
"""The cache's folder of rungs, beside its ``scenes``."""


class Rungs:
    """A scene's rungs, shared by every renderer of it across threads: each is built or
    opened once (``scene_rung``)."""

    def __init__(self, allowed: frozenset[tuple[int, int]] | None = None) -> None:
        self._held: dict[tuple[int, int], Rung] = {}
        self._lock = threading.Lock()
        # (j, steps) the renderers may build (limit_rungs); None: any
        self._allowed = allowed

    def allow(self, js: Iterable[int], steps: int) -> None:
        """Add rungs to those renderers may build, which from the first call are only those."""
        with self._lock:
            self._allowed = (self._allowed or frozenset()) | {(j, steps) for j in js}

    def allowed(self, j: int, steps: int) -> bool:
        return self._allowed is None or (j, steps) in self._allowed

    def get(self, scene: PreparedScene, j: int, steps: int) -> Rung:
        hit = self._held.get((j, steps))
        if hit is None:
            with self._lock:
                hit = self._held.get((j, steps))
                if hit is None:
                    hit = _rung(scene, j, steps)
                    self._held[(j, steps)] = hit
        return hit

    def held(self) -> list[Rung]:
        return list(self._held.values())

    # a scene sent to another process (pickled) takes no rung along, only which it may
    # build: it opens them again there
    def __getstate__(self) -> dict[str, object]:
        return {"allowed": self._allowed}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__init__(state.get("allowed"))  # type: ignore[misc]


def rungs(scene: PreparedScene) -> Rungs:
    """The rungs held with ``scene`` (one holder a scene, whichever thread asks first)."""
    held = scene.extras.get("rungs")
    if held is None:
        held = scene.extras.setdefault("rungs", Rungs())  # atomic: one holder wins
    return held


def scene_rung(scene: PreparedScene, j: int, steps: int = LADDER_STEPS) -> Rung:
    """Rung ``j`` of a ladder of ``steps`` rungs an octave: held, else from the cache beside
    the scene's entry, else built (and cached, when the scene is)."""
    return rungs(scene).get(scene, j, steps)


def limit_rungs(scene: PreparedScene, render: RenderContext) -> list[int]:
    """Let the ladder filter build, of ``scene``'s rungs, only those ``render``'s camera and
    altitudes ask for (with those of any context limited before): its renderers draw any
    other altitude or lens with the exact filter, so a client asking many altitudes of a
    preview or a render server makes it build nothing. The rungs (none for the other
    filters). A scene no context limits builds any rung on first use."""
    if render.filter != "ladder":
        return []
    js = rungs_for(render.camera, render.altitude_range, scene.grid.pixel_size, LADDER_STEPS)
    rungs(scene).allow(js, LADDER_STEPS)
    return js


def prepare_rungs(scene: PreparedScene, render: RenderContext) -> int:
    """Limit ``scene``'s rungs to ``render``'s (``limit_rungs``) and build (or open) them
    ahead, so no crop of a stream waits for one; the number of rungs (none for the other
    filters)."""
    js = limit_rungs(scene, render)
    for j in js:
        scene_rung(scene, j, LADDER_STEPS)
    return len(js)


def sweep_rungs(root: Path) -> list[Path]:
    """Remove the rungs an earlier ``LADDER_VERSION`` built under the cache at ``root``: no
    key asks for them again. Done once a process, before its first rung from that cache."""
    return sweep_versions(root / RUNGS_FOLDER, LADDER_VERSION, "ladder rungs")


_swept: set[Path] = set()
_swept_lock = threading.Lock()


def _rung(scene: PreparedScene, j: int, steps: int) -> Rung:
    valid = None if scene.validity.all_valid else np.asarray(scene.valid)
    if scene.path is None:
        return build_rung(np.asarray(scene.levels[0]), valid, j, steps)
    # beside the scene's entry, keyed by it and by the rung: the rungs an altitude range
    # asks for are built once, whichever run asks first
    root = scene.path.parent.parent
    with _swept_lock:
        if root not in _swept:
            _swept.add(root)
            sweep_rungs(root)
    folder = root / RUNGS_FOLDER / f"{scene.path.name}-{steps}-{j}-v{LADDER_VERSION}"
    hit = _load_rung(folder)
    if hit is not None:
        return hit
    with locked(root, folder.name):
        hit = _load_rung(folder)
        if hit is not None:
            return hit
        t = time.monotonic()
        rung = build_rung(np.asarray(scene.levels[0]), valid, j, steps)
        meta = {"j": j, "steps": steps, "sx": rung.sx, "sy": rung.sy, "version": LADDER_VERSION}
        publish(folder, {"pixels": rung.pixels}, meta, "rung.json")
        log.info(
            "prepared rung %d/%d of scene %s (%d x %d px) in %.1f s",
            j, steps, scene.id, rung.pixels.shape[1], rung.pixels.shape[0],
            time.monotonic() - t,
        )  # fmt: skip
    loaded = _load_rung(folder)
    assert loaded is not None
    return loaded


def _load_rung(folder: Path) -> Rung | None:
    meta_file = folder / "rung.json"
    if not meta_file.is_file():
        return None
    try:
        meta = json.loads(meta_file.read_text())
        pixels = np.load(folder / "pixels.npy", mmap_mode="r")
        return Rung(
            int(meta["j"]), int(meta["steps"]), pixels, float(meta["sx"]), float(meta["sy"])
        )
    except (OSError, ValueError, KeyError, EOFError):
        # damaged after it was written (a truncated file): rebuild it, as scenes are
        shutil.rmtree(folder, ignore_errors=True)
        return None
