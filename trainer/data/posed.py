"""Posed image folders: a finite set of photographs with their poses, as a ``BatchSource``.

The paper's terrestrial experiments (Cambridge Landmarks, 7-Scenes) and a user's own aerial
frames are the same thing to the trainer: images, each with a pose. Three layouts are read
(``read_dataset("KIND:PATH", split)``):

- ``cambridge:PATH``: ``dataset_train.txt`` / ``dataset_test.txt``, three header lines,
  then ``path X Y Z W P Q R`` (position, then the orientation quaternion w, x, y, z);
- ``sevenscenes:PATH``: ``TrainSplit.txt`` / ``TestSplit.txt`` naming ``sequenceN``, whose
  frames are ``seq-NN/frame-NNNNNN.color.png``, each with a 4 x 4 camera-to-world
  ``frame-NNNNNN.pose.txt`` (the quaternion is taken from its rotation);
- ``folder:PATH``: ``train.csv`` / ``test.csv`` (or ``folder:FILE.csv``, one file for any
  split) with a header: ``path,x,y,altitude,yaw`` (aerial frames, yaw in radians, or
  ``yaw_deg`` in degrees; the project's convention, protocols/pose.py) or
  ``path,x,y,z,qw,qx,qy,qz`` (6-DoF); an optional ``crs.txt`` beside it names the CRS of
  x and y (for latitude and longitude in the answers).

Poses come out as (N, 4) ``x, y, altitude, yaw`` (kind ``aerial``) or (N, 7)
``x, y, z, qw, qx, qy, qz`` (kind ``6dof``), the quaternion of unit norm with its first
non-zero component positive (q and -q are one rotation). Every missing file, malformed line,
non-finite value or zero quaternion is a ``DatasetError`` naming the file and the line.

``PosedSource`` decodes in DataLoader worker processes and preprocesses as PoseNet does:
the shorter side resized to ``resize``, then a ``crop`` x ``crop`` square, random for
training (6-DoF only: an aerial pose is the image centre's, so a shifted crop would move it)
and centred for evaluation. Each epoch is a permutation of the set drawn from (seed, epoch);
each random crop from (seed, epoch, image); the position (epoch, batch) is saved with a
checkpoint, so a resumed run sees exactly the batches the interrupted one would have.
"""

from __future__ import annotations

import csv
import logging
import math
import multiprocessing
import re
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

from protocols import Split
from trainer.data.stream import TrainBatch
from trainer.errors import TrainerError

log = logging.getLogger("hinted.posed")

PoseKind = Literal["aerial", "6dof"]
LAYOUTS = ("cambridge", "sevenscenes", "folder")
SPLIT_FILES: dict[str, dict[Split, str]] = {
    "cambridge": {Split.train: "dataset_train.txt", Split.test: "dataset_test.txt"},
    "sevenscenes": {Split.train: "TrainSplit.txt", Split.test: "TestSplit.txt"},
    "folder": {Split.train: "train.csv", Split.test: "test.csv"},
}
AERIAL_COLUMNS = ("path", "x", "y", "altitude")
SIXDOF_COLUMNS = ("path", "x", "y", "z", "qw", "qx", "qy", "qz")
ZERO = 1e-9
"""Quaternion components this small count as zero for the sign rule (rounding noise)."""
ORTHONORMAL_TOL = 1e-2
"""How far a 7-Scenes rotation may be from orthonormal (its matrices are rounded to 1e-7,
and some drift by 1e-4); past this it is no rotation and the line is refused."""


class DatasetError(TrainerError):
    """A posed image set is missing, malformed or holds a bad pose or image."""


