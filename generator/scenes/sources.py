"""Scene sources: find the R, G, B bands and their metadata, read them onto a metric grid.

A scene is one acquisition of an area. Supported sources:

* a multi-band GeoTIFF or COG (band order configurable, or read from band
  descriptions such as ``B04``/``red``);
* a folder of single-band files named as in Sentinel-2 products (``*_B02.tif``,
  ``*_B04_10m.jp2``, ...), with the acquisition date in a ``dates.txt`` beside
  the bands;
* a Sentinel-2 SAFE product (a ``.SAFE`` folder, possibly partial, or its
  ``.zip``; L1C and L2A), with quantification, radiometric offset, date and
  processing baseline read from ``MTD_MSIL1C.xml`` / ``MTD_MSIL2A.xml``;
* an 8-bit RGB raster (such as the TCI), passed through unconverted.

A raster in a geographic CRS is reprojected to its UTM zone at 10 m, so a metre
is a metre in every direction. DN 0 and the declared nodata are invalid.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import re
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import rasterio
import rasterio.errors
from affine import Affine
from rasterio.crs import CRS
from rasterio.warp import Resampling, reproject, transform_bounds

from generator.errors import (
    CorruptRasterError,
    EmptySceneError,
    MissingBandError,
    MissingCRSError,
    SceneError,
    UnknownSourceError,
)
from protocols import SceneDescriptor

SourceKind = Literal["geotiff", "bands", "safe", "rgb8"]
# a product's cloud layer: L2A's scene classification (SCL, 20 m) or L1C's cloud mask
# (MSK_CLASSI_B00, 60 m, processing baseline 4 and later: bands opaque clouds, cirrus, snow)
MaskKind = Literal["scl", "classi"]
_MASK_FILE: dict[MaskKind, re.Pattern[str]] = {
    "scl": re.compile(r"/IMG_DATA/R20m/[^/]*_SCL_20m\.jp2$"),
    "classi": re.compile(r"/QI_DATA/MSK_CLASSI_B00\.jp2$"),
}
# SCL classes that are clouds or their shadows: 3 cloud shadow, 8 and 9 cloud (medium and high
# probability), 10 thin cirrus
SCL_CLOUDY = (3, 8, 9, 10)
RGB_BANDS = ("B04", "B03", "B02")  # Sentinel-2 red, green, blue at 10 m
# Sentinel-2 band_id in the product metadata: B01=0, B02=1, B03=2, B04=3, ...
_S2_BAND_ID = {"B02": 1, "B03": 2, "B04": 3}
_BAND_FILE = re.compile(r"(?:^|_)(B0[234])(?:_10m)?\.(?:tif|tiff|jp2)$", re.IGNORECASE)
_DATE = re.compile(r"(\d{4})-?(\d{2})-?(\d{2})")
DEFAULT_GEOGRAPHIC_RESOLUTION = 10.0


@dataclass(frozen=True)
class SceneSource:
    """What to load, as a user configures it. Unset fields are read from the source."""

    path: Path
    kind: SourceKind | None = None
    band_order: tuple[int, int, int] | None = None  # 1-based band indexes of R, G, B
    date: dt.date | None = None
    quantification: float | None = None
    offset: float | None = None
    scene_id: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))


@dataclass(frozen=True)
class Band:
    """One band to read: a GDAL path and a 1-based band index in it."""

    url: str
    index: int = 1


@dataclass(frozen=True)
class ResolvedSource:
    """A source with its bands found and its metadata read."""

    path: Path
    kind: SourceKind
    bands: tuple[Band, Band, Band]  # R, G, B
    scene_id: str
    date: dt.date | None
    quantification: float
    offset: float
    eight_bit: bool
    files: tuple[Path, ...]  # what the cache key depends on
    metadata: dict[str, str] = field(default_factory=dict)
    # the product's cloud layer, where it has one: its cloudy pixels count as no-data
    cloud_mask: Band | None = None
    mask_kind: MaskKind | None = None


@dataclass(frozen=True)
class Grid:
    """A north-up pixel grid in a projected CRS with square pixels."""

    crs: str
    transform: Affine
    width: int
    height: int

    @property
    def pixel_size(self) -> float:
        return float(self.transform.a)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) in metres."""
        left, top = self.transform.c, self.transform.f
        return (
            left,
            top - self.height * self.pixel_size,
            left + self.width * self.pixel_size,
            top,
        )

    @classmethod
    def of(cls, d: SceneDescriptor) -> Grid:
        """The grid a scene descriptor describes."""
        t = Affine(d.pixel_size, 0.0, d.bounds.left, 0.0, -d.pixel_size, d.bounds.top)
        return cls(d.crs, t, d.width, d.height)

    def key(self) -> dict[str, object]:
        return {
            "crs": self.crs,
            "transform": list(self.transform)[:6],
            "shape": [self.height, self.width],
        }


