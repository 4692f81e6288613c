"""The Copernicus Data Space Ecosystem: OData catalogue, identity service, Nodes downloads.

A small client on httpx rather than a library: the maintained CDSE clients either
fix the service addresses (so no test server can stand in), or do not combine
``Nodes(...)`` single-file access, range resume and per-file checksums. The wire
formats are those the CDSE documentation gives: ``GET {catalogue}/Products?$filter=...``
answers ``{"value": [...], "@odata.nextLink": ...}`` with ``Id``, ``Name``,
``ContentLength``, ``Online``, ``Checksum`` (a list of ``{Algorithm, Value}``),
``ContentDate``, ``GeoFootprint`` and ``Attributes`` (with ``$expand=Attributes``);
tokens come from the Keycloak token endpoint (client ``cdse-public``, password
grant, then refresh-token grant); a product's files are listed by
``{download}/Products({id})/Nodes`` (``{"result": [...]}``) and fetched by
``.../Nodes(a)/Nodes(b)/$value``, with the bearer token.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx

from generator.fetch.credentials import Credentials
from generator.fetch.errors import (
    AuthError,
    FetchError,
    NoNodesError,
    OfflineError,
)
from generator.fetch.products import (
    PRODUCT_TYPES,
    Product,
    Query,
    check_product_name,
    order_products,
    product_name,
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
from generator.fetch.transfer import Retry, Trust, download, open_stream, retry_after

log = logging.getLogger("hinted.fetch")

CATALOGUE_URL = "https://catalogue.dataspace.copernicus.eu/odata/v1"
DOWNLOAD_URL = "https://download.dataspace.copernicus.eu/odata/v1"
TOKEN_URL = (
    "https://identity.dataspace.copernicus.eu/auth/realms/CDSE/protocol/openid-connect/token"
)
CLIENT_ID = "cdse-public"
PAGE = 100  # $top per request; the catalogue allows up to 1000
MAX_MATCHES = 2000  # the catalogue stops paging past $skip 10,000 anyway


class Tokens:
    """Access tokens from the identity service, refreshed before they expire."""

    def __init__(self, client: httpx.Client, url: str, creds: Credentials) -> None:
        self.client, self.url, self.creds = client, url, creds
        self._lock = threading.Lock()
        self._access: str | None = None
        self._refresh: str | None = None
        self._access_until = 0.0
        self._refresh_until = 0.0

    def _grant(self, data: dict[str, str]) -> None:
        try:
            r = self.client.post(self.url, data={"client_id": CLIENT_ID, **data})
        except httpx.TransportError as e:
            raise FetchError(f"cannot reach the identity service {self.url}: {e}") from None
        if r.status_code in (400, 401):
            try:
                body = r.json()
                why = f"{body.get('error')}: {body.get('error_description')}"
            except ValueError:
                why = f"HTTP {r.status_code}"
            if data["grant_type"] == "refresh_token":
                raise AuthError(f"refresh refused ({why})")
            raise AuthError(
                f"the Copernicus Data Space refused the user name or password from "
                f"{self.creds.source} ({why}); check them (an account is free at "
                "https://dataspace.copernicus.eu)"
            )
        if r.status_code >= 400:
            raise FetchError(f"the identity service {self.url} answered HTTP {r.status_code}")
        body = r.json()
        now = time.monotonic()
        self._access = body["access_token"]
        self._access_until = now + float(body.get("expires_in", 600)) - 30  # a margin
        self._refresh = body.get("refresh_token")
        self._refresh_until = now + float(body.get("refresh_expires_in", 0)) - 30

    def header(self) -> dict[str, str]:
        with self._lock:
            now = time.monotonic()
            if self._access is None or now >= self._access_until:
                if self._refresh and now < self._refresh_until:
                    try:
                        self._grant({"grant_type": "refresh_token", "refresh_token": self._refresh})
                        log.debug("refreshed the access token")
                    except AuthError:
                        self._password_grant()
                else:
                    self._password_grant()
            return {"Authorization": f"Bearer {self._access}"}

    def _password_grant(self) -> None:
        self._grant(
            {
                "grant_type": "password",
                "username": self.creds.username,
                "password": self.creds.password.get_secret_value(),
            }
        )

    def expire(self) -> None:
        """Forget the access token (the hub refused it): the next header refreshes."""
        with self._lock:
            self._access_until = 0.0


def _attr(attrs: list[dict[str, Any]], name: str) -> Any:
    return next((a.get("Value") for a in attrs if a.get("Name") == name), None)


def _date(text: str) -> dt.datetime:
    return dt.datetime.fromisoformat(text.replace("Z", "+00:00"))


def parse_product(p: dict[str, Any]) -> Product:
    """One element of the catalogue's ``value`` list."""
    try:
        attrs = p.get("Attributes") or []
        cloud = _attr(attrs, "cloudCover")
        checks = {
            str(c["Algorithm"]).upper(): str(c["Value"])
            for c in p.get("Checksum") or []
            if c.get("Algorithm") and c.get("Value")
        }
        return Product(
            id=str(p["Id"]),
            name=product_name(str(p["Name"])),
            date=_date(p["ContentDate"]["Start"]),
            cloud_cover=None if cloud is None else float(cloud),
            size=int(p["ContentLength"]) if p.get("ContentLength") else None,
            online=p.get("Online"),
            checksums=checks,
            footprint=p.get("GeoFootprint"),
            attributes={a["Name"]: a.get("Value") for a in attrs if "Name" in a},
        )
    except (KeyError, TypeError, ValueError) as e:
        raise FetchError(
            f"the catalogue returned a product this client cannot read ({type(e).__name__}: {e})"
        ) from None