@dataclass(frozen=True)
class PosedSet:
    """One split of a posed image set."""

    name: str  # "cambridge:/data/KingsCollege (train)"
    paths: tuple[Path, ...]
    poses: npt.NDArray[np.float64]  # (N, 4) aerial or (N, 7) 6-DoF
    kind: PoseKind
    crs: str | None = None
    scene: str = ""  # the set's folder name: the scene id of its samples

    def __len__(self) -> int:
        return len(self.paths)

    def sample(self, count: int, seed: int) -> PosedSet:
        """``count`` of its images drawn with ``seed`` (in their listed order), or all of them."""
        if count >= len(self):
            return self
        keep = np.sort(np.random.default_rng(seed).choice(len(self), count, replace=False))
        return PosedSet(
            self.name, tuple(self.paths[i] for i in keep), self.poses[keep], self.kind, self.crs,
            self.scene,
        )  # fmt: skip


# -- poses ------------------------------------------------------------------------------------


def canonical_quaternion(q: Sequence[float] | npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``q`` (w, x, y, z) of unit norm, its first non-zero component positive; ValueError for
    a non-finite or zero quaternion."""
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,) or not np.isfinite(a).all():
        raise ValueError(f"a quaternion is 4 finite numbers, got {a.tolist()}")
    n = float(np.linalg.norm(a))
    if n < ZERO:
        raise ValueError("the quaternion has norm zero: it is no rotation")
    a = a / n
    for c in a:
        if abs(c) > ZERO:
            return -a if c < 0 else a
    raise AssertionError("unreachable: a unit quaternion has a non-zero component")


def matrix_to_quaternion(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The canonical quaternion (w, x, y, z) of a 3 x 3 rotation (Shepperd's method: the
    largest of the four squared components is taken first, so 180-degree turns are exact);
    ValueError where ``r`` is not a rotation within ``ORTHONORMAL_TOL``."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise ValueError("a rotation is 3 x 3 finite numbers")
    off = float(np.abs(r.T @ r - np.eye(3)).max())
    if off > ORTHONORMAL_TOL or np.linalg.det(r) <= 0:
        raise ValueError(
            f"the 3 x 3 block is no rotation (R^T R is {off:.3g} from the identity, determinant "
            f"{np.linalg.det(r):.3g})"
        )
    t = np.trace(r)
    squares = np.array([1 + t, 1 + 2 * r[0, 0] - t, 1 + 2 * r[1, 1] - t, 1 + 2 * r[2, 2] - t])
    i = int(np.argmax(squares))
    s = math.sqrt(max(squares[i], 0.0)) * 2  # 4 |q_i|
    if i == 0:
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif i == 1:
        q = [(r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif i == 2:
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s]
    else:
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4]
    return canonical_quaternion(q)


def quaternion_angle_deg(a: npt.ArrayLike, b: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The rotation angle between unit quaternions ``a`` and ``b`` (..., 4), in degrees:
    2 acos |<a, b>| (q and -q are the same rotation)."""
    dot = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1))
    return np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0)))


# -- layouts ----------------------------------------------------------------------------------


def _floats(values: Sequence[str], where: str, names: Sequence[str]) -> list[float]:
    out = []
    for name, v in zip(names, values, strict=True):
        try:
            x = float(v)
        except ValueError:
            raise DatasetError(f"{where}: {name} is {v!r}, not a number") from None
        if not math.isfinite(x):
            raise DatasetError(f"{where}: {name} is {v}; poses must be finite")
        out.append(x)
    return out


def _image(root: Path, rel: str, where: str) -> Path:
    path = (root / rel).resolve()
    if not path.is_file():
        raise DatasetError(
            f"{where}: the image {rel} is missing (looked for {path}); restore it or remove "
            f"its line"
        )
    return path


def _six_dof(values: Sequence[float], where: str) -> list[float]:
    try:
        q = canonical_quaternion(values[3:7])
    except ValueError as e:
        raise DatasetError(f"{where}: {e}") from None
    return [*values[:3], *q.tolist()]


def _split_file(root: Path, split: Split, layout: str) -> Path:
    names = SPLIT_FILES[layout]
    path = root / names[split]
    if not path.is_file():
        raise DatasetError(
            f"{layout}:{root}: {names[split]} is missing; a {layout} set holds "
            f"{' and '.join(names.values())}"
        )
    return path


