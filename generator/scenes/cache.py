"""Prepared scenes on disk, as memory-mappable arrays shared through the page cache.

An entry is a folder named by a hash of everything that determines its content
(the source files' paths, sizes and modification times, the band selection, the
conversion parameters and the target grid). It holds the 8-bit RGB image
pyramid (``rgb_<k>.npy``), the validity mask and its pyramid, and ``scene.json``
(the scene descriptor with its conversion record). Entries are written to a
temporary folder and renamed into place when complete, so a crash never leaves
a half-written entry and concurrent builders of the same entry are harmless.
Several processes that open one entry share its pages.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from generator.scenes.pyramid import Validity, image_pyramid, validity_pyramid
from generator.scenes.sources import Grid
from protocols import SceneDescriptor

log = logging.getLogger("hinted.cache")

CACHE_FORMAT = 2
ENV_CACHE_DIR = "HINTED_CACHE_DIR"


def default_cache_dir() -> Path:
    env = os.environ.get(ENV_CACHE_DIR)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hinted-networks"


def cache_key(parts: dict[str, object]) -> str:
    blob = json.dumps({"format": CACHE_FORMAT, **parts}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def file_fingerprint(path: Path) -> list[object]:
    """What identifies a source file's content cheaply: path, size and mtime."""
    st = path.stat()
    return [str(path.resolve()), st.st_size, st.st_mtime_ns]


@dataclass(frozen=True)
class PreparedScene:
    """A scene ready to render: descriptor, RGB pyramid, validity (all memory-mapped)."""

    descriptor: SceneDescriptor
    levels: list[npt.NDArray[np.uint8]]  # level k: (H >> k, W >> k, 3)
    valid: npt.NDArray[np.bool_]  # (H, W)
    validity: Validity
    path: Path | None = None  # the cache entry, when cached
    # what a later stage derives from the scene and keeps with it, by name (the render
    # room's ladder rungs: generator/render/rungs.py); never part of the scene's identity
    extras: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def id(self) -> str:
        return self.descriptor.id

    @property
    def grid(self) -> Grid:
        return Grid.of(self.descriptor)


def _save_arrays(folder: Path, arrays: dict[str, npt.NDArray[np.generic]]) -> None:
    for name, a in arrays.items():
        np.save(folder / f"{name}.npy", np.ascontiguousarray(a))


def _load(folder: Path) -> PreparedScene:
    meta = json.loads((folder / "scene.json").read_text())
    n = int(meta["levels"])

    def load(name: str) -> npt.NDArray[np.uint8]:
        return np.load(folder / f"{name}.npy", mmap_mode="r")

    valid = np.load(folder / "valid.npy", mmap_mode="r").view(np.bool_)
    return PreparedScene(
        descriptor=SceneDescriptor.model_validate(meta["descriptor"]),
        levels=[load(f"rgb_{k}") for k in range(n)],
        valid=valid,
        validity=Validity(
            [load(f"any_{k}") for k in range(n)],
            [load(f"frac_{k}") for k in range(n)],
            all_valid=bool(meta["all_valid"]),
        ),
        path=folder,
    )


def _entry_arrays(
    rgb: npt.NDArray[np.uint8], valid: npt.NDArray[np.bool_]
) -> tuple[int, bool, dict[str, npt.NDArray[np.generic]]]:
    levels = image_pyramid(rgb)
    validity = validity_pyramid(valid)
    arrays: dict[str, npt.NDArray[np.generic]] = {"valid": valid.astype(np.uint8)}
    for k, lv in enumerate(levels):
        arrays[f"rgb_{k}"] = lv
    for k in range(validity.levels):
        arrays[f"any_{k}"] = validity.any[k]
        arrays[f"frac_{k}"] = validity.frac[k]
    return len(levels), validity.all_valid, arrays


def prepare_in_memory(
    descriptor: SceneDescriptor, rgb: npt.NDArray[np.uint8], valid: npt.NDArray[np.bool_]
) -> PreparedScene:
    levels = image_pyramid(rgb)
    return PreparedScene(descriptor, levels, valid, validity_pyramid(valid))


