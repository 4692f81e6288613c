"""``sentinel-fetch prepare``: downloaded products into a tiles folder and its region manifest.

Each product (a SAFE zip, or a SAFE folder such as a partial download) is first
read by the generator's own loader, so a product it could not load is reported
and skipped, never written. Only what the generator needs is extracted (the 10 m
B02/B03/B04, the product metadata, and ``manifest.safe``), into a hidden folder
that is renamed into place when complete. ``region.yaml`` is merged (entries of
other scenes are kept) and replaced atomically; each entry records the scene id,
acquisition date, tile, level, cloud cover, processing baseline and radiometric
offset.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import stat
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import yaml

from generator.errors import GeneratorError
from generator.fetch.errors import FetchError, UnsafeNameError
from generator.fetch.products import REGIONS, product_name, shown
from generator.fetch.safe import MANIFEST, inner_path, inside, needed
from generator.scenes.sources import ResolvedSource, SceneSource, resolve
from generator.scenes.tiles import MANIFEST_NAMES, RegionManifest, SceneEntry

log = logging.getLogger("hinted.fetch")


@dataclass(frozen=True)
class Prepared:
    entry: SceneEntry
    path: Path


def products_in(paths: list[Path]) -> list[Path]:
    """The SAFE zips and folders among ``paths`` (a folder of downloads is searched)."""
    out: list[Path] = []
    for p in paths:
        if not p.exists():
            raise FetchError(f"{p}: no such file or folder")
        if _is_product(p):
            out.append(p)
        elif p.is_dir():
            found = sorted(q for q in p.iterdir() if _is_product(q) and not q.name.startswith("."))
            if not found:
                raise FetchError(f"{p}: holds no SAFE product (a .zip or a .SAFE folder)")
            out += found
        else:
            raise FetchError(f"{p}: not a SAFE product (a .zip or a .SAFE folder)")
    return out


def _is_product(p: Path) -> bool:
    if p.is_dir():
        return p.suffix.upper() == ".SAFE"
    return p.suffix.lower() == ".zip" and p.name.startswith("S2")


def _inner(info: zipfile.ZipInfo, where: str) -> str | None:
    """A zip member's path inside its .SAFE folder, None outside one (skipped), or
    ``UnsafeNameError`` for a member that names a place outside the product (``..``, an
    absolute path, a backslash, a NUL) or is a symbolic link."""
    parts = info.filename.split("/")
    if len(parts) < 2 or not parts[0].upper().endswith(".SAFE") or info.is_dir():
        if info.filename.startswith("/") or ".." in parts or "\\" in info.filename:
            inner_path(info.filename, f"{where}: a zip member")  # raises, naming it
        return None
    if stat.S_ISLNK(info.external_attr >> 16):
        raise UnsafeNameError(
            f"{where}: the zip member {shown(info.filename)} is a symbolic link; the product is "
            "skipped and nothing of it is written"
        )
    return inner_path("/".join(parts[1:]), f"{where}: the zip member {shown(info.filename)}")


def _extract(product: Path, into: Path) -> None:
    """The needed files of ``product`` into the folder ``into`` (which does not exist yet).
    Every member's place is checked before the first is written."""
    into.mkdir(parents=True)
    if product.is_dir():
        top = product.resolve()
        picked = []
        for f in product.rglob("*"):
            rel = f.relative_to(product).as_posix()
            if not (f.is_file() and (needed(rel) or rel == MANIFEST)):
                continue
            if f.is_symlink() or not f.resolve().is_relative_to(top):
                raise UnsafeNameError(
                    f"{product}: {rel} is a link (to {shown(os.readlink(f)) if f.is_symlink() else 'outside'}); "
                    "a product's files must be its own: the product is skipped"
                )
            picked.append((f, inside(into, rel, str(product))))
        for f, target in picked:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, target)
        return
    with zipfile.ZipFile(product) as zf:
        members = []
        for info in zf.infolist():
            inner = _inner(info, str(product))
            if inner is not None and (needed(inner) or inner == MANIFEST):
                members.append((info, inside(into, inner, str(product))))
        for info, target in members:
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, target.open("wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)


def _entry(r: ResolvedSource, path: str) -> SceneEntry:
    meta = r.metadata
    name = r.scene_id
    tile = next((p[1:] for p in name.split("_") if len(p) == 6 and p.startswith("T")), None)
    cloud = meta.get("cloud_cover")
    level = meta.get("level")
    return SceneEntry(
        path=path,
        id=name,
        date=r.date,
        tile=tile,
        level="L2A" if level == "L2A" else "L1C" if level == "L1C" else None,
        cloud_cover=float(cloud) if cloud not in (None, "") else None,
        processing_baseline=meta.get("processing_baseline") or None,
        offset=r.offset,
    )


def prepare(products: list[Path], tiles: Path, region: str) -> list[Prepared]:
    """Extract ``products`` into ``tiles/region`` and merge them into its ``region.yaml``."""
    folder = tiles / region
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    try:
        return _prepare(products, folder, region)
    finally:
        if created:  # a prepare that made nothing leaves no empty region behind
            with contextlib.suppress(OSError):
                folder.rmdir()


def _prepare(products: list[Path], folder: Path, region: str) -> list[Prepared]:
    done: list[Prepared] = []
    failed: list[str] = []
    for product in products_in(products):
        name = product_name(product.name)
        try:
            resolve(SceneSource(product))  # the generator can load it, or we say why
        except (GeneratorError, ValueError) as e:
            failed.append(f"{product}: {e}")
            log.error("skipped %s: %s", product, e)
            continue
        final = folder / f"{name}.SAFE"
        if not final.exists():
            staging = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=folder))
            try:
                _extract(product, staging / "x.SAFE")
                os.replace(staging / "x.SAFE", final)
            except UnsafeNameError as e:
                failed.append(str(e))
                log.error("skipped %s: %s", product, e)
                continue
            except (OSError, zipfile.BadZipFile) as e:
                failed.append(f"{product}: extraction failed ({e})")
                continue
            finally:
                shutil.rmtree(staging, ignore_errors=True)
        try:
            resolved = resolve(SceneSource(final))
        except (GeneratorError, ValueError) as e:  # should not happen: the source loaded
            failed.append(f"{final}: {e}")
            continue
        done.append(Prepared(_entry(resolved, final.name), final))
        print(f"prepared {final}")
    if done:
        write_manifest(folder, region, [d.entry for d in done])
    if failed:
        raise FetchError(
            f"{len(failed)} product(s) could not be prepared (the others were):\n  "
            + "\n  ".join(failed)
        )
    return done