def read_cambridge(root: Path, split: Split) -> PosedSet:
    """A Cambridge Landmarks scene: ``dataset_train.txt`` or ``dataset_test.txt``."""
    path = _split_file(root, split, "cambridge")
    paths, poses = [], []
    names = ("X", "Y", "Z", "W", "P", "Q", "R")
    for n, line in enumerate(_lines(path), 1):
        if n <= 3 or not line.strip():  # the header: a title, the columns, a blank line
            continue
        where = f"{path}, line {n}"
        parts = line.split()
        if len(parts) != 8:
            raise DatasetError(
                f"{where}: {len(parts)} fields; a line is 'path X Y Z W P Q R' (8 fields)"
            )
        values = _floats(parts[1:], where, names)
        paths.append(_image(root, parts[0], where))
        poses.append(_six_dof(values, where))
    return _posed(f"cambridge:{root} ({split.value})", paths, poses, "6dof", None, root)


def read_sevenscenes(root: Path, split: Split) -> PosedSet:
    """A 7-Scenes scene: the sequences ``TrainSplit.txt`` or ``TestSplit.txt`` names."""
    path = _split_file(root, split, "sevenscenes")
    paths, poses = [], []
    for n, line in enumerate(_lines(path), 1):
        if not line.strip():
            continue
        where = f"{path}, line {n}"
        m = re.fullmatch(r"\s*sequence(\d+)\s*", line)
        if not m:
            raise DatasetError(f"{where}: {line.strip()!r} is not 'sequenceN'")
        seq = root / f"seq-{int(m[1]):02d}"
        if not seq.is_dir():
            raise DatasetError(f"{where}: names {seq.name}, which is missing under {root}")
        frames = sorted(seq.glob("frame-*.color.png"))
        if not frames:
            raise DatasetError(f"{where}: {seq} holds no frame-NNNNNN.color.png")
        for image in frames:
            pose_file = image.with_name(image.name.replace(".color.png", ".pose.txt"))
            paths.append(image.resolve())
            poses.append(_pose_matrix(pose_file))
    return _posed(f"sevenscenes:{root} ({split.value})", paths, poses, "6dof", None, root)


def _pose_matrix(path: Path) -> list[float]:
    """x, y, z, qw, qx, qy, qz from a 4 x 4 camera-to-world matrix file."""
    if not path.is_file():
        raise DatasetError(f"{path}: the pose of {path.name.split('.')[0]} is missing")
    rows = [line.split() for line in _lines(path) if line.strip()]
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        raise DatasetError(f"{path}: a pose file holds 4 rows of 4 numbers")
    m = np.array(
        [_floats(r, f"{path}, line {i}", [f"column {j}" for j in range(1, 5)])
         for i, r in enumerate(rows, 1)]
    )  # fmt: skip
    if np.abs(m[3] - [0, 0, 0, 1]).max() > ORTHONORMAL_TOL:
        raise DatasetError(f"{path}: the last row is {m[3].tolist()}, not 0 0 0 1")
    try:
        q = matrix_to_quaternion(m[:3, :3])
    except ValueError as e:
        raise DatasetError(f"{path}: {e}") from None
    return [*m[:3, 3].tolist(), *q.tolist()]


