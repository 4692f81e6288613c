"""Resumable, verified, retried, atomic HTTP downloads (httpx).

A file is written as ``NAME.part`` beside its destination and renamed into place
only once complete and verified, so an interrupted or failed download never
leaves a file that looks complete; a rerun resumes the ``.part`` with an HTTP
range request (and starts over if the server ignores the range). Network errors
and 5xx answers are retried with exponential backoff, resuming where the bytes
stopped; a checksum mismatch deletes the bytes and downloads again, up to the
attempt limit, then fails with nothing left in place.

httpx's own transport retries cover only failed connections, not a 5xx or a body
cut off halfway, hence the loop here. Redirects are followed by hand: httpx (rightly)
drops the ``Authorization`` header when a redirect leaves the origin, and the
Copernicus Data Space redirects downloads to other hosts of its own domain; the
bearer token is sent again only to trusted origins (those configured, and hosts
under the download host's own domain).
"""

from __future__ import annotations

import datetime as dt
import email.utils
import errno
import hashlib
import logging
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urljoin, urlsplit

import httpx
from tqdm import tqdm

from generator.fetch.errors import (
    AuthError,
    ChecksumError,
    FetchError,
    MalformedChecksumError,
    OfflineError,
    VerifyError,
)

log = logging.getLogger("hinted.fetch")
CHUNK = 1 << 20
# strongest first: the one used when a catalogue publishes several
ALGORITHMS = ("BLAKE3", "SHA3-256", "MD5")
HEX_DIGITS = {"BLAKE3": 64, "SHA3-256": 64, "MD5": 32}  # BLAKE3's default 32-byte output


class _Hasher(Protocol):
    def update(self, data: bytes, /) -> Any: ...

    def hexdigest(self) -> str: ...


def hasher(algorithm: str) -> _Hasher:
    a = algorithm.upper()
    if a == "MD5":
        return hashlib.md5(usedforsecurity=False)
    if a in ("SHA3-256", "SHA3_256"):
        return hashlib.sha3_256()
    if a == "BLAKE3":
        from blake3 import blake3

        return blake3()
    raise FetchError(f"unknown checksum algorithm {algorithm!r} (known: {', '.join(ALGORITHMS)})")


def pick_checksum(
    checksums: Mapping[str, str], source: str = "the catalogue's", label: str = "a file"
) -> tuple[str, str] | None:
    """The strongest known (algorithm, hex digest) of a catalogue's checksums, or
    ``MalformedChecksumError`` when that digest is not one (its length or its digits): a
    record the hub damaged, which a download checked against it would blame on the bytes."""
    norm = {k.upper().replace("_", "-"): v for k, v in checksums.items() if v}
    for a in ALGORITHMS:
        if a in norm:
            digest = norm[a].strip().lower()
            if not re.fullmatch(rf"[0-9a-f]{{{HEX_DIGITS[a]}}}", digest):
                from generator.fetch.products import shown

                raise MalformedChecksumError(
                    f"{label}: {source} {a} checksum {shown(norm[a], 80)} is malformed (an {a} "
                    f"is {HEX_DIGITS[a]} hex digits), so the file cannot be verified; nothing "
                    "was downloaded. The hub's record is damaged: try again later or another hub"
                )
            return a, digest
    return None


def file_digest(path: Path, algorithm: str) -> str:
    h = hasher(algorithm)
    with path.open("rb") as fh:
        while chunk := fh.read(CHUNK):
            h.update(chunk)
    return h.hexdigest().lower()


def matches(
    path: Path, size: int | None, checksums: Mapping[str, str], source: str = "the manifest's"
) -> bool:
    """Whether the file at ``path`` has this size and the strongest of these checksums."""
    want = pick_checksum(checksums, source, path.name)
    if size is not None and path.stat().st_size != size:
        return False
    return want is None or file_digest(path, want[0]) == want[1]


def origin(url: str) -> tuple[str, str, int]:
    u = urlsplit(url)
    port = u.port or (443 if u.scheme == "https" else 80)
    return (u.scheme, (u.hostname or "").lower(), port)


@dataclass
class Trust:
    """Where a bearer token may go: configured origins, and https hosts under their domains."""

    origins: set[tuple[str, str, int]] = field(default_factory=set)
    suffixes: set[str] = field(default_factory=set)

    @classmethod
    def of(cls, urls: Iterable[str]) -> Trust:
        t = cls()
        for url in urls:
            o = origin(url)
            t.origins.add(o)
            labels = o[1].split(".")
            if o[0] == "https" and len(labels) >= 3 and not o[1].replace(".", "").isdigit():
                t.suffixes.add("." + ".".join(labels[1:]))
        return t

    def __call__(self, url: str) -> bool:
        o = origin(url)
        return o in self.origins or (
            o[0] == "https" and any(o[1].endswith(s) for s in self.suffixes)
        )