# -- opening files, with errors that name them ------------------------------------------


def _open(url: str, display: str | Path | None = None) -> rasterio.DatasetReader:
    try:
        return rasterio.open(url)
    except rasterio.errors.RasterioIOError as e:
        raise CorruptRasterError(
            display or url,
            f"is not a readable raster ({e})",
            "check that the file is complete (re-download it) or remove it from the tiles folder",
        ) from e


def _check_crs(ds: rasterio.DatasetReader, display: str | Path) -> CRS:
    if ds.crs is None:
        raise MissingCRSError(
            display,
            "has no coordinate reference system, so its pixels cannot be placed on the ground",
            "assign one (e.g. gdal_edit.py -a_srs EPSG:32632 FILE) or use the product's original file",
        )
    return ds.crs


# -- resolving each kind of source ----------------------------------------------------


def detect_kind(path: Path) -> SourceKind:
    if not path.exists():
        raise UnknownSourceError(
            path, "does not exist", "check the path in the region configuration"
        )
    if path.is_dir():
        if path.suffix.upper() == ".SAFE" or any(path.glob("MTD_MSIL*.xml")):
            return "safe"
        return "bands"
    if path.suffix.lower() == ".zip":
        return "safe"
    with _open(str(path), path) as ds:
        if ds.count >= 3 and all(d == "uint8" for d in ds.dtypes[:3]):
            return "rgb8"
    return "geotiff"


def resolve(source: SceneSource) -> ResolvedSource:
    """Find the bands and metadata of a source; raises a SceneError naming what is wrong."""
    kind = source.kind or detect_kind(source.path)
    if kind == "safe":
        r = _resolve_safe(source)
    elif kind == "bands":
        r = _resolve_band_folder(source)
    else:
        r = _resolve_raster(source, kind)
    quant = source.quantification if source.quantification is not None else r.quantification
    off = source.offset if source.offset is not None else r.offset
    return dataclasses.replace(
        r,
        scene_id=source.scene_id or r.scene_id,
        date=source.date or r.date,
        quantification=quant,
        offset=off,
    )


def _resolve_raster(source: SceneSource, kind: SourceKind) -> ResolvedSource:
    path = source.path
    with _open(str(path), path) as ds:
        _check_crs(ds, path)
        count = ds.count
        order = source.band_order or _order_from_descriptions(ds.descriptions) or (1, 2, 3)
        if count < 3 or max(order) > count:
            raise MissingBandError(
                path,
                f"has {count} band(s) but red, green and blue are needed (band order {order})",
                "use a raster with three or more bands, set band_order, or point at a band folder",
            )
        eight_bit = kind == "rgb8" or all(ds.dtypes[i - 1] == "uint8" for i in order)
    date = source.date or _date_from_dates_txt(path.parent, path.stem)
    r, g, b = (Band(str(path), i) for i in order)
    return ResolvedSource(
        path=path,
        kind="rgb8" if eight_bit else "geotiff",
        bands=(r, g, b),
        scene_id=path.stem,
        date=date,
        quantification=10000.0,
        offset=0.0,
        eight_bit=eight_bit,
        files=(path,),
    )


def _order_from_descriptions(descriptions: tuple[str | None, ...]) -> tuple[int, int, int] | None:
    names = {"red": "B04", "green": "B03", "blue": "B02"}
    found: dict[str, int] = {}
    for i, d in enumerate(descriptions, start=1):
        if not d:
            continue
        key = names.get(d.strip().lower(), d.strip().upper())
        m = re.search(r"B0?([234])\b", key)
        if m:
            found[f"B0{m.group(1)}"] = i
    if all(b in found for b in RGB_BANDS):
        return found["B04"], found["B03"], found["B02"]
    return None


def _find_bands(folder_files: list[str], where: Path) -> dict[str, str]:
    hits: dict[str, list[str]] = {b: [] for b in RGB_BANDS}
    for name in folder_files:
        m = _BAND_FILE.search(Path(name).name)
        if m:
            hits[m.group(1).upper()].append(name)
    for band, names in hits.items():
        if not names:
            raise MissingBandError(
                where,
                f"has no {band} file (looked for *_{band}.tif, *_{band}.jp2, *_{band}_10m.jp2)",
                "download the missing band or point at a folder that holds B02, B03 and B04",
            )
        if len(names) > 1:
            raise SceneError(
                where,
                f"holds several {band} files ({', '.join(sorted(names))})",
                "keep one acquisition per folder",
            )
    return {b: names[0] for b, names in hits.items()}