def read_folder(root: Path, split: Split) -> PosedSet:
    """A folder with ``train.csv`` and ``test.csv``, or one CSV file given by its path."""
    if root.suffix.lower() == ".csv":
        path, base = root, root.parent
        if not path.is_file():
            raise DatasetError(f"folder:{root}: the file is missing")
    else:
        path = _split_file(root, split, "folder")
        base = root
    crs_file = base / "crs.txt"
    crs = crs_file.read_text().strip() or None if crs_file.is_file() else None
    with path.open(newline="", encoding="utf-8-sig") as f:
        try:
            rows = list(csv.reader(f))
        except (csv.Error, UnicodeDecodeError) as e:
            raise DatasetError(f"{path}: not a readable CSV ({e})") from None
    if not rows:
        raise DatasetError(f"{path}: empty; the first line names the columns")
    header = [h.strip().lower() for h in rows[0]]
    aerial = header[:4] == list(AERIAL_COLUMNS) and header[4:] in (["yaw"], ["yaw_deg"])
    if not aerial and header != list(SIXDOF_COLUMNS):
        raise DatasetError(
            f"{path}, line 1: the columns are {','.join(header)}; use "
            f"{','.join(AERIAL_COLUMNS)},yaw (radians) or yaw_deg for aerial frames, or "
            f"{','.join(SIXDOF_COLUMNS)}"
        )
    paths, poses = [], []
    for n, row in enumerate(rows[1:], 2):
        if not any(c.strip() for c in row):
            continue
        where = f"{path}, line {n}"
        if len(row) != len(header):
            raise DatasetError(f"{where}: {len(row)} fields, the header names {len(header)}")
        values = _floats(row[1:], where, header[1:])
        paths.append(_image(base, row[0].strip(), where))
        if aerial:
            if values[2] <= 0:
                raise DatasetError(f"{where}: altitude {values[2]:g}; it must be above ground")
            yaw = math.radians(values[3]) if header[4] == "yaw_deg" else values[3]
            poses.append([values[0], values[1], values[2], math.remainder(yaw, math.tau)])
        else:
            poses.append(_six_dof(values, where))
    label = f"folder:{root}" + ("" if root.suffix.lower() == ".csv" else f" ({split.value})")
    return _posed(label, paths, poses, "aerial" if aerial else "6dof", crs, base)


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not UTF-8 text ({e})") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot be read ({e.strerror})") from None


def _posed(
    name: str, paths: list[Path], poses: list[list[float]], kind: PoseKind, crs: str | None,
    root: Path,
) -> PosedSet:  # fmt: skip
    if not paths:
        raise DatasetError(f"{name}: no images are listed")
    width = 4 if kind == "aerial" else 7
    return PosedSet(
        name, tuple(paths), np.array(poses, np.float64).reshape(-1, width), kind, crs,
        root.resolve().name,
    )  # fmt: skip


def has_test_split(spec: str) -> bool:
    """Whether ``spec`` has a test split of its own (a single CSV file has none)."""
    kind, _, rest = spec.partition(":")
    root = Path(rest).expanduser()
    names = SPLIT_FILES.get(kind)
    return names is not None and root.is_dir() and (root / names[Split.test]).is_file()


def read_dataset(spec: str, split: Split) -> PosedSet:
    """``KIND:PATH`` (cambridge, sevenscenes or folder), one split of it."""
    kind, sep, rest = spec.partition(":")
    if not sep or kind not in LAYOUTS or not rest:
        raise DatasetError(
            f"dataset {spec!r}: give KIND:PATH with KIND one of {', '.join(LAYOUTS)} "
            f"(e.g. cambridge:/data/KingsCollege)"
        )
    root = Path(rest).expanduser()
    if not root.exists():
        raise DatasetError(f"dataset {spec!r}: {root} does not exist")
    reader = {"cambridge": read_cambridge, "sevenscenes": read_sevenscenes, "folder": read_folder}
    return reader[kind](root, split)


# -- images -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Preprocess:
    """PoseNet's: the shorter side to ``resize`` px, then a ``crop`` px square (random where
    ``random_crop``, else centred)."""

    resize: int = 256
    crop: int = 224
    random_crop: bool = False

    def __post_init__(self) -> None:
        if not 8 <= self.crop <= self.resize:
            raise DatasetError(
                f"crop {self.crop} px and resize {self.resize} px: the crop must be 8 px or "
                f"more and no larger than the resized shorter side"
            )


