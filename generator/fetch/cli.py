"""``sentinel-fetch``: find, download and prepare Sentinel-2 tiles for the generator.

  sentinel-fetch regions                                 the paper's seven regions
  sentinel-fetch search --region montreal --start 2021-01-01 --end 2022-12-31 --max-cloud 10
  sentinel-fetch download --tile 18TXR --start 2021-07-01 --end 2021-07-31 --limit 2 --out downloads
  sentinel-fetch prepare downloads --tiles tiles --region montreal

Backends: ``cdse`` (the Copernicus Data Space Ecosystem, the official archive;
searching needs no account, downloading does) and ``dhus`` (a DHuS hub such as
a national mirror, through sentinelsat; ``--hub-url`` or ``DHUS_URL``).
Credentials come from ``CDSE_USERNAME``/``CDSE_PASSWORD`` (``DHUS_USER``/
``DHUS_PASSWORD`` for dhus), then ``~/.netrc`` (the token or hub host), then a
prompt on a terminal; never from a flag, which would leave them in the shell
history. Downloads fetch only the 10 m visible bands and the metadata where the
hub serves single files (``--whole`` for the full zip).

Exit status: 0 when everything asked for is done; 1 when some product failed (or on a
bad answer from a hub); 2 for a usage error (a bad flag, date, tile or query); 3 when the
only products not downloaded are offline (archived: ask again later); 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import logging
import math
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx

from generator.fetch import cdse
from generator.fetch.credentials import Credentials, find_credentials
from generator.fetch.errors import AuthError, FetchError, OfflineError, UsageError
from generator.fetch.products import (
    REGIONS,
    Hub,
    Product,
    Query,
    bbox_wkt,
    check_tile,
    footprints_geojson,
    geojson_wkt,
    human_size,
    parse_date,
    shown,
    split_unsafe,
    table,
)
from generator.fetch.transfer import BYTES, CANCEL, Cancelled, Retry

log = logging.getLogger("hinted.fetch")
CDSE_MAX_CONNECTIONS = 4  # the official archive's limit per user
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_OFFLINE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
PROGRESS_EVERY_S = 5.0  # off a terminal: the overall line this often


def _join_values(argv: list[str]) -> list[str]:
    """``--order -date`` as ``--order=-date``: argparse takes a value starting with '-' for an
    option, though that is how the help (and the error for a bad --order) spell it."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if argv[i] == "--order" and nxt.startswith("-") and not nxt.startswith("--"):
            out.append(f"--order={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


ORDERS = ("date", "cloud", "size")


def _number(kind: type[int] | type[float], low: float, high: float | None = None) -> Any:
    """An argparse type: a finite number in [low, high]; anything else is a usage error (exit
    2) before anything is searched (nan, for one, would reach the catalogue)."""

    def parse(text: str) -> int | float:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {kind.__name__}") from None
        if not math.isfinite(v) or v < low or (high is not None and v > high):
            where = f"from {low:g} to {high:g}" if high is not None else f"{low:g} or more"
            whole = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"{text!r}: give {whole} {where}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _query_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("what to find")
    g.add_argument("--tile", action="append", default=[], help="MGRS tile, e.g. 18TXR (repeatable)")
    g.add_argument("--region", choices=sorted(REGIONS), help="one of the paper's seven regions")
    g.add_argument("--geojson", type=Path, help="area of interest: a GeoJSON file (WGS84)")
    g.add_argument(
        "--bbox", type=float, nargs=4, metavar=("WEST", "SOUTH", "EAST", "NORTH"), help="degrees"
    )
    g.add_argument("--start", help="first acquisition date, e.g. 2021-01-01")
    g.add_argument("--end", help="last acquisition date (inclusive)")
    g.add_argument("--level", choices=["L1C", "L2A"], default="L2A", help="product level")
    g.add_argument(
        "--max-cloud",
        type=_number(float, 0, 100),
        default=None,
        help="maximum cloud cover, percent",
    )
    g.add_argument("--limit", type=_number(int, 1), default=None, help="at most this many products")
    g.add_argument("--name", action="append", default=[], help="a product name (repeatable)")
    g.add_argument("--id", action="append", default=[], help="a product id (repeatable)")
    g.add_argument(
        "--order", default="-date", help="date, cloud or size; a leading '-' for descending"
    )
    g.add_argument("--footprints", type=Path, help="write the matches' footprints as GeoJSON")


def _hub_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("where")
    g.add_argument(
        "--backend",
        choices=["cdse", "dhus"],
        default=os.environ.get("SENTINEL_FETCH_BACKEND", "cdse"),
        help="cdse: the Copernicus Data Space (default); dhus: a DHuS hub (env SENTINEL_FETCH_BACKEND)",
    )
    g.add_argument(
        "--hub-url", default=os.environ.get("DHUS_URL"), help="dhus: the hub (env DHUS_URL)"
    )
    g.add_argument(
        "--catalogue-url", default=os.environ.get("CDSE_CATALOGUE_URL", cdse.CATALOGUE_URL)
    )
    g.add_argument("--download-url", default=os.environ.get("CDSE_DOWNLOAD_URL", cdse.DOWNLOAD_URL))
    g.add_argument("--token-url", default=os.environ.get("CDSE_TOKEN_URL", cdse.TOKEN_URL))
    g.add_argument("--netrc", type=Path, default=None, help="another netrc file")
    g.add_argument("--attempts", type=_number(int, 1), default=5, help="tries per request or file")
    g.add_argument(
        "--backoff",
        type=_number(float, 0),
        default=2.0,
        help="first retry delay, seconds (doubled each time; a server's Retry-After wins, up "
        "to a minute)",
    )
    g.add_argument("--quiet", action="store_true", help="no progress bars")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sentinel-fetch",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--log-level", default="WARNING")
    sub = p.add_subparsers(dest="command", required=True)
    # --log-level before or after the subcommand; the subcommand's wins where both are given
    after = argparse.ArgumentParser(add_help=False)
    after.add_argument("--log-level", default=argparse.SUPPRESS, help="default WARNING")
    sub.add_parser("regions", help="the paper's seven regions and their tiles", parents=[after])
    s = sub.add_parser("search", help="print the matching products", parents=[after])
    _query_flags(s)
    _hub_flags(s)
    d = sub.add_parser("download", help="download the matching products", parents=[after])
    _query_flags(d)
    _hub_flags(d)
    d.add_argument("--out", type=Path, default=Path("downloads"), help="where products go")
    d.add_argument("--whole", action="store_true", help="the full zip, not only what is needed")
    d.add_argument("--concurrency", type=_number(int, 1), default=CDSE_MAX_CONNECTIONS)
    r = sub.add_parser(
        "prepare", help="turn downloaded products into a tiles folder", parents=[after]
    )
    r.add_argument("products", type=Path, nargs="+", help="SAFE zips or folders, or their folder")
    r.add_argument("--tiles", type=Path, required=True, help="the tiles folder")
    r.add_argument("--region", required=True, help="the region (a sub-folder of the tiles folder)")
    return p