@dataclass
class Retry:
    attempts: int = 5
    backoff_s: float = 2.0  # doubled after each failure
    max_backoff_s: float = 60.0
    sleep: Callable[[float], None] = time.sleep

    def wait(self, attempt: int, why: str, what: str, after: float | None = None) -> None:
        """Sleep before attempt ``attempt + 2``: the backoff, or the server's ``Retry-After``
        (``after`` seconds) where it asks for longer, up to ``max_backoff_s``."""
        delay = min(self.max_backoff_s, max(self.backoff_s * 2**attempt, after or 0.0))
        if after:
            why = f"{why}, Retry-After {after:g} s"
        log.warning(
            "%s: %s; retrying in %s s (attempt %d of %d)",
            what,
            why,
            f"{delay:.0f}" if delay >= 1 else f"{delay:.2g}",
            attempt + 2,
            self.attempts,
        )
        self.sleep(delay)


class Cancelled(FetchError):
    """The run was interrupted (SIGINT, SIGTERM); what was written stays resumable."""


class _Transient(Exception):
    """A failure worth retrying (network, 5xx, 429); the message says which, and ``after``
    the server's Retry-After, if it gave one."""

    def __init__(self, message: str, after: float | None = None) -> None:
        super().__init__(message)
        self.after = after


def retry_after(r: Any) -> float | None:
    """A 429 or 503 answer's ``Retry-After`` in seconds (delta-seconds or an HTTP date), from
    an httpx or a requests response."""
    value = r.headers.get("retry-after", "").strip()
    if not value:
        return None
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        return None
    return max(0.0, (when - dt.datetime.now(dt.UTC)).total_seconds())


def short_label(label: str, width: int = 48) -> str:
    """A progress label that fits ``width``: cut in the middle, so the file's end (its band
    and extension) stays."""
    if len(label) <= width:
        return label
    tail = width * 2 // 3
    return label[: width - tail - 1] + "…" + label[-tail:]


def disk_error(e: OSError, path: Path, label: str, needed: int | None = None) -> FetchError:
    """A filesystem error as one line: the file, the cause and, when the disk is full, the
    space the file still needs and what is free there."""
    why = e.strerror or str(e)
    more = ""
    if e.errno == errno.ENOSPC:
        try:
            free = shutil.disk_usage(next(p for p in (path, *path.parents) if p.exists())).free
        except (OSError, StopIteration):
            free = None
        from generator.fetch.products import human_size

        need = f"it needs {human_size(needed)} more, " if needed else ""
        more = f" ({need}{human_size(free)} free there): free some space and rerun to resume"
    return FetchError(f"{label}: cannot write {path}: {why}{more}")


def open_in(path: Path, mode: str) -> Any:
    """``path.open(mode)``, making its folder first; again if another thread or process
    removed that folder meanwhile (a product that ends removes an empty ``.partial/``):
    between the two, or inside ``mkdir`` itself, which raises FileExistsError when the
    folder it found existing is gone by the time it checks (CI met it at --concurrency 4)."""
    for _ in range(10):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return path.open(mode)
        except (FileNotFoundError, FileExistsError):
            if path.parent.exists() and not path.parent.is_dir():
                raise  # a file where the folder goes: no retry makes it a folder
            continue
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.open(mode)


def open_stream(
    client: httpx.Client,
    url: str,
    *,
    headers: Mapping[str, str],
    auth: Callable[[], dict[str, str]] | None,
    trust: Trust,
    max_redirects: int = 5,
) -> httpx.Response:
    """GET ``url`` as a stream, following redirects with the token only to trusted origins."""
    for _ in range(max_redirects + 1):
        h = dict(headers)
        if auth is not None and trust(url):
            h.update(auth())
        req = client.build_request("GET", url, headers=h)
        r = client.send(req, stream=True, follow_redirects=False)
        if r.is_redirect and "location" in r.headers:
            r.close()
            url = urljoin(url, r.headers["location"])
            continue
        return r
    raise FetchError(f"more than {max_redirects} redirects from {url}; the hub is misbehaving")


CANCEL = threading.Event()
"""Set on SIGINT or SIGTERM: every transfer stops at its next chunk, its ``.part`` kept."""
BYTES = [0]  # bytes written by every transfer of this process (the overall progress line)
_BYTES_LOCK = threading.Lock()


