"""sentinel-fetch against fake hubs on 127.0.0.1 (see tests/fake_hubs.py for their formats)."""

from __future__ import annotations

import hashlib
import json
import logging
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import unquote_plus

import numpy as np
import pytest

from generator.fetch.cli import main
from generator.fetch.transfer import Trust, open_stream
from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.tiles import load_manifest, region_from_tiles
from protocols import Camera, Pose, Split
from tests.fake_hubs import (
    PASSWORD,
    USER,
    FakeCdse,
    FakeDhus,
    FakeProduct,
    FakeServer,
    make_product,
)

FAST = ["--attempts", "3", "--backoff", "0", "--quiet"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def products(tmp_path_factory: pytest.TempPathFactory) -> list[FakeProduct]:
    rng = np.random.default_rng(7)
    rows, cols = np.mgrid[0:100, 0:100]
    base = np.stack([500 + 20 * cols, 800 + 15 * rows, 1200 + 10 * (rows + cols)])
    dn = (base + rng.integers(0, 50, size=base.shape)).astype(np.uint16)
    tmp = tmp_path_factory.mktemp("products")
    return [
        make_product(tmp, dn, date="2023-06-15", cloud=12.5),
        make_product(tmp, dn[:, ::-1].copy(), date="2023-12-15", cloud=3.0, sha3=True),
    ]


@pytest.fixture
def hub(products: list[FakeProduct], monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeCdse]:
    for p in products:
        p.online = True
    h = FakeCdse(products)
    for var, url in (
        ("CDSE_CATALOGUE_URL", h.catalogue_url),
        ("CDSE_DOWNLOAD_URL", h.download_url),
        ("CDSE_TOKEN_URL", h.token_url),
    ):
        monkeypatch.setenv(var, url)
    monkeypatch.setenv("CDSE_USERNAME", USER)
    monkeypatch.setenv("CDSE_PASSWORD", PASSWORD)
    monkeypatch.setenv("NETRC", "/nonexistent")
    yield h
    h.stop()


@pytest.fixture
def dhus(products: list[FakeProduct], monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeDhus]:
    for p in products:
        p.online = True
    h = FakeDhus(products)
    monkeypatch.setenv("DHUS_URL", h.hub_url)
    monkeypatch.setenv("DHUS_USER", USER)
    monkeypatch.setenv("DHUS_PASSWORD", PASSWORD)
    monkeypatch.setenv("NETRC", "/nonexistent")
    yield h
    h.stop()


def value_requests(server: FakeServer, suffix: str) -> list[dict[str, str]]:
    return [
        hdr for method, path, hdr in server.requests if method == "GET" and path.endswith(suffix)
    ]


def leftovers(folder: Path) -> list[Path]:
    return [
        p
        for p in folder.rglob("*")
        if p.name.endswith((".part", ".incomplete")) or p.name == ".partial"
    ]


# -- search ----------------------------------------------------------------------------------


def test_search_pages_through_the_catalogue_and_prints_the_table(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    geo = tmp_path / "matches.geojson"
    args = ["search", "--tile", "32TPP", "--level", "L1C", "--footprints", str(geo), *FAST]
    assert main(args) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["name", "date", "cloud", "%", "size", "online"]
    # newest first, both pages (the fake serves one product per page, linked by @odata.nextLink)
    assert products[1].name in lines[2] and products[0].name in lines[3]
    assert "3.0" in lines[2] and "12.5" in lines[3] and lines[2].rstrip().endswith("yes")
    assert "2 product(s)" in out
    listed = [
        path for _, path, _ in hub.catalogue.requests if path.startswith("/odata/v1/Products")
    ]
    assert len(listed) == 2 and "%24skip=1" in listed[1]
    doc = json.loads(geo.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 2
    assert doc["features"][0]["geometry"]["type"] == "Polygon"
    assert not hub.grants  # searching needs no account
    assert main(["search", "--tile", "32TPP", "--level", "L1C", "--order", "cloud", *FAST]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert products[1].name in rows[2]  # least cloudy first


def test_no_results_and_bad_queries_are_clear(
    hub: FakeCdse, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["search", "--tile", "18TXR", "--level", "L1C", *FAST]) == 0
    assert "no products match" in capsys.readouterr().err
    assert main(["search", "--region", "montreal", "--max-cloud", "0", *FAST]) == 0
    assert main(["search", "--tile", "XYZ", *FAST]) == 2
    assert "'XYZ' is not an MGRS tile id" in capsys.readouterr().err
    assert main(["search", *FAST]) == 2
    assert "say what to find" in capsys.readouterr().err
    assert main(["search", "--tile", "32TPP", "--start", "2023-07-01", "--end", "2023-06-01"]) == 2
    assert "ends (2023-06-01) before it starts" in capsys.readouterr().err
    assert main(["search", "--bbox", "12", "45", "11", "46"]) == 2
    assert "WEST SOUTH EAST NORTH" in capsys.readouterr().err


def test_search_by_date_and_cloud_and_id(
    hub: FakeCdse, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["search", "--tile", "32TPP", "--level", "L1C", *FAST]
    assert main([*common, "--start", "2023-06-15", "--end", "2023-06-15"]) == 0
    out = capsys.readouterr().out
    assert products[0].name in out and products[1].name not in out
    assert main([*common, "--max-cloud", "5"]) == 0
    out = capsys.readouterr().out
    assert products[1].name in out and products[0].name not in out
    assert main(["search", "--id", products[0].id, *FAST]) == 0
    assert products[0].name in capsys.readouterr().out


def test_a_server_error_recovers_after_a_retry(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    hub.catalogue.faults.errors["/odata/v1/Products"] = 1
    hub.download.faults.errors["/$value"] = 2
    args = ["download", "--id", products[0].id, "--whole", "--out", str(tmp_path), *FAST]
    assert main(args) == 0
    assert (tmp_path / f"{products[0].name}.zip").read_bytes() == products[0].zip_bytes
    assert len(value_requests(hub.download, "/$value")) == 3


# -- downloads -------------------------------------------------------------------------------


def test_partial_download_fetches_only_what_the_generator_needs_each_verified(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    p = products[1]  # its manifest uses SHA3-256
    assert main(["download", "--id", p.id, "--out", str(tmp_path), *FAST]) == 0
    safe = tmp_path / f"{p.name}.SAFE"
    got = sorted(f.relative_to(safe).as_posix() for f in safe.rglob("*") if f.is_file())
    assert got == sorted(f for f in p.files if "QI_DATA" not in f)
    for rel in got:
        assert (safe / rel).read_bytes() == p.files[rel]
    assert not value_requests(hub.download, f"Products({p.id})/$value")  # never the whole zip
    assert not leftovers(tmp_path)
    assert hub.grants["password"] == 1  # one token for every file


def test_a_corrupted_file_is_downloaded_again(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    p = products[0]
    hub.download.faults.corrupt["_B03.jp2)/$value"] = 1
    assert main(["download", "--id", p.id, "--out", str(tmp_path), *FAST]) == 0
    band = next((tmp_path / f"{p.name}.SAFE").rglob("*_B03.jp2"))
    assert band.read_bytes() == next(v for k, v in p.files.items() if k.endswith("_B03.jp2"))
    assert len(value_requests(hub.download, "_B03.jp2)/$value")) == 2


def test_checksum_mismatch_retries_then_fails_leaving_nothing(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = products[0]
    hub.download.faults.corrupt["/$value"] = 3
    assert main(["download", "--id", p.id, "--whole", "--out", str(tmp_path), *FAST]) == 1
    err = capsys.readouterr().err
    assert "BLAKE3 checksum did not match the catalogue's in 3 attempt(s)" in err
    assert "nothing was kept" in err and "1 failed" in err
    assert list(tmp_path.iterdir()) == []  # neither the zip nor a .part


def test_resume_after_the_server_drops_the_connection_mid_file(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    p = products[0]
    half = len(p.zip_bytes) // 2
    hub.download.faults.drop_after["/$value"] = half
    assert main(["download", "--id", p.id, "--whole", "--out", str(tmp_path), *FAST]) == 0
    assert (tmp_path / f"{p.name}.zip").read_bytes() == p.zip_bytes
    first, second = value_requests(hub.download, "/$value")
    assert "Range" not in first and second["Range"] == f"bytes={half}-"
    assert not leftovers(tmp_path)


def test_an_interrupted_download_resumes_on_the_next_run(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    p = products[0]
    part = tmp_path / ".partial" / f"{p.name}.zip.part"
    part.parent.mkdir()
    part.write_bytes(p.zip_bytes[:1000])  # what a killed run leaves: never the final name
    assert main(["download", "--id", p.id, "--whole", "--out", str(tmp_path), *FAST]) == 0
    assert value_requests(hub.download, "/$value")[0]["Range"] == "bytes=1000-"
    assert (tmp_path / f"{p.name}.zip").read_bytes() == p.zip_bytes and not part.exists()
    assert not leftovers(tmp_path)  # .partial/ goes once empty
    # a .part where earlier releases kept it (beside the zip) resumes too
    older = tmp_path / "older" / f"{p.name}.zip.part"
    older.parent.mkdir()
    older.write_bytes(p.zip_bytes[:2000])
    assert main(["download", "--id", p.id, "--whole", "--out", str(older.parent), *FAST]) == 0
    assert value_requests(hub.download, "/$value")[-1]["Range"] == "bytes=2000-"
    assert not leftovers(older.parent)


def test_expired_tokens_are_refreshed(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    hub.expires_in = 30  # the client renews 30 s early: every request needs a fresh token
    assert main(["download", "--id", products[0].id, "--out", str(tmp_path), *FAST]) == 0
    assert hub.grants["password"] == 1 and hub.grants["refresh_token"] >= 4


def test_wrong_credentials_are_a_clear_error_that_never_shows_them(
    hub: FakeCdse,
    products: list[FakeProduct],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("CDSE_PASSWORD", "not-" + PASSWORD)
    args = [
        "--log-level",
        "DEBUG",
        "download",
        "--id",
        products[0].id,
        "--out",
        str(tmp_path),
        *FAST,
    ]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "refused the user name or password from CDSE_USERNAME/CDSE_PASSWORD" in err
    assert "invalid_grant: Invalid user credentials" in err
    assert list(tmp_path.iterdir()) == []
    # and with the right ones, at debug level, neither the password nor a token shows anywhere
    monkeypatch.setenv("CDSE_PASSWORD", PASSWORD)
    assert main(args) == 0
    seen = capsys.readouterr()
    text = seen.out + seen.err + caplog.text
    assert PASSWORD not in text and "acc-" not in text and "ref-" not in text


def test_credentials_from_netrc(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("CDSE_USERNAME")
    monkeypatch.delenv("CDSE_PASSWORD")
    rc = tmp_path / "netrc"
    rc.write_text(f"machine 127.0.0.1 login {USER} password {PASSWORD}\n")
    rc.chmod(0o600)
    out = tmp_path / "out"
    assert (
        main(["download", "--id", products[0].id, "--out", str(out), "--netrc", str(rc), *FAST])
        == 0
    )
    assert (out / f"{products[0].name}.SAFE").is_dir()
    assert (
        main(
            [
                "download",
                "--id",
                products[0].id,
                "--out",
                str(out),
                "--netrc",
                str(tmp_path / "none"),
                *FAST,
            ]
        )
        == 1
    )


def test_offline_products_are_reported_as_such(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    products[0].online = False
    assert (
        main(
            [
                "download",
                "--id",
                products[0].id,
                "--id",
                products[1].id,
                "--out",
                str(tmp_path),
                *FAST,
            ]
        )
        == 3
    )
    err = capsys.readouterr().err
    assert f"offline: {products[0].name} is archived (Online: false)" in err
    assert "1 downloaded, 1 offline, 0 failed" in err


def test_without_single_file_access_the_whole_zip_is_fetched(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    hub.nodes_enabled = False
    assert main(["download", "--id", products[0].id, "--out", str(tmp_path), *FAST]) == 0
    assert (tmp_path / f"{products[0].name}.zip").read_bytes() == products[0].zip_bytes


def test_concurrency_is_bounded_by_the_archive_limit(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["download", "--id", products[0].id, "--out", str(tmp_path), "--concurrency", "8", *FAST]
    searches = len(hub.catalogue.requests)
    assert main(args) == 2  # a usage error, refused before the search runs
    assert "allows 4 connections per user" in capsys.readouterr().err
    assert len(hub.catalogue.requests) == searches


def test_the_token_follows_redirects_only_to_trusted_origins() -> None:
    class Target(FakeServer):
        def handle(self, h):  # type: ignore[no-untyped-def]
            self.send(h, 200, b"data", "application/octet-stream")

    target = Target()

    class Redirect(FakeServer):
        def handle(self, h):  # type: ignore[no-untyped-def]
            self.send(h, 307, b"", "text/plain", {"Location": target.url + "/file"})

    start = Redirect()
    import httpx

    try:
        with httpx.Client() as client:
            for trusted in ([start.url, target.url], [start.url]):
                r = open_stream(
                    client,
                    start.url + "/x",
                    headers={},
                    auth=lambda: {"Authorization": "Bearer T"},
                    trust=Trust.of(trusted),
                )
                r.read()
                r.close()
                assert r.content == b"data"
            got = [hdr.get("Authorization") for _, _, hdr in target.requests]
            assert got == ["Bearer T", None]  # never sent to an origin nobody configured
        assert Trust.of(["https://download.dataspace.copernicus.eu/odata/v1"])(
            "https://zipper.dataspace.copernicus.eu/x"
        )
        assert not Trust.of(["https://download.dataspace.copernicus.eu"])("https://evil.example/x")
    finally:
        start.stop()
        target.stop()


# -- DHuS through sentinelsat -------------------------------------------------------------------


def test_dhus_search_and_partial_download_through_sentinelsat(
    dhus: FakeDhus, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["--backend", "dhus", *FAST]
    assert main(["search", "--tile", "32TPP", "--level", "L1C", *base]) == 0
    out = capsys.readouterr().out
    assert products[0].name in out and products[1].name in out and "yes" in out
    p = products[0]
    assert (
        main(["download", "--name", p.name, "--level", "L1C", "--out", str(tmp_path), *base]) == 0
    )
    safe = tmp_path / f"{p.name}.SAFE"
    got = sorted(f.relative_to(safe).as_posix() for f in safe.rglob("*") if f.is_file())
    assert got == sorted(f for f in p.files if "QI_DATA" not in f)
    assert not leftovers(tmp_path)


def test_dhus_whole_download_resumes_and_verifies(
    dhus: FakeDhus, products: list[FakeProduct], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from generator.fetch.dhus import DhusHub

    monkeypatch.setattr(DhusHub, "chunk_size", 1 << 14)  # the fake product is 70 KB
    p = products[1]
    dhus.faults.drop_after[f"('{p.id}')/$value"] = 40_000
    dhus.faults.errors["/dhus/search"] = 1
    args = [
        "download",
        "--name",
        p.name,
        "--level",
        "L1C",
        "--whole",
        "--out",
        str(tmp_path),
        "--backend",
        "dhus",
        *FAST,
    ]
    assert main(args) == 0
    assert (tmp_path / f"{p.name}.zip").read_bytes() == p.zip_bytes
    ranges = [h.get("Range") for h in value_requests(dhus, f"('{p.id}')/$value")]
    assert "bytes=32768-" in ranges  # two whole chunks were kept
    assert not leftovers(tmp_path)


def test_dhus_errors_wrong_password_offline_and_the_official_archive(
    dhus: FakeDhus,
    products: list[FakeProduct],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    products[0].online = False
    args = [
        "download",
        "--name",
        products[0].name,
        "--level",
        "L1C",
        "--whole",
        "--out",
        str(tmp_path),
        "--backend",
        "dhus",
        *FAST,
    ]
    assert main(args) == 3  # only offline: ask again later
    assert "is archived (offline); the hub has started restoring it" in capsys.readouterr().err
    assert not (tmp_path / ".partial").exists()  # an offline product leaves no empty .partial/
    monkeypatch.setenv("DHUS_PASSWORD", "wrong")
    assert main(["search", "--tile", "32TPP", "--backend", "dhus", *FAST]) == 1
    err = capsys.readouterr().err
    assert (
        "refused the user name or password from DHUS_USER/DHUS_PASSWORD" in err
        and "wrong" not in err
    )
    for url in (
        "https://scihub.copernicus.eu/dhus",
        "https://catalogue.dataspace.copernicus.eu/odata/v1",
    ):
        assert main(["search", "--tile", "32TPP", "--backend", "dhus", "--hub-url", url]) == 1
        assert "Use --backend cdse" in capsys.readouterr().err


# -- prepare ------------------------------------------------------------------------------


def test_prepare_makes_a_region_the_generator_loads_and_renders(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    downloads = tmp_path / "downloads"
    # one partial SAFE folder, one whole zip: prepare takes both
    assert main(["download", "--id", products[0].id, "--out", str(downloads), *FAST]) == 0
    assert (
        main(["download", "--id", products[1].id, "--whole", "--out", str(downloads), *FAST]) == 0
    )
    (downloads / "S2X_broken.zip").write_bytes(b"not a zip")  # skipped, with a message
    tiles = tmp_path / "tiles"
    only_broken = tmp_path / "only-broken"
    only_broken.mkdir()
    (only_broken / "S2X_broken.zip").write_bytes(b"not a zip")
    assert main(["prepare", str(only_broken), "--tiles", str(tiles), "--region", "empty"]) == 1
    assert not (tiles / "empty").exists()  # a prepare that made nothing leaves no region folder
    capsys.readouterr()
    assert main(["prepare", str(downloads), "--tiles", str(tiles), "--region", "trento"]) == 1
    err = capsys.readouterr().err
    assert "1 product(s) could not be prepared" in err and "S2X_broken.zip" in err
    manifest, folder = load_manifest(tiles, "trento")
    by_id = {s.id: s for s in manifest.scenes}
    assert set(by_id) == {p.name for p in products}
    s0 = by_id[products[0].name]
    assert str(s0.date) == "2023-06-15" and s0.tile == "32TPP" and s0.level == "L1C"
    assert s0.cloud_cover == 12.5 and s0.processing_baseline == "05.09" and s0.offset == -1000
    extracted = folder / f"{products[1].name}.SAFE"
    assert not list(extracted.rglob("*QI_DATA*")) and (extracted / "manifest.safe").is_file()
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]
    region = region_from_tiles(tiles, "trento", cache=SceneCache(tmp_path / "cache"))
    assert {s.descriptor.split for s in region.scenes} == {Split.train, Split.test}
    scene = region.scenes[0]
    b = scene.descriptor.bounds
    pose = Pose(x=(b.left + b.right) / 2, y=(b.bottom + b.top) / 2, altitude=150.0, yaw=0.3)
    crop = Renderer(scene, RenderContext(Camera(width=32, height=32))).render(pose)
    assert crop.shape == (32, 32, 3) and crop.min() > 0 and crop.std() > 1
    # a second prepare merges: the manifest keeps both scenes once
    (downloads / "S2X_broken.zip").unlink()
    assert main(["prepare", str(downloads), "--tiles", str(tiles), "--region", "trento"]) == 0
    assert len(load_manifest(tiles, "trento")[0].scenes) == 2


def test_area_search_by_geojson_reaches_both_catalogues(
    hub: FakeCdse, dhus: FakeDhus, tmp_path: Path
) -> None:
    area = tmp_path / "area.geojson"
    ring = [[11.1, 45.1], [11.3, 45.1], [11.3, 45.3], [11.1, 45.3], [11.1, 45.1]]
    area.write_text(
        json.dumps(
            {
                "type": "Feature",
                "properties": {},
                "geometry": {"type": "Polygon", "coordinates": [ring]},
            }
        )
    )
    assert main(["search", "--geojson", str(area), "--level", "L1C", *FAST]) == 0
    from urllib.parse import unquote_plus

    sent = unquote_plus(hub.catalogue.requests[0][1])
    assert "OData.CSC.Intersects(area=geography'SRID=4326;POLYGON((11.1000 45.1000" in sent
    assert (
        main(["search", "--geojson", str(area), "--level", "L1C", "--backend", "dhus", *FAST]) == 0
    )
    assert 'footprint:"Intersects(POLYGON((11.1000 45.1000' in unquote_plus(dhus.requests[0][1])
    (tmp_path / "bad.geojson").write_text("{}")
    assert main(["search", "--geojson", str(tmp_path / "bad.geojson"), *FAST]) == 2


# -- issue 16: the failures found against independent fakes, and the exit codes --------------


def test_order_takes_a_leading_minus_as_a_separate_word(
    hub: FakeCdse, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["search", "--tile", "32TPP", "--level", "L1C", *FAST]
    assert main([*common, "--order", "-date"]) == 0
    out = capsys.readouterr().out
    assert out.index(products[1].name) < out.index(products[0].name)  # newest first
    assert main([*common, "--order", "cloud"]) == 0
    out = capsys.readouterr().out
    assert out.index(products[1].name) < out.index(products[0].name)  # 3 % before 12.5 %
    assert main([*common, "--order", "-colour"]) == 2
    assert "give date, cloud or size" in capsys.readouterr().err


def test_max_cloud_is_exact_on_the_wire_and_checked_again(
    hub: FakeCdse, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    from generator.fetch.products import Query, within

    common = ["search", "--tile", "32TPP", "--level", "L1C", *FAST]
    assert main([*common, "--max-cloud", "12.49"]) == 0
    out = capsys.readouterr().out
    assert products[0].name not in out and products[1].name in out  # 12.5 > 12.49, not rounded
    sent = [path for _, path, _ in hub.catalogue.requests if "cloudCover" in unquote_plus(path)]
    assert "Value le 12.49)" in unquote_plus(sent[-1])
    # and a hub that rounds anyway is checked on this side
    from generator.fetch.cdse import parse_product

    p = parse_product(hub.entity(products[0]))
    assert within([p], Query(tiles=("32TPP",), max_cloud=12.49)) == []


def test_the_file_listing_is_retried_and_a_dying_token_refreshed(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    hub.download.faults.errors["/Nodes"] = 2  # two 503s from the download host only
    args = [
        "download",
        "--id",
        products[0].id,
        "--id",
        products[1].id,
        "--out",
        str(tmp_path),
        *FAST,
    ]
    assert main(args) == 0
    assert (tmp_path / f"{products[0].name}.SAFE").is_dir() and (
        tmp_path / f"{products[1].name}.SAFE"
    ).is_dir()
    hub.listing_401 = 1  # a token refused before its announced expiry: refreshed, retried
    out2 = tmp_path / "again"
    assert main([*args[: -len(FAST) - 2], "--out", str(out2), *FAST]) == 0
    hub.listing_401 = 10**6  # refused every time: that product fails, with a summary
    out3 = tmp_path / "third"
    assert main(["download", "--id", products[0].id, "--out", str(out3), *FAST]) == 1


def test_an_unreachable_download_host_is_one_clear_line(
    hub: FakeCdse,
    products: list[FakeProduct],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("CDSE_DOWNLOAD_URL", "http://127.0.0.1:9/odata/v1")
    assert main(["download", "--id", products[0].id, "--out", str(tmp_path), *FAST]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "cannot reach 127.0.0.1:9" in err and "--download-url" in err
    assert err.count(products[0].name) == 1  # the product's name once


def test_dhus_orders_before_it_limits_and_ends_at_the_end_of_the_day(
    dhus: FakeDhus, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["search", "--tile", "32TPP", "--level", "L1C", "--backend", "dhus", *FAST]
    assert main([*common, "--order=cloud", "--limit", "1"]) == 0
    out = capsys.readouterr().out
    assert products[1].name in out and products[0].name not in out  # the least cloudy overall
    # a product taken at midnight belongs to the day it starts, not to the --end before it
    m = _at_midnight(products[0])
    dhus.products[m.id] = m
    assert main([*common, "--end", "2023-06-15"]) == 0
    out = capsys.readouterr().out
    assert products[0].name in out and m.name not in out
    assert main([*common, "--end", "2023-06-16"]) == 0
    assert m.name in capsys.readouterr().out


def test_cdse_ends_at_the_end_of_the_day_too(
    hub: FakeCdse, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["search", "--tile", "32TPP", "--level", "L1C", *FAST]
    m = _at_midnight(products[0])
    hub.products[m.id] = m
    assert main([*common, "--end", "2023-06-15"]) == 0
    out = capsys.readouterr().out
    assert products[0].name in out and m.name not in out
    assert main([*common, "--end", "2023-06-16"]) == 0
    assert m.name in capsys.readouterr().out


def _at_midnight(p: FakeProduct) -> FakeProduct:
    """A copy of ``p`` taken at 2023-06-16T00:00:00.000, the first instant after the 15th."""
    import dataclasses
    import datetime as dt
    import uuid

    name = p.name.replace("20230615T101559", "20230616T000000")
    when = dt.datetime(2023, 6, 16, tzinfo=dt.UTC)
    return dataclasses.replace(p, name=name, date=when, id=str(uuid.uuid4()))


def test_log_level_after_the_subcommand(hub: FakeCdse, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["search", "--tile", "32TPP", "--log-level", "DEBUG", *FAST]) == 0
    assert main(["regions", "--log-level", "INFO"]) == 0


def test_a_corrupted_manifest_is_fetched_again_and_never_kept(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = products[0]
    hub.download.faults.corrupt["manifest.safe)/$value"] = 1  # one bad answer: fetched again
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "a"), *FAST]) == 0
    assert (tmp_path / "a" / f"{p.name}.SAFE" / "manifest.safe").read_bytes() == p.files[
        "manifest.safe"
    ]
    hub.download.faults.corrupt["manifest.safe)/$value"] = 100  # corruption that never stops
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "b"), *FAST]) == 1
    err = capsys.readouterr().err
    assert "none parsed (nothing was kept: a rerun starts afresh)" in err
    assert not list((tmp_path / "b").rglob("manifest.safe"))
    hub.download.faults.corrupt.clear()  # the hub heals: the rerun works without any clean-up
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "b"), *FAST]) == 0


def test_a_wrong_password_is_tried_once_for_the_whole_run(
    hub: FakeCdse,
    products: list[FakeProduct],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("CDSE_PASSWORD", "wrong")
    args = ["download", "--id", products[0].id, "--id", products[1].id, "--out", str(tmp_path)]
    assert main([*args, *FAST]) == 1
    assert hub.grants["password"] == 1  # one failed login, not one per product
    assert "wrong" not in capsys.readouterr().err


def test_a_name_whose_level_contradicts_level_is_explained(
    hub: FakeCdse, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["search", "--name", products[0].name, *FAST]) == 0  # an L1C name, --level L2A
    assert "is an L1C product, but --level is L2A" in capsys.readouterr().err


def test_progress_off_a_terminal_and_short_labels(
    hub: FakeCdse,
    products: list[FakeProduct],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import generator.fetch.cli as cli

    monkeypatch.setattr(cli, "PROGRESS_EVERY_S", 0.05)
    hub.download.faults.slow["/$value"] = 200_000.0
    args = [
        "download",
        "--id",
        products[0].id,
        "--out",
        str(tmp_path),
        "--attempts",
        "3",
        "--backoff",
        "0",
    ]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "sentinel-fetch: [0/1] 0 done, 0 offline, 0 failed;" in err  # every few seconds
    from generator.fetch.cdse import parse_product

    assert parse_product(hub.entity(products[0])).short == "T32TPP 2023-06-15"


def test_sigint_stops_the_transfers_at_once_and_keeps_them_resumable(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    hub.download.faults.slow["/$value"] = 20_000.0  # a product takes seconds at this rate
    env = {k: v for k, v in os.environ.items() if k.startswith(("CDSE_", "NETRC", "PATH", "HOME"))}
    cmd = [sys.executable, "-m", "generator.fetch.cli", "download", "--id", products[0].id,
           "--id", products[1].id, "--out", str(tmp_path), "--concurrency", "1", *FAST]  # fmt: skip
    proc = subprocess.Popen(
        cmd, env=env, stderr=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1]
    )

    def band_parts() -> list[Path]:
        # a band's transfer under way: the manifest and the metadata come first and, a few KB
        # each, are done (and renamed) within a poll or two, so their .part says nothing
        return [f for f in tmp_path.rglob("*.part") if ".jp2" in f.name]

    deadline = time.monotonic() + 60
    while not band_parts() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert band_parts(), "no band's transfer started"
    proc.send_signal(signal.SIGINT)
    t = time.monotonic()
    _, err = proc.communicate(timeout=30)
    assert time.monotonic() - t < 3.0  # within about a second, not after every queued product
    assert proc.returncode == 130, err
    assert "0 downloaded, 0 offline, 0 failed, 2 not started or stopped" in err
    assert "resume on the next run" in err
    assert list((tmp_path / ".partial").rglob("*.part"))  # kept, resumable


def test_sub_second_backoffs_are_shown_as_such(caplog: pytest.LogCaptureFixture) -> None:
    from generator.fetch.transfer import Retry

    with caplog.at_level(logging.WARNING, logger="hinted.fetch"):
        Retry(attempts=3, backoff_s=0.25, sleep=lambda _s: None).wait(0, "HTTP 503", "x")
    assert "retrying in 0.25 s (attempt 2 of 3)" in caplog.text


def test_dhus_downloads_retry_in_one_layer(
    dhus: FakeDhus, products: list[FakeProduct], tmp_path: Path
) -> None:
    dhus.faults.errors["/$value"] = 1000  # the download host fails every time
    args = ["download", "--id", products[0].id, "--whole", "--out", str(tmp_path),
            "--backend", "dhus", *FAST]  # fmt: skip
    assert main(args) == 1
    tries = [r for r in dhus.requests if r[0] == "GET" and r[1].endswith("/$value")]
    assert 1 <= len(tries) <= 3  # --attempts 3, not 3 x 3


def test_failure_messages_say_whose_checksum_and_what_was_kept(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = products[0]
    hub.download.faults.corrupt["B04.jp2)/$value"] = 100  # a band whose bytes are always wrong
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "a"), *FAST]) == 1
    err = capsys.readouterr().err
    assert "checksum did not match manifest.safe's" in err and "the catalogue's" not in err
    hub.download.faults.corrupt.clear()
    hub.download.faults.errors["/$value"] = 1000  # nothing ever arrives: no .part to keep
    assert main(["download", "--id", p.id, "--whole", "--out", str(tmp_path / "b"), *FAST]) == 1
    err = capsys.readouterr().err
    assert "gave up after 3 attempts" in err and "is kept" not in err


# -- concurrent and full-disk runs, and the last fault paths (issue 27) ------------------------


def _env() -> dict[str, str]:
    import os

    keep = ("CDSE_", "DHUS_", "NETRC", "PATH", "HOME")
    return {k: v for k, v in os.environ.items() if k.startswith(keep)}


def _run(args: list[str]) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "generator.fetch.cli", *args]
    return subprocess.Popen(
        cmd, env=_env(), stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT
    )


def _verified(folder: Path, p: FakeProduct) -> None:
    """Every file of ``p`` under ``folder`` is the hub's, byte for byte, and nothing is left
    half-written."""
    safe = folder / f"{p.name}.SAFE"
    got = sorted(f.relative_to(safe).as_posix() for f in safe.rglob("*") if f.is_file())
    assert got == sorted(f for f in p.files if "QI_DATA" not in f)
    for rel in got:
        assert (safe / rel).read_bytes() == p.files[rel], rel


def test_two_runs_into_one_folder_never_overwrite_a_verified_file(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path
) -> None:
    import time

    hub.download.faults.slow["/$value"] = 15_000.0  # seconds a product: the two runs meet
    ids = ["--id", products[0].id, "--id", products[1].id]
    for mode in ([], ["--whole"]):
        out = tmp_path / ("whole" if mode else "nodes")
        args = ["download", *ids, "--out", str(out), *mode, *FAST]
        first = _run(args)
        deadline = time.monotonic() + 60
        while not list(out.rglob("*.part")) and time.monotonic() < deadline:
            time.sleep(0.02)
        second = _run(args)  # while the first is writing
        results = [(p.wait(60), p.communicate()[1]) for p in (first, second)]
        for rc, err in results:
            assert rc == 0, err
            assert "Traceback" not in err
        for p in products:
            if mode:
                assert (out / f"{p.name}.zip").read_bytes() == p.zip_bytes
            else:
                _verified(out, p)
        assert not leftovers(out)
        # each product was fetched once: the second run waited for the first, then found it done
        assert any("another sentinel-fetch run is downloading it" in err for _, err in results)


def test_whole_zips_at_concurrency_4_share_the_staging_folder(
    hub: FakeCdse, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rng = np.random.default_rng(3)
    dn = rng.integers(100, 3000, (3, 100, 100)).astype(np.uint16)
    extra = [
        make_product(tmp_path / "build", dn, date=f"2023-0{m}-15", cloud=1.0) for m in (2, 3, 4, 5)
    ]
    hub.products.update({p.id: p for p in extra})
    # at full speed a product ends while another has asked for its zip but not yet opened
    # its .part: the old clean-up removed .partial/ then (FileNotFoundError)
    ids = [a for p in extra for a in ("--id", p.id)]
    out = tmp_path / "out"
    for _ in range(5):  # a race: a few runs
        assert (
            main(["download", *ids, "--whole", "--concurrency", "4", "--out", str(out), *FAST]) == 0
        )
        assert "4 downloaded, 0 offline, 0 failed" in capsys.readouterr().err
        for p in extra:
            assert (out / f"{p.name}.zip").read_bytes() == p.zip_bytes
        assert not leftovers(out)
        for p in extra:
            (out / f"{p.name}.zip").unlink()


@pytest.fixture
def small_disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A 64 KiB filesystem: a tmpfs where the tests run as root and may mount, else a folder
    whose writes fail with ENOSPC once 64 KiB are written (injected)."""
    import errno
    import os

    where = tmp_path / "disk"
    where.mkdir()
    if os.geteuid() == 0:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)], capture_output=True
        )
        if r.returncode == 0:
            try:
                yield where
            finally:
                subprocess.run(["umount", str(where)], check=False)
            return
    import generator.fetch.transfer as transfer

    real = transfer.open_in
    written = [0]

    class Full:
        def __init__(self, fh: Any) -> None:
            self.fh = fh

        def __enter__(self) -> Full:
            return self

        def __exit__(self, *a: object) -> None:
            self.fh.close()

        def write(self, data: bytes) -> int:
            if written[0] + len(data) > 64 * 1024:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            written[0] += len(data)
            return int(self.fh.write(data))

        def tell(self) -> int:
            return int(self.fh.tell())

    monkeypatch.setattr(transfer, "open_in", lambda path, mode: Full(real(path, mode)))
    yield where


def test_a_full_disk_fails_the_product_with_one_line_and_a_summary(
    hub: FakeCdse, products: list[FakeProduct], small_disk: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ids = ["--id", products[0].id, "--id", products[1].id]  # 70 KB zips: neither fits
    assert (
        main(["download", *ids, "--whole", "--concurrency", "1", "--out", str(small_disk), *FAST])
        == 1
    )
    err = capsys.readouterr().err
    assert "Traceback" not in err
    fails = [line for line in err.splitlines() if line.startswith("failed: ")]
    assert len(fails) == 2
    for p in products:  # one line each: the product, the file, the cause, the space
        (line,) = [f for f in fails if p.name in f]
        assert f"{p.name}.zip.part" in line and "No space left on device" in line
        assert "more, " in line and "free there): free some space and rerun" in line
    assert "0 downloaded, 0 offline, 2 failed" in err
    assert not [f for f in small_disk.rglob("*.zip")]  # nothing under a final name


@pytest.mark.parametrize("shape", ["file", "under-file", "read-only"])
def test_an_out_that_cannot_be_a_folder_is_a_usage_error_before_the_search(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, shape: str,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    import os

    afile = tmp_path / "afile"
    afile.write_text("x")
    out = {
        "file": afile,
        "under-file": afile / "sub" / "out",
        "read-only": tmp_path / "ro" / "out",
    }[shape]
    if shape == "read-only":
        ro = tmp_path / "ro"
        ro.mkdir()
        if os.geteuid() == 0:  # root writes through permissions: a read-only mount instead
            if subprocess.run(
                ["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)]
            ).returncode:
                pytest.skip("cannot mount a read-only filesystem here")
        else:
            ro.chmod(0o500)
    try:
        assert main(["download", "--id", products[0].id, "--out", str(out), *FAST]) == 2
    finally:
        if shape == "read-only" and os.geteuid() == 0:
            subprocess.run(["umount", str(tmp_path / "ro")], check=False)
    err = capsys.readouterr().err
    assert f"--out {out}" in err and "Traceback" not in err
    assert {
        "file": "is a file",
        "under-file": f"is under {afile}, a file",
        "read-only": "cannot write there",
    }[shape] in err
    assert not hub.catalogue.requests  # refused before anything was searched


def _wrong_manifest(p: FakeProduct) -> bytes:
    """``p``'s manifest with B04's checksum changed: the same size, and it parses."""
    text = p.files["manifest.safe"].decode()
    band = next(k for k in p.files if k.endswith("_B04.jp2"))
    digest = hashlib.md5(p.files[band]).hexdigest()
    wrong = digest[:-1] + ("0" if digest[-1] != "0" else "1")
    assert digest in text
    return text.replace(digest, wrong).encode()


def test_a_wrong_manifest_of_the_right_size_is_fetched_again_and_never_promoted(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = products[0]  # an MD5 manifest
    wrong = _wrong_manifest(p)
    assert len(wrong) == len(p.files["manifest.safe"])
    # one wrong answer: B04 fails against it, the manifest is fetched again, and all is well
    hub.download.faults.replace["manifest.safe)/$value"] = [1, wrong]
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "a"), *FAST]) == 0
    _verified(tmp_path / "a", p)
    # a wrong manifest kept in .partial/ by an earlier run: the rerun recovers by itself
    staging = tmp_path / "b" / ".partial" / f"{p.name}.SAFE"
    staging.mkdir(parents=True)
    (staging / "manifest.safe").write_bytes(wrong)
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "b"), *FAST]) == 0
    _verified(tmp_path / "b", p)
    # a longer kept copy is refused by the listing's size before anything is fetched against it
    staging = tmp_path / "c" / ".partial" / f"{p.name}.SAFE"
    staging.mkdir(parents=True)
    (staging / "manifest.safe").write_bytes(p.files["manifest.safe"] + b"<!-- more -->")
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "c"), *FAST]) == 0
    _verified(tmp_path / "c", p)
    # a hub that always serves the wrong one: the product fails and nothing is promoted
    capsys.readouterr()
    hub.download.faults.replace["manifest.safe)/$value"] = [10**6, wrong]
    assert main(["download", "--id", p.id, "--out", str(tmp_path / "d"), *FAST]) == 1
    err = capsys.readouterr().err
    assert "B04.jp2: the MD5 checksum did not match manifest.safe's" in err
    assert not (tmp_path / "d" / f"{p.name}.SAFE").exists()


def test_dhus_ctrl_c_stops_at_the_next_chunk(
    dhus: FakeDhus, products: list[FakeProduct], tmp_path: Path
) -> None:
    import signal
    import time

    dhus.faults.slow["/$value"] = 20_000.0  # seconds per product at this rate
    for mode in ([], ["--whole"]):
        out = tmp_path / ("whole" if mode else "nodes")
        names = [a for p in products for a in ("--name", p.name)]
        proc = _run(
            [
                "download",
                *names,
                "--level",
                "L1C",
                "--out",
                str(out),
                "--backend",
                "dhus",
                *mode,
                *FAST,
            ]
        )
        deadline = time.monotonic() + 60
        while (
            not [*out.rglob("*.part"), *out.rglob("*.incomplete")] and time.monotonic() < deadline
        ):
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(signal.SIGINT)
        t = time.monotonic()
        _, err = proc.communicate(timeout=30)
        assert time.monotonic() - t < 3.0, err  # at the next chunk, not when transfers end
        assert proc.returncode == 130, err
        assert "0 downloaded" in err and "resume on the next run" in err
        assert "Traceback" not in err


def test_dhus_includes_the_last_millisecond_of_the_end_day(
    dhus: FakeDhus, products: list[FakeProduct], capsys: pytest.CaptureFixture[str]
) -> None:
    import dataclasses
    import datetime as dt
    import uuid

    late = dataclasses.replace(
        products[0],
        name=products[0].name.replace("20230615T101559", "20230615T235959"),
        date=dt.datetime(2023, 6, 15, 23, 59, 59, 999000, tzinfo=dt.UTC),
        id=str(uuid.uuid4()),
    )
    dhus.products[late.id] = late
    args = ["search", "--tile", "32TPP", "--level", "L1C", "--backend", "dhus", *FAST]
    assert main([*args, "--end", "2023-06-15"]) == 0
    assert late.name in capsys.readouterr().out
    assert main([*args, "--end", "2023-06-14"]) == 0
    assert late.name not in capsys.readouterr().out


def test_dhus_attempts_count_per_file(
    dhus: FakeDhus, products: list[FakeProduct], tmp_path: Path
) -> None:
    p = products[0]
    needed = [k for k in p.files if k.endswith((".jp2", ".xml")) and "QI_DATA" not in k]
    assert len(needed) >= 4
    for k in needed:  # each file's connection drops once, half-way
        dhus.faults.drop_after[f"Nodes('{k.rsplit('/', 1)[-1]}')/$value"] = len(p.files[k]) // 2
    args = ["download", "--name", p.name, "--level", "L1C", "--out", str(tmp_path),
            "--backend", "dhus", "--attempts", "2", "--backoff", "0", "--quiet"]  # fmt: skip
    assert main(args) == 0  # two tries per file are enough; per product they were not
    _verified(tmp_path, p)


def test_retry_after_is_honoured(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import time

    hub.catalogue.faults.retry_after_s = hub.download.faults.retry_after_s = 1
    hub.catalogue.faults.throttle["/odata/v1/Products"] = 1
    hub.download.faults.throttle["/$value"] = 1
    t = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="hinted.fetch"):
        args = ["download", "--tile", "32TPP", "--level", "L1C", "--limit", "1", "--whole"]
        assert main([*args, "--out", str(tmp_path), *FAST]) == 0  # --backoff 0: its own is 0 s
    assert time.monotonic() - t >= 2.0  # the server's two seconds
    assert caplog.text.count("Retry-After 1 s; retrying in 1 s") == 2


@pytest.mark.parametrize(
    "flag",
    [["--max-cloud", "nan"], ["--max-cloud", "-5"], ["--max-cloud", "101"], ["--attempts", "0"],
     ["--backoff", "-1"], ["--limit", "0"], ["--concurrency", "0"], ["--attempts", "inf"]],
)  # fmt: skip
def test_values_that_make_no_sense_are_usage_errors(
    hub: FakeCdse, tmp_path: Path, flag: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["download", "--tile", "32TPP", "--out", str(tmp_path), *flag])
    assert e.value.code == 2
    assert f"argument {flag[0]}" in capsys.readouterr().err
    assert not hub.catalogue.requests


def test_a_download_service_that_says_offline_is_offline(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    hub.offline_on_download.add(products[0].id)  # the catalogue still says Online: true
    for mode in ([], ["--whole"]):
        assert main(["download", "--id", products[0].id, "--out", str(tmp_path), *mode, *FAST]) == 3
        err = capsys.readouterr().err
        assert "offline: " in err and "says the product is offline (HTTP 422" in err
        assert "0 downloaded, 1 offline, 0 failed" in err


def test_sizes_name_their_source_and_labels_keep_the_extension(
    hub: FakeCdse, products: list[FakeProduct], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from generator.fetch.transfer import short_label

    p = products[0]
    band = next(k for k in p.files if k.endswith("_B04.jp2"))
    hub.download.faults.replace["B04.jp2)/$value"] = [100, p.files[band] + b"extra"]
    assert main(["download", "--id", p.id, "--out", str(tmp_path), *FAST]) == 1
    err = capsys.readouterr().err
    assert f"bytes, manifest.safe says {len(p.files[band])}" in err and "catalogue" not in err
    label = "T32TPP 2023-06-15 T32TPP_20230615T101559_B04_10m.jp2"  # an L2A band's progress bar
    cut = short_label(label)
    assert len(label) > 48 and len(cut) == 48
    assert cut.endswith("_B04_10m.jp2") and cut.startswith("T32TPP 2023")
    assert short_label(label[:48]) == label[:48]


def test_open_in_survives_its_folder_made_and_removed_by_another_run_mid_mkdir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The race CI met at --concurrency 4: mkdir finds .partial/ made by another thread
    (EEXIST), which then removes it as empty before mkdir checks it is a folder, so pathlib
    raises FileExistsError; open_in makes the folder again."""
    import os

    from generator.fetch.transfer import open_in

    real = os.mkdir
    raced = []

    def mkdir(path: object, mode: int = 0o777) -> None:
        if not raced:  # another run made it, then removed it, between two steps of ours
            raced.append(path)
            raise FileExistsError(17, "File exists", str(path))
        real(path, mode)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "mkdir", mkdir)
    with open_in(tmp_path / "out" / ".partial" / "x.part", "ab") as fh:
        fh.write(b"x")
    assert raced and (tmp_path / "out" / ".partial" / "x.part").read_bytes() == b"x"
    (tmp_path / "file").write_text("")  # a file where the folder goes is not retried away
    with pytest.raises(FileExistsError):
        open_in(tmp_path / "file" / "x.part", "ab")