def _query(args: argparse.Namespace) -> Query:
    tiles = [check_tile(t) for t in args.tile]
    if args.region:
        tiles += [t for t in REGIONS[args.region].tiles if t not in tiles]
    if args.geojson and args.bbox:
        raise UsageError("give --geojson or --bbox, not both")
    area = geojson_wkt(args.geojson) if args.geojson else bbox_wkt(args.bbox) if args.bbox else None
    if not (tiles or area or args.name or args.id):
        raise UsageError(
            "say what to find: --tile, --region, --geojson, --bbox, --name or --id "
            "(sentinel-fetch regions lists the paper's regions)"
        )
    for name in args.name:  # a name's level that contradicts --level finds nothing: say why
        level = "L1C" if "MSIL1C" in name else "L2A" if "MSIL2A" in name else None
        if level and level != args.level:
            print(
                f"sentinel-fetch: --name {name} is an {level} product, but --level is "
                f"{args.level} (the default is L2A): add --level {level} to find it",
                file=sys.stderr,
            )
    return Query(
        tiles=tuple(tiles),
        area_wkt=area,
        start=parse_date(args.start, "--start") if args.start else None,
        end=parse_date(args.end, "--end") if args.end else None,
        level=args.level,
        max_cloud=args.max_cloud,
        limit=args.limit,
        names=tuple(args.name),
        ids=tuple(args.id),
        order=args.order,
    )


def _credentials(args: argparse.Namespace, required: bool) -> Credentials | None:
    if args.backend == "dhus":
        if not args.hub_url:
            raise FetchError("--backend dhus needs --hub-url (or DHUS_URL): the hub's address")
        return find_credentials("DHUS_USER", "DHUS_PASSWORD", args.hub_url, netrc_file=args.netrc)
    if not required:
        return None
    return find_credentials("CDSE_USERNAME", "CDSE_PASSWORD", args.token_url, netrc_file=args.netrc)


