"""``hinted-locate``: where was this frame taken? From the command line, or over HTTP.

    hinted-locate frame.png --checkpoint runs/hr/checkpoint.pt [--geojson out.geojson]
    hinted-locate serve --checkpoint runs/hr/checkpoint.pt      # POST /localize

The pose is printed as x, y (metres in the region's CRS), altitude and compass heading,
with latitude and longitude where the CRS is known (recorded in the checkpoint, or
``--crs``) and rasterio can transform it; hinted models add their other hypotheses. The
footprint is written as GeoJSON (RFC 7946 longitude/latitude where the CRS is known,
otherwise the CRS's own metres under a named ``crs`` member). The input's assumptions
are in ``trainer/infer/locate.py``.

This lives in the orchestration layer: the generator and its image stay free of torch.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any, cast

from orchestration.answers import answer, feature_collection
from orchestration.errors import OrchestrationError

log = logging.getLogger("hinted.locate")


def _line(a: dict[str, Any]) -> str:
    p = a["pose"]
    where = f" (lat {p['lat']:.6f}, lon {p['lon']:.6f})" if "lat" in p else ""
    text = (
        f"{a['image']}: x {p['x']:.1f} m, y {p['y']:.1f} m{where}, altitude {p['altitude']:.0f} m, "
        f"heading {p['heading_deg']:.1f} deg"
    )
    hyps = a["hypotheses"]
    if len(hyps) > 1 or hyps[0]["support"] < 1.0:
        text += "".join(
            f"\n  hypothesis {i + 1}: x {h['x']:.1f}, y {h['y']:.1f}, altitude {h['altitude']:.0f} m, "
            f"heading {h['heading_deg']:.1f} deg, support {100 * h['support']:.0f} %"
            + (f", {h['distance_m']:.0f} m from the fix" if "distance_m" in h else "")
            + (f", weight {h['weight']:.2f}" if "weight" in h else "")
            + (f", score {h['score']:.3f}" if h.get("score") is not None else "")
            for i, h in enumerate(hyps)
        )
    c = a.get("check")
    if c is not None:
        text += f"\n  checked against the map ({c['method']}): score {c['score']:.3f}"
        if c.get("hypothesis"):
            text += f", hypothesis {c['hypothesis']} kept"
        if c["found"] is None:
            text += " (no calibration.json beside the checkpoint: no confidence)"
        else:
            text += f", confidence {100 * c['confidence']:.0f} %"
            text += (
                "" if c["found"] else f": NOT FOUND (below {c['threshold']:.3f}; do not trust it)"
            )
    return text


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hinted-locate",
        description="Localize camera frames with a trained checkpoint: the pose (and lat/lon "
        "where the CRS is known), a hinted model's hypotheses, and the footprint as GeoJSON. "
        "`hinted-locate serve` answers POST /localize instead.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Frames are taken to be nadir 8-bit RGB, of the region the checkpoint learned, "
        "through the training camera's field of view unless --hfov-deg says otherwise; each "
        "is centre-cropped to the camera's aspect and resized to its pixels.",
    )
    p.add_argument("images", nargs="*", type=Path, help="image files (PNG, JPEG, TIFF, ...)")
    p.add_argument("--checkpoint", type=Path, required=True, help="a hinted-train checkpoint.pt")
    p.add_argument("--crs", default=None, help="the region's CRS, where the checkpoint lacks it")
    p.add_argument("--hfov-deg", type=float, default=None, help="the frames' field of view")
    p.add_argument("--hints", type=int, default=16, help="first hints per frame (hinted models)")
    p.add_argument("--seed", type=int, default=0, help="the first hints' seed")
    fix = p.add_mutually_exclusive_group()
    fix.add_argument(
        "--fix", type=float, nargs=2, metavar=("X", "Y"), default=None,
        help="where the camera is thought to be, in the region's CRS (metres): the first "
        "hints are drawn around it and the hypotheses weighed by it (give --fix-sigma)",
    )  # fmt: skip
    fix.add_argument(
        "--fix-lonlat", type=float, nargs=2, metavar=("LON", "LAT"), default=None,
        help="the same fix in degrees (needs the region's CRS: the checkpoint's, or --crs)",
    )  # fmt: skip
    p.add_argument(
        "--fix-sigma", type=float, default=None, metavar="M",
        help="how far off the fix may be: one standard deviation in metres, each of x and y",
    )  # fmt: skip
    m = p.add_argument_group(
        "checking against the map",
        "With the map the model was trained on (--tiles and --region, as the generator takes "
        "them), each answer is checked against it: every hypothesis's view rendered and "
        "compared with the frame, the best kept and refined by render-and-compare (--method "
        "verify, the default with a map), with its score and, where hinted-experiment verify "
        "left a calibration.json beside the checkpoint, its confidence and 'not found' below "
        "the threshold; --method match runs the classic NCC matcher instead (seconds a frame).",
    )
    m.add_argument("--tiles", type=Path, default=None, help="the tiles folder of the map")
    m.add_argument("--region", default=None, help="the region of --tiles the model learned")
    m.add_argument(
        "--map-scene", default=None,
        help="the scene (date) to check against (default: the region's first training scene)",
    )  # fmt: skip
    m.add_argument(
        "--method", choices=("network", "verify", "match"), default=None,
        help="network: the network's answer alone; verify (default with a map): checked and "
        "refined; match: the NCC matcher, no network",
    )  # fmt: skip
    m.add_argument(
        "--score", choices=("ncc", "gradient", "orientation"), default=None,
        help="how views are compared (default: the calibration's, else gradient)",
    )  # fmt: skip
    p.add_argument("--geojson", type=Path, default=None, help="write the footprints here")
    p.add_argument("--json", action="store_true", help="print JSON, one object per frame")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda where present)")
    p.add_argument("--host", default="127.0.0.1", help="serve: the address to bind")
    p.add_argument("--port", type=int, default=8001, help="serve: the port")
    p.add_argument(
        "--max-per-client",
        type=int,
        default=8,
        help="serve: requests at once from one client address (429 past it; raise it behind a "
        "reverse proxy, where every request has the proxy's address)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    serve = bool(argv) and argv[0] == "serve"
    p = _parser()
    args = p.parse_args(argv[1:] if serve else argv)
    if not serve and not args.images:
        p.error("give at least one image (or `hinted-locate serve --checkpoint FILE`)")
    if not 1 <= args.hints <= 1024:
        p.error(f"--hints {args.hints}: give 1 to 1024")
    if not 1 <= args.max_per_client <= 10_000:
        p.error(f"--max-per-client {args.max_per_client}: give 1 to 10000")
    if args.hfov_deg is not None and not 1.0 <= args.hfov_deg <= 170.0:
        p.error(f"--hfov-deg {args.hfov_deg}: give 1 to 170 degrees")
    given = args.fix is not None or args.fix_lonlat is not None
    if given and args.fix_sigma is None:
        p.error("a fix needs --fix-sigma: how far off it may be, in metres")
    if args.fix_sigma is not None and not given:
        p.error("--fix-sigma without a fix: give --fix X Y or --fix-lonlat LON LAT")
    if serve and given:
        p.error("serve takes each request's fix (POST /localize?fix_x=...), not --fix")
    if (args.tiles is None) != (args.region is None):
        p.error("the map needs both --tiles DIR and --region NAME")
    if args.method in ("verify", "match") and args.tiles is None:
        p.error(f"--method {args.method} checks against the map: give --tiles and --region")
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
    try:
        return _run(args, serve)
    except OrchestrationError as e:
        print(f"hinted-locate: {e}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace, serve: bool) -> int:
    import torch

    from orchestration.answers import projected
    from trainer.errors import TrainerError
    from trainer.infer.locate import Fix, Locator, decode_frame

    if not args.checkpoint.is_file():
        raise OrchestrationError(
            f"{args.checkpoint}: no such checkpoint; give the checkpoint.pt of a hinted-train run"
        )
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        locator = Locator(args.checkpoint, device, hints=args.hints, seed=args.seed)
    except TrainerError as e:
        raise OrchestrationError(str(e)) from e
    crs = args.crs or locator.crs
    if serve:
        try:
            import fastapi  # noqa: F401
            import uvicorn
        except ImportError as e:
            raise OrchestrationError(
                f"serving needs FastAPI and uvicorn (no module {e.name!r}): "
                "pip install 'hinted-networks[trainer,generator]'"
            ) from e

        from orchestration.locate_api import create_app, serve_limits
        from protocols.serving import server_config

        limits = serve_limits(args.max_per_client)
        check = open_map(args, locator) if args.tiles is not None else None
        app = create_app(locator, crs, limits, check)
        print(f"hinted-locate: POST frames to http://{args.host}:{args.port}/localize", flush=True)
        uvicorn.Server(server_config(app, args.host, args.port, limits, log_level="warning")).run()
        return 0
    fix = None
    try:
        if args.fix is not None:
            fix = Fix(args.fix[0], args.fix[1], args.fix_sigma)
        elif args.fix_lonlat is not None:
            x, y = projected(crs, args.fix_lonlat[0], args.fix_lonlat[1], "--fix-lonlat")
            fix = Fix(x, y, args.fix_sigma)
        if fix is not None:
            locator.check_fix(fix)
    except TrainerError as e:
        raise OrchestrationError(str(e)) from e
    check = open_map(args, locator) if args.tiles is not None else None
    method = args.method or ("verify" if check is not None else "network")
    answers, failed = [], 0
    for path in args.images:
        try:
            data = path.read_bytes()
        except OSError as e:
            print(f"hinted-locate: {path}: cannot read ({e.strerror})", file=sys.stderr)
            failed += 1
            continue
        try:
            image, shape = decode_frame(data, str(path), locator.camera)
            del data
            loc = locator.locate(image, str(path), args.hfov_deg, shape, fix)
        except TrainerError as e:
            print(f"hinted-locate: {e}", file=sys.stderr)
            failed += 1
            continue
        if check is not None and method != "network":
            from orchestration.mapcheck import Method, checked_answer

            a = checked_answer(check, locator, image, loc, crs, cast(Method, method), args.hfov_deg)
        else:
            a = answer(loc, crs)
        answers.append(a)
        print(json.dumps(a) if args.json else _line(a), flush=True)
    if args.geojson is not None and answers:
        tmp = args.geojson.with_name(args.geojson.name + ".tmp")
        tmp.write_text(json.dumps(feature_collection(answers, crs), indent=1))
        tmp.replace(args.geojson)
        if not args.json:
            print(f"footprints: {args.geojson}")
    if answers and not crs and not args.json:
        print("(no CRS known: give --crs EPSG:... for latitude and longitude)", file=sys.stderr)
    return 1 if failed else 0


def open_map(args: argparse.Namespace, locator: Any) -> Any:
    """The map check of ``--tiles``/``--region`` (its scene: ``--map-scene`` or the first
    training one) through the checkpoint's camera and altitudes, with the calibration beside
    the checkpoint where there is one."""
    try:
        from generator.errors import GeneratorError
        from generator.loader import open_region
        from generator.render.context import RenderContext
        from generator.settings import load_settings
        from orchestration.mapcheck import MapCheck, read_calibration
    except ImportError as e:
        raise OrchestrationError(
            f"checking against the map renders it with the generator (no module {e.name!r}): "
            "pip install 'hinted-networks[trainer,generator]', or leave out --tiles"
        ) from e
    from protocols import Split
    from protocols.settings import SettingsError

    try:
        region = open_region(load_settings(tiles=args.tiles, region=args.region))
        scene = (
            region.scene(args.map_scene)
            if args.map_scene is not None
            else next(iter(region.split(Split.train) or region.scenes))
        )
    except (GeneratorError, SettingsError) as e:
        raise OrchestrationError(f"the map: {e}") from e
    if locator.crs and scene.descriptor.crs != locator.crs:
        raise OrchestrationError(
            f"the map {scene.id!r} is in {scene.descriptor.crs}, the checkpoint's region in "
            f"{locator.crs}: give the tiles and region the model was trained on"
        )
    calibrated = read_calibration(args.checkpoint)
    score = args.score or (calibrated[0] if calibrated else "gradient")
    calibration = calibrated[1] if calibrated and calibrated[0] == score else None
    ctx = RenderContext(locator.camera, locator.altitudes())
    reach = calibrated[2] if calibrated else 2.0
    return MapCheck(scene, ctx, score=score, calibration=calibration, reach=reach)


if __name__ == "__main__":
    raise SystemExit(main())