def write_manifest(folder: Path, region: str, entries: list[SceneEntry]) -> Path:
    path = folder / "region.yaml"
    other = [folder / m for m in MANIFEST_NAMES if m != "region.yaml" and (folder / m).is_file()]
    if other:
        raise FetchError(
            f"{other[0]} exists: prepare writes region.yaml; merge or remove {other[0].name} first"
        )
    if path.is_file():
        try:
            doc = yaml.safe_load(path.read_text()) or {}
            manifest = RegionManifest.model_validate({"name": region, **doc})
        except (yaml.YAMLError, ValueError, TypeError) as e:
            raise FetchError(
                f"{path} is not a valid region manifest ({e}); fix or remove it"
            ) from None
        scenes = {s.path: s for s in manifest.scenes}
    else:
        known = REGIONS.get(region)
        manifest = RegionManifest(
            name=region,
            description=known.description if known else "",
            hemisphere=known.hemisphere if known else "north",
            scenes=entries,
        )
        scenes = {}
    for entry in entries:
        scenes[entry.path] = entry
    manifest = manifest.model_copy(update={"scenes": sorted(scenes.values(), key=lambda s: s.path)})
    doc = manifest.model_dump(mode="json", exclude_none=True, exclude={"name"})
    tmp = path.with_name(f".region.yaml.tmp-{os.getpid()}")
    tmp.write_text(
        "# written by sentinel-fetch prepare; edit freely (splits, descriptions)\n"
        + yaml.safe_dump(doc, sort_keys=False)
    )
    os.replace(tmp, path)
    return path