def make_hub(args: argparse.Namespace, creds: Credentials | None) -> Hub:
    retry = Retry(attempts=max(1, args.attempts), backoff_s=args.backoff)
    progress = not args.quiet and sys.stderr.isatty()
    if args.backend == "dhus":
        from generator.fetch.dhus import DhusHub

        assert creds is not None
        return DhusHub(creds, args.hub_url, retry=retry, progress=progress)
    return cdse.CdseHub(
        creds,
        catalogue_url=args.catalogue_url,
        download_url=args.download_url,
        token_url=args.token_url,
        retry=retry,
        progress=progress,
    )


def _search(hub: Hub, query: Query, args: argparse.Namespace) -> tuple[list[Product], int]:
    """The matches whose names are product names, printed, and the number skipped: a name
    that is not one (a path, say) is never printed in the table nor downloaded."""
    products, unsafe = split_unsafe(hub.search(query))
    for p in unsafe:
        print(
            f"skipped: {shown(p.name)} (id {shown(p.id, 60)}) is not a Sentinel-2 product name; "
            "the catalogue is damaged or hostile",
            file=sys.stderr,
        )
    if not products:
        print("no products match; widen the dates, the cloud cover or the area", file=sys.stderr)
    else:
        print(table(products))
        total = sum(p.size or 0 for p in products)
        print(
            f"{len(products)} product(s), {human_size(total)} as whole zips"
            + (f"; {len(unsafe)} skipped (names that are not product names)" if unsafe else "")
        )
    if args.footprints:
        tmp = args.footprints.with_name(args.footprints.name + ".tmp")
        tmp.write_text(footprints_geojson(products))
        tmp.replace(args.footprints)
    return products, len(unsafe)


def _check_download_flags(args: argparse.Namespace) -> None:
    """What can be refused before anything is searched or asked for."""
    if args.backend == "cdse" and args.concurrency > CDSE_MAX_CONNECTIONS:
        raise UsageError(
            f"--concurrency {args.concurrency}: the Copernicus Data Space allows "
            f"{CDSE_MAX_CONNECTIONS} connections per user"
        )
    check_out(args.out)


def check_out(out: Path) -> None:
    """``--out`` is a folder this process can write in (made if missing): a file there, a file
    above it, a read-only or forbidden place is a usage error before anything is searched."""
    for above in (out, *out.parents):
        if above.exists() and not above.is_dir():
            where = "is a file" if above == out else f"is under {above}, a file"
            raise UsageError(f"--out {out} {where}; give a folder (it is made if missing)")
        if above.is_dir():
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out, prefix=".sentinel-fetch-probe-"):
            pass
    except OSError as e:
        raise UsageError(
            f"--out {out}: cannot write there ({e.strerror or e}); give a folder you can write"
        ) from None


