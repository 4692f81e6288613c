"""Products, queries, the hub interface, and the paper's seven regions."""

from __future__ import annotations

import datetime as dt
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from generator.fetch.errors import UnsafeNameError, UsageError

Level = Literal["L1C", "L2A"]
PRODUCT_TYPES: dict[str, str] = {"L1C": "S2MSI1C", "L2A": "S2MSI2A"}
# S2B_MSIL2A_20210706T153819_N0301_R011_T18TXR_20210706T180322
_NAME = re.compile(
    r"^(?P<mission>S2[ABCD])_MSI(?P<level>L1C|L2A)_(?P<start>\d{8}T\d{6})_N(?P<baseline>\d{4})"
    r"_R(?P<orbit>\d{3})_T(?P<tile>\d{2}[A-Z]{3})_(?P<discriminator>\d{8}T\d{6})"
)
# The whole name, anchored at both ends: the compact naming (since December 2016, and the
# Copernicus Data Space's name for every product) or the older one the first products carried.
# Either is letters, digits and '_' alone, so a name that passes can name no other folder.
_FULL_NAME = re.compile(
    r"S2[ABCD]_MSI(L1C|L2A)_\d{8}T\d{6}_N\d{4}_R\d{3}_T\d{2}[A-Z]{3}_\d{8}T\d{6}"
    r"|S2[AB]_OPER_PRD_MSI(L1C|L2A)_[A-Z0-9]{4}_\d{8}T\d{6}_R\d{3}_V\d{8}T\d{6}_\d{8}T\d{6}"
)
_TILE = re.compile(r"^\d{2}[C-HJ-NP-X][A-HJ-NP-Z]{2}$")  # MGRS: zone, band, 100 km square


@dataclass(frozen=True)
class Region:
    """One of the paper's seven regions: its MGRS tiles, and the hemisphere for the seasons."""

    name: str
    tiles: tuple[str, ...]
    description: str
    hemisphere: Literal["north", "south"] = "north"


REGIONS: dict[str, Region] = {
    r.name: r
    for r in (
        Region("al-ahsa", ("39QXD",), "Al-Ahsa, Saudi Arabia: desert and oasis farmland"),
        Region("beijing", ("50TMK",), "Beijing, China: dense city, strong seasons"),
        Region("death-valley", ("11SMA",), "Death Valley, USA: desert, little seasonal change"),
        Region("finke-gorge", ("52KHU",), "Finke Gorge, Australia", hemisphere="south"),
        Region("montreal", ("18TXR",), "Montreal, Canada: snow in winter"),
        Region("moscow", ("37UDB",), "Moscow, Russia: snow in winter"),
        Region("tokyo", ("54SUE",), "Tokyo, Japan: dense city and sea"),
    )
}


def check_tile(tile: str) -> str:
    t = tile.strip().upper().removeprefix("T")
    if not _TILE.match(t):
        raise UsageError(
            f"{tile!r} is not an MGRS tile id (two digits, a latitude band and two letters, "
            "e.g. 18TXR)"
        )
    return t


@dataclass(frozen=True)
class Product:
    id: str
    name: str  # without .SAFE / .zip
    date: dt.datetime
    cloud_cover: float | None
    size: int | None  # bytes of the whole zip
    online: bool | None  # None: the hub did not say
    checksums: dict[str, str] = field(default_factory=dict)  # e.g. {"MD5": "..."}
    footprint: dict[str, Any] | None = None  # GeoJSON geometry
    attributes: dict[str, Any] = field(default_factory=dict)

    @property
    def short(self) -> str:
        """The tile and date, for progress lines: 'T32TPP 2023-06-15'."""
        m = re.search(r"_T(\d{2}[A-Z]{3})_", self.name)
        return f"T{m[1] if m else '?'} {self.date:%Y-%m-%d}"

    @property
    def level(self) -> str:
        m = _NAME.match(self.name)
        return m["level"] if m else "?"

    @property
    def tile(self) -> str:
        m = _NAME.match(self.name)
        return m["tile"] if m else "?"

    @property
    def safe_name(self) -> str:
        return self.name + ".SAFE"


def product_name(name: str) -> str:
    """A product name without its .SAFE or .zip suffix."""
    for suffix in (".zip", ".SAFE"):
        name = name.removesuffix(suffix)
    return name


def shown(text: str, limit: int = 120) -> str:
    """A name from outside as it may be printed: quoted, control characters escaped, cut."""
    r = repr(text)
    return r if len(r) <= limit else r[: limit - 4] + "...'"


def is_product_name(name: str) -> bool:
    """Whether ``name`` (without .SAFE or .zip) is a whole Sentinel-2 product name."""
    return _FULL_NAME.fullmatch(name) is not None


def check_product_name(name: str, where: str) -> str:
    """``name`` if it is a whole Sentinel-2 product name, else ``UnsafeNameError``: a name
    from a catalogue becomes a folder under --out, so anything else could name another."""
    if not is_product_name(name):
        raise UnsafeNameError(
            f"{where} gave a product name that is not a Sentinel-2 product name: {shown(name)} "
            "(expected e.g. S2B_MSIL2A_20210706T153819_N0301_R011_T18TXR_20210706T180322); "
            "skipped, nothing written. The hub's catalogue is damaged or hostile: report it to "
            "its operator"
        )
    return name


