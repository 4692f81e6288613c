"""hinted-farm up, the Docker-free launcher, at a tiny budget."""

import re
from pathlib import Path

import pytest

from orchestration.farm import main


@pytest.mark.slow
def test_farm_trains_both_models_and_prints_the_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import socket

    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("HINTED_ALTITUDE", "300,400")
    monkeypatch.setenv("HINTED_SYNTHETIC_SIZE", "512")
    # two ports the OS says are free, held together so that they differ (the port after a
    # free one may be taken)
    with socket.socket() as a, socket.socket() as b:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        port, reply = a.getsockname()[1], b.getsockname()[1]
    args = [
            "up", "--generators", "1", "--minutes", "0.05", "--out", str(tmp_path / "farm"),
            "--size", "32", "--batch-size", "32", "--eval-count", "32",
            "--stream-address", f"tcp://127.0.0.1:{port}", "--eval-address", f"tcp://127.0.0.1:{reply}",
    ]  # fmt: skip
    monkeypatch.delenv("MAKELEVEL", raising=False)
    assert main(args) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "mean pose (trivial)" in out and "hinted_residual" in out and "posenet2" in out
    # the closing lines: the best model against the mean pose, the plot, the viewer's address
    closing = captured.err.strip().splitlines()[-2:]
    assert re.fullmatch(
        r"hinted-farm: best: (posenet2|hinted_residual) at \d+\.\d\d x the mean pose's median "
        r"lateral error \([\d,]+ m against [\d,]+ m\)",
        closing[0],
    ), closing
    assert "http://127.0.0.1:8000/viewer" in closing[1] and "--runs" in closing[1]
    for model in ("hinted_residual", "posenet2"):
        assert (tmp_path / "farm" / model / "checkpoint.pt").exists()
    assert (tmp_path / "farm" / "eval" / "results.json").exists()
    assert (tmp_path / "farm" / "eval" / "footprints.png").stat().st_size > 10_000
    # --view serves the viewer over the results: what it starts, checked here without blocking
    import time

    import httpx

    from orchestration.processes import spawn_viewer, stop

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        view_port = s.getsockname()[1]
    proc = spawn_viewer(tmp_path / "farm", view_port, ["--width=32", "--height=32"])
    try:
        deadline, cfg = time.monotonic() + 60, None
        while cfg is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                cfg = httpx.get(f"http://127.0.0.1:{view_port}/viewer/config", timeout=2).json()
            except httpx.HTTPError:
                time.sleep(0.3)
        assert cfg is not None, "the viewer did not answer"
        assert [r["name"] for r in cfg["runs"]] == ["eval"] and cfg["camera"]["width"] == 32
        assert "<svg" in httpx.get(f"http://127.0.0.1:{view_port}/viewer").text
    finally:
        stop([proc])