class SceneCache:
    """A folder of prepared scenes. ``get_or_build`` converts at most once per key."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()
        self.sweep()

    def sweep(self) -> list[Path]:
        """Remove the temporary folders of builds that died mid-write, in every kind of entry
        (scenes, regions, and what later stages derive, such as the ladder's rungs): those of
        a process of this host that no longer runs, and any older than ``STALE_S`` (another
        host's)."""
        removed = []
        for folder in sorted(self.root.iterdir()) if self.root.is_dir() else ():
            if not folder.is_dir() or folder.name == "locks":
                continue
            for tmp in folder.glob(".*"):
                if tmp.is_dir() and _abandoned(tmp):
                    shutil.rmtree(tmp, ignore_errors=True)
                    removed.append(tmp)
        if removed:
            log.info("removed %d unfinished cache entries of dead builds", len(removed))
        return removed

    def entry(self, key: str) -> Path:
        return self.root / "scenes" / key

    def get(self, key: str) -> PreparedScene | None:
        folder = self.entry(key)
        if not (folder / "scene.json").is_file():
            return None
        try:
            return _load(folder)
        except (OSError, ValueError, KeyError):
            # An entry damaged after it was written (disk trouble, a manual edit): rebuild it.
            shutil.rmtree(folder, ignore_errors=True)
            return None

    def get_or_build(
        self,
        key: str,
        build: Callable[[], tuple[SceneDescriptor, npt.NDArray[np.uint8], npt.NDArray[np.bool_]]],
    ) -> PreparedScene:
        hit = self.get(key)
        if hit is not None:
            return hit
        with self._lock(key):  # one process builds; the others wait, then open its entry
            hit = self.get(key)
            if hit is not None:
                return hit
            return self._build(key, build)

    def _build(
        self,
        key: str,
        build: Callable[[], tuple[SceneDescriptor, npt.NDArray[np.uint8], npt.NDArray[np.bool_]]],
    ) -> PreparedScene:
        t = time.monotonic()
        descriptor, rgb, valid = build()
        n, all_valid, arrays = _entry_arrays(rgb, valid)
        meta = {
            "levels": n,
            "all_valid": all_valid,
            "descriptor": descriptor.model_dump(mode="json"),
        }
        publish(self.entry(key), arrays, meta, "scene.json")
        # a first run prepares every scene once: one line each is its progress
        log.info(
            "prepared scene %s (%d x %d px, %d pyramid levels) in %.1f s, cached in %s",
            descriptor.id, descriptor.width, descriptor.height, n, time.monotonic() - t, self.root,
        )  # fmt: skip
        loaded = self.get(key)
        assert loaded is not None
        return loaded

    def validity(self, key: str, build: Callable[[], npt.NDArray[np.bool_]]) -> Validity:
        """The validity pyramid of a region (the pixels valid in all its scenes), cached like a scene."""
        folder = self.root / "regions" / key
        meta_file = folder / "validity.json"
        if not meta_file.is_file():
            with self._lock(f"region-{key}"):
                if not meta_file.is_file():
                    self._build_validity(folder, build)
        try:
            return _load_validity(folder, meta_file)
        except (OSError, ValueError, KeyError, EOFError) as e:
            # damaged after it was written (a truncated file): rebuild it, as scenes are
            log.warning("%s: damaged (%s); rebuilding it", folder, e)
            shutil.rmtree(folder, ignore_errors=True)
            return self.validity(key, build)

    def _lock(self, key: str) -> contextlib.AbstractContextManager[None]:
        return locked(self.root, key)

    def _build_validity(self, folder: Path, build: Callable[[], npt.NDArray[np.bool_]]) -> None:
        v = validity_pyramid(build())
        arrays: dict[str, npt.NDArray[np.generic]] = {}
        for k in range(v.levels):
            arrays[f"any_{k}"] = v.any[k]
            arrays[f"frac_{k}"] = v.frac[k]
        meta = {"levels": v.levels, "all_valid": v.all_valid}
        publish(folder, arrays, meta, "validity.json")


def publish(
    final: Path,
    arrays: dict[str, npt.NDArray[np.generic]],
    meta: Mapping[str, object],
    meta_name: str,
) -> None:
    """Write an entry into a temporary folder, then rename it into place in one step."""
    final.parent.mkdir(parents=True, exist_ok=True)
    owner = f"{socket.gethostname()}-{os.getpid()}"  # whose it is, for sweep()
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{owner}.", dir=final.parent))
    try:
        _save_arrays(tmp, arrays)
        (tmp / meta_name).write_text(json.dumps(meta, indent=1))  # written last: marks completion
        try:
            os.rename(tmp, final)
        except OSError:
            # Another process finished the same entry first; theirs is as good as ours.
            if not (final / meta_name).is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def locked(root: Path, key: str) -> Iterator[None]:
    """An exclusive lock on building ``key``, across processes that share the cache
    (replicas of a farm, the preview): the first builds, the others block here."""
    locks = root / "locks"
    locks.mkdir(parents=True, exist_ok=True)
    with (locks / f"{key}.lock").open("a") as fh:
        t = time.monotonic()
        fcntl.flock(fh, fcntl.LOCK_EX)
        if time.monotonic() - t > 1.0:
            log.info("waited %.0f s for another process to build %s", time.monotonic() - t, key)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


STALE_S = 24 * 3600.0
"""An unfinished cache entry older than this is abandoned whoever wrote it."""


def _abandoned(tmp: Path) -> bool:
    """Whether a temporary entry folder belongs to no running build."""
    try:
        age = time.time() - tmp.stat().st_mtime
    except OSError:
        return False
    if age > STALE_S:
        return True
    # .{key}.{host}-{pid}.{random}: a build of this host whose process is gone
    m = re.fullmatch(r"\.[^.]+\.(?P<host>.+)-(?P<pid>\d+)\.[^.]+", tmp.name)
    if m is None or m["host"] != socket.gethostname():
        return False
    pid = m["pid"]
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _load_validity(folder: Path, meta_file: Path) -> Validity:
    meta = json.loads(meta_file.read_text())
    n = int(meta["levels"])
    any_ = [np.load(folder / f"any_{k}.npy", mmap_mode="r") for k in range(n)]
    frac = [np.load(folder / f"frac_{k}.npy", mmap_mode="r") for k in range(n)]
    return Validity(any_, frac, all_valid=bool(meta["all_valid"]))


def sweep_versions(folder: Path, version: int, what: str) -> list[Path]:
    """Remove the entries of ``folder`` (one kind of derived entry, each named
    ``...-v<version>``) that an earlier version of their content built: no key asks for them
    again. Unfinished builds (hidden folders) are ``SceneCache.sweep``'s."""
    old = [
        d
        for d in (folder.iterdir() if folder.is_dir() else ())
        if (m := _VERSIONED.search(d.name)) and int(m[1]) < version
    ]
    for d in old:
        shutil.rmtree(d, ignore_errors=True)
    if old:
        log.info("removed %d %s of earlier versions from %s", len(old), what, folder)
    return old


_VERSIONED = re.compile(r"^[^.].*-v(\d+)$")  # a published, versioned entry's folder
