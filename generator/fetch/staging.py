"""Where a product is fetched before it appears: ``.partial/`` under ``--out``, one run at a
time per product, and a partial product only ever promoted whole and verified.

Both backends stage here: the CDSE client and the DHuS one fetch a product's needed files
(``safe.needed_objects``) against its ``manifest.safe``, and the folder is renamed into
place only once every file matches the manifest that goes with it.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from generator.fetch.errors import FetchError, UnsafeNameError, VerifyError
from generator.fetch.safe import MANIFEST, DataObject, inside, needed_objects, parse_manifest
from generator.fetch.transfer import CANCEL, Cancelled, Retry, matches, open_in

log = logging.getLogger("hinted.fetch")
PARTIAL = ".partial"  # under --out: every file being fetched, out of sight until verified


@contextlib.contextmanager
def product_lock(out: Path, name: str, poll_s: float = 0.5) -> Iterator[None]:
    """Hold ``out/.partial/NAME.lock`` while a product is fetched, so that two runs into one
    folder (a cron job and a retry by hand) never write one product's files at once: the
    second waits for the first, then finds the product done (or resumes what it left).

    An advisory ``flock``: the kernel drops it when its holder dies, so a killed run leaves
    no stale lock. The file is removed while held; a waiter that then gets the removed
    file's lock sees that its path now names another file (or none) and opens it again.
    While any product is in progress its lock file keeps ``.partial/`` from being removed
    as empty. ``CANCEL`` stops the wait.
    """
    path = out / PARTIAL / f"{name}.lock"
    said = False
    while True:
        fh = open_in(path, "a+b")
        try:
            while True:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if not said:
                        log.warning(
                            "%s: another sentinel-fetch run is downloading it into %s; waiting "
                            "for it (%s)",
                            name,
                            out,
                            path,
                        )
                        said = True
                    if CANCEL.wait(poll_s):
                        raise Cancelled(f"{name}: interrupted while another run held it") from None
            try:
                same = os.fstat(fh.fileno()).st_ino == os.stat(path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # its holder removed it as we waited: lock the one there now
                continue
            try:
                yield
            finally:
                path.unlink(missing_ok=True)  # still held: no one else can be in between
            return
        finally:
            fh.close()


def remove_empty_partial(out: Path) -> None:
    """Remove ``out/.partial/`` if nothing is left there to resume (nor any run at work)."""
    with contextlib.suppress(OSError):
        (out / PARTIAL).rmdir()


def stage_partial(
    name: str,
    staging: Path,
    manifest: Callable[[bool], list[DataObject]],
    fetch: Callable[[DataObject, Path], None],
) -> None:
    """Fetch a product's needed files into ``staging`` (its ``.SAFE`` folder under
    ``.partial/``), each verified against ``manifest.safe``.

    ``manifest(fresh)`` stages the manifest and parses it (``fresh``: fetched again, not the
    copy kept there); ``fetch(obj, path)`` downloads one file, verified by its size and
    checksum, and raises ``VerifyError`` when it never matched. A file that never matches
    may mean a wrong manifest (one kept from an earlier run, or a bad answer of the right
    size): the manifest is fetched once more, and if it differs, every file is checked
    against the new one. A file kept from an earlier run is verified again before it counts.
    """
    failed: tuple[VerifyError, bytes] | None = None  # the first try's error, its manifest
    for fresh in (False, True):
        objects = needed_objects(manifest(fresh), name)
        text = (staging / MANIFEST).read_bytes()
        if failed is not None and text == failed[1]:
            raise failed[0]  # the same manifest again: the file is wrong, not the manifest
        try:
            # every place first: a manifest naming one file outside fails before any is fetched
            paths = [inside(staging, obj.path, f"{name}: {MANIFEST}") for obj in objects]
            for obj, path in zip(objects, paths, strict=True):
                if path.exists() and not matches(path, obj.size, obj.checksums):
                    log.info(
                        "%s: the kept %s does not match %s; fetching it again",
                        name,
                        obj.path,
                        MANIFEST,
                    )
                    path.unlink()
                fetch(obj, path)
            return
        except VerifyError as e:
            if fresh:
                raise
            failed = (e, text)
            log.warning(
                "%s: %s; fetching %s again before giving up (the staged one may be wrong)",
                name,
                e,
                MANIFEST,
            )


def stage_manifest(
    name: str,
    path: Path,
    size: int | None,
    fresh: bool,
    fetch: Callable[[Path, int | None], None],
    retry: Retry,
) -> list[DataObject]:
    """``manifest.safe`` staged at ``path`` and parsed: verified by the ``size`` the hub
    lists for it (a copy kept from an earlier run too), and fetched again, a bounded number
    of times, when a kept or a fresh copy does not parse, so that one corrupted answer
    never sticks. ``fresh``: not the kept copy, whatever it is. ``fetch(path, size)``
    downloads it."""
    if path.exists() and (fresh or (size is not None and path.stat().st_size != size)):
        path.unlink()  # a kept copy the hub disowns: never trusted, never promoted
    why = ""
    for attempt in range(retry.attempts):
        fetch(path, size)
        try:
            return parse_manifest(path.read_bytes(), name)
        except UnsafeNameError:
            path.unlink(missing_ok=True)  # a hostile manifest: not kept, not fetched again
            raise
        except FetchError as e:
            why = str(e)
            path.unlink(missing_ok=True)  # never kept: the next run fetches it afresh
            if attempt + 1 < retry.attempts:
                retry.wait(attempt, f"{MANIFEST} does not parse", name)
    raise FetchError(
        f"{why}; fetched {retry.attempts} times, none parsed (nothing was kept: a rerun starts "
        "afresh); the hub may be serving a damaged manifest, try again later"
    )
