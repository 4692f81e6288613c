"""DHuS hubs (national mirrors, collaborative ground segments) through sentinelsat.

sentinelsat speaks the DHuS OpenSearch and OData v1 APIs. The official archive
left DHuS in 2023 for the Copernicus Data Space Ecosystem, whose APIs are
different (sentinelsat's documentation says so): pointing this backend at the
old or new official addresses is refused with a message that suggests
``--backend cdse``.

Searches, product entries and whole zips go through sentinelsat, which downloads a zip
into ``*.incomplete``, resumes it with range requests, checks its MD5 and stops at its
next chunk when ``CANCEL`` is set. Single files do not: sentinelsat's node filter counts
its attempts per product (one dropped connection per file fails a product of five) and
cannot stop mid-file, so they are fetched by ``transfer.download`` against the hub's
documented ``Nodes('...')/$value`` addresses, as the CDSE client fetches its own, and
staged the same way (``staging.stage_partial``). This module adds the retry with backoff,
the per-product lock and staging folder that keep a half-fetched product out of sight,
and clear errors.
"""

from __future__ import annotations

import base64
import concurrent.futures
import datetime as dt
import functools
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx

from generator.fetch.credentials import Credentials
from generator.fetch.errors import (
    AuthError,
    ChecksumError,
    FetchError,
    OfflineError,
    UnsafeNameError,
)
from generator.fetch.products import (
    PRODUCT_TYPES,
    Product,
    Query,
    check_product_name,
    is_product_name,
    order_products,
    product_name,
    shown,
    within,
)
from generator.fetch.safe import MANIFEST, DataObject
from generator.fetch.staging import (
    PARTIAL,
    product_lock,
    remove_empty_partial,
    stage_manifest,
    stage_partial,
)
from generator.fetch.transfer import (
    CANCEL,
    Cancelled,
    Retry,
    Trust,
    disk_error,
    download,
    pick_checksum,
    retry_after,
)

log = logging.getLogger("hinted.fetch")
OFFICIAL_HOSTS = ("scihub.copernicus.eu", "apihub.copernicus.eu", "colhub.copernicus.eu")
_SIZE = re.compile(r"^\s*([\d.]+)\s*(B|KB|MB|GB|TB)\s*$", re.IGNORECASE)


def check_hub_url(url: str) -> None:
    host = (urlsplit(url).hostname or "").lower()
    if not host:
        raise FetchError(f"--hub-url {url!r} is not a URL like https://mirror.example/dhus")
    if (
        host in OFFICIAL_HOSTS
        or host == "dataspace.copernicus.eu"
        or host.endswith(".dataspace.copernicus.eu")
    ):
        raise FetchError(
            f"{url} is the official Copernicus archive, which no longer runs DHuS: since 2023 it "
            "is the Copernicus Data Space Ecosystem, and sentinelsat (this backend) cannot talk to "
            "it, as sentinelsat's documentation says. Use --backend cdse; keep --backend dhus for "
            "national mirrors that run DHuS"
        )


def _bytes(size: Any) -> int | None:
    if isinstance(size, int | float):
        return int(size)
    m = _SIZE.match(str(size or ""))
    if not m:
        return None
    power = ("B", "KB", "MB", "GB", "TB").index(m[2].upper())
    return int(float(m[1]) * 1024**power)


@functools.cache
def _checked_api() -> type[Any]:
    """sentinelsat's client with the zip's file name checked: sentinelsat takes it from the
    hub's ``Content-Disposition`` (or its ``Filename`` attribute) and writes the zip there, so
    a hostile hub could name any path."""
    from sentinelsat import SentinelAPI

    class CheckedAPI(SentinelAPI):
        def _get_filename(self, product_info: dict[str, Any]) -> str:
            name = str(super()._get_filename(product_info))
            if not (name.endswith(".zip") and is_product_name(name.removesuffix(".zip"))):
                raise UnsafeNameError(
                    f"the hub at {self.api_url} names the zip of {shown(product_info.get('title', '?'))} "
                    f"{shown(name)}, not NAME.zip for a Sentinel-2 product name; skipped, "
                    "nothing written"
                )
            return name

    return CheckedAPI