def _filter(q: Query) -> str:
    f = [
        "Collection/Name eq 'SENTINEL-2'",
        "Attributes/OData.CSC.StringAttribute/any(att:att/Name eq 'productType' and "
        f"att/OData.CSC.StringAttribute/Value eq '{PRODUCT_TYPES[q.level]}')",
    ]
    if q.tiles:
        f.append("(" + " or ".join(f"contains(Name,'_T{t}_')" for t in q.tiles) + ")")
    if q.names:
        f.append("(" + " or ".join(f"Name eq '{product_name(n)}.SAFE'" for n in q.names) + ")")
    if q.start:
        f.append(f"ContentDate/Start ge {q.start.isoformat()}T00:00:00.000Z")
    if q.end:
        f.append(f"ContentDate/Start lt {(q.end + dt.timedelta(days=1)).isoformat()}T00:00:00.000Z")
    if q.max_cloud is not None:
        f.append(
            "Attributes/OData.CSC.DoubleAttribute/any(att:att/Name eq 'cloudCover' and "
            f"att/OData.CSC.DoubleAttribute/Value le {q.max_cloud!r})"  # exact, not rounded
        )
    if q.area_wkt:
        f.append(f"OData.CSC.Intersects(area=geography'SRID=4326;{q.area_wkt}')")
    return " and ".join(f)


