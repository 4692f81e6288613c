"""``hinted-generator``: the generator service.

Commands:
  run       render training batches onto the ZeroMQ stream and answer render requests
  serve     answer render requests only (evaluation sets, explicit poses)
  preview   serve the REST preview (FastAPI on uvicorn)
  scenes    print the region's scenes, dates and splits
  regions   list the regions of the tiles folder

Settings come from the defaults, then ``--config FILE`` (YAML or JSON), then
``HINTED_*`` environment variables, then flags (``--batch-size 32``; every
setting has one: ``hinted-generator COMMAND --help`` lists a command's).
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import uvicorn
import zmq

from generator.errors import GeneratorError
from generator.loader import open_region
from generator.scenes.regions import Region
from generator.scenes.tiles import list_regions
from generator.serve.batches import BatchMaker, new_replica_id
from generator.serve.stream import RenderServer, SampleStream, SocketOptions, StreamStats
from generator.settings import (
    CAMERA_FIELDS,
    PREVIEW_FIELDS,
    RUN_FIELDS,
    SOURCE_FIELDS,
    GeneratorSettings,
    load_settings,
)
from protocols import Split
from protocols.curve import CurveError, load_keys, start_authenticator
from protocols.serving import server_config
from protocols.settings import SettingsError, add_setting_flags, flags_of

log = logging.getLogger("hinted.generator")


COMMANDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "run": (
        "render training batches onto the ZeroMQ stream and answer render requests",
        RUN_FIELDS,
    ),
    "serve": (
        "answer render requests only (evaluation sets, explicit poses, overviews); it takes "
        "run's settings, so one set of flags starts either, and ignores the stream's",
        RUN_FIELDS,
    ),
    "preview": (
        "serve the REST preview (FastAPI on uvicorn)",
        (*SOURCE_FIELDS, *CAMERA_FIELDS, *PREVIEW_FIELDS[1:]),
    ),
    "scenes": ("print the region's scenes, dates and splits", SOURCE_FIELDS),
    "regions": ("list the regions of the tiles folder", ("tiles",)),
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hinted-generator",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (helptext, fields) in COMMANDS.items():
        c = sub.add_parser(name, help=helptext, description=helptext)
        c.add_argument("--config", type=Path, default=None, help="YAML or JSON settings file")
        c.add_argument("--log-level", default="INFO", help="default INFO")
        add_setting_flags(c, GeneratorSettings, only=fields)
    return p


def _run(settings: GeneratorSettings, region: Region, stream_batches: bool = True) -> int:
    """``run``: the stream, the render server, the preview; ``serve``: no stream."""
    if not stream_batches and not settings.reply_address:
        raise GeneratorError("serve needs --reply-address (where to answer render requests)")
    stats = StreamStats()
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    if threading.current_thread() is threading.main_thread():  # tests run it in a thread
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
    curve = load_keys(settings.curve_keys) if settings.curve_keys else None
    # our own context: terminating it at the end waits for queued batches to go out
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    # the ZAP handler for the sockets this process binds (the render server; a bound stream)
    auth = (
        start_authenticator(ctx, curve)
        if curve and (settings.reply_address or settings.stream_bind)
        else None
    )
    server_thread = None
    if settings.reply_address:
        server = RenderServer(
            region,
            settings.render,
            SocketOptions(settings.reply_address, bind=True, curve=curve),
            max_count=settings.max_eval_count,
            max_reply_bytes=settings.max_reply_mib * 2**20,
            stats=stats,
            context=ctx,
        )
    # every part that binds binds here, before any thread starts: an address in use fails the
    # start with its message and a non-zero exit, not a dead thread behind a healthy /health
    web, web_socket = None, None
    try:
        if settings.reply_address:
            server.open()
        if settings.serve_preview:
            web, web_socket = (
                _preview_server(settings, region, stats.snapshot),
                _bind_preview(settings),
            )
    except GeneratorError:
        if settings.reply_address:
            server.close()
        if auth is not None:
            auth.stop()
        ctx.destroy(0)
        raise
    if settings.reply_address:
        server_thread = threading.Thread(
            target=server.run, args=(stop,), name="render-server", daemon=True
        )
        server_thread.start()
    web_thread = None
    if web is not None:
        web_thread = threading.Thread(
            target=web.run, kwargs={"sockets": [web_socket]}, name="preview", daemon=True
        )
        web_thread.start()
    maker = BatchMaker(region, settings.render, split=Split.train)
    stream = SampleStream(
        maker,
        SocketOptions(
            settings.stream_address,
            bind=settings.stream_bind,
            hwm=settings.send_hwm,
            sndbuf=settings.sndbuf,
            curve=curve,
        ),
        batch_size=settings.batch_size,
        stream_seed=settings.seed,
        replica=settings.replica_id or new_replica_id(),
        max_batches=settings.max_batches,
        log_interval_s=settings.log_interval_s,
        stats=stats,
        context=ctx,
    )
    if stream_batches:
        sent = stream.run(stop)
    else:
        log.info("serving render requests only (no stream)")
        while not stop.wait(0.5):
            pass
        sent = 0
    stop.set()
    if server_thread is not None:
        server_thread.join(5)
    if web is not None and web_thread is not None:
        web.should_exit = True
        web_thread.join(5)
    if auth is not None:
        auth.stop()
    ctx.term()
    log.info("stopped after %d batches (%d crops)", sent, stats.crops)
    return 0


def _preview_server(
    settings: GeneratorSettings,
    region: Region,
    health: Callable[[], dict[str, object]] | None = None,
) -> uvicorn.Server:
    from generator.serve.preview import create_app

    app = create_app(
        region,
        settings.render,
        max_size=settings.preview_max_size,
        runs=settings.runs,
        localize_url=settings.localize_url,
        health=health,
        limits=settings.preview_limits,
    )
    config = server_config(
        app, settings.preview_host, settings.preview_port, settings.preview_limits, log_level="info"
    )
    return uvicorn.Server(config)


def _bind_preview(settings: GeneratorSettings) -> socket.socket:
    """The preview's listening socket, bound here: uvicorn binds in its own thread and, where
    it cannot, exits that thread alone."""
    host, port = settings.preview_host, settings.preview_port
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, addr = infos[0]
        sock = socket.socket(family, kind, proto)
    except OSError as e:
        raise GeneratorError(
            f"cannot serve the preview on {host}:{port}: {e}; check --preview-host"
        ) from e
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(2048)
    except OSError as e:
        sock.close()
        raise GeneratorError(
            f"cannot bind the preview to {host}:{port}: {e.strerror or e}; choose another "
            "--preview-port (or stop what holds it)"
        ) from e
    sock.set_inheritable(True)
    return sock


def _preview(settings: GeneratorSettings, region: Region) -> int:
    server = _preview_server(settings, region)
    sock = _bind_preview(settings)
    print(
        f"viewer: http://{settings.preview_host}:{settings.preview_port}/viewer"
        + (f" (runs from {settings.runs})" if settings.runs else ""),
        flush=True,
    )
    server.run(sockets=[sock])
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        settings = load_settings(args.config, **flags_of(args, GeneratorSettings))
        if args.command == "regions":
            if settings.tiles is None:
                print("synthetic (built in; set --tiles to list a tiles folder)")
            else:
                for name in list_regions(settings.tiles):
                    print(name)
            return 0
        if settings.curve_keys is not None:
            load_keys(settings.curve_keys)  # a bad key folder fails before the region loads
        region = open_region(settings)
        if args.command == "scenes":
            print(
                f"region {region.name}: {region.grid.width} x {region.grid.height} px at {region.grid.pixel_size} m, {region.grid.crs}"
            )
            for s in region.scenes:
                d = s.descriptor
                print(f"  {d.id:<48} {d.date!s:<12} {d.split.value if d.split else '-':<6}")
            return 0
        if args.command in ("run", "serve"):
            return _run(settings, region, stream_batches=args.command == "run")
        return _preview(settings, region)
    except SettingsError as e:
        print(f"hinted-generator {args.command}: {e}", file=sys.stderr)
        return 2
    except (GeneratorError, CurveError, FileNotFoundError, ValueError) as e:
        print(f"hinted-generator: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
