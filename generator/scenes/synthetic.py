"""The built-in synthetic region: a procedural, georeferenced, 16-bit area on several dates.

So that everything runs with no downloaded data. Deterministic from a seed. The
default is 4096 x 4096 pixels at 10 m (41 km across, room for the default 2-3 km
altitudes) in UTM zone 18N, with:

* structure at several scales: fractal terrain (hills, valleys, lakes, a
  river), forests, a lattice of fields with hedges and tracks, towns with
  street grids, straight roads, and fine texture;
* real visual ambiguity: the field lattice repeats, and ``lookalikes`` patches
  (7.7 km squares) are exact copies of one source patch, terrain included, so
  crops of the copies are nearly identical on every date;
* seasons that differ from place to place: snow above a date's snowline (so it
  depends on terrain height), each field in its own growth phase (crop type and
  sowing date vary per field), deciduous forest turning and shedding, ice on
  water, and the sun's elevation changing the hill shading.

The digital numbers are reflectance x 10000 (quantification 10000, offset 0),
like a Level-1C product before processing baseline 04.00. Scenes go through the
same 8-bit conversion and cache as any real scene, so generation is paid once.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt
from affine import Affine

from generator.scenes.cache import PreparedScene, SceneCache, cache_key
from generator.scenes.convert import Conversion, to_uint8
from generator.scenes.regions import Region, descriptor_for, region_of
from generator.scenes.sources import Grid
from protocols import Lookalikes, SceneDescriptor, Split

SYNTHETIC_VERSION = 2  # 2: the scene descriptor records the look-alike patches
F32 = npt.NDArray[np.float32]

# Classes of the land-cover map.
FIELD, FOREST, WATER, ROOF, STREET, HEDGE = range(6)


@dataclass(frozen=True)
class SeasonalDate:
    """One acquisition of the synthetic area: its date, snowline and sun elevation."""

    date: dt.date
    snowline_m: float  # terrain above this is snow-covered (inf: no snow)
    sun_elevation_deg: float
    split: Split | None = None


DEFAULT_DATES = (
    SeasonalDate(dt.date(2021, 1, 20), 420.0, 22.0, Split.train),
    SeasonalDate(dt.date(2021, 4, 18), 700.0, 48.0, Split.train),
    SeasonalDate(dt.date(2021, 7, 6), math.inf, 63.0, Split.train),
    SeasonalDate(dt.date(2021, 10, 14), 850.0, 33.0, Split.test),
    SeasonalDate(dt.date(2022, 2, 9), 520.0, 28.0, Split.test),
    SeasonalDate(dt.date(2022, 8, 17), math.inf, 56.0, Split.test),
    SeasonalDate(dt.date(2022, 5, 12), 860.0, 55.0, Split.test),
    SeasonalDate(dt.date(2021, 11, 3), 720.0, 26.0, Split.train),
)
"""Two dates per season, one for training and one for test, as the paper splits its scenes."""


@dataclass(frozen=True)
class SyntheticConfig:
    seed: int = 0
    size: int = 4096  # pixels on a side
    pixel_size: float = 10.0
    crs: str = "EPSG:32618"
    origin: tuple[float, float] = (480000.0, 5060000.0)  # top-left corner, metres
    dates: tuple[SeasonalDate, ...] = DEFAULT_DATES
    relief_m: float = 1000.0
    field_size_px: tuple[int, int] = (40, 56)
    # "lattice": rows of rectangular fields (unchanged by a half turn, as farmland often is);
    # "voronoi": irregular fields of about the same size, which no rotation maps onto
    # themselves (issue 36's test of whether the lattice is why heading goes unlearned)
    fields: Literal["lattice", "voronoi"] = "lattice"
    lookalike_px: int = 768
    n_lookalikes: int = 3  # the source patch and its copies
    # each patch's centre as (east, south) fractions of the side from the top-left corner,
    # the first the source; None: random cells of a coarse grid (n_lookalikes of them)
    lookalike_at: tuple[tuple[float, float], ...] | None = None
    n_towns: int = 6
    name: str = "synthetic"

    @property
    def grid(self) -> Grid:
        t = Affine(self.pixel_size, 0.0, self.origin[0], 0.0, -self.pixel_size, self.origin[1])
        return Grid(self.crs, t, self.size, self.size)

    def key(self) -> dict[str, object]:
        key = {"synthetic": SYNTHETIC_VERSION, **asdict(self)}
        if self.lookalike_at is None:  # the key every earlier region had: its cache entries
            del key["lookalike_at"]
        if self.fields == "lattice":  # likewise
            del key["fields"]
        return key

    @classmethod
    def of_size(cls, size: int) -> SyntheticConfig:
        """The region at ``size`` pixels a side, its look-alike patches scaled with it (the one
        rule every command uses, so one size is one region and one cache entry)."""
        default = cls()
        if size == default.size:
            return default
        return cls(size=size, lookalike_px=max(64, size * default.lookalike_px // default.size))


@dataclass
class _Layers:
    """Per-pixel inputs that every date renders from (copied together for look-alikes)."""

    height: F32
    cls: npt.NDArray[np.uint8]
    crop: npt.NDArray[np.uint8]  # field crop type 0..3
    shift: F32  # field sowing shift, days
    tint: F32  # per-field / per-building brightness variation
    conifer: F32  # 0..1 conifer share of forest
    texture: F32  # fine texture, unit variance
    mid: F32  # texture at 50-300 m: canopy, snow patches
    lookalikes: list[tuple[int, int]] = field(default_factory=list)  # (row, col) top-left


def _fractal(rng: np.random.Generator, n: int, base: int, octaves: int, persistence: float) -> F32:
    acc = np.zeros((n, n), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        g = base * 2**o + 1
        grid = rng.standard_normal((g, g)).astype(np.float32)
        acc += amp * cv2.resize(grid, (n, n), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
    acc /= total
    return acc


def _layers(cfg: SyntheticConfig) -> _Layers:
    rng = np.random.default_rng(cfg.seed)
    n = cfg.size
    height = _fractal(rng, n, 3, 7, 0.5)
    height = (height - height.min()) / (height.max() - height.min())
    height = (height**1.3 * cfg.relief_m).astype(np.float32)
    rows, cols = np.mgrid[0:n, 0:n].astype(np.float32)

    cls = np.full((n, n), FIELD, np.uint8)
    # Forest on hills and in scattered woods.
    woods = _fractal(rng, n, 8, 5, 0.55)
    cls[(height > 0.62 * cfg.relief_m) | (woods > 0.7)] = FOREST
    conifer = np.clip(_fractal(rng, n, 6, 4, 0.5) * 2 + height / cfg.relief_m, 0, 1).astype(
        np.float32
    )

    # Fields, each with its own crop, sowing shift and tint, and hedges between them: rows of
    # fields, each row of blocks shifted by its own offset. The lattice is drawn either way,
    # so that the rest of the region (towns, roads, the river) is the same with either field
    # shape; Voronoi cells draw from a generator of their own.
    fh, fw = cfg.field_size_px
    frow = (rows // fh).astype(np.int64)
    offsets = rng.integers(0, fw, size=n // fh + 2)
    xs = cols + offsets[frow]
    fcol = (xs // fw).astype(np.int64)
    n_r, n_c = int(frow.max()) + 1, int(fcol.max()) + 1
    crop_table = rng.integers(0, 4, size=(n_r, n_c)).astype(np.uint8)
    shift_table = rng.uniform(-25, 25, size=(n_r, n_c)).astype(np.float32)
    tint_table = rng.uniform(0.85, 1.15, size=(n_r, n_c)).astype(np.float32)
    if cfg.fields == "voronoi":
        cells = np.random.default_rng([cfg.seed, 1])
        label, edge = _voronoi_fields(cells, n, cfg.field_size_px)
        n_fields = int(label.max()) + 1
        crop = cells.integers(0, 4, size=n_fields).astype(np.uint8)[label]
        shift = cells.uniform(-25, 25, size=n_fields).astype(np.float32)[label]
        tint = cells.uniform(0.85, 1.15, size=n_fields).astype(np.float32)[label]
    else:
        crop = crop_table[frow, fcol]
        shift = shift_table[frow, fcol]
        tint = tint_table[frow, fcol]
        edge = ((rows % fh) < 1) | ((xs % fw) < 1)
    cls[(cls == FIELD) & edge] = HEDGE

    # Lakes in the lowest ground, and a meandering river.
    cls[height < 0.04 * cfg.relief_m] = WATER
    wiggle = cv2.resize(
        rng.standard_normal((1, 24)).astype(np.float32), (n, 1), interpolation=cv2.INTER_CUBIC
    )[0]
    river_y = n * 0.55 + n * 0.08 * np.sin(np.arange(n) / n * 5.0 * math.pi) + n * 0.03 * wiggle
    cls[np.abs(rows - river_y[None, :]) < 3.5] = WATER

    # Towns: a street grid with building lots of varied roofs.
    for _ in range(cfg.n_towns):
        size = int(rng.integers(120, 260))
        r0, c0 = (int(v) for v in rng.integers(0, n - size, size=2))
        _town(rng, cls, tint, r0, c0, size)

    # Straight roads across the area.
    for _ in range(3):
        ang = rng.uniform(0, math.pi)
        r0, c0 = rng.uniform(0, n, size=2)
        dist = np.abs((rows - r0) * math.cos(ang) - (cols - c0) * math.sin(ang))
        cls[(dist < 1.2) & (cls != WATER)] = STREET

    texture = rng.standard_normal((n, n)).astype(np.float32)
    mid = _fractal(rng, n, 128, 3, 0.7) * 3.0
    layers = _Layers(height, cls, crop, shift, tint, conifer, texture, mid)
    _copy_lookalikes(rng, cfg, layers)
    return layers


def _voronoi_fields(
    rng: np.random.Generator, n: int, field_size_px: tuple[int, int]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Irregular fields: the Voronoi cells of one random seed per field's area (as many
    fields as the lattice has), each pixel labelled with its nearest seed by OpenCV's
    labelled distance transform; the edge is where a pixel's right or lower neighbour lies
    in another field."""
    count = max(1, n * n // (field_size_px[0] * field_size_px[1]))
    seeds = np.ones((n, n), np.uint8)
    seeds[rng.integers(0, n, count), rng.integers(0, n, count)] = 0
    _, label = cv2.distanceTransformWithLabels(
        seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    label = label.astype(np.int64) - 1  # 1-based
    edge = np.zeros((n, n), bool)
    edge[:, :-1] |= label[:, :-1] != label[:, 1:]
    edge[:-1, :] |= label[:-1, :] != label[1:, :]
    return label, edge


def _town(
    rng: np.random.Generator, cls: npt.NDArray[np.uint8], tint: F32, r0: int, c0: int, size: int
) -> None:
    block, street = 16, 2
    sub = cls[r0 : r0 + size, c0 : c0 + size]
    sub_tint = tint[r0 : r0 + size, c0 : c0 + size]
    sub[:] = ROOF
    for i in range(0, size, 4):
        for j in range(0, size, 4):
            sub_tint[i : i + 4, j : j + 4] = rng.uniform(0.6, 1.5)
    rr, cc = np.mgrid[0:size, 0:size]
    sub[((rr % block) < street) | ((cc % block) < street)] = STREET


def lookalike_corners(cfg: SyntheticConfig) -> list[tuple[int, int]]:
    """(row, col) top-left corners of the placed look-alike patches (``lookalike_at``).

    Raises ValueError naming the patch when one would leave the region or overlap another.
    """
    assert cfg.lookalike_at is not None
    n, p = cfg.size, cfg.lookalike_px
    corners: list[tuple[int, int]] = []
    for i, (fx, fy) in enumerate(cfg.lookalike_at):
        inside = 0.0 <= fx <= 1.0 and 0.0 <= fy <= 1.0  # False for NaN too
        r, c = (round(fy * n - p / 2), round(fx * n - p / 2)) if inside else (-1, -1)
        if not (0 <= r <= n - p and 0 <= c <= n - p):
            lo, hi = p / 2 / n, 1 - p / 2 / n
            raise ValueError(
                f"look-alike patch {i} at ({fx:g}, {fy:g}) leaves the region: a {p} px patch's "
                f"centre must lie within {lo:.3f}..{hi:.3f} of the {n} px side on both axes"
            )
        for k, (r2, c2) in enumerate(corners):
            if abs(r - r2) < p and abs(c - c2) < p:
                raise ValueError(
                    f"look-alike patches {k} and {i} overlap: centres at least {p / n:.3f} of "
                    f"the side apart on one axis ({p} px patches on a {n} px side)"
                )
        corners.append((r, c))
    return corners


def _copy_lookalikes(rng: np.random.Generator, cfg: SyntheticConfig, layers: _Layers) -> None:
    """Copy one patch, terrain and all, to the places set, or to places spread over the area."""
    n, p = cfg.size, cfg.lookalike_px
    if cfg.lookalike_at is not None:
        if len(cfg.lookalike_at) < 2:
            return
        corners = lookalike_corners(cfg)
    else:
        if cfg.n_lookalikes < 2 or p * 2 > n:
            return
        # Corners on a coarse grid of cells, so patches never overlap.
        cells = max(2, n // (p + p // 4))
        picks = rng.choice(cells * cells, size=min(cfg.n_lookalikes, cells * cells), replace=False)
        step = n // cells
        corners = [
            (int(k // cells) * step + (step - p) // 2, int(k % cells) * step + (step - p) // 2)
            for k in picks
        ]
    (sr, sc), rest = corners[0], corners[1:]
    for name in ("height", "cls", "crop", "shift", "tint", "conifer", "texture", "mid"):
        a = getattr(layers, name)
        for r, c in rest:
            a[r : r + p, c : c + p] = a[sr : sr + p, sc : sc + p]
    layers.lookalikes = corners


def lookalike_centres(cfg: SyntheticConfig = SyntheticConfig()) -> list[tuple[float, float]]:
    """(x, y) in metres of the look-alike patches' centres; the first is the source."""
    corners = _layers_cached(cfg).lookalikes
    left, top = cfg.origin
    half = cfg.lookalike_px / 2
    return [
        (left + (c + half) * cfg.pixel_size, top - (r + half) * cfg.pixel_size) for r, c in corners
    ]


_LAYER_CACHE: dict[tuple[object, ...], _Layers] = {}


def _layers_cached(cfg: SyntheticConfig) -> _Layers:
    key = (repr(cfg.key()),)
    if key not in _LAYER_CACHE:
        _LAYER_CACHE.clear()  # one region's layers at a time: they are large
        _LAYER_CACHE[key] = _layers(cfg)
    return _LAYER_CACHE[key]


# -- rendering one date -----------------------------------------------------------------

_SOIL = np.array([0.17, 0.135, 0.10], np.float32)
_GREEN = np.array([0.045, 0.095, 0.040], np.float32)
_YELLOW = np.array([0.23, 0.19, 0.085], np.float32)
_STUBBLE = np.array([0.21, 0.18, 0.13], np.float32)
_GRASS_WINTER = np.array([0.11, 0.11, 0.07], np.float32)
_FOREST_SUMMER = np.array([0.035, 0.065, 0.030], np.float32)
_FOREST_AUTUMN = np.array([0.13, 0.075, 0.030], np.float32)
_FOREST_BARE = np.array([0.085, 0.075, 0.060], np.float32)
_CONIFER = np.array([0.025, 0.045, 0.028], np.float32)
_WATER = np.array([0.020, 0.035, 0.055], np.float32)
_ICE = np.array([0.45, 0.50, 0.55], np.float32)
_SNOW = np.array([0.80, 0.82, 0.86], np.float32)
_ROOF = np.array([0.16, 0.145, 0.14], np.float32)
_STREET = np.array([0.095, 0.095, 0.10], np.float32)
_HEDGE = np.array([0.05, 0.07, 0.04], np.float32)


def _bump(doy: float, start: F32 | float, length: float) -> F32:
    """A growth curve: 0 before ``start``, rising to 1 and back to 0 over ``length`` days."""
    t = (doy - np.asarray(start, np.float32)) % 365.0 / length
    return np.where(t < 1.0, np.sin(np.pi * np.clip(t, 0, 1)), 0.0).astype(np.float32)


def _field_colour(doy: float, crop: npt.NDArray[np.uint8], shift: F32) -> F32:
    """(H, W, 3) reflectance of fields on day ``doy``: each field in its own phase."""
    out = np.empty((*crop.shape, 3), np.float32)
    # crop 0: winter cereal, green in spring, ripe in early summer, stubble after harvest
    # crop 1: maize, bare until late spring, green in summer, ripe in autumn
    # crop 2: pasture, green except in winter
    # crop 3: vegetables on bare soil with short green spells
    plans = {
        0: (60.0, 120.0, 170.0),
        1: (140.0, 110.0, 250.0),
        2: (80.0, 230.0, 300.0),
        3: (120.0, 60.0, 190.0),
    }
    for c, (start, length, ripe) in plans.items():
        m = crop == c
        if not m.any():
            continue
        s = shift[m]
        green = _bump(doy, start + s, length)[:, None]
        ripeness = np.clip(1.0 - np.abs(doy - (ripe + s)) / 25.0, 0, 1)[:, None]
        after = (((doy - (ripe + s)) % 365.0) < 90.0)[:, None]
        base = np.where(after, _STUBBLE, _GRASS_WINTER if c == 2 else _SOIL)
        col = base * (1 - green) + _GREEN * green
        col = col * (1 - ripeness) + _YELLOW * ripeness
        out[m] = col
    return out


def _hillshade(
    height: F32,
    pixel: float,
    sun_elevation_deg: float,
    azimuth_deg: float = 155.0,
    exaggeration: float = 4.0,
) -> F32:
    dz_drow, dz_dcol = np.gradient(height * exaggeration, pixel)
    el, az = math.radians(sun_elevation_deg), math.radians(azimuth_deg)
    light = np.array(
        [math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)], np.float32
    )
    # normal of z(E, N): (-dz/dE, -dz/dN, 1); rows grow southward so dz/dN = -dz/drow
    nx, ny = -dz_dcol, dz_drow
    shade = (nx * light[0] + ny * light[1] + light[2]) / np.sqrt(nx * nx + ny * ny + 1.0)
    return np.clip(shade / light[2], 0.25, 1.8).astype(np.float32)


def render_date(cfg: SyntheticConfig, date: SeasonalDate) -> npt.NDArray[np.uint16]:
    """(3, H, W) uint16 DN (R, G, B; reflectance x 10000) of one date."""
    L = _layers_cached(cfg)
    doy = float(date.date.timetuple().tm_yday)
    rgb = _field_colour(doy, L.crop, L.shift) * L.tint[..., None]

    forest = L.cls == FOREST
    leaf = _bump(doy, 110.0, 200.0)[()]  # leaves out from late April to early November
    turning = float(np.clip(1.0 - abs(doy - 285.0) / 25.0, 0, 1))
    decid = _FOREST_SUMMER * leaf + _FOREST_BARE * (1 - leaf)
    decid = decid * (1 - turning) + _FOREST_AUTUMN * turning
    con = L.conifer[forest][:, None]
    canopy = np.clip(1.0 + 0.25 * L.mid[forest], 0.4, 1.8)[:, None]
    rgb[forest] = (_CONIFER * con + decid * (1 - con)) * canopy

    frozen = 1.0 if date.snowline_m < 300 else 0.0
    rgb[L.cls == WATER] = _WATER * (1 - frozen) + _ICE * frozen
    roof = L.cls == ROOF
    rgb[roof] = _ROOF * L.tint[roof][:, None]
    rgb[L.cls == STREET] = _STREET
    rgb[L.cls == HEDGE] = _HEDGE * (0.6 + 0.6 * leaf)

    rgb *= (1.0 + 0.03 * L.texture + 0.03 * L.mid)[..., None]
    if math.isfinite(date.snowline_m):
        depth = np.clip((L.height + 40.0 * L.mid - date.snowline_m) / 80.0, 0, 1)
        hold = np.where(forest, 0.45, np.where(roof | (L.cls == STREET), 0.7, 1.0)).astype(
            np.float32
        )
        snow = (depth * hold)[..., None]
        rgb = rgb * (1 - snow) + _SNOW * snow
    rgb *= _hillshade(L.height, cfg.pixel_size, date.sun_elevation_deg)[..., None]
    haze = 0.012 + 0.01 * math.sin(doy / 365.0 * 2 * math.pi)
    rgb += haze
    dn = np.clip(np.rint(rgb * 10000.0), 1, 65535).astype(np.uint16)
    return np.ascontiguousarray(dn.transpose(2, 0, 1))


def scene_id(cfg: SyntheticConfig, date: SeasonalDate) -> str:
    return f"{cfg.name}-{date.date.isoformat()}"


def synthetic_scene(
    cfg: SyntheticConfig,
    date: SeasonalDate,
    conversion: Conversion | None = None,
    cache: SceneCache | None = None,
) -> PreparedScene:
    conversion = conversion or Conversion()
    cache = cache or SceneCache()
    key = cache_key({"source": cfg.key(), "date": asdict(date), "conversion": conversion.__dict__})

    def build() -> tuple[SceneDescriptor, npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
        dn = render_date(cfg, date)
        valid = np.ones(dn.shape[1:], np.bool_)
        rgb, record = to_uint8(dn, valid, conversion, 10000.0, 0.0)
        desc = descriptor_for(
            scene_id(cfg, date),
            cfg.grid,
            date=date.date,
            split=date.split,
            conversion=record,
            sources=["synthetic"],
        )
        centres = lookalike_centres(cfg)  # the layers render_date built, cached
        if len(centres) > 1:
            side = cfg.lookalike_px * cfg.pixel_size
            how = f"one {side:.0f} m patch of the synthetic region copied, terrain and all"
            if cfg.lookalike_at is not None:
                how += ", to the places set (synthetic_lookalike_at)"
            group = Lookalikes(width=side, height=side, centres=tuple(centres), how=how)
            desc = desc.model_copy(update={"lookalikes": (group,)})
        return desc, rgb, valid

    return cache.get_or_build(key, build)


def synthetic_region(
    cfg: SyntheticConfig | None = None,
    conversion: Conversion | None = None,
    cache: SceneCache | None = None,
) -> Region:
    """The built-in region: one scene per date, converted and cached like any other."""
    cfg = cfg or SyntheticConfig()
    cache = cache or SceneCache()
    scenes = [synthetic_scene(cfg, d, conversion, cache) for d in cfg.dates]
    # the layers (about 0.5 GB at the default size) only serve generation: a service
    # that keeps running holds the cached scenes, not them
    _LAYER_CACHE.clear()
    return region_of(cfg.name, cfg.grid, scenes, cache)