class CdseHub:
    name = "cdse"

    def __init__(
        self,
        creds: Credentials | None,
        *,
        catalogue_url: str = CATALOGUE_URL,
        download_url: str = DOWNLOAD_URL,
        token_url: str = TOKEN_URL,
        retry: Retry | None = None,
        progress: bool = True,
        timeout_s: float = 60.0,
    ) -> None:
        self.catalogue = catalogue_url.rstrip("/")
        self.download_base = download_url.rstrip("/")
        self.retry = retry or Retry()
        self.progress = progress
        self.client = httpx.Client(timeout=httpx.Timeout(timeout_s, connect=30.0))
        self.trust = Trust.of([self.catalogue, self.download_base])
        self._creds = creds
        self._token_url = token_url
        self._tokens: Tokens | None = None

    def close(self) -> None:
        self.client.close()

    def check_credentials(self) -> None:
        """One login now, before any product starts: a wrong password fails once."""
        self.tokens.header()

    @property
    def tokens(self) -> Tokens:
        if self._tokens is None:
            if self._creds is None:
                raise AuthError("downloads from the Copernicus Data Space need an account")
            self._tokens = Tokens(self.client, self._token_url, self._creds)
        return self._tokens

    # -- search (needs no account) ---------------------------------------------------------

    def _get_json(self, url: str, params: dict[str, str] | None = None) -> Any:
        for attempt in range(self.retry.attempts):
            after = None
            try:
                r = self.client.get(url, params=params)
            except httpx.TransportError as e:
                why = f"{type(e).__name__}: {e}"
            else:
                if r.status_code < 400:
                    try:
                        return r.json()
                    except ValueError:
                        raise FetchError(
                            f"{url}: the catalogue answered something not JSON"
                        ) from None
                if r.status_code < 500 and r.status_code != 429:
                    raise FetchError(
                        f"the catalogue refused the search (HTTP {r.status_code}): {r.text[:300]}"
                    )
                why, after = f"HTTP {r.status_code}", retry_after(r)
            if attempt + 1 == self.retry.attempts:
                raise FetchError(f"the catalogue at {self.catalogue} failed: {why}")
            self.retry.wait(attempt, why, "search", after)
        raise AssertionError("unreachable")

    def search(self, query: Query) -> list[Product]:
        found: list[Product] = []
        for pid in query.ids:
            found.append(
                parse_product(
                    self._get_json(f"{self.catalogue}/Products({pid})", {"$expand": "Attributes"})
                )
            )
        if query.ids and not (query.tiles or query.names or query.area_wkt):
            return order_products(within(found, query), query.order)[: query.limit]
        key = query.order.lstrip("-")
        server_order = "desc" if query.order.startswith("-") else "asc"
        params: dict[str, str] | None = {
            "$filter": _filter(query),
            "$orderby": f"ContentDate/Start {server_order}",
            "$top": str(min(PAGE, query.limit or PAGE)),
            "$expand": "Attributes",
        }
        url: str | None = f"{self.catalogue}/Products"
        while url is not None:
            page = self._get_json(url, params)
            if not isinstance(page, dict) or not isinstance(page.get("value"), list):
                raise FetchError("the catalogue's answer has no 'value' list of products")
            found += [parse_product(p) for p in page["value"]]
            if key == "date" and query.limit is not None and len(found) >= query.limit:
                break
            if len(found) >= MAX_MATCHES:
                log.warning(
                    "more than %d matches: ordering by %s among the first %d by date; narrow the "
                    "dates or the area",
                    MAX_MATCHES,
                    key,
                    MAX_MATCHES,
                )
                break
            url, params = page.get("@odata.nextLink"), None  # the link carries the query
        unique = list({p.id: p for p in found}.values())  # an --id may match the filter too
        return order_products(within(unique, query), query.order)[: query.limit]

    # -- downloads ---------------------------------------------------------------------------

    def _nodes_url(self, product: Product, parts: list[str]) -> str:
        return f"{self.download_base}/Products({product.id})" + "".join(
            f"/Nodes({quote(p, safe='._-')})" for p in parts
        )

    def _list(self, product: Product, parts: list[str]) -> list[dict[str, Any]]:
        """A Nodes listing, with the retry policy of every other request: network errors, 5xx
        and 429 are retried with backoff, and a 401 refreshes the token once (it may have
        expired before its announced time); a second 401 fails this product only."""
        url = self._nodes_url(product, parts) + "/Nodes"
        refreshed = False
        for attempt in range(self.retry.attempts):
            after = None
            try:
                r = open_stream(
                    self.client, url, headers={}, auth=self.tokens.header, trust=self.trust
                )
                try:
                    r.read()
                finally:
                    r.close()
            except httpx.TransportError as e:
                why = f"cannot reach {urlsplit(url).netloc} ({type(e).__name__}: {e})"
            else:
                if r.status_code == 401 and not refreshed:
                    refreshed = True
                    self.tokens.expire()
                    continue
                if r.status_code < 500 and r.status_code != 429:
                    break
                why, after = f"listing its files failed (HTTP {r.status_code})", retry_after(r)
            if attempt + 1 == self.retry.attempts:
                raise FetchError(
                    f"{why}; check the download address (--download-url, CDSE_DOWNLOAD_URL) "
                    "and the network"
                )
            self.retry.wait(attempt, why, f"{product.name}: listing", after)
        else:
            raise FetchError("listing its files failed: no attempt left")
        if r.status_code == 401:
            raise FetchError("the hub refused a fresh access token for the file listing")
        if r.status_code == 422 and "offline" in r.text.lower():
            # the download service's word, as for a file or the whole zip (transfer._fetch)
            raise OfflineError(
                f"{product.name}: the download service says the product is offline (HTTP 422: "
                f"{r.text[:200].strip()}); it is archived: rerun once it is restored"
            )
        if r.status_code in (400, 403, 404, 405, 501):
            raise NoNodesError(f"no Nodes listing (HTTP {r.status_code})")
        if r.status_code >= 400:
            raise FetchError(f"listing its files failed (HTTP {r.status_code})")
        try:
            result = r.json()["result"]
        except (ValueError, KeyError, TypeError):
            raise NoNodesError("the Nodes listing is not a 'result' list") from None
        return list(result)

    def _file(
        self,
        url: str,
        dest: Path,
        size: int | None,
        sums: dict[str, str],
        label: str,
        source: str = "the catalogue",
    ) -> None:
        download(
            self.client,
            url,
            dest,
            size=size,
            checksums=sums,
            checksum_source=f"{source}'s",
            size_source=source,
            auth=self.tokens.header,
            refresh_auth=self.tokens.expire,
            trust=self.trust,
            retry=self.retry,
            progress=self.progress,
            label=label,
        )

    def download(self, product: Product, dest: Path, *, partial: bool) -> Path:
        check_product_name(product.name, f"the catalogue at {self.catalogue}")
        if product.online is False:
            raise OfflineError(
                f"{product.name} is archived (Online: false) and cannot be downloaded now; the "
                "Copernicus Data Space restores archived products on request: order it at "
                "https://browser.dataspace.copernicus.eu and rerun when it is online"
            )
        try:
            with product_lock(dest, product.name):  # one run at a time per product
                if partial:
                    try:
                        return self._download_partial(product, dest)
                    except NoNodesError as e:
                        log.warning("%s; downloading the whole zip instead", e)
                return self._download_whole(product, dest)
        finally:
            remove_empty_partial(dest)

    def _download_whole(self, product: Product, dest: Path) -> Path:
        target = dest / f"{product.name}.zip"
        if target.exists():
            return target
        # under .partial/ like every partial download, renamed into place once verified
        staging = dest / PARTIAL / target.name
        older = dest / f"{target.name}.part"  # where releases before this one kept it
        if older.exists() and not staging.with_name(staging.name + ".part").exists():
            staging.parent.mkdir(parents=True, exist_ok=True)
            os.replace(older, staging.with_name(staging.name + ".part"))
        self._file(
            f"{self.download_base}/Products({product.id})/$value",
            staging,
            product.size,
            product.checksums,
            f"{product.short} zip",
        )
        os.replace(staging, target)
        return target

    def _manifest(
        self, product: Product, root: str, staging: Path, fresh: bool
    ) -> list[DataObject]:
        """The product's ``manifest.safe`` (``staging.stage_manifest``), checked against the
        size its Nodes listing gives."""
        listed = {n.get("Name"): n for n in self._list(product, [root])}
        size = listed.get(MANIFEST, {}).get("ContentLength")
        size = int(size) if isinstance(size, int | str) and str(size).isdigit() else None

        def fetch(path: Path, size: int | None) -> None:
            url = self._nodes_url(product, [root, MANIFEST]) + "/$value"
            label = f"{product.short} {MANIFEST}"
            self._file(url, path, size, {}, label, source="the file listing")

        return stage_manifest(product.name, staging / MANIFEST, size, fresh, fetch, self.retry)

    def _download_partial(self, product: Product, dest: Path) -> Path:
        final = dest / product.safe_name
        if final.is_dir():
            return final
        roots = [n.get("Name") for n in self._list(product, [])]
        root = (
            product.safe_name
            if product.safe_name in roots
            else (roots[0] if len(roots) == 1 else None)
        )
        if not root:
            raise NoNodesError(f"{product.name}: the Nodes listing has no {product.safe_name}")
        # everything goes under .partial/ and the folder appears whole, once every file is
        # verified against the manifest that goes with them
        staging = dest / PARTIAL / product.safe_name

        def fetch(obj: DataObject, path: Path) -> None:
            self._file(
                self._nodes_url(product, [root, *obj.path.split("/")]) + "/$value",
                path,
                obj.size,
                obj.checksums,
                f"{product.short} {obj.path.rsplit('/', 1)[-1]}",
                source=MANIFEST,
            )

        stage_partial(
            product.name,
            staging,
            lambda fresh: self._manifest(product, root, staging, fresh),
            fetch,
        )
        staging.rename(final)
        return final
