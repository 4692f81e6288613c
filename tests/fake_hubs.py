"""Fake Sentinel-2 hubs on 127.0.0.1, built from the services' documented wire formats.

``FakeCdse``: the Copernicus Data Space Ecosystem. The catalogue's OData JSON
(``value`` lists, ``@odata.nextLink`` paging, ``Checksum`` as a list of
``{Algorithm, Value}``, ``Online``, ``ContentLength``, ``ContentDate``,
``GeoFootprint``, ``Attributes`` with ``@odata.type``/``Name``/``Value``/``ValueType``),
the Keycloak token endpoint (``password`` and ``refresh_token`` grants for client
``cdse-public``; ``invalid_grant`` on a bad password), and the download service
(``Products(id)/$value``, ``Nodes`` listings as ``{"result": [...]}``,
``Nodes(a)/Nodes(b)/$value`` files, bearer tokens, HTTP range requests).

``FakeDhus``: a DHuS hub. OpenSearch ``/search?format=json`` feeds
(``feed/opensearch:totalResults``, ``entry`` with ``str``/``date``/``double``
lists), OData v1 verbose JSON (``{"d": {...}}`` with ``/Date(ms)/`` times and one
``Checksum`` object), ``Online/$value``, ``Nodes('...')`` paths, basic
authentication, ``Content-Disposition`` on ``$value``, range requests.

Both count requests and can inject faults: a connection dropped mid-file, 5xx
answers, 429 with Retry-After, corrupted or other bytes (a wrong manifest of the right
size), slow streams, products offline (in the catalogue, or at the download service only). Every server runs in a thread and
is stopped by the fixture that started it.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import hashlib
import io
import json
import re
import threading
import uuid as uuidlib
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np

from tests.safe import make_safe

USER, PASSWORD = "researcher", "s3cret-Pa55word"


# -- products -----------------------------------------------------------------------------


@dataclass
class FakeProduct:
    name: str  # without .SAFE
    zip_bytes: bytes
    files: dict[str, bytes]  # path inside the .SAFE -> bytes (manifest.safe included)
    date: dt.datetime
    cloud: float
    tile: str
    level: str
    online: bool = True
    id: str = field(default_factory=lambda: str(uuidlib.uuid4()))


def _manifest(files: dict[str, bytes], sha3: bool) -> bytes:
    objs = []
    for i, (path, data) in enumerate(sorted(files.items())):
        name, digest = (
            ("SHA3-256", hashlib.sha3_256(data).hexdigest())
            if sha3
            else ("MD5", hashlib.md5(data).hexdigest())
        )
        objs.append(
            f'<dataObject ID="obj_{i}"><byteStream mimeType="application/octet-stream" size="{len(data)}">'
            f'<fileLocation locatorType="URL" href="./{path}"/>'
            f'<checksum checksumName="{name}">{digest}</checksum></byteStream></dataObject>'
        )
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<xfdu:XFDU xmlns:xfdu="urn:ccsds:schema:xfdu:1" version="esa/safe/sentinel/1.1/sentinel-2/msi/archive_l1c_user_product">'
        "<informationPackageMap/><metadataSection/>"
        f"<dataObjectSection>{''.join(objs)}</dataObjectSection></xfdu:XFDU>"
    ).encode()


def make_product(
    tmp: Path,
    dn: np.ndarray,
    *,
    date: str,
    level: str = "L1C",
    sha3: bool = False,
    cloud: float = 12.5,
) -> FakeProduct:
    """A tiny real SAFE (MTD XML, 10 m bands as JP2) plus an unneeded file, with its manifest."""
    work = tmp / f"build-{date}-{level}"
    work.mkdir(parents=True)
    safe = make_safe(work, dn, level=level, date=date)
    files = {p.relative_to(safe).as_posix(): p.read_bytes() for p in safe.rglob("*") if p.is_file()}
    # something the generator does not need, which a partial download must skip
    files["GRANULE/QI_DATA/MSK_CLOUDS_B00.gml"] = b"<gml/>" * 4000
    files["manifest.safe"] = _manifest(files, sha3)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for path, data in sorted(files.items()):
            zf.writestr(f"{safe.name}/{path}", data)
    name = safe.name.removesuffix(".SAFE")
    d = dt.datetime.fromisoformat(date + "T10:15:59.024000+00:00")
    return FakeProduct(name, buf.getvalue(), files, d, cloud, "32TPP", level)


# -- the HTTP plumbing --------------------------------------------------------------------


def _aware(d: dt.datetime) -> dt.datetime:
    return d if d.tzinfo is not None else d.replace(tzinfo=dt.UTC)


class Faults:
    def __init__(self) -> None:
        self.drop_after: dict[
            str, int
        ] = {}  # path suffix -> bytes sent before the connection drops (once)
        self.errors: Counter[str] = Counter()  # path suffix -> 503 answers still to give
        self.corrupt: Counter[str] = Counter()  # path suffix -> corrupted answers still to give
        self.slow: dict[str, float] = {}  # path suffix -> bytes per second, for every answer
        # path suffix -> 429 answers still to give, each with Retry-After: retry_after_s
        self.throttle: Counter[str] = Counter()
        self.retry_after_s = 1
        # path suffix -> [answers still to give, the bytes to give instead of the file's]
        self.replace: dict[str, list[Any]] = {}

    def replacement(self, path: str) -> bytes | None:
        for suffix, left in self.replace.items():
            if path.endswith(suffix) and left[0] > 0:
                left[0] -= 1
                return bytes(left[1])
        return None

    def take(self, table: Counter[str] | dict[str, int], path: str) -> Any:
        for suffix in list(table):
            if path.endswith(suffix) and table[suffix]:
                if isinstance(table, Counter):
                    table[suffix] -= 1
                    return True
                return table.pop(suffix)
        return None


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def handle_error(self, request: Any, client_address: Any) -> None:
        import sys

        if isinstance(sys.exc_info()[1], ConnectionError):
            return  # a client that hung up (a full disk, a signal): not the server's fault
        super().handle_error(request, client_address)


class FakeServer:
    """One HTTP server in a thread; ``handle(h)`` answers each request."""

    def __init__(self) -> None:
        self.requests: list[tuple[str, str, dict[str, str]]] = []
        self.faults = Faults()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a: Any) -> None:
                pass

            def do_GET(self) -> None:
                owner._dispatch(self)

            def do_POST(self) -> None:
                owner._dispatch(self)

            def do_HEAD(self) -> None:
                owner._dispatch(self)

        self.httpd = _Server(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def _dispatch(self, h: BaseHTTPRequestHandler) -> None:
        self.requests.append((h.command, h.path, dict(h.headers.items())))
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):  # a client gone
            self.handle(h)

    def handle(self, h: BaseHTTPRequestHandler) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)

    # helpers
    @staticmethod
    def send(
        h: BaseHTTPRequestHandler,
        status: int,
        body: bytes,
        ctype: str,
        headers: dict[str, str] | None = None,
    ) -> None:
        h.send_response(status)
        h.send_header("Content-Type", ctype)
        h.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            h.send_header(k, v)
        h.end_headers()
        if h.command != "HEAD":
            h.wfile.write(body)

    def throttled(self, h: BaseHTTPRequestHandler, path: str) -> bool:
        """A 429 with Retry-After, where the faults say so (then True: answered)."""
        if not self.faults.take(self.faults.throttle, path):
            return False
        retry = {"Retry-After": str(self.faults.retry_after_s)}
        self.send(h, 429, b'{"detail": "Too Many Requests"}', "application/json", retry)
        return True

    def json(self, h: BaseHTTPRequestHandler, status: int, doc: Any) -> None:
        self.send(h, status, json.dumps(doc).encode(), "application/json")

    def file(
        self,
        h: BaseHTTPRequestHandler,
        path: str,
        data: bytes,
        headers: dict[str, str] | None = None,
    ) -> None:
        """Bytes with range support and the configured faults (which a HEAD never uses up)."""
        if h.command == "HEAD":
            self.send(
                h,
                200,
                data,
                "application/octet-stream",
                {**(headers or {}), "Accept-Ranges": "bytes"},
            )
            return
        if self.faults.take(self.faults.errors, path):
            self.send(h, 503, b"<html><body>Service Unavailable</body></html>", "text/html")
            return
        if self.throttled(h, path):
            return
        other = self.faults.replacement(path)
        if other is not None:
            data = other
        if self.faults.take(self.faults.corrupt, path):
            data = bytes(b ^ 0xFF for b in data[:64]) + data[64:]
        start = 0
        rng = h.headers.get("Range")
        status = 200
        extra = dict(headers or {})
        extra["Accept-Ranges"] = "bytes"
        if rng:
            m = re.match(r"bytes=(\d+)-(\d*)$", rng)
            assert m, rng
            start = int(m[1])
            end = int(m[2]) if m[2] else len(data) - 1
            if start >= len(data):
                self.send(h, 416, b"", "text/plain", {"Content-Range": f"bytes */{len(data)}"})
                return
            status = 206
            extra["Content-Range"] = f"bytes {start}-{end}/{len(data)}"
            data = data[start : end + 1]
        drop = self.faults.take(self.faults.drop_after, path)
        h.send_response(status)
        h.send_header("Content-Type", "application/octet-stream")
        h.send_header("Content-Length", str(len(data)))
        for k, v in extra.items():
            h.send_header(k, v)
        h.end_headers()
        if h.command == "HEAD":
            return
        if drop is not None:
            h.wfile.write(data[:drop])
            h.wfile.flush()
            h.close_connection = True
            h.connection.shutdown(2)  # the server drops the connection mid-file
            return
        rate = next((r for suffix, r in self.faults.slow.items() if path.endswith(suffix)), None)
        if rate:  # a slow stream: 1 KiB at a time at the given rate
            import time

            try:
                for i in range(0, len(data), 1024):
                    h.wfile.write(data[i : i + 1024])
                    h.wfile.flush()
                    time.sleep(1024 / rate)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the client stopped reading: what a cancelled transfer does
            return
        h.wfile.write(data)


def _path_query(h: BaseHTTPRequestHandler) -> tuple[str, dict[str, list[str]]]:
    u = urlsplit(h.path)
    return unquote(u.path), parse_qs(u.query)


def _form(h: BaseHTTPRequestHandler) -> dict[str, str]:
    n = int(h.headers.get("Content-Length") or 0)
    return {k: v[0] for k, v in parse_qs(h.rfile.read(n).decode()).items()}


# -- the Copernicus Data Space Ecosystem ----------------------------------------------------

_PRODUCTS_BY_ID = re.compile(r"^/odata/v1/Products\(([0-9a-f-]{36})\)(/.*)?$")


class FakeCdse:
    """Identity + catalogue on one server, downloads on another, as in the real service."""

    def __init__(
        self, products: list[FakeProduct], *, expires_in: int = 600, refresh_expires_in: int = 3600
    ) -> None:
        self.products = {p.id: p for p in products}
        self.expires_in, self.refresh_expires_in = expires_in, refresh_expires_in
        self.tokens: dict[str, float] = {}  # access token -> expiry (server clock)
        self.refresh_tokens: set[str] = set()
        self.grants: Counter[str] = Counter()
        self.page_size = 1  # small pages, so that paging by @odata.nextLink is exercised
        self.nodes_enabled = True
        self.listing_401 = 0  # listings still to refuse with 401, whatever the token
        # ids the catalogue lists as online that the download service calls offline (422)
        self.offline_on_download: set[str] = set()
        # ids whose Nodes listing the download service answers with 422 offline, as it does
        # for an archived product
        self.offline_on_listing: set[str] = set()
        # id -> the catalogue's Checksum list in place of the true one (a damaged record)
        self.checksums: dict[str, list[dict[str, str]]] = {}
        outer = self

        class Catalogue(FakeServer):
            def handle(self, h: BaseHTTPRequestHandler) -> None:
                outer._catalogue(self, h)

        class Download(FakeServer):
            def handle(self, h: BaseHTTPRequestHandler) -> None:
                outer._download(self, h)

        self.catalogue = Catalogue()
        self.download = Download()

    # urls, as a user would configure them
    @property
    def catalogue_url(self) -> str:
        return self.catalogue.url + "/odata/v1"

    @property
    def download_url(self) -> str:
        return self.download.url + "/odata/v1"

    @property
    def token_url(self) -> str:
        return self.catalogue.url + "/auth/realms/CDSE/protocol/openid-connect/token"

    def stop(self) -> None:
        self.catalogue.stop()
        self.download.stop()

    # -- identity
    def _issue(self) -> dict[str, Any]:
        import time

        access, refresh = f"acc-{uuidlib.uuid4().hex}", f"ref-{uuidlib.uuid4().hex}"
        self.tokens[access] = time.monotonic() + self.expires_in
        self.refresh_tokens.add(refresh)
        return {
            "access_token": access,
            "expires_in": self.expires_in,
            "refresh_expires_in": self.refresh_expires_in,
            "refresh_token": refresh,
            "token_type": "Bearer",
            "not-before-policy": 0,
            "session_state": str(uuidlib.uuid4()),
            "scope": "AUDIENCE_PUBLIC openid email profile ondemand_processing user-context",
        }

    def _token(self, s: FakeServer, h: BaseHTTPRequestHandler) -> None:
        form = _form(h)
        grant = form.get("grant_type", "")
        self.grants[grant] += 1
        if form.get("client_id") != "cdse-public":
            s.json(
                h,
                401,
                {
                    "error": "invalid_client",
                    "error_description": "Invalid client or Invalid client credentials",
                },
            )
        elif (
            grant == "password"
            and form.get("username") == USER
            and form.get("password") == PASSWORD
        ):
            s.json(h, 200, self._issue())
        elif grant == "password":
            s.json(
                h, 401, {"error": "invalid_grant", "error_description": "Invalid user credentials"}
            )
        elif grant == "refresh_token" and form.get("refresh_token") in self.refresh_tokens:
            self.refresh_tokens.discard(form["refresh_token"])
            s.json(h, 200, self._issue())
        elif grant == "refresh_token":
            s.json(h, 400, {"error": "invalid_grant", "error_description": "Token is not active"})
        else:
            s.json(
                h,
                400,
                {"error": "unsupported_grant_type", "error_description": "Unsupported grant_type"},
            )

    def authorized(self, h: BaseHTTPRequestHandler) -> bool:
        import time

        auth = h.headers.get("Authorization", "")
        tok = auth.removeprefix("Bearer ")
        return auth.startswith("Bearer ") and self.tokens.get(tok, 0) > time.monotonic()

    # -- catalogue
    def entity(self, p: FakeProduct) -> dict[str, Any]:
        blake = __import__("blake3").blake3(p.zip_bytes).hexdigest()
        return {
            "@odata.mediaContentType": "application/octet-stream",
            "Id": p.id,
            "Name": p.name + ".SAFE",
            "ContentType": "application/octet-stream",
            "ContentLength": len(p.zip_bytes),
            "OriginDate": "2023-06-15T12:51:02.000Z",
            "PublicationDate": "2023-06-15T13:01:00.000Z",
            "ModificationDate": "2023-06-15T13:01:00.000Z",
            "Online": p.online,
            "EvictionDate": "9999-12-31T23:59:59.999Z" if p.online else "2023-07-01T00:00:00.000Z",
            "S3Path": f"/eodata/Sentinel-2/MSI/{p.level}/2023/06/15/{p.name}.SAFE",
            "Checksum": self.checksums.get(
                p.id,
                [
                    {
                        "Value": hashlib.md5(p.zip_bytes).hexdigest(),
                        "Algorithm": "MD5",
                        "ChecksumDate": "2023-06-15T12:51:10.000Z",
                    },
                    {
                        "Value": blake,
                        "Algorithm": "BLAKE3",
                        "ChecksumDate": "2023-06-15T12:51:10.000Z",
                    },
                ],
            ),
            "ContentDate": {
                "Start": p.date.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z",
                "End": p.date.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z",
            },
            "Footprint": "geography'SRID=4326;POLYGON ((11.0 45.0, 12.4 45.0, 12.4 46.0, 11.0 46.0, 11.0 45.0))'",
            "GeoFootprint": {
                "type": "Polygon",
                "coordinates": [
                    [[11.0, 45.0], [12.4, 45.0], [12.4, 46.0], [11.0, 46.0], [11.0, 45.0]]
                ],
            },
            "Attributes": [
                {
                    "@odata.type": "#OData.CSC.DoubleAttribute",
                    "Name": "cloudCover",
                    "Value": p.cloud,
                    "ValueType": "Double",
                },
                {
                    "@odata.type": "#OData.CSC.StringAttribute",
                    "Name": "productType",
                    "Value": "S2MSI" + p.level[1:],
                    "ValueType": "String",
                },
                {
                    "@odata.type": "#OData.CSC.StringAttribute",
                    "Name": "tileId",
                    "Value": p.tile,
                    "ValueType": "String",
                },
                {
                    "@odata.type": "#OData.CSC.StringAttribute",
                    "Name": "processingBaseline",
                    "Value": "05.09",
                    "ValueType": "String",
                },
            ],
        }

    def _matches(self, p: FakeProduct, flt: str) -> bool:
        """The parts of $filter that the tests use; anything else is ignored, like a loose server."""
        tiles = re.findall(r"contains\(Name,'_T(\w{5})_'\)", flt)
        if tiles and p.tile not in tiles:
            return False
        ptype = re.search(r"Value eq '(S2MSI\w+)'", flt)
        if ptype and ptype[1] != "S2MSI" + p.level[1:]:
            return False
        cloud = re.search(r"'cloudCover' and att/OData.CSC.DoubleAttribute/Value le ([\d.]+)", flt)
        if cloud and p.cloud > float(cloud[1]):
            return False
        start = re.search(r"ContentDate/Start ge (\S+)", flt)
        if start and p.date < dt.datetime.fromisoformat(start[1].replace("Z", "+00:00")):
            return False
        end = re.search(r"ContentDate/Start lt (\S+)", flt)
        return not (end and p.date >= dt.datetime.fromisoformat(end[1].replace("Z", "+00:00")))

    def _catalogue(self, s: FakeServer, h: BaseHTTPRequestHandler) -> None:
        path, q = _path_query(h)
        if path.endswith("/openid-connect/token") and h.command == "POST":
            self._token(s, h)
            return
        if s.faults.take(s.faults.errors, path):
            s.send(h, 503, b'{"detail": "Service Unavailable"}', "application/json")
            return
        if s.throttled(h, path):
            return
        m = _PRODUCTS_BY_ID.match(path)
        if m and not m[2]:
            p = self.products.get(m[1])
            if p is None:
                s.json(h, 404, {"detail": {"message": f"Product {m[1]} not found"}})
            else:
                s.json(
                    h,
                    200,
                    {
                        "@odata.context": "$metadata#Products(Attributes())/$entity",
                        **self.entity(p),
                    },
                )
            return
        if path == "/odata/v1/Products":
            flt = q.get("$filter", [""])[0]
            top = min(int(q.get("$top", ["20"])[0]), self.page_size)
            skip = int(q.get("$skip", ["0"])[0])
            found = sorted(
                (p for p in self.products.values() if self._matches(p, flt)),
                key=lambda p: p.date,
                reverse="desc" in q.get("$orderby", [""])[0],
            )
            page = found[skip : skip + top]
            doc: dict[str, Any] = {
                "@odata.context": "$metadata#Products(Attributes())",
                "value": [self.entity(p) for p in page],
            }
            if skip + top < len(found):
                from urllib.parse import urlencode

                nxt = {k: v[0] for k, v in q.items()}
                nxt["$skip"] = str(skip + top)
                doc["@odata.nextLink"] = f"{s.url}/odata/v1/Products?{urlencode(nxt)}"
            s.json(h, 200, doc)
            return
        s.json(h, 404, {"detail": "Not Found"})

    # -- downloads
    def _download(self, s: FakeServer, h: BaseHTTPRequestHandler) -> None:
        path, _ = _path_query(h)
        m = _PRODUCTS_BY_ID.match(path)
        p = self.products.get(m[1]) if m else None
        if m is None or p is None:
            s.json(h, 404, {"detail": "Not Found"})
            return
        if not self.authorized(h):
            s.json(h, 401, {"detail": "Expired signature!"})
            return
        rest = m[2] or ""
        if p.id in self.offline_on_download and rest.endswith("/$value"):
            s.json(h, 422, {"detail": "Product is offline"})
            return
        if rest == "/$value":
            if not p.online:
                s.json(h, 422, {"detail": "Product is offline"})
                return
            s.file(
                h,
                path,
                p.zip_bytes,
                {"Content-Disposition": f'attachment; filename="{p.name}.zip"'},
            )
            return
        if not self.nodes_enabled:
            s.json(h, 404, {"detail": "Not Found"})
            return
        if path.endswith("/Nodes") and s.faults.take(s.faults.errors, "/Nodes"):
            s.json(h, 503, {"detail": "Service Unavailable"})  # the download host alone
            return
        if path.endswith("/Nodes") and p.id in self.offline_on_listing:
            s.json(h, 422, {"detail": "Product is offline"})
            return
        if path.endswith("/Nodes") and self.listing_401 > 0:
            self.listing_401 -= 1  # a token that died before its announced expiry
            s.json(h, 401, {"detail": "Expired signature!"})
            return
        nodes = re.findall(r"/Nodes\(([^)]*)\)", rest)
        tail = re.sub(r"(/Nodes\([^)]*\))*", "", rest)
        root = p.name + ".SAFE"
        if not nodes and tail == "/Nodes":
            s.json(
                h,
                200,
                {"result": [self._node(s, p, [root], len({f.split("/")[0] for f in p.files}))]},
            )
            return
        if not nodes or nodes[0] != root:
            s.json(h, 404, {"detail": "Not Found"})
            return
        inner = "/".join(nodes[1:])
        if tail == "/$value" and inner in p.files:
            s.file(h, path, p.files[inner])
            return
        if tail == "/Nodes":
            prefix = inner + "/" if inner else ""
            children = sorted(
                {f[len(prefix) :].split("/")[0] for f in p.files if f.startswith(prefix)}
            )
            if not children:
                s.json(h, 404, {"detail": "Not Found"})
                return
            s.json(h, 200, {"result": [self._node(s, p, [*nodes, c], 0) for c in children]})
            return
        s.json(h, 404, {"detail": "Not Found"})

    def _node(
        self, s: FakeServer, p: FakeProduct, nodes: list[str], children: int
    ) -> dict[str, Any]:
        inner = "/".join(nodes[1:])
        uri = f"{s.url}/odata/v1/Products({p.id})" + "".join(f"/Nodes({n})" for n in nodes)
        return {
            "Id": nodes[-1],
            "Name": nodes[-1],
            "ContentLength": len(p.files.get(inner, b"")),
            "ChildrenNumber": children,
            "Nodes": {"uri": uri + "/Nodes"},
        }


# -- a DHuS hub ------------------------------------------------------------------------------


def _ms(d: dt.datetime) -> str:
    return f"/Date({int(d.timestamp() * 1000)})/"


class FakeDhus(FakeServer):
    """A DHuS hub at ``url + '/dhus/'``."""

    def __init__(self, products: list[FakeProduct]) -> None:
        self.products = {p.id: p for p in products}
        # id -> the OData Name (sentinelsat's product_root_dir is Name + .SAFE) in place of
        # the product's, and the zip's Content-Disposition file name in place of NAME.zip
        self.odata_names: dict[str, str] = {}
        self.dispositions: dict[str, str] = {}
        super().__init__()

    @property
    def hub_url(self) -> str:
        return self.url + "/dhus/"

    def _authorized(self, h: BaseHTTPRequestHandler) -> bool:
        want = "Basic " + base64.b64encode(f"{USER}:{PASSWORD}".encode()).decode()
        return h.headers.get("Authorization") == want

    def entry(self, p: FakeProduct) -> dict[str, Any]:
        iso = p.date.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
        base = f"{self.hub_url}odata/v1/Products('{p.id}')"
        return {
            "title": p.name,
            "link": [
                {"href": base + "/$value"},
                {"rel": "alternative", "href": base + "/"},
                {"rel": "icon", "href": base + "/Products('Quicklook')/$value"},
            ],
            "id": p.id,
            "summary": f"Date: {iso}, Instrument: MSI, Satellite: Sentinel-2, Size: {len(p.zip_bytes) / 1024:.2f} KB",
            "ondemand": "false",
            "date": [
                {"name": "beginposition", "content": iso},
                {"name": "endposition", "content": iso},
                {"name": "ingestiondate", "content": iso},
            ],
            "int": [
                {"name": "orbitnumber", "content": "32000"},
                {"name": "relativeorbitnumber", "content": "65"},
            ],
            "double": {"name": "cloudcoverpercentage", "content": str(p.cloud)},
            "str": [
                {"name": "filename", "content": p.name + ".SAFE"},
                {"name": "format", "content": "SAFE"},
                {"name": "identifier", "content": p.name},
                {"name": "instrumentshortname", "content": "MSI"},
                {"name": "platformname", "content": "Sentinel-2"},
                {"name": "producttype", "content": "S2MSI" + p.level[1:]},
                {"name": "processingbaseline", "content": "05.09"},
                {"name": "tileid", "content": p.tile},
                {"name": "size", "content": f"{len(p.zip_bytes) / 1024:.2f} KB"},
                {
                    "name": "footprint",
                    "content": "MULTIPOLYGON (((11.0 45.0, 12.4 45.0, 12.4 46.0, 11.0 46.0, 11.0 45.0)))",
                },
                {"name": "uuid", "content": p.id},
            ],
        }

    def odata(self, p: FakeProduct) -> dict[str, Any]:
        base = f"{self.hub_url}odata/v1/Products('{p.id}')"
        return {
            "d": {
                "__metadata": {
                    "id": base,
                    "uri": base,
                    "type": "DHuS.Product",
                    "content_type": "application/octet-stream",
                    "media_src": base + "/$value",
                    "edit_media": base + "/$value",
                },
                "Id": p.id,
                "Name": self.odata_names.get(p.id, p.name),
                "ContentType": "application/octet-stream",
                "ContentLength": str(len(p.zip_bytes)),
                "ChildrenNumber": "1",
                "Value": None,
                "CreationDate": _ms(p.date),
                "IngestionDate": _ms(p.date),
                "ModificationDate": _ms(p.date),
                "EvictionDate": None,
                "Online": p.online,
                "OnDemand": False,
                "ContentDate": {
                    "__metadata": {"type": "DHuS.TimeRange"},
                    "Start": _ms(p.date),
                    "End": _ms(p.date),
                },
                "Checksum": {
                    "__metadata": {"type": "DHuS.Checksum"},
                    "Algorithm": "MD5",
                    "Value": hashlib.md5(p.zip_bytes).hexdigest().upper(),
                },
                "ContentGeometry": '<gml:Polygon srsName="http://www.opengis.net/gml/srs/epsg.xml#4326" xmlns:gml="http://www.opengis.net/gml"><gml:outerBoundaryIs><gml:LinearRing><gml:coordinates>45.0,11.0 45.0,12.4 46.0,12.4 46.0,11.0 45.0,11.0</gml:coordinates></gml:LinearRing></gml:outerBoundaryIs></gml:Polygon>',
                "Class": {"__deferred": {"uri": base + "/Class"}},
                "Attributes": {"__deferred": {"uri": base + "/Attributes"}},
            }
        }

    def handle(self, h: BaseHTTPRequestHandler) -> None:
        path, q = _path_query(h)
        if not self._authorized(h):
            self.send(
                h,
                401,
                b"<html><head><title>Error</title></head><body><h1>HTTP Status 401 - Full authentication is required to access this resource</h1></body></html>",
                "text/html",
            )
            return
        if self.faults.take(self.faults.errors, path):
            self.send(
                h,
                503,
                b"<html><body><h1>503 Service Temporarily Unavailable</h1></body></html>",
                "text/html",
            )
            return
        if path == "/dhus/search":
            text = q.get("q", [""])[0]
            found = list(self.products.values())
            fm = re.search(r"filename:(\S+)", text)
            if fm:
                rx = re.compile("^" + re.escape(fm[1].strip('"')).replace(r"\*", ".*") + "$")
                found = [p for p in found if rx.match(p.name + ".SAFE")]
            tm = re.search(r"producttype:(\S+)", text)
            if tm:
                found = [p for p in found if "S2MSI" + p.level[1:] == tm[1].strip('"')]
            # OpenSearch date ranges are inclusive at both ends, as the hub's are
            dm = re.search(r"beginposition:\[(\S+) TO (\S+)\]", text, re.IGNORECASE)
            if dm:

                def when(v: str, default: dt.datetime) -> dt.datetime:
                    v = v.strip('"')
                    if v in ("*", "NOW"):
                        return default
                    return dt.datetime.fromisoformat(v.replace("Z", "+00:00"))

                lo = when(dm[1], dt.datetime.min.replace(tzinfo=dt.UTC))
                hi = when(dm[2], dt.datetime.max.replace(tzinfo=dt.UTC))
                found = [p for p in found if lo <= _aware(p.date) <= hi]
            om = q.get("orderby", ["beginposition asc"])[0].split()
            if om and om[0] == "beginposition":
                found.sort(key=lambda p: p.date, reverse=om[-1] == "desc")
            start, rows = int(q.get("start", ["0"])[0]), int(q.get("rows", ["100"])[0])
            page = [self.entry(p) for p in found[start : start + rows]]
            feed: dict[str, Any] = {
                "opensearch:Query": {"startPage": "1", "searchTerms": text},
                "opensearch:totalResults": str(len(found)),
                "opensearch:startIndex": str(start),
                "opensearch:itemsPerPage": str(rows),
                "id": f"{self.hub_url}search?q={text}",
                "title": "Sentinels Scientific Data Hub search results for: " + text,
            }
            if len(page) == 1:
                feed["entry"] = page[0]  # DHuS gives one entry as an object, not a list
            elif page:
                feed["entry"] = page
            self.json(h, 200, {"feed": feed})
            return
        m = re.match(r"^/dhus/odata/v1/Products\('([0-9a-f-]{36})'\)(.*)$", path)
        p = self.products.get(m[1]) if m else None
        if m is None or p is None:
            self.json(
                h, 404, {"error": {"code": None, "message": {"lang": "en", "value": "Invalid key"}}}
            )
            return
        rest = m[2]
        if rest == "":
            self.json(h, 200, self.odata(p))
        elif rest == "/Attributes('Filename')/Value/$value":
            self.send(h, 200, (p.name + ".SAFE").encode(), "text/plain")
        elif rest == "/Online/$value":
            self.send(h, 200, b"true" if p.online else b"false", "text/plain")
        elif rest == "/$value":
            if not p.online:
                self.send(
                    h, 202, b"", "text/plain", {"cause-message": "The product has been requested"}
                )
                return
            zip_name = self.dispositions.get(p.id, f"{p.name}.zip")
            self.file(
                h, path, p.zip_bytes, {"Content-Disposition": f'inline; filename="{zip_name}"'}
            )
        else:
            nodes = re.findall(r"/Nodes\('([^']*)'\)", rest)
            tail = re.sub(r"(/Nodes\('[^']*'\))*", "", rest)
            inner = "/".join(nodes[1:])
            if not nodes or nodes[0] != p.name + ".SAFE" or inner not in p.files:
                self.json(
                    h,
                    404,
                    {"error": {"code": None, "message": {"lang": "en", "value": "Node not found"}}},
                )
            elif tail == "/$value":
                self.file(h, path, p.files[inner])
            else:
                self.json(
                    h,
                    200,
                    {
                        "d": {
                            "Id": nodes[-1],
                            "Name": nodes[-1],
                            "ContentLength": str(len(p.files[inner])),
                            "ChildrenNumber": "0",
                        }
                    },
                )
