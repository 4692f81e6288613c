"""Nothing from outside names a path: hostile product names, manifest hrefs and zip members
against the fake hubs of both backends, and malformed checksums and offline listings.

Every test here failed on the code before it: a product Name of ``../../../x_<real>`` was
written at that path, a manifest's backslashes and a zip's symbolic links went through, a
catalogue checksum of "abc" was blamed on the download, and a 422 "offline" from the Nodes
listing was a failure rather than offline.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

from generator.fetch.cli import main
from tests.fake_hubs import PASSWORD, USER, FakeCdse, FakeDhus, FakeProduct, _manifest, make_product

FAST = ["--attempts", "2", "--backoff", "0", "--quiet"]


@pytest.fixture(scope="module")
def real(tmp_path_factory: pytest.TempPathFactory) -> FakeProduct:
    rng = np.random.default_rng(3)
    dn = rng.integers(300, 3000, size=(3, 100, 100)).astype(np.uint16)
    return make_product(tmp_path_factory.mktemp("real"), dn, date="2023-06-15")


def hostile_names(real: str, root: Path) -> dict[str, str]:
    """Names a catalogue could answer with, each aiming outside --out (or valid as a prefix)."""
    return {
        "dotdot": f"../../../x_{real}",
        "absolute": str(root / "abs" / f"x_{real}"),
        "inner-dotdot": f"{real}/../../../../x",
        "backslash": f"..\\..\\x_{real}",
        "nul": f"{real}\x00x",
        "prefix": f"{real}_EXTRA",
    }


def outside(root: Path, out: Path) -> list[Path]:
    """Everything under ``root`` but ``out``, what it holds and the folders above it."""
    return [p for p in root.rglob("*") if not p.is_relative_to(out) and p not in out.parents]


def _cdse(products: list[FakeProduct], monkeypatch: pytest.MonkeyPatch) -> FakeCdse:
    h = FakeCdse(products)
    monkeypatch.setenv("CDSE_CATALOGUE_URL", h.catalogue_url)
    monkeypatch.setenv("CDSE_DOWNLOAD_URL", h.download_url)
    monkeypatch.setenv("CDSE_TOKEN_URL", h.token_url)
    monkeypatch.setenv("CDSE_USERNAME", USER)
    monkeypatch.setenv("CDSE_PASSWORD", PASSWORD)
    monkeypatch.setenv("NETRC", "/nonexistent")
    return h


def _dhus(products: list[FakeProduct], monkeypatch: pytest.MonkeyPatch) -> FakeDhus:
    h = FakeDhus(products)
    monkeypatch.setenv("DHUS_URL", h.hub_url)
    monkeypatch.setenv("DHUS_USER", USER)
    monkeypatch.setenv("DHUS_PASSWORD", PASSWORD)
    monkeypatch.setenv("NETRC", "/nonexistent")
    return h


@pytest.mark.parametrize("backend", ["cdse", "dhus"])
@pytest.mark.parametrize(
    "kind", ["dotdot", "absolute", "inner-dotdot", "backslash", "nul", "prefix"]
)
def test_a_hostile_product_name_is_skipped_and_nothing_is_written_outside_out(
    real: FakeProduct,
    backend: str,
    kind: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    root = tmp_path / "a" / "b" / "c"
    out = root / "out"
    name = hostile_names(real.name, tmp_path)[kind]
    bad = dataclasses.replace(real, name=name)
    hub = _cdse([bad], monkeypatch) if backend == "cdse" else _dhus([bad], monkeypatch)
    try:
        select = ["--id", bad.id] if backend == "cdse" else ["--tile", "32TPP", "--level", "L1C"]
        assert main(["search", "--backend", backend, *select, *FAST]) == 0
        got = capsys.readouterr()
        assert "skipped: " in got.err and repr(name)[:40] in got.err
        assert name not in got.out or not name  # never in the table
        for mode in ([], ["--whole"]):
            code = main(
                ["download", "--backend", backend, *select, "--out", str(out), *mode, *FAST]
            )
            err = capsys.readouterr().err
            assert code == 1, err
            assert "skipped: " in err and "not a Sentinel-2 product name" in err
            assert "1 skipped" in err or "no products match" in err
            assert outside(tmp_path, out) == [], outside(tmp_path, out)
            assert not [p for p in out.rglob("*") if p.is_file()]
    finally:
        hub.stop()


def test_the_hubs_refuse_a_hostile_name_even_when_handed_one(
    real: FakeProduct, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Below the command line too: each backend's download checks the name before any file."""
    from generator.fetch.cdse import CdseHub
    from generator.fetch.credentials import Credentials
    from generator.fetch.errors import UnsafeNameError
    from generator.fetch.products import Product

    product = Product(real.id, f"../../x_{real.name}", real.date, None, None, True)
    hub = _cdse([real], monkeypatch)
    try:
        client = CdseHub(
            Credentials(USER, PASSWORD, "test"),  # type: ignore[arg-type]
            catalogue_url=hub.catalogue_url,
            download_url=hub.download_url,
            token_url=hub.token_url,
            progress=False,
        )
        with pytest.raises(UnsafeNameError, match="not a Sentinel-2 product name"):
            client.download(product, tmp_path / "out", partial=True)
        client.close()
    finally:
        hub.stop()
    assert not (tmp_path / "out").exists() and not list(tmp_path.parent.glob("x_*"))