def split_unsafe(products: Sequence[Product]) -> tuple[list[Product], list[Product]]:
    """The products whose names are product names, and those whose names are not."""
    ok = [p for p in products if is_product_name(p.name)]
    return ok, [p for p in products if not is_product_name(p.name)]


@dataclass(frozen=True)
class Query:
    tiles: tuple[str, ...] = ()
    area_wkt: str | None = None  # WGS84 polygon
    start: dt.date | None = None
    end: dt.date | None = None  # inclusive
    level: Level = "L2A"
    max_cloud: float | None = None
    limit: int | None = None
    names: tuple[str, ...] = ()
    ids: tuple[str, ...] = ()
    order: str = "-date"  # date, cloud or size; '-' for descending

    def __post_init__(self) -> None:
        key = self.order.lstrip("-")
        if key not in ("date", "cloud", "size"):
            raise UsageError(
                f"--order {self.order!r}: order by date, cloud or size ('-' first for descending)"
            )
        if self.start and self.end and self.end < self.start:
            raise UsageError(f"the date range ends ({self.end}) before it starts ({self.start})")
        if self.limit is not None and self.limit < 1:
            raise UsageError(f"--limit must be at least 1, got {self.limit}")


def within(products: Sequence[Product], query: Query) -> list[Product]:
    """The products that meet the query's cloud limit exactly (a hub may round it)."""
    if query.max_cloud is None:
        return list(products)
    limit = query.max_cloud
    return [p for p in products if p.cloud_cover is None or p.cloud_cover <= limit]


def order_products(products: Sequence[Product], order: str) -> list[Product]:
    key = order.lstrip("-")

    def k(p: Product) -> tuple[bool, float]:
        v = {"date": p.date.timestamp(), "cloud": p.cloud_cover, "size": p.size}[key]
        return (v is None, float(v or 0.0))  # unknowns last

    out = sorted(products, key=k, reverse=order.startswith("-"))
    if order.startswith("-"):  # keep unknowns last when descending too
        out = [p for p in out if k(p)[0] is False] + [p for p in out if k(p)[0]]
    return out


class Hub(Protocol):
    name: str

    def search(self, query: Query) -> list[Product]: ...

    def download(self, product: Product, dest: Path, *, partial: bool) -> Path: ...

    def close(self) -> None: ...


def human_size(n: int | None) -> str:
    if n is None:
        return "?"
    size = float(n)
    for unit in ("B", "KB", "MB", "GB"):
        if size < 1024 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GB"


def table(products: Sequence[Product]) -> str:
    rows = [("name", "date", "cloud %", "size", "online")]
    for p in products:
        rows.append(
            (
                p.name,
                p.date.strftime("%Y-%m-%d %H:%M"),
                "?" if p.cloud_cover is None else f"{p.cloud_cover:.1f}",
                human_size(p.size),
                {True: "yes", False: "no (archived)", None: "?"}[p.online],
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join([lines[0], "  ".join("-" * w for w in widths), *lines[1:]])


def footprints_geojson(products: Sequence[Product]) -> str:
    """A FeatureCollection of the matches' footprints, with their properties."""
    features = [
        {
            "type": "Feature",
            "geometry": p.footprint,
            "properties": {
                "id": p.id,
                "name": p.name,
                "date": p.date.isoformat(),
                "cloud_cover": p.cloud_cover,
                "size": p.size,
                "online": p.online,
                "tile": p.tile,
                "level": p.level,
            },
        }
        for p in products
    ]
    return json.dumps({"type": "FeatureCollection", "features": features}, indent=1)


def bbox_wkt(bbox: Sequence[float]) -> str:
    west, south, east, north = bbox
    if not (-180 <= west < east <= 180 and -90 <= south < north <= 90):
        raise UsageError(
            f"--bbox {list(bbox)} is not WEST SOUTH EAST NORTH in degrees (west < east, south < north)"
        )
    ring = [(west, south), (east, south), (east, north), (west, north), (west, south)]
    return "POLYGON((" + ", ".join(f"{x:.6f} {y:.6f}" for x, y in ring) + "))"


def geojson_wkt(path: Path) -> str:
    """The area of a GeoJSON file (a geometry, Feature or FeatureCollection) as WKT."""
    from sentinelsat import geojson_to_wkt, read_geojson

    try:
        return str(geojson_to_wkt(read_geojson(str(path))))
    except FileNotFoundError:
        raise UsageError(f"--geojson {path}: no such file") from None
    except (ValueError, KeyError, TypeError, IndexError) as e:
        raise UsageError(
            f"--geojson {path}: not a GeoJSON polygon in WGS84 degrees ({type(e).__name__}: {e})"
        ) from None


def parse_date(text: str, what: str) -> dt.date:
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise UsageError(f"{what} {text!r} is not a date like 2023-06-15") from None