def load_image(
    path: Path, pre: Preprocess, rng: np.random.Generator | None
) -> npt.NDArray[np.uint8]:
    """(crop, crop, 3) RGB uint8 of ``path``; ``rng`` draws the random crop's corner. Pillow
    decodes (a JPEG at a reduced size where that still covers ``resize``: its draft mode),
    then a box filter shrinks (the exact area average) or a bilinear one enlarges."""
    with Image.open(path) as f:
        w, h = f.size
        if min(w, h) < 1:
            raise DatasetError(f"{path}: an image of {w} x {h} pixels")
        scale = pre.resize / min(w, h)
        f.draft("RGB", (max(1, round(w * scale)), max(1, round(h * scale))))
        img = f.convert("RGB")
    w, h = img.size
    scale = pre.resize / min(w, h)
    size = (max(pre.resize, round(w * scale)), max(pre.resize, round(h * scale)))
    box = Image.Resampling.BOX if scale < 1 else Image.Resampling.BILINEAR
    a = np.array(img.resize(size, box) if size != (w, h) else img, dtype=np.uint8)  # writable
    h, w = a.shape[:2]
    if rng is not None and pre.random_crop:
        top, left = int(rng.integers(0, h - pre.crop + 1)), int(rng.integers(0, w - pre.crop + 1))
    else:
        top, left = (h - pre.crop) // 2, (w - pre.crop) // 2
    return np.ascontiguousarray(a[top : top + pre.crop, left : left + pre.crop])


class _Images(Dataset[tuple[Any, Any]]):
    """Index (epoch, i) to (image, i): decoded in the worker, its crop from (seed, epoch, i)."""

    def __init__(self, data: PosedSet, pre: Preprocess, seed: int) -> None:
        self.data, self.pre, self.seed = data, pre, seed

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, key: tuple[int, int]) -> tuple[Any, Any]:
        epoch, i = key
        rng = np.random.default_rng([self.seed, epoch, i]) if self.pre.random_crop else None
        try:
            return torch.from_numpy(load_image(self.data.paths[i], self.pre, rng)), i
        except DatasetError as e:
            return str(e), i  # raised in the main process, as one line
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
            # Pillow's own, on one file: unknown format, truncated, corrupt, too many pixels
            return f"{self.data.paths[i]}: not an image that decodes ({type(e).__name__}: {e})", i


def _collate(items: list[tuple[Any, Any]]) -> tuple[Any, list[int]]:
    bad = [x for x, _ in items if isinstance(x, str)]
    if bad:
        return bad[0], []
    return torch.stack([x for x, _ in items]), [i for _, i in items]


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


WORKER_START = "forkserver"
"""How decoding workers start: from a fork server, not a fork of the trainer. A trainer holds
threads (torch's OpenMP pool, the stream's receiver, logging) whose locks a forked child
inherits mid-use: a worker forked after training began hung for good here, in a lock, on
its first torch call."""


def _loader_options(workers: int) -> dict[str, Any]:
    if not workers:
        return {"num_workers": 0}
    ctx = multiprocessing.get_context(WORKER_START)
    # the server imports this module (torch, Pillow) once; each worker forks from it ready
    ctx.set_forkserver_preload([__name__])
    return {
        "num_workers": workers, "worker_init_fn": _worker_init, "multiprocessing_context": ctx,
        "prefetch_factor": 2, "persistent_workers": True,
    }  # fmt: skip


@dataclass(frozen=True)
class _Batches:
    """The batch sampler: this rank's batches from (epoch, batch) on, epoch after epoch (one
    loader, and its workers, for the whole run)."""

    source: PosedSource
    epoch: int
    batch: int

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        src, b = self.source, self.source.batch_size
        epoch, first = self.epoch, self.batch
        while True:
            order = src.order(epoch)
            for k in range(first, src.batches_per_epoch):
                g = k * src.world + src.rank
                yield [(epoch, int(i)) for i in order[g * b : (g + 1) * b]]
            epoch, first = epoch + 1, 0


