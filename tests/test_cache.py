import os
from pathlib import Path

import numpy as np
import pytest

import generator.scenes.regions
from generator.scenes.cache import SceneCache
from generator.scenes.convert import Conversion
from generator.scenes.regions import load_scene
from generator.scenes.sources import SceneSource


@pytest.fixture
def reads(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """Counts how often a source is actually read and converted."""
    calls: list[Path] = []
    real = generator.scenes.regions.read_on_grid

    def counting(resolved, grid):  # type: ignore[no-untyped-def]
        calls.append(resolved.path)
        return real(resolved, grid)

    monkeypatch.setattr(generator.scenes.regions, "read_on_grid", counting)
    return calls


def test_second_load_reuses_the_memory_mapped_entry(
    fake_tile: Path, cache: SceneCache, reads: list[Path], caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("INFO", logger="hinted.cache"):
        a = load_scene(SceneSource(fake_tile), cache=cache)
    # a first preparation says so, one line per scene: the progress of a first run
    assert "prepared scene fake (100 x 100 px" in caplog.text
    b = load_scene(SceneSource(fake_tile), cache=cache)
    assert len(reads) == 1 and a.path == b.path
    assert isinstance(b.levels[0], np.memmap) and isinstance(b.validity.any[0], np.memmap)
    assert np.array_equal(np.asarray(a.levels[0]), np.asarray(b.levels[0]))
    # a restart (a new cache object on the same folder) does not convert again
    load_scene(SceneSource(fake_tile), cache=SceneCache(cache.root))
    assert len(reads) == 1
    # nothing half-written is left beside the entry
    assert [p.name for p in (cache.root / "scenes").iterdir()] == [a.path.name]  # type: ignore[union-attr]


def test_other_conversion_or_changed_source_is_a_new_entry(
    fake_tile: Path, cache: SceneCache, reads: list[Path]
) -> None:
    a = load_scene(SceneSource(fake_tile), cache=cache)
    b = load_scene(SceneSource(fake_tile), conversion=Conversion(high=0.2), cache=cache)
    assert a.path != b.path and len(reads) == 2
    assert b.descriptor.conversion is not None and b.descriptor.conversion.high == 0.2
    st = fake_tile.stat()
    os.utime(fake_tile, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    c = load_scene(SceneSource(fake_tile), cache=cache)
    assert c.path not in (a.path, b.path) and len(reads) == 3


def test_damaged_entry_is_rebuilt(fake_tile: Path, cache: SceneCache, reads: list[Path]) -> None:
    a = load_scene(SceneSource(fake_tile), cache=cache)
    assert a.path is not None
    (a.path / "rgb_0.npy").write_bytes(b"junk")
    b = load_scene(SceneSource(fake_tile), cache=cache)
    assert len(reads) == 2 and np.asarray(b.levels[0]).shape == (100, 100, 3)


def test_failed_build_leaves_no_entry(tmp_path: Path, cache: SceneCache) -> None:
    from generator.errors import EmptySceneError
    from tests.conftest import write_tif

    path = write_tif(tmp_path / "empty.tif", np.zeros((3, 20, 20), np.uint16))
    with pytest.raises(EmptySceneError):
        load_scene(SceneSource(path), cache=cache)
    assert not (cache.root / "scenes").exists() or not any((cache.root / "scenes").iterdir())


def test_region_validity_is_cached_and_shared(
    tmp_path: Path, fake_dn: np.ndarray, cache: SceneCache
) -> None:
    from generator.scenes.regions import build_region
    from tests.conftest import write_tif

    a = fake_dn.copy()
    a[:, 10:20, 10:20] = 0
    p1 = write_tif(tmp_path / "d1.tif", a)
    p2 = write_tif(tmp_path / "d2.tif", fake_dn)
    sources = [SceneSource(p1, scene_id="a"), SceneSource(p2, scene_id="b")]
    first = build_region("r", sources, cache=cache)
    again = build_region("r", sources, cache=cache)
    assert isinstance(again.validity.frac[0], np.memmap)
    assert np.array_equal(np.asarray(first.validity.frac[0]), np.asarray(again.validity.frac[0]))
    assert again.validity.frac[0][15, 15] == 255 and again.validity.frac[0][50, 50] == 0
    assert len(list((cache.root / "regions").iterdir())) == 1


def test_processes_sharing_a_cache_build_each_entry_once(tmp_path: Path) -> None:
    """Replicas of a farm start together on one cache volume: one builds, the others wait and
    open its entry (the first start no longer builds the same region three times)."""
    import subprocess
    import sys

    code = f"""
import sys, time, numpy as np
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from generator.scenes.cache import SceneCache
from protocols import Bounds, SceneDescriptor

def build():
    with open({str(tmp_path / "builds.txt")!r}, "a") as fh:
        fh.write("built\\n")
    time.sleep(1.0)
    d = SceneDescriptor(id="s", crs="EPSG:32632", bounds=Bounds(left=0, bottom=0, right=640, top=640),
                        pixel_size=10, width=64, height=64)
    return d, np.full((64, 64, 3), 7, np.uint8), np.ones((64, 64), bool)

scene = SceneCache({str(tmp_path / "cache")!r}).get_or_build("k", build)
assert np.asarray(scene.levels[0])[0, 0, 0] == 7
"""
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(3)]
    assert [p.wait(120) for p in procs] == [0, 0, 0]
    assert (tmp_path / "builds.txt").read_text().count("built") == 1