def _with_file(p: FakeProduct, path: str, data: bytes = b"x" * 100) -> FakeProduct:
    """The product with one more file in its manifest (and Nodes), at ``path``."""
    files = {k: v for k, v in p.files.items() if k != "manifest.safe"}
    files[path] = data
    files["manifest.safe"] = _manifest(files, sha3=False)
    return dataclasses.replace(p, files=files)


@pytest.mark.parametrize("backend", ["cdse", "dhus"])
@pytest.mark.parametrize(
    "href",
    [
        "../../../../evil.txt",
        "/tmp/evil-absolute.txt",
        "GRANULE/../../../evil.txt",
        "GRANULE\\..\\..\\evil.txt",
        "C:/evil.txt",
        "GRANULE//IMG_DATA/x_B02.jp2",
    ],
)
def test_a_manifest_href_outside_the_product_fails_it_in_one_line_writing_nothing(
    real: FakeProduct,
    backend: str,
    href: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad = _with_file(real, href)
    out = tmp_path / "d1" / "d2" / "out"
    hub = _cdse([bad], monkeypatch) if backend == "cdse" else _dhus([bad], monkeypatch)
    try:
        select = ["--id", bad.id] if backend == "cdse" else ["--tile", "32TPP", "--level", "L1C"]
        code = main(["download", "--backend", backend, *select, "--out", str(out), *FAST])
        err = capsys.readouterr().err
        assert code == 1, err
        failed = [line for line in err.splitlines() if line.startswith("failed: ")]
        assert len(failed) == 1 and "names a file outside the product" in failed[0], err
        assert repr(href)[1:20] in failed[0]  # as the manifest gives it, quoted
        assert outside(tmp_path, out) == []
        assert not Path("/tmp/evil-absolute.txt").exists()
        # nothing kept, not even the hostile manifest: a rerun asks again
        assert not [p for p in out.rglob("*") if p.is_file()], list(out.rglob("*"))
    finally:
        hub.stop()


def test_dhus_a_hostile_product_folder_or_zip_name_is_refused(
    real: FakeProduct,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The DHuS hub names the product's folder (its OData Name) and the zip (Content-Disposition)
    apart from the search's title: each is checked where it is used."""
    hub = _dhus([real], monkeypatch)
    out = tmp_path / "x" / "out"
    select = ["--tile", "32TPP", "--level", "L1C"]
    try:
        hub.odata_names[real.id] = f"../../../evil_{real.name}"
        assert main(["download", "--backend", "dhus", *select, "--out", str(out), *FAST]) == 1
        err = capsys.readouterr().err
        assert "names the product's folder" in err and "nothing written" in err
        hub.odata_names.clear()
        hub.dispositions[real.id] = f"../../../evil_{real.name}.zip"
        assert (
            main(["download", "--backend", "dhus", *select, "--out", str(out), "--whole", *FAST])
            == 1
        )
        err = capsys.readouterr().err
        assert "names the zip of" in err and "nothing written" in err
        assert outside(tmp_path, out) == []
        assert not [p for p in out.rglob("*") if p.is_file()]
        hub.dispositions.clear()  # the same product, named as it should be, downloads
        assert (
            main(["download", "--backend", "dhus", *select, "--out", str(out), "--whole", *FAST])
            == 0
        )
        assert (out / f"{real.name}.zip").is_file()
    finally:
        hub.stop()


# -- zip members (sentinel-fetch prepare) ---------------------------------------------------


def _zip_with(p: FakeProduct, tmp: Path, member: zipfile.ZipInfo, data: bytes) -> Path:
    path = tmp / f"{p.name}.zip"
    path.write_bytes(p.zip_bytes)
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr(member, data)
    return path


@pytest.mark.parametrize(
    "member",
    [
        "{safe}/../../../../evil_B02.jp2",
        "../../evil.txt",
        "/tmp/evil-member.txt",
        "{safe}/GRANULE\\..\\..\\evil_B02.jp2",
        "{safe}/GRANULE/x/QI_DATA/link.gml@symlink",  # a real SAFE holds no link
    ],
)
def test_prepare_refuses_a_zip_member_outside_the_product_or_a_link(
    real: FakeProduct, member: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from generator.fetch.errors import FetchError
    from generator.fetch.prepare import prepare

    name = member.replace("{safe}", f"{real.name}.SAFE").removesuffix("@symlink")
    info = zipfile.ZipInfo(name)
    data = b"evil"
    if member.endswith("@symlink"):
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        data = b"/etc/passwd"
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    product = _zip_with(real, downloads, info, data)
    tiles = tmp_path / "t1" / "tiles"
    with pytest.raises(FetchError) as e:
        prepare([product], tiles, "r")
    assert "could not be prepared" in str(e.value)
    assert "outside the product" in str(e.value) or "symbolic link" in str(e.value)
    assert not Path("/tmp/evil-member.txt").exists()
    assert [p for p in tmp_path.rglob("*") if "evil" in p.name] == []
    assert not tiles.exists() or not [p for p in tiles.rglob("*") if p.is_file()]


def test_prepare_refuses_a_safe_folder_whose_band_is_a_link_outside(
    real: FakeProduct, tmp_path: Path
) -> None:
    from generator.fetch.errors import FetchError
    from generator.fetch.prepare import prepare

    with zipfile.ZipFile(io.BytesIO(real.zip_bytes)) as zf:
        zf.extractall(tmp_path / "downloads")
    safe = tmp_path / "downloads" / f"{real.name}.SAFE"
    band = next(safe.rglob("*_B02.jp2"))
    secret = tmp_path / "secret.jp2"
    secret.write_bytes(band.read_bytes())
    band.unlink()
    band.symlink_to(secret)
    with pytest.raises(FetchError, match="is a link"):
        prepare([safe], tmp_path / "tiles", "r")
    assert not [p for p in (tmp_path / "tiles").rglob("*") if p.is_file()]


def test_inner_paths_are_checked_and_resolved(tmp_path: Path) -> None:
    from generator.fetch.errors import UnsafeNameError
    from generator.fetch.safe import inner_path, inside

    assert inner_path("./GRANULE/a/IMG_DATA/b_B02.jp2", "m") == "GRANULE/a/IMG_DATA/b_B02.jp2"
    for bad in ("", "/x", "../x", "a/../../x", "a\\b", "a\x00b", "C:x", "a//b", "a/./b", "."):
        with pytest.raises(UnsafeNameError, match="outside the product"):
            inner_path(bad, "m")
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "link").symlink_to(tmp_path)
    with pytest.raises(UnsafeNameError, match="resolves outside"):
        inside(tmp_path / "p", "link/x", "m")
    assert inside(tmp_path / "p", "a/b", "m") == tmp_path / "p" / "a" / "b"


# -- checksums and offline --------------------------------------------------------------------


def test_a_malformed_catalogue_checksum_is_called_malformed_not_a_damaged_file(
    real: FakeProduct,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    hub = _cdse([real], monkeypatch)
    try:
        for value, algorithm in (("abc", "MD5"), ("z" * 32, "MD5"), ("0" * 63, "BLAKE3")):
            hub.checksums[real.id] = [{"Algorithm": algorithm, "Value": value}]
            code = main(["download", "--id", real.id, "--out", str(tmp_path), "--whole", *FAST])
            err = capsys.readouterr().err
            assert code == 1
            assert f"the catalogue's {algorithm} checksum {value!r} is malformed" in err, err
            assert "did not match" not in err and "damaged file" not in err
            assert not list(tmp_path.rglob("*.zip*"))
            assert not [r for r in hub.download.requests if r[1].endswith("/$value")]
    finally:
        hub.stop()


@pytest.mark.parametrize("backend", ["cdse", "dhus"])
def test_a_malformed_digest_in_the_manifest_names_the_manifest(
    real: FakeProduct,
    backend: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    band = next(k for k in real.files if k.endswith("_B02.jp2"))
    good = hashlib.md5(real.files[band]).hexdigest()
    manifest = real.files["manifest.safe"].replace(good.encode(), b"not-hex-" + b"q" * 24)
    bad = dataclasses.replace(real, files={**real.files, "manifest.safe": manifest})
    hub = _cdse([bad], monkeypatch) if backend == "cdse" else _dhus([bad], monkeypatch)
    try:
        select = ["--id", bad.id] if backend == "cdse" else ["--tile", "32TPP", "--level", "L1C"]
        code = main(["download", "--backend", backend, *select, "--out", str(tmp_path), *FAST])
        err = capsys.readouterr().err
        assert code == 1
        assert "manifest.safe's MD5 checksum 'not-hex-" in err and "is malformed" in err, err
        assert "did not match" not in err
        assert not (tmp_path / f"{bad.name}.SAFE").exists()
    finally:
        hub.stop()


def test_an_offline_answer_to_the_file_listing_is_offline(
    real: FakeProduct,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    hub = _cdse([real], monkeypatch)
    try:
        hub.offline_on_listing.add(real.id)
        assert main(["download", "--id", real.id, "--out", str(tmp_path), *FAST]) == 3
        err = capsys.readouterr().err
        assert "offline: " in err and "says the product is offline (HTTP 422" in err
        assert "0 downloaded, 1 offline, 0 failed" in err and "listing its files failed" not in err
    finally:
        hub.stop()
