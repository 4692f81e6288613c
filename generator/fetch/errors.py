"""What can go wrong while fetching; every message names the input and what to do."""

from __future__ import annotations


class FetchError(Exception):
    """A search, download or preparation that cannot go on."""


class AuthError(FetchError):
    """The hub refused the credentials (never part of the message)."""


class OfflineError(FetchError):
    """The product is archived (not online); it cannot be downloaded now."""


class VerifyError(FetchError):
    """A file kept failing its size or checksum; nothing was kept."""


class ChecksumError(VerifyError):
    """A download kept failing its checksum; nothing was kept."""


class NoNodesError(FetchError):
    """The hub does not serve single files of this product: download the whole zip."""


class UsageError(FetchError):
    """A bad command line (a flag, date, tile or query): exit status 2."""


class UnsafeNameError(FetchError):
    """A name or path from a hub (a product name, a manifest's href, a zip member) that is not
    what it must be, or that would lie outside its folder: the product is skipped, nothing
    is written."""


class MalformedChecksumError(FetchError):
    """A checksum that is not one (wrong length, not hex): the hub's record, not the bytes."""