class _Progress:
    """The overall line: products done, offline and failed, and the bytes written. On a
    terminal it is printed as each product ends; off one (CI, a log) every few seconds."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.total, self.quiet, self.every_s = total, quiet, PROGRESS_EVERY_S
        self.done = self.offline = self.failed = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if not quiet and not sys.stderr.isatty():
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()

    def line(self) -> str:
        return (
            f"[{self.done + self.offline + self.failed}/{self.total}] {self.done} done, "
            f"{self.offline} offline, {self.failed} failed; {human_size(BYTES[0])} written"
        )

    def ended(self) -> None:
        if not self.quiet and sys.stderr.isatty():
            print(self.line(), file=sys.stderr, flush=True)

    def _tick(self) -> None:
        while not self._stop.wait(self.every_s):
            print(f"sentinel-fetch: {self.line()}", file=sys.stderr, flush=True)

    def close(self) -> None:
        self._stop.set()


def _download(hub: Hub, products: list[Product], args: argparse.Namespace, skipped: int = 0) -> int:
    # a wrong password fails once, here, not once per product (which may trip a lockout)
    check = getattr(hub, "check_credentials", None)
    if check is not None:
        check()
    workers = max(1, min(args.concurrency, len(products)))
    done: list[Path] = []
    offline: list[str] = []
    failed: list[str] = []
    progress = _Progress(len(products), args.quiet)
    interrupted: list[int] = []
    pool = concurrent.futures.ThreadPoolExecutor(workers)
    futures = {pool.submit(hub.download, p, args.out, partial=not args.whole): p for p in products}

    def on_signal(signum: int, _frame: object) -> None:
        # queued products are cancelled; running transfers stop at their next chunk
        interrupted.append(signum)
        CANCEL.set()
        for f in futures:
            f.cancel()

    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, on_signal)
    try:
        for f in concurrent.futures.as_completed(futures):
            p = futures[f]
            if f.cancelled():
                continue
            try:
                done.append(f.result())
                progress.done += 1
                print(f"downloaded {done[-1]}")
            except OfflineError as e:
                offline.append(str(e))
                progress.offline += 1
            except Cancelled:
                pass
            except AuthError:
                for other in futures:
                    other.cancel()
                raise
            except FetchError as e:  # the product's name once, whether the message has it or not
                failed.append(str(e) if p.name in str(e) else f"{p.name}: {e}")
                progress.failed += 1
            except OSError as e:  # a folder that cannot be made or renamed: this product fails
                where = f" {e.filename}" if e.filename else ""
                failed.append(f"{p.name}: cannot write{where}: {e.strerror or e}")
                progress.failed += 1
            progress.ended()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        progress.close()
        for sig, h in handlers.items():
            signal.signal(sig, h)
        CANCEL.clear()
    for msg in offline:
        print(f"offline: {msg}", file=sys.stderr)
    for msg in failed:
        print(f"failed: {msg}", file=sys.stderr)
    left = len(products) - len(done) - len(offline) - len(failed)
    print(
        f"{len(done)} downloaded, {len(offline)} offline, {len(failed)} failed"
        + (f", {skipped} skipped (not product names)" if skipped else "")
        + (f", {left} not started or stopped" if left else "")
        + f" into {args.out}",
        file=sys.stderr,
    )
    if interrupted:
        print(
            "sentinel-fetch: interrupted; partial downloads (*.part under .partial/) resume on "
            "the next run",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if done:
        print(
            f"next: sentinel-fetch prepare {args.out} --tiles tiles --region NAME", file=sys.stderr
        )
    if failed or skipped:
        return EXIT_FAILED
    return EXIT_OFFLINE if offline else EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(_join_values(list(sys.argv[1:] if argv is None else argv)))
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    hub: Hub | None = None
    try:
        if args.command == "regions":
            for r in REGIONS.values():
                print(f"{r.name:<14} {', '.join(r.tiles):<8} {r.description}")
            return 0
        if args.command == "prepare":
            from generator.fetch.prepare import prepare

            prepare(args.products, args.tiles, args.region)
            print(
                f"next: hinted-generator scenes --tiles {args.tiles} --region {args.region}",
                file=sys.stderr,
            )
            return 0
        if args.backend == "dhus" and args.hub_url:
            from generator.fetch.dhus import check_hub_url

            check_hub_url(args.hub_url)
        if args.order.lstrip("-") not in ORDERS:
            raise UsageError(
                f"--order {args.order}: give date, cloud or size, with a leading '-' for "
                "descending (--order -date)"
            )
        if args.command == "download":
            _check_download_flags(args)
        query = _query(args)  # a bad query fails before credentials are asked for
        creds = _credentials(args, required=args.command == "download")
        hub = make_hub(args, creds)
        products, skipped = _search(hub, query, args)
        if args.command == "search":
            return 0
        if not products:
            return EXIT_FAILED if skipped else EXIT_OK
        return _download(hub, products, args, skipped)
    except UsageError as e:
        print(f"sentinel-fetch: {e}", file=sys.stderr)
        return EXIT_USAGE
    except FetchError as e:
        print(f"sentinel-fetch: {e}", file=sys.stderr)
        return EXIT_FAILED
    except httpx.HTTPError as e:  # a transport failure no layer below turned into a message
        host = urlsplit(str(e.request.url)).netloc if _has_request(e) else "the hub"
        print(
            f"sentinel-fetch: cannot reach {host} ({type(e).__name__}: {e}); check the address "
            "(--catalogue-url, --download-url, --token-url, --hub-url) and the network",
            file=sys.stderr,
        )
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(
            "sentinel-fetch: interrupted; partial downloads (*.part, .partial/) resume on the next run",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    finally:
        if hub is not None:
            hub.close()


def _has_request(e: httpx.HTTPError) -> bool:
    try:
        e.request  # noqa: B018  (raises when the error carries no request)
    except RuntimeError:
        return False
    return True


if __name__ == "__main__":
    raise SystemExit(main())
