"""A location as JSON: the pose (with longitude and latitude where the CRS is known), a hinted
model's hypotheses and the footprint as GeoJSON. ``hinted-locate`` prints it and ``POST
/localize`` answers it; its own module, so that neither of those imports the other."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from trainer.infer.locate import Location

log = logging.getLogger("hinted.locate")


def lonlat(crs: str | None, xy: list[tuple[float, float]]) -> list[tuple[float, float]] | None:
    """(lon, lat) of projected points, or None where the CRS is unknown or cannot be
    transformed here (rasterio is the generator's dependency, not the trainer's)."""
    if not crs:
        return None
    try:
        from rasterio.crs import CRS
        from rasterio.errors import CRSError
        from rasterio.warp import transform
    except ImportError:
        return None
    try:
        lon, lat = transform(CRS.from_user_input(crs), CRS.from_epsg(4326), *zip(*xy, strict=True))
    except (CRSError, ValueError) as e:
        log.warning("cannot transform from %s to longitude/latitude: %s", crs, e)
        return None
    return list(zip(lon, lat, strict=True))


def projected(crs: str | None, lon: float, lat: float, where: str) -> tuple[float, float]:
    """(x, y) in ``crs`` of a longitude and latitude; ``FixError`` naming ``where`` where the
    CRS is unknown or cannot be transformed here."""
    from trainer.errors import FixError

    if not crs:
        raise FixError(
            f"{where}: a fix in longitude and latitude needs the region's CRS, which this "
            "checkpoint does not record; give --crs EPSG:..., or the fix in the CRS's metres"
        )
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise FixError(
            f"{where}: longitude {lon}, latitude {lat}: give degrees (-180..180, -90..90)"
        )
    try:
        from rasterio.crs import CRS
        from rasterio.errors import CRSError
        from rasterio.warp import transform
    except ImportError as e:
        raise FixError(
            f"{where}: a longitude and latitude fix needs rasterio here (pip install "
            "'hinted-networks[generator]'), or give the fix in the CRS's metres"
        ) from e
    try:
        x, y = transform(CRS.from_epsg(4326), CRS.from_user_input(crs), [lon], [lat])
    except (CRSError, ValueError) as e:
        raise FixError(f"{where}: cannot transform a longitude and latitude to {crs}: {e}") from e
    return float(x[0]), float(y[0])


def answer(loc: Location, crs: str | None) -> dict[str, Any]:
    """The JSON of one location: pose, hypotheses and footprint (a GeoJSON Feature)."""
    p = loc.pose
    ring = [(float(e), float(n)) for e, n in loc.corners] + [
        (float(loc.corners[0, 0]), float(loc.corners[0, 1]))
    ]
    geo = lonlat(crs, [(p.x, p.y), *ring])
    pose: dict[str, Any] = {
        "x": round(p.x, 2),
        "y": round(p.y, 2),
        "altitude": round(p.altitude, 2),
        "heading_deg": round(loc.heading_deg, 2),
        "crs": crs,
    }
    if geo is not None:
        pose["lon"], pose["lat"] = (round(v, 7) for v in geo[0])
    coords = [list(c) for c in (geo[1:] if geo is not None else ring)]
    feature: dict[str, Any] = {
        "type": "Feature",
        "geometry": {"type": "Polygon", "coordinates": [coords]},
        "properties": {"image": loc.name, **pose, "heading_edge": "the first edge"},
    }
    return {
        "image": loc.name,
        "input_shape": list(loc.input_shape),
        "pose": pose,
        "hypotheses": [
            {
                "x": round(h.pose.x, 2),
                "y": round(h.pose.y, 2),
                "altitude": round(h.pose.altitude, 2),
                "heading_deg": round(math.degrees(h.pose.yaw) % 360.0, 2),
                "support": round(h.support, 4),
                "iterations": round(h.iterations, 2),
                **({} if h.distance_m is None else {"distance_m": round(h.distance_m, 1)}),
                **({} if h.weight is None else {"weight": round(h.weight, 4)}),
            }
            for h in loc.hypotheses
        ],
        "footprint": feature,
        "lonlat": geo is not None,
        **({"fix": _fix(loc, crs)} if loc.fix is not None else {}),
    }


def _fix(loc: Location, crs: str | None) -> dict[str, Any]:
    """The fix the answer was drawn around, and how far the answer lies from it."""
    f = loc.fix
    assert f is not None
    out: dict[str, Any] = {"x": round(f.x, 2), "y": round(f.y, 2), "sigma_m": f.sigma_m}
    geo = lonlat(crs, [(f.x, f.y)])
    if geo is not None:
        out["lon"], out["lat"] = (round(v, 7) for v in geo[0])
    out["distance_m"] = round(math.hypot(loc.pose.x - f.x, loc.pose.y - f.y), 1)
    return out


def feature_collection(answers: list[dict[str, Any]], crs: str | None) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "type": "FeatureCollection",
        "features": [a["footprint"] for a in answers],
    }
    if answers and not all(a["lonlat"] for a in answers) and crs:
        # not RFC 7946: say which CRS the metres are in (the 2008 GeoJSON member)
        doc["crs"] = {"type": "name", "properties": {"name": crs}}
    return doc
