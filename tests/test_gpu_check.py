"""benchmarks/gpu_check.py --smoke: the prepared GPU run's whole path, on the CPU."""

import os
from pathlib import Path

import pytest


@pytest.mark.slow
def test_the_gpu_check_runs_its_whole_path_on_the_cpu(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from benchmarks.gpu_check import main

    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("HINTED_SYNTHETIC_SIZE", raising=False)
    monkeypatch.delenv("HINTED_ALTITUDE", raising=False)
    assert main(["--smoke", "--out", str(tmp_path / "out")]) == 0
    # the settings it gave its generators are not left to the rest of the process
    assert os.environ["HINTED_CACHE_DIR"] == str(tmp_path / "cache")
    assert "HINTED_SYNTHETIC_SIZE" not in os.environ and "HINTED_ALTITUDE" not in os.environ
    table = (tmp_path / "out" / "gpu_check.md").read_text()
    assert "smoke" in table
    for row in ("| 1. small, batch 8, 32 px, synthetic tensors |", "| 2. the same through the stream",
                "| 2b. the generators meanwhile | ", "| 2c. to feed 8 such GPUs at step 1's rate | ",
                "| 3. mean pose (trivial), no training |", "| 3. posenet2", "| 3. hinted_residual"):  # fmt: skip
        assert row in table, row
    assert (tmp_path / "out" / "farm" / "eval" / "results.json").is_file()
