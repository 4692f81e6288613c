"""Benchmark figures in one place: each benchmark writes benchmarks/results/NAME.json
(benchmarks/record.py) and the site renders it where benchmarks/README.md marks it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_a_record_is_written_whole_with_its_machine_and_a_quick_run_writes_none(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from benchmarks import record

    monkeypatch.setattr(record, "RESULTS", tmp_path / "results")
    monkeypatch.setattr("sys.argv", ["benchmarks/x_bench.py", "--rounds", "2"])
    rows = [["fast", 3352.4, 2923.0]]
    out = record.write("x_bench", {"ratio": 0.84}, [record.table("rates", ["a", "b", "c"], rows)])
    assert out == tmp_path / "results" / "x_bench.json"
    r = json.loads(out.read_text())
    assert r["command"] == "python benchmarks/x_bench.py --rounds 2"
    assert r["figures"] == {"ratio": 0.84} and r["tables"][0]["rows"] == rows
    assert {"cpu", "cores", "load_average_1min", "versions"} <= set(r["machine"])
    assert [p.name for p in (tmp_path / "results").iterdir()] == ["x_bench.json"]  # no temp
    monkeypatch.setenv(record.NO_RECORD, "1")
    assert record.write("y_bench", {}, []) is None
    assert not (tmp_path / "results" / "y_bench.json").exists()


def test_the_site_renders_a_benchmarks_figures_where_the_readme_marks_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import docs.hooks as hooks

    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "README.md").write_text("# B\n\n<!-- figures: x_bench -->\nafter\n")
    record = {
        "benchmark": "x_bench", "date": "2026-12-24 01:00 UTC", "command": "python x.py",
        "machine": {"cpu": "AMD EPYC", "cores": 2, "memory_gib": 23.4, "bfloat16": "none native",
                    "load_average_1min": 0.1, "platform": "Linux", "versions": {"numpy": "2"}},
        "figures": {"ladder_over_fast": {"median": 0.84, "min": 0.8, "max": 0.9}},
        "tables": [{"title": "rates", "columns": ["pipeline", "best"], "rows": [["fast", 3352.4]]}],
    }  # fmt: skip
    path = tmp_path / "benchmarks" / "results" / "x_bench.json"
    path.write_text(json.dumps(record))
    monkeypatch.setattr(hooks, "ROOT", tmp_path)
    page = hooks.benchmarks_page()
    assert "<!--" not in page and page.endswith("after\n")
    assert "python x.py" in page and "AMD EPYC, 2 cores" in page and "as it began: 0.1" in page
    assert "| fast | 3,352 |" in page and "median 0.84, min 0.8, max 0.9" in page
    path.unlink()
    with pytest.raises(FileNotFoundError, match=r"x_bench\.json: no figures; run benchmarks"):
        hooks.benchmarks_page()


def test_every_marked_benchmark_has_committed_figures() -> None:
    marked = re.findall(r"<!-- figures: ([\w-]+) -->", (ROOT / "benchmarks/README.md").read_text())
    assert set(marked) >= {"render_bench", "service_bench", "trainer_bench"}
    for name in marked:
        r = json.loads((ROOT / "benchmarks" / "results" / f"{name}.json").read_text())
        assert r["benchmark"] == name and r["tables"], name
        assert (ROOT / "benchmarks" / f"{name}.py").is_file(), name