class _Transient(FetchError):
    """A network or server failure that outlasted its attempts (a caller may retry more)."""


class DhusHub:
    name = "dhus"
    # sentinelsat reads and writes whole chunks (its default is 1 MiB): a dropped connection
    # loses at most one, and Ctrl-C waits for at most one (under a second at 20 KB/s)
    chunk_size = 1 << 14

    def __init__(
        self,
        creds: Credentials,
        url: str,
        *,
        retry: Retry | None = None,
        progress: bool = True,
        concurrency: int = 4,
    ) -> None:
        check_hub_url(url)
        self.url = url
        self.creds = creds
        self.retry = retry or Retry()
        self.progress = progress
        self.api = _checked_api()(
            creds.username, creds.password.get_secret_value(), url, show_progressbars=progress
        )
        self.api.concurrent_dl_limit = concurrency
        self.client = httpx.Client(timeout=httpx.Timeout(60.0, connect=30.0))
        self.trust = Trust.of([url])

    def close(self) -> None:
        self.api.session.close()
        self.client.close()

    def _call(self, what: str, fn: Callable[[], Any], attempts: int | None = None) -> Any:
        """``fn()`` with the retry policy (``attempts`` tries; default the policy's)."""
        from requests import RequestException
        from sentinelsat import (
            LTAError,
            LTATriggered,
            SentinelAPIError,
            ServerError,
            UnauthorizedError,
        )

        tries = attempts or self.retry.attempts
        for attempt in range(tries):
            after = None
            try:
                return fn()
            except (LTATriggered, LTAError):
                raise  # the caller says what an archived product means
            except UnauthorizedError:
                raise AuthError(
                    f"the hub at {self.url} refused the user name or password from "
                    f"{self.creds.source}; check them"
                ) from None
            except (ServerError, RequestException) as e:
                why = f"{type(e).__name__}: {getattr(e, 'msg', None) or e}"
                answer = getattr(e, "response", None)
                after = retry_after(answer) if answer is not None else None
            except SentinelAPIError as e:
                raise FetchError(f"{what}: the hub at {self.url} answered: {e.msg}") from None
            if attempt + 1 == tries:
                raise _Transient(f"{what}: the hub at {self.url} failed: {why}")
            self.retry.wait(attempt, why, what, after)
        raise AssertionError("unreachable")

    def _product(self, uuid: str, p: dict[str, Any]) -> Product:
        date = p.get("beginposition")
        if not isinstance(date, dt.datetime):
            raise FetchError(f"the hub returned product {uuid} without a beginposition date")
        geometry = None
        if p.get("footprint"):
            try:
                geometry = self.api.to_geojson({uuid: p})["features"][0]["geometry"]
            except (ValueError, KeyError, IndexError, TypeError):
                geometry = None
        try:
            online: bool | None = bool(self.api.is_online(uuid))
        except Exception:  # an old DHuS without the attribute, or a hiccup: unknown
            online = None
        cloud = p.get("cloudcoverpercentage")
        checks = {k.upper(): str(p[k]) for k in ("md5", "sha3-256") if p.get(k)}
        return Product(
            id=uuid,
            name=product_name(str(p.get("title") or p.get("filename") or uuid)),
            date=date.replace(tzinfo=dt.UTC) if date.tzinfo is None else date,
            cloud_cover=None if cloud is None else float(cloud),
            size=_bytes(p.get("size")),
            online=online,
            checksums=checks,
            footprint=geometry,
            attributes={k: v for k, v in p.items() if isinstance(v, str | int | float)},
        )

    def search(self, query: Query) -> list[Product]:
        found: dict[str, dict[str, Any]] = {}
        for pid in query.ids:

            def odata(pid: str = pid) -> Any:
                return self.api.get_product_odata(pid)

            info = self._call(f"product {pid}", odata)
            found[pid] = {**info, "beginposition": info.get("date")}
        keywords: dict[str, Any] = {
            "platformname": "Sentinel-2",
            "producttype": PRODUCT_TYPES[query.level],
        }
        if query.max_cloud is not None:
            keywords["cloudcoverpercentage"] = (0, query.max_cloud)
        if query.start or query.end:
            # the hub's range is inclusive at both ends: --end is the last millisecond of that
            # day, not the next midnight. As text: sentinelsat formats a datetime to the second
            # (23:59:59Z), which would miss a product sensed at 23:59:59.5
            last = f"{query.end.isoformat()}T23:59:59.999Z" if query.end else "NOW"
            keywords["date"] = (query.start or "*", last)
        patterns: list[str | None] = [f"*_T{t}_*" for t in query.tiles]
        patterns += [product_name(n) + "*" for n in query.names]
        order = ("-" if query.order.startswith("-") else "+") + "beginposition"
        # the hub orders by date; for another order every match is fetched, then sorted and cut
        limit = query.limit if query.order.lstrip("-") == "date" else None
        if patterns or query.area_wkt or not query.ids:
            for pattern in patterns or [None]:
                kw = dict(keywords)
                if pattern:
                    kw["filename"] = pattern

                def run(kw: dict[str, Any] = kw) -> Any:
                    return self.api.query(area=query.area_wkt, order_by=order, limit=limit, **kw)

                found.update(self._call("search", run))
        products = [self._product(uuid, p) for uuid, p in found.items()]
        return order_products(within(products, query), query.order)[: query.limit]

    def download(self, product: Product, dest: Path, *, partial: bool) -> Path:
        check_product_name(product.name, f"the hub at {self.url}")
        try:
            with product_lock(dest, product.name):  # one run at a time per product
                if partial:
                    return self._download_partial(product, dest)
                return self._download_whole(product, dest)
        finally:
            remove_empty_partial(dest)

    def _download_whole(self, product: Product, dest: Path) -> Path:
        """The zip, through sentinelsat (its checksum, resume and archive handling), stopped
        at its next chunk by ``CANCEL``."""
        from requests import RequestException
        from sentinelsat.download import Downloader

        final = dest / f"{product.name}.zip"
        if final.exists():
            return final
        pick_checksum(product.checksums, "the hub's", product.name)  # a malformed one, said so
        staging = dest / PARTIAL
        downloader = Downloader(self.api, verify_checksum=True, max_attempts=1)
        downloader.chunk_size = self.chunk_size

        def once() -> dict[str, Any]:
            try:
                return downloader.download(product.id, staging, stop_event=CANCEL)
            except concurrent.futures.CancelledError:
                raise Cancelled(f"{product.name}: interrupted (the .incomplete is kept)") from None
            except RequestException:
                raise  # an OSError too, but the network's: retried by _call
            except OSError as e:
                raise disk_error(e, Path(e.filename or staging), product.name) from None

        got = Path(self._download_once(product, once)["path"])
        final = dest / got.name
        os.replace(got, final)
        return final

    # single files: sentinelsat's node filter counts its attempts per product and cannot
    # be stopped mid-file, so the files go through transfer.download (attempts per file,
    # stopped at the next chunk, resumed, verified), as the CDSE ones do
    def _node_url(self, product: Product, root: str, parts: list[str], tail: str) -> str:
        nodes = "".join(f"/Nodes('{quote(p, safe='._-')}')" for p in [root, *parts])
        return f"{self.url.rstrip('/')}/odata/v1/Products('{product.id}'){nodes}{tail}"

    def _file(
        self, url: str, dest: Path, size: int | None, sums: dict[str, str], label: str, source: str
    ) -> None:
        download(
            self.client,
            url,
            dest,
            size=size,
            checksums=sums,
            checksum_source=f"{source}'s",
            size_source=source,
            auth=self._basic,
            trust=self.trust,
            retry=self.retry,
            progress=self.progress,
            label=label,
        )

    def _basic(self) -> dict[str, str]:
        pair = f"{self.creds.username}:{self.creds.password.get_secret_value()}".encode()
        return {"Authorization": "Basic " + base64.b64encode(pair).decode()}

    def _node_size(self, product: Product, root: str, name: str) -> int | None:
        """A node's ContentLength from its OData entry, or None where the hub gives none."""
        url = self._node_url(product, root, [name], "?$format=json")
        try:
            r = self.client.get(url, headers=self._basic())
            size = r.json()["d"]["ContentLength"] if r.status_code == 200 else None
        except (httpx.HTTPError, ValueError, KeyError, TypeError):
            return None
        return int(str(size)) if str(size).isdigit() else None

    def _manifest(
        self, product: Product, root: str, staging: Path, fresh: bool
    ) -> list[DataObject]:
        """The product's ``manifest.safe`` (``staging.stage_manifest``), checked against the
        size its node entry gives."""

        def fetch(path: Path, size: int | None) -> None:
            url = self._node_url(product, root, [MANIFEST], "/$value")
            label = f"{product.short} {MANIFEST}"
            self._file(url, path, size, {}, label, "the hub's node entry")

        size = self._node_size(product, root, MANIFEST)
        return stage_manifest(product.name, staging / MANIFEST, size, fresh, fetch, self.retry)

    def _download_partial(self, product: Product, dest: Path) -> Path:
        from sentinelsat import LTAError, LTATriggered
        from sentinelsat.download import Downloader

        final = dest / product.safe_name
        if final.exists():
            return final
        info = self._call(product.name, lambda: self.api.get_product_odata(product.id))
        root = str(info.get("product_root_dir") or product.safe_name)
        if not (root.endswith(".SAFE") and is_product_name(root.removesuffix(".SAFE"))):
            raise UnsafeNameError(
                f"{product.name}: the hub at {self.url} names the product's folder "
                f"{shown(root)}, not NAME.SAFE for a Sentinel-2 product name; skipped, nothing "
                "written"
            )
        staging = dest / PARTIAL / root
        if not (staging / MANIFEST).exists():  # sentinelsat's check: archived, restore asked

            def trigger() -> bool:
                return bool(Downloader(self.api).trigger_offline_retrieval(product.id))

            try:
                if self._call(product.name, trigger):
                    raise LTATriggered(product.id)
            except (LTATriggered, LTAError) as e:
                raise self._offline(product, e) from None

        def fetch(obj: DataObject, path: Path) -> None:
            self._file(
                self._node_url(product, root, obj.path.split("/"), "/$value"),
                path,
                obj.size,
                obj.checksums,
                f"{product.short} {obj.path.rsplit('/', 1)[-1]}",
                MANIFEST,
            )

        stage_partial(
            product.name,
            staging,
            lambda fresh: self._manifest(product, root, staging, fresh),
            fetch,
        )
        staging.rename(final)
        return final

    @staticmethod
    def _offline(product: Product, e: Exception) -> OfflineError:
        from sentinelsat import LTATriggered

        if isinstance(e, LTATriggered):
            return OfflineError(
                f"{product.name} is archived (offline); the hub has started restoring it from "
                "its long-term archive: rerun in a while (often hours)"
            )
        return OfflineError(
            f"{product.name} is archived (offline) and the hub did not accept a restore "
            f"request now ({getattr(e, 'msg', e)}); rerun later"
        )

    def _download_once(self, product: Product, once: Callable[[], Any]) -> Any:
        """One retry layer for a download: transport and server errors and checksum
        mismatches share the policy's attempts (sentinelsat's own retries are off)."""
        from sentinelsat import InvalidChecksumError, LTAError, LTATriggered

        bad_sums = 0
        for attempt in range(self.retry.attempts):
            try:
                return self._call(product.name, once, attempts=1)
            except _Transient as e:
                if attempt + 1 == self.retry.attempts:
                    raise FetchError(f"{e}; gave up after {self.retry.attempts} attempts") from None
                self.retry.wait(attempt, str(e), product.name)
            except (LTATriggered, LTAError) as e:
                raise self._offline(product, e) from None
            except InvalidChecksumError:
                bad_sums += 1  # sentinelsat deleted the bad bytes
                if attempt + 1 == self.retry.attempts:
                    raise ChecksumError(
                        f"{product.name}: the checksum did not match the hub's in {bad_sums} "
                        "attempt(s); nothing was kept. Try again later or another hub"
                    ) from None
                self.retry.wait(attempt, "checksum mismatch", product.name)
        raise FetchError(f"{product.name}: gave up after {self.retry.attempts} attempts")
