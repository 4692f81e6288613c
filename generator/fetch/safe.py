"""What of a SAFE product the generator needs, and the product's ``manifest.safe``.

The generator reads the 10 m visible bands (B02, B03, B04), the product
metadata (``MTD_MSIL1C.xml`` / ``MTD_MSIL2A.xml``) and the cloud layer where the product
has one (L2A's ``SCL_20m``, L1C's ``MSK_CLASSI_B00``; cloudy pixels are no-data): about
1/8 of a 1 GB zip.
``manifest.safe`` (XFDU) lists every file of the product with its size and
checksum (MD5, or SHA3-256 in recent processing baselines), so each single file
can be verified on its own.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from generator.fetch.errors import FetchError, UnsafeNameError
from generator.fetch.products import shown

MANIFEST = "manifest.safe"
_METADATA = re.compile(r"^MTD_MSIL(1C|2A)\.xml$")
_L1C_BAND = re.compile(r"^GRANULE/[^/]+/IMG_DATA/[^/]+_B0[234]\.jp2$")
_L2A_BAND = re.compile(r"^GRANULE/[^/]+/IMG_DATA/R10m/[^/]+_B0[234]_10m\.jp2$")
# the cloud layers (their cloudy pixels are no-data): L2A's scene classification, L1C's mask
_L2A_SCL = re.compile(r"^GRANULE/[^/]+/IMG_DATA/R20m/[^/]+_SCL_20m\.jp2$")
_L1C_CLOUDS = re.compile(r"^GRANULE/[^/]+/QI_DATA/MSK_CLASSI_B00\.jp2$")


@dataclass(frozen=True)
class DataObject:
    path: str  # relative to the .SAFE folder, '/'-separated, no leading './'
    size: int | None
    checksums: dict[str, str]


def inner_path(path: str, where: str) -> str:
    """``path`` as a file's place inside a product folder (``'/'``-separated, relative, no
    ``'./'``), or ``UnsafeNameError``: an href or a zip member names a path the hub chose, so
    an absolute one, a ``..``, a backslash, a drive or a NUL could name a file elsewhere."""
    p = path.removeprefix("./")
    parts = p.split("/")
    bad = (
        not p
        or p.startswith("/")
        or "\\" in p
        or "\0" in p
        or re.match(r"^[A-Za-z]:", p) is not None
        or any(x in ("", ".", "..") for x in parts)
    )
    if bad:
        raise UnsafeNameError(
            f"{where} names a file outside the product: {shown(path)}; the product is skipped "
            "and nothing of it is written"
        )
    return p


def inside(folder: Path, path: str, where: str) -> Path:
    """``folder / path``, checked as ``inner_path`` does and then resolved (links in the
    folder included): it must lie inside ``folder``."""
    target = folder / inner_path(path, where)
    top = folder.resolve()
    if not target.resolve().is_relative_to(top):
        raise UnsafeNameError(
            f"{where}: {shown(path)} resolves outside {folder} (through a link); the product is "
            "skipped and nothing of it is written"
        )
    return target


def needed(path: str) -> bool:
    """Whether the generator reads this file of a product (its path inside the .SAFE)."""
    p = path.removeprefix("./")
    return any(r.match(p) for r in (_METADATA, _L1C_BAND, _L2A_BAND, _L2A_SCL, _L1C_CLOUDS))


def parse_manifest(data: bytes, where: str) -> list[DataObject]:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise FetchError(f"{where}: manifest.safe is not valid XML ({e})") from None
    out = []
    for obj in root.iter():
        if obj.tag.rsplit("}", 1)[-1] != "dataObject":
            continue
        stream = next((e for e in obj.iter() if e.tag.rsplit("}", 1)[-1] == "byteStream"), None)
        loc = next((e for e in obj.iter() if e.tag.rsplit("}", 1)[-1] == "fileLocation"), None)
        if stream is None or loc is None or not loc.get("href"):
            continue
        sums = {
            (e.get("checksumName") or "").upper(): (e.text or "").strip()
            for e in obj.iter()
            if e.tag.rsplit("}", 1)[-1] == "checksum"
        }
        size = (stream.get("size") or "").strip()
        path = inner_path(loc.get("href", ""), f"{where}: {MANIFEST}")
        if size and not size.isdigit():
            raise FetchError(
                f"{where}: {MANIFEST} gives {path} a size of {shown(size, 40)}, not a number of "
                "bytes"
            )
        out.append(
            DataObject(path, int(size) if size else None, {k: v for k, v in sums.items() if v})
        )
    return out


def needed_objects(objects: list[DataObject], where: str) -> list[DataObject]:
    """The metadata and three bands, or an error naming what the manifest lacks."""
    picked = [o for o in objects if needed(o.path)]
    has_mtd = any(_METADATA.match(o.path) for o in picked)
    bands = {b for o in picked for b in ("B02", "B03", "B04") if f"_{b}" in o.path}
    if not has_mtd or bands != {"B02", "B03", "B04"}:
        raise FetchError(
            f"{where}: manifest.safe lists no {'product metadata' if not has_mtd else 'B02/B03/B04 at 10 m'}; "
            "download the whole product (--whole)"
        )
    return picked
