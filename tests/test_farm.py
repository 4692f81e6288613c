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
    # two tables: uninformed, then from a position fix with the fix as its own row
    assert out.count("mean pose (trivial)") == 2
    assert out.count("the position fix itself (no network)") == 1
    assert out.index("mean pose (trivial)") < out.index("the position fix itself")
    # the closing lines: the best model against the mean pose, against the fix, the viewer
    err = captured.err.strip().splitlines()
    best = [line for line in err if "best: " in line]
    assert len(best) == 2, err
    model = r"(posenet2|hinted_residual) at \d+\.\d\d x"
    assert re.fullmatch(
        rf"hinted-farm: best: {model} the mean pose's median lateral error "
        r"\([\d,]+ m against [\d,]+ m\)",
        best[0],
    ), best
    assert re.fullmatch(
        rf"hinted-farm: from the fix, best: {model} the fix's own median lateral error "
        r"\([\d,]+ m against [\d,]+ m\)",
        best[1],
    ), best
    assert "http://127.0.0.1:8000/viewer" in err[-1] and "--runs" in err[-1]
    assert err.index(best[1]) == len(err) - 2
    for model in ("hinted_residual", "posenet2"):
        assert (tmp_path / "farm" / model / "checkpoint.pt").exists()
    for run in ("eval", "eval-fix"):
        assert (tmp_path / "farm" / run / "results.json").exists()
        assert (tmp_path / "farm" / run / "footprints.png").stat().st_size > 10_000
    # the fix's row is the first hints the models were refined from: the same fixes for both
    # (up to each model's whitening's round trip)
    import json

    rows = {
        r["name"]: r
        for r in json.loads((tmp_path / "farm" / "eval-fix" / "results.json").read_text())
    }
    fix = rows["the position fix itself (no network)"]
    assert fix["mean_iterations"] == 0 and fix["median"]["altitude_m"] < 1e-6
    for name, r in rows.items():
        if name.startswith(("hinted_residual", "posenet2")):
            first = r["per_iteration"][0]
            assert first["lateral_m"] == pytest.approx(fix["median"]["lateral_m"], rel=1e-6)
            assert first["heading_deg"] == pytest.approx(fix["median"]["heading_deg"], rel=1e-6)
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
        assert [r["name"] for r in cfg["runs"]] == ["eval", "eval-fix"] and cfg["camera"][
            "width"
        ] == 32
        assert "<svg" in httpx.get(f"http://127.0.0.1:{view_port}/viewer").text
    finally:
        stop([proc])