def download(
    client: httpx.Client,
    url: str,
    dest: Path,
    *,
    size: int | None = None,
    checksums: Mapping[str, str] | None = None,
    checksum_source: str = "the catalogue's",
    size_source: str = "the catalogue",
    auth: Callable[[], dict[str, str]] | None = None,
    refresh_auth: Callable[[], None] | None = None,
    trust: Trust | None = None,
    retry: Retry | None = None,
    progress: bool = True,
    label: str | None = None,
) -> Path:
    """Download ``url`` to ``dest``, resumably and verified; returns ``dest``."""
    retry = retry or Retry()
    trust = trust or Trust.of([url])
    label = label or dest.name
    want = pick_checksum(checksums or {}, checksum_source, label)
    part = dest.with_name(dest.name + ".part")
    if dest.exists():
        return dest  # only ever renamed into place once verified
    if CANCEL.is_set():
        raise Cancelled(f"{label}: interrupted before it started")
    bad_sums = 0
    refreshed = False
    for attempt in range(retry.attempts):
        try:
            _fetch(client, url, part, size, auth, trust, progress, label)
        except _Transient as e:
            if attempt + 1 == retry.attempts:
                kept = (
                    f" (the partial file {part} is kept: rerun to resume)" if part.exists() else ""
                )
                raise FetchError(
                    f"{label}: {e}; gave up after {retry.attempts} attempts{kept}"
                ) from None
            retry.wait(attempt, str(e), label, e.after)
            continue
        except OSError as e:  # the disk is full, read-only, gone: this file fails, said once
            have = part.stat().st_size if part.exists() else 0
            raise disk_error(e, part, label, None if size is None else size - have) from None
        except AuthError:
            if refresh_auth is None or refreshed:
                raise
            refreshed = True
            refresh_auth()  # an expired token: one fresh one, then the same request again
            continue
        got = part.stat().st_size
        if size is not None and got != size:
            part.unlink()
            if attempt + 1 == retry.attempts:
                raise VerifyError(f"{label}: got {got} bytes, {size_source} says {size}")
            retry.wait(attempt, f"got {got} bytes, {size_source} says {size}", label)
            continue
        if want is not None:
            algorithm, expected = want
            actual = file_digest(part, algorithm)
            if actual != expected:
                part.unlink()  # the bytes are wrong: resuming them would keep them wrong
                bad_sums += 1
                if attempt + 1 == retry.attempts:
                    raise ChecksumError(
                        f"{label}: the {algorithm} checksum did not match {checksum_source} in "
                        f"{bad_sums} attempt(s) (expected {expected}, got {actual}); nothing was kept. "
                        "The hub may be serving a damaged file: try again later or another hub"
                    )
                retry.wait(attempt, f"{algorithm} checksum mismatch", label)
                continue
        elif size is not None:
            log.info("%s: no checksum is published for it; checked the size only", label)
        else:
            log.info("%s: no checksum or size is published for it; nothing to check", label)
        try:
            os.replace(part, dest)
        except OSError as e:
            raise disk_error(e, dest, label) from None
        return dest
    raise FetchError(f"{label}: gave up after {retry.attempts} attempts")


def _fetch(
    client: httpx.Client,
    url: str,
    part: Path,
    size: int | None,
    auth: Callable[[], dict[str, str]] | None,
    trust: Trust,
    progress: bool,
    label: str,
) -> None:
    have = part.stat().st_size if part.exists() else 0
    if size is not None and have > size:
        part.unlink()
        have = 0
    if size is not None and have == size and size > 0:
        return  # complete from an earlier run: verify it
    headers = {"Range": f"bytes={have}-"} if have else {}
    try:
        r = open_stream(client, url, headers=headers, auth=auth, trust=trust)
    except httpx.TransportError as e:
        raise _Transient(f"{type(e).__name__}: {e}") from None
    try:
        if r.status_code == 416 and have:  # nothing past what we have
            return
        if r.status_code == 401:
            raise AuthError(f"{label}: the hub refused the access token (HTTP 401)")
        if r.status_code == 202:
            raise OfflineError(
                f"{label}: the hub accepted a retrieval request (HTTP 202): the product is "
                "archived and not online yet; rerun later"
            )
        if r.status_code >= 500 or r.status_code == 429:
            raise _Transient(
                f"HTTP {r.status_code} from {urlsplit(str(r.url)).hostname}", retry_after(r)
            )
        if r.status_code == 422 and "offline" in _reason(r).lower():
            # the download service's word, whatever the catalogue said a moment ago
            raise OfflineError(
                f"{label}: the download service says the product is offline (HTTP 422: "
                f"{_reason(r)}); it is archived: rerun once it is restored"
            )
        if r.status_code >= 400:
            raise FetchError(
                f"{label}: HTTP {r.status_code} from {r.url.copy_with(query=None)}: {_reason(r)}"
            )
        if r.status_code == 200 and have:
            log.info("%s: the server ignored the range request; starting over", label)
            have = 0
        total = size
        if total is None and "content-length" in r.headers:
            total = have + int(r.headers["content-length"])
        bar = tqdm(
            total=total,
            initial=have,
            unit="B",
            unit_scale=True,
            unit_divisor=1024,
            desc=short_label(label),
            disable=not progress,
            leave=False,
        )
        try:
            with open_in(part, "ab" if have else "wb") as fh:
                for chunk in r.iter_bytes():  # as it arrives: a drop keeps every byte so far
                    fh.write(chunk)
                    bar.update(len(chunk))
                    with _BYTES_LOCK:
                        BYTES[0] += len(chunk)
                    if CANCEL.is_set():  # a signal: stop here, the .part resumes next time
                        raise Cancelled(f"{label}: interrupted after {fh.tell()} bytes")
        except httpx.TransportError as e:  # a dropped connection mid-body: resume from here
            raise _Transient(f"{type(e).__name__} after {part.stat().st_size} bytes") from None
        finally:
            bar.close()
    finally:
        r.close()


def _reason(r: httpx.Response) -> str:
    try:
        r.read()
        text = r.text.strip()
    except httpx.HTTPError:
        return r.reason_phrase
    return (text[:300] or r.reason_phrase).replace("\n", " ")