def _resolve_band_folder(source: SceneSource) -> ResolvedSource:
    folder = source.path
    files = [str(p) for p in sorted(folder.iterdir()) if p.is_file()]
    bands = _find_bands(files, folder)
    for f in bands.values():
        with _open(f) as ds:
            _check_crs(ds, f)
    date = source.date or _date_from_dates_txt(folder, folder.name)
    r, g, b = (Band(bands[n]) for n in RGB_BANDS)
    return ResolvedSource(
        path=folder,
        kind="bands",
        bands=(r, g, b),
        scene_id=f"{folder.parent.name}-{folder.name}" if folder.parent.name else folder.name,
        date=date,
        quantification=10000.0,
        offset=0.0,
        eight_bit=False,
        files=tuple(Path(bands[n]) for n in RGB_BANDS),
    )


def _parse_date(text: str) -> dt.date | None:
    m = _DATE.search(text)
    if not m:
        return None
    try:
        return dt.date(int(m.group(1)), int(m.group(2)), int(m.group(3)))
    except ValueError:
        return None


def _date_from_dates_txt(folder: Path, name: str) -> dt.date | None:
    """The date for ``name`` from a ``dates.txt`` in ``folder`` or its parent.

    The shared samples hold ``date_1: 20150704`` for folder ``imgs_1``; a file
    with a single date applies to everything beside it.
    """
    keys = {name.lower()}
    m = re.search(r"_(\d+)$", name)
    if m:
        keys.add(f"date_{m.group(1)}")
    for where in (folder, folder.parent):
        txt = where / "dates.txt"
        if not txt.is_file():
            continue
        entries: dict[str, str] = {}
        for line in txt.read_text().splitlines():
            if ":" in line:
                k, v = line.split(":", 1)
                entries[k.strip().lower()] = v.strip()
            elif line.strip():
                entries[""] = line.strip()
        for k in keys:
            if k in entries:
                d = _parse_date(entries[k])
                if d is None:
                    raise SceneError(
                        txt, f"entry {k!r} is not a date ({entries[k]!r})", "write YYYYMMDD"
                    )
                return d
        if len(entries) == 1:
            return _parse_date(next(iter(entries.values())))
    return None


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def parse_safe_metadata(xml_bytes: bytes, where: Path) -> dict[str, str]:
    """The fields of MTD_MSIL1C.xml / MTD_MSIL2A.xml the generator uses, as strings."""
    try:
        root = ET.fromstring(xml_bytes)
    except ET.ParseError as e:
        raise CorruptRasterError(
            where, f"product metadata is not valid XML ({e})", "re-download the product"
        ) from e
    out: dict[str, str] = {}
    for el in root.iter():
        tag = _local(el.tag)
        text = (el.text or "").strip()
        if tag in ("QUANTIFICATION_VALUE", "BOA_QUANTIFICATION_VALUE"):
            out["quantification"] = text
        elif tag in ("RADIO_ADD_OFFSET", "BOA_ADD_OFFSET"):
            out[f"offset_{el.get('band_id')}"] = text
        elif tag == "PROCESSING_BASELINE":
            out["processing_baseline"] = text
        elif tag == "PRODUCT_START_TIME":
            out["start_time"] = text
        elif tag == "PRODUCT_TYPE":
            out["product_type"] = text
        elif tag == "Cloud_Coverage_Assessment":
            out["cloud_cover"] = text
        elif tag == "PRODUCT_URI":
            out["product_uri"] = text
    return out


