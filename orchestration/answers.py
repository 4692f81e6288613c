"""A location as JSON: the pose (with longitude and latitude where the CRS is known), a hinted
model's hypotheses and the footprint as GeoJSON. ``hinted-locate`` prints it and ``POST
/localize`` answers it; its own module, so that neither of those imports the other."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from trainer.locate import Location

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
            }
            for h in loc.hypotheses
        ],
        "footprint": feature,
        "lonlat": geo is not None,
    }


def feature_collection(answers: list[dict[str, Any]], crs: str | None) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "type": "FeatureCollection",
        "features": [a["footprint"] for a in answers],
    }
    if answers and not all(a["lonlat"] for a in answers) and crs:
        # not RFC 7946: say which CRS the metres are in (the 2008 GeoJSON member)
        doc["crs"] = {"type": "name", "properties": {"name": crs}}
    return doc