@dataclass
class PosedSource:
    """Batches of a posed set, epoch after epoch, in an order drawn from (seed, epoch).

    Every batch holds ``batch_size`` images (the last incomplete one of an epoch is dropped,
    as a shuffled set's would be); ``state_dict`` is (epoch, batch), the position after the
    batches ``next`` has returned (not those the workers have prefetched). Under torchrun,
    rank r of ``world`` serves the epoch's batches r, r + world, ...: every rank the same
    order, no image twice in an epoch."""

    data: PosedSet
    batch_size: int
    pre: Preprocess = field(default_factory=Preprocess)
    seed: int = 0
    workers: int = 2
    rank: int = 0
    world: int = 1
    epoch: int = 0
    batch: int = 0
    _it: Iterator[tuple[Any, list[int]]] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise DatasetError(f"batch size {self.batch_size}: give 1 or more")
        if len(self.data) < self.batch_size * self.world:
            ranks = f" for each of {self.world} ranks" if self.world > 1 else ""
            raise DatasetError(
                f"{self.data.name}: {len(self.data)} images, fewer than one batch of "
                f"{self.batch_size}{ranks}; use a smaller batch size"
            )

    @property
    def batches_per_epoch(self) -> int:
        """This rank's batches an epoch."""
        return len(self.data) // self.batch_size // self.world

    def order(self, epoch: int) -> npt.NDArray[np.int64]:
        """The images of ``epoch``, in the order they are served."""
        return np.random.default_rng([self.seed, epoch, 0x5E7]).permutation(len(self.data))

    def poses(self) -> npt.NDArray[np.float64]:
        """Every training pose (for the whitening: the set's own, no image read)."""
        return self.data.poses

    def _start(self) -> None:
        loader = DataLoader(
            _Images(self.data, self.pre, self.seed),
            batch_sampler=_Batches(self, self.epoch, self.batch),
            collate_fn=_collate,
            **_loader_options(self.workers),
        )
        self._it = iter(loader)  # the iterator holds the loader and its workers

    def next(self) -> TrainBatch:
        t = time.perf_counter()
        if self.batch >= self.batches_per_epoch:  # the loader goes on into the next epoch
            self.epoch, self.batch = self.epoch + 1, 0
        if self._it is None:
            self._start()
        assert self._it is not None
        images, index = next(self._it)
        if isinstance(images, str):
            self._stop()
            raise DatasetError(images)
        self.batch += 1
        poses = torch.from_numpy(self.data.poses[index])
        scenes = [self.data.scene] * len(index)
        return TrainBatch(images, poses, scenes, time.perf_counter() - t, None, self.data.crs)

    def __iter__(self) -> Iterator[TrainBatch]:
        while True:
            yield self.next()

    def interrupt(self) -> None:
        """Nothing waits long here (the images are local): a stop takes the next step."""

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "batch": self.batch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self._stop()
        self.epoch, self.batch = int(state.get("epoch", 0)), int(state.get("batch", 0))

    def _stop(self) -> None:
        self._it = None  # its workers are shut down when the iterator goes

    def close(self) -> None:
        self._stop()


def preprocess_for(data: PosedSet, image_size: int, resize: int | None, train: bool) -> Preprocess:
    """The preprocessing of ``data``: aerial frames resized to the crop and centred (their pose
    is the centre's); 6-DoF ones to 8/7 of it (PoseNet's 256 for 224), cropped at random
    when training."""
    six = data.kind == "6dof"
    if resize is None:
        resize = round(image_size * 8 / 7) if six else image_size
    return Preprocess(resize, image_size, random_crop=six and train)


def load_eval_set(
    data: PosedSet, pre: Preprocess, workers: int = 2
) -> tuple[torch.Tensor, npt.NDArray[np.float64]]:
    """Every image of ``data`` centre-cropped, in order: (N, crop, crop, 3) uint8, and poses."""
    centre = Preprocess(pre.resize, pre.crop, random_crop=False)
    loader = DataLoader(
        _Images(data, centre, 0),
        batch_sampler=[[(0, i) for i in range(k, min(k + 64, len(data)))]
                       for k in range(0, len(data), 64)],
        collate_fn=_collate, **_loader_options(workers),
    )  # fmt: skip
    parts = []
    for images, _ in loader:
        if isinstance(images, str):
            raise DatasetError(images)
        parts.append(images)
    return torch.cat(parts), data.poses.copy()