def _resolve_safe(source: SceneSource) -> ResolvedSource:
    path = source.path
    if path.is_dir():
        names = [str(p.relative_to(path)) for p in path.rglob("*") if p.is_file()]

        def read(name: str) -> bytes:
            return (path / name).read_bytes()

        def url(name: str) -> str:
            return str(path / name)
    else:
        try:
            zf = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError) as e:
            raise CorruptRasterError(
                path, f"is not a readable zip archive ({e})", "re-download the product"
            ) from e
        with zf:
            names = [n for n in zf.namelist() if not n.endswith("/")]
            mtd_names = [n for n in names if re.search(r"MTD_MSIL(1C|2A)\.xml$", n)]
            mtd_bytes = {n: zf.read(n) for n in mtd_names}

        def read(name: str) -> bytes:
            return mtd_bytes[name]

        def url(name: str) -> str:
            return f"/vsizip/{path.resolve()}/{name}"

    mtd = [n for n in names if re.search(r"(^|/)MTD_MSIL(1C|2A)\.xml$", n)]
    if not mtd:
        raise MissingBandError(
            path,
            "has no MTD_MSIL1C.xml or MTD_MSIL2A.xml product metadata",
            "download the metadata file with the bands (sentinel-fetch does) or load the bands as a folder",
        )
    meta = parse_safe_metadata(read(mtd[0]), path / mtd[0])
    level2 = "MSIL2A" in mtd[0]
    img = [n for n in names if "/IMG_DATA/" in f"/{n}" and (not level2 or "/R10m/" in f"/{n}")]
    found = _find_bands(img, path)
    baseline = meta.get("processing_baseline", "")
    try:
        new_baseline = float(baseline) >= 4.0
    except ValueError:
        new_baseline = False
    offsets = {b: meta.get(f"offset_{i}") for b, i in _S2_BAND_ID.items()}
    if all(v is not None for v in offsets.values()):
        vals = {float(v) for v in offsets.values() if v is not None}
        if len(vals) != 1:
            raise SceneError(
                path, f"has different offsets per band ({offsets})", "set offset explicitly"
            )
        offset = vals.pop()
    else:
        offset = -1000.0 if new_baseline else 0.0
    quant = float(meta.get("quantification", "10000"))
    name = path.name.removesuffix(".zip").removesuffix(".SAFE")
    meta["level"] = "L2A" if level2 else "L1C"
    kind: MaskKind = "scl" if level2 else "classi"
    masks = [n for n in names if _MASK_FILE[kind].search(f"/{n}")]
    mask = Band(url(masks[0])) if masks else None
    return ResolvedSource(
        path=path,
        kind="safe",
        bands=tuple(Band(url(found[b])) for b in RGB_BANDS),  # type: ignore[arg-type]
        scene_id=name,
        date=_parse_date(meta.get("start_time", "")),
        quantification=quant,
        offset=offset,
        eight_bit=False,
        files=(path,)
        if not path.is_dir()
        else (
            *tuple(path / found[b] for b in RGB_BANDS),
            path / mtd[0],
            *(path / m for m in masks[:1]),
        ),
        metadata=meta,
        cloud_mask=mask,
        mask_kind=kind if mask is not None else None,
    )


# -- grids and reading ---------------------------------------------------------------------


def utm_crs(lon: float, lat: float) -> str:
    zone = min(60, max(1, math.floor((lon + 180.0) / 6.0) + 1))
    return f"EPSG:{32600 + zone if lat >= 0 else 32700 + zone}"


def native_grid(resolved: ResolvedSource) -> Grid:
    """The grid a source is loaded onto by itself: its own, or its UTM zone at 10 m."""
    url = resolved.bands[0].url
    with _open(url, resolved.path) as ds:
        crs = _check_crs(ds, resolved.path)
        if (
            not crs.is_geographic
            and ds.transform.b == 0
            and ds.transform.d == 0
            and math.isclose(ds.transform.a, -ds.transform.e, rel_tol=1e-6)
        ):
            return Grid(crs.to_string(), ds.transform, ds.width, ds.height)
        if crs.is_geographic:
            lon = (ds.bounds.left + ds.bounds.right) / 2
            lat = (ds.bounds.bottom + ds.bounds.top) / 2
            dst, res = utm_crs(lon, lat), DEFAULT_GEOGRAPHIC_RESOLUTION
        else:
            dst, res = crs.to_string(), abs(ds.transform.a)
        b = transform_bounds(crs, dst, *ds.bounds, densify_pts=21)
    return grid_for_bounds(dst, b, res)


def grid_for_bounds(crs: str, bounds: tuple[float, float, float, float], res: float) -> Grid:
    """The grid of pixels of size ``res`` aligned on multiples of ``res`` that lie within ``bounds``."""
    left = math.ceil(bounds[0] / res) * res
    top = math.floor(bounds[3] / res) * res
    width = math.floor((bounds[2] - left) / res)
    height = math.floor((top - bounds[1]) / res)
    if width < 1 or height < 1:
        raise ValueError(f"bounds {bounds} hold no whole {res} m pixel")
    return Grid(crs, Affine(res, 0.0, left, 0.0, -res, top), width, height)


