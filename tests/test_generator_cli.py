"""Settings precedence and the hinted-generator command, in-process."""

from pathlib import Path

import pytest
import zmq

from generator.cli import main
from generator.settings import load_settings
from protocols import decode_batch
from protocols.settings import SettingsError


def test_settings_precedence_file_env_flags(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("batch_size: 16\naltitude: low\nseed: 3\nwidth: 128\n")
    s = load_settings(cfg)
    assert (s.batch_size, s.altitude, s.seed, s.width) == (16, (1000.0, 2000.0), 3, 128)
    monkeypatch.setenv("HINTED_BATCH_SIZE", "24")
    monkeypatch.setenv("HINTED_ALTITUDE", "3000,5000")
    s = load_settings(cfg)
    assert (s.batch_size, s.altitude, s.seed) == (24, (3000.0, 5000.0), 3)
    s = load_settings(cfg, batch_size="8", altitude=["wide"])
    assert (s.batch_size, s.altitude) == (8, (1000.0, 5000.0))


def test_bad_settings_are_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(SettingsError, match=r"^--altitude: .*altitude must be min and max metres"):
        load_settings(altitude="5000,1000")
    with pytest.raises(SettingsError, match=r"^--batch-size: .*valid integer.*'lots'"):
        load_settings(batch_size="lots")
    monkeypatch.setenv("HINTED_SEND_HWM", "0")
    with pytest.raises(SettingsError, match=r"^--send-hwm \(env HINTED_SEND_HWM\): .*greater than"):
        load_settings()
    with pytest.raises(SettingsError, match="no such file"):
        load_settings(tmp_path / "missing.yaml")


def test_run_streams_batches_to_a_bound_trainer(tmp_path: Path) -> None:
    ctx = zmq.Context.instance()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    try:
        args = [
            "run",
            "--synthetic-size", "512",
            "--cache-dir", str(tmp_path / "cache"),
            "--width", "32", "--height", "32",
            "--altitude", "300", "400",
            "--batch-size", "4",
            "--max-batches", "3",
            "--stream-address", f"tcp://127.0.0.1:{port}",
            "--reply-address", "tcp://127.0.0.1:*",
            "--replica-id", "test-replica",
            "--seed", "9",
        ]  # fmt: skip
        assert main(args) == 0
        got = []
        for _ in range(3):
            assert pull.poll(20_000)
            got.append(decode_batch(pull.recv_multipart(copy=False)))
        assert [b.header.sequence for b in got] == [0, 1, 2]
        assert {b.header.replica for b in got} == {"test-replica"} and got[
            0
        ].header.stream_seed == 9
        assert got[0].images.shape == (4, 32, 32, 3)
    finally:
        pull.close(0)


def test_commands_report_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenes", "--tiles", str(tmp_path), "--region", "nope"]) == 1
    assert "no region 'nope'" in capsys.readouterr().err
    assert main(["scenes", "--synthetic-size", "0"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("hinted-generator scenes: --synthetic-size: ") and len(err.splitlines()) == 1
    )
    assert "_Settings" not in err
    assert main(["run", "--curve-keys", str(tmp_path / "nokeys")]) == 1
    assert "nokeys does not exist; create keys with: hinted-farm keys" in capsys.readouterr().err
    small = [
        "--synthetic-size",
        "256",
        "--cache-dir",
        str(tmp_path / "c"),
        "--altitude",
        "300",
        "400",
    ]
    assert main(["serve", "--reply-address", "", *small]) == 1
    assert "serve needs --reply-address" in capsys.readouterr().err


def test_run_with_preview_reports_the_stream_in_health(tmp_path: Path) -> None:
    import socket
    import threading
    import time

    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        web_port = s.getsockname()[1]
    ctx = zmq.Context.instance()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    # a receiver that does not read yet holds the stream on back-pressure, so the
    # service is still up while /health is asked (98 kB batches, 16 kB buffers)
    pull.setsockopt(zmq.RCVHWM, 1)
    pull.setsockopt(zmq.RCVBUF, 16384)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    args = [
        "run", "--synthetic-size", "512", "--cache-dir", str(tmp_path / "cache"),
        "--width", "64", "--height", "64", "--altitude", "300", "400", "--batch-size", "8",
        "--send-hwm", "1", "--sndbuf", "16384",
        "--max-batches", "5", "--stream-address", f"tcp://127.0.0.1:{port}",
        "--reply-address", "tcp://127.0.0.1:*", "--serve-preview", "--preview-port", str(web_port),
    ]  # fmt: skip
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(main(args)), daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 60
        health: dict[str, object] = {}
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"http://127.0.0.1:{web_port}/health", timeout=2).json()
                if int(health.get("batches_sent", 0)) >= 1:  # type: ignore[call-overload]
                    break
            except httpx.HTTPError:
                pass  # not up yet
            time.sleep(0.1)
        assert health.get("status") == "ok" and int(health["batches_sent"]) >= 1  # type: ignore[call-overload]
        assert {"crops_per_s", "blocked_s", "rejected"} <= set(health)
        for _ in range(5):
            assert pull.poll(20_000)
            decode_batch(pull.recv_multipart(copy=False))
        t.join(30)
        assert rc == [0]
    finally:
        pull.close(0)


@pytest.mark.parametrize("command", ["run", "serve", "preview", "scenes", "regions"])
def test_each_command_has_its_own_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: hinted-generator {command}")
    assert "--tiles" in out and "env HINTED_TILES" in out
    # each lists its own settings only: the stream's are run's (and serve's, which takes run's)
    assert ("--batch-size" in out) == (command in ("run", "serve"))