def source_bounds(resolved: ResolvedSource, crs: str) -> tuple[float, float, float, float]:
    with _open(resolved.bands[0].url, resolved.path) as ds:
        src_crs = _check_crs(ds, resolved.path)
        left, bottom, right, top = transform_bounds(src_crs, crs, *ds.bounds, densify_pts=21)
        return left, bottom, right, top


def read_on_grid(
    resolved: ResolvedSource, grid: Grid
) -> tuple[npt.NDArray[np.uint16] | npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    """Read R, G, B onto ``grid``: (3, H, W) DN (uint8 if passthrough) and the validity mask."""
    dtype = np.uint8 if resolved.eight_bit else np.uint16
    out = np.zeros((3, grid.height, grid.width), dtype=dtype)
    dst_crs = CRS.from_user_input(grid.crs)
    for i, band in enumerate(resolved.bands):
        with _open(band.url, resolved.path) as ds:
            src_crs = _check_crs(ds, band.url)
            nodata = ds.nodatavals[band.index - 1]
            window = _aligned_window(ds, src_crs, dst_crs, grid)
            try:
                if window is not None:
                    arr = ds.read(band.index, window=window, boundless=True, fill_value=0)
                else:
                    arr = ds.read(band.index)
            except rasterio.errors.RasterioIOError as e:
                raise CorruptRasterError(
                    band.url, f"cannot be read ({e})", "re-download the file"
                ) from e
            if nodata is not None and not math.isnan(nodata) and nodata != 0:
                arr[arr == nodata] = 0
            if window is not None:
                out[i] = arr.astype(dtype, copy=False)
            else:
                reproject(
                    arr,
                    out[i],
                    src_transform=ds.transform,
                    src_crs=src_crs,
                    src_nodata=0,
                    dst_transform=grid.transform,
                    dst_crs=dst_crs,
                    dst_nodata=0,
                    resampling=Resampling.bilinear,
                )
    valid = np.any(out != 0, axis=0) if resolved.eight_bit else np.all(out != 0, axis=0)
    if resolved.cloud_mask is not None and resolved.mask_kind is not None:
        cloudy = read_clouds(resolved.cloud_mask, resolved.mask_kind, grid, resolved.path)
        valid &= ~cloudy
        out[:, cloudy] = 0  # no-data, as everywhere: DN 0
    if not valid.any():
        raise EmptySceneError(
            resolved.path,
            "has no valid pixel on the region's grid (every pixel is 0 or the declared nodata)",
            "check that the file covers the region and is not an empty product",
        )
    return out, valid


def read_clouds(band: Band, kind: MaskKind, grid: Grid, display: Path) -> npt.NDArray[np.bool_]:
    """A product's cloud layer on ``grid``, nearest neighbour: True where cloudy (``SCL_CLOUDY``
    classes; any of the CLASSI mask's opaque-cloud and cirrus bands)."""
    dst_crs = CRS.from_user_input(grid.crs)
    with _open(band.url, display) as ds:
        src_crs = _check_crs(ds, band.url)
        n = 1 if kind == "scl" else min(2, ds.count)  # CLASSI: opaque clouds, cirrus
        try:
            layer = ds.read(list(range(1, n + 1)))
        except rasterio.errors.RasterioIOError as e:
            raise CorruptRasterError(
                band.url, f"cannot be read ({e})", "re-download the file"
            ) from e
        cloudy = np.isin(layer[0], SCL_CLOUDY) if kind == "scl" else np.any(layer != 0, axis=0)
        out = np.zeros((grid.height, grid.width), np.uint8)
        reproject(
            cloudy.astype(np.uint8), out, src_transform=ds.transform, src_crs=src_crs,
            dst_transform=grid.transform, dst_crs=dst_crs, resampling=Resampling.nearest,
        )  # fmt: skip
    return out.astype(bool)


def _aligned_window(
    ds: rasterio.DatasetReader, src_crs: CRS, dst_crs: CRS, grid: Grid
) -> rasterio.windows.Window | None:
    """A window when the source's pixels coincide with the grid's, else None (resample)."""
    t, g = ds.transform, grid.transform
    if src_crs != dst_crs or not (
        math.isclose(t.a, g.a) and math.isclose(t.e, g.e) and t.b == 0 and t.d == 0
    ):
        return None
    col = (g.c - t.c) / t.a
    row = (g.f - t.f) / t.e
    if abs(col - round(col)) > 1e-6 or abs(row - round(row)) > 1e-6:
        return None
    return rasterio.windows.Window(round(col), round(row), grid.width, grid.height)
