"""docker-compose.yml's services as local processes: train, preview, lose a replica, resume.

Without a Docker engine (tests/engine/ runs the file on a real one), the test reads
each service's command and environment from the file, interpolates them as compose
does (``${VAR:-default}``, ``$$``), and stands in for the container network: service
names and ``0.0.0.0`` become 127.0.0.1 with a port of each process's own, and the
volumes become temporary folders. Every wait is on an event (a log line, a file, a
port), never a sleep.
"""

from __future__ import annotations

import csv
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
# the images' console scripts, as modules of this checkout
SCRIPTS = {"hinted-generator": "generator.cli", "hinted-train": "orchestration.train_cli"}
# what a user's .env would set to make the farm small enough for two CPU cores
DOTENV = {
    "HINTED_TRAINER_BACKBONE": "small",
    "HINTED_WIDTH": "32",
    "HINTED_HEIGHT": "32",
    "HINTED_BATCH_SIZE": "8",
    "HINTED_SYNTHETIC_SIZE": "512",
    "HINTED_ALTITUDE": "300,400",
    "HINTED_TRAINER_STEPS": "1000000",
    "HINTED_TRAINER_EVAL_EVERY": "0",
    "HINTED_TRAINER_EVAL_COUNT": "16",
    "HINTED_TRAINER_CHECKPOINT_EVERY": "20",
    "HINTED_TRAINER_LOG_EVERY": "10",
    "HINTED_TRAINER_WHITENING_POSES": "200",
    "HINTED_TRAINER_REPLICA_TIMEOUT": "10",
    "HINTED_TRAINER_TIMEOUT": "300",
    "HINTED_LOG_INTERVAL_S": "2",
}
# a variable whose default holds no other: the innermost of nested ones
VAR = re.compile(r"\$\{(\w+)(?::?-([^${}]*))?\}")


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose interpolation: ${X}, ${X:-default} (unset or empty: default), a default that
    is itself a variable (${X:-${Y:-d}}, innermost first), $$ for $."""
    parts = value.split("$$")
    for i, part in enumerate(parts):
        while (done := VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), part)) != part:
            part = done
        parts[i] = part
    return "$".join(parts)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Farm:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
        self.ports = {
            "stream": free_port(),
            "reply-0": free_port(),
            "reply-1": free_port(),
            "health-0": free_port(),
            "health-1": free_port(),
            "preview": free_port(),
        }
        self.volumes = {"/tiles": tmp / "tiles", "/cache": tmp / "cache", "/runs": tmp / "runs"}
        for v in self.volumes.values():
            v.mkdir(exist_ok=True)  # an empty tiles folder: the built-in synthetic region
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}

    def localize(self, text: str, instance: int) -> str:
        """The container network and volumes, as this host's ports and folders."""
        p = self.ports
        text = text.replace("tcp://trainer:5555", f"tcp://127.0.0.1:{p['stream']}")
        text = text.replace("tcp://0.0.0.0:5555", f"tcp://127.0.0.1:{p['stream']}")
        text = text.replace("tcp://generator:5554", f"tcp://127.0.0.1:{p['reply-0']}")
        text = text.replace("tcp://0.0.0.0:5554", f"tcp://127.0.0.1:{p[f'reply-{instance}']}")
        for mount, local in self.volumes.items():
            if text == mount or text.startswith(mount + "/") or text.startswith("--out=" + mount):
                text = text.replace(mount, str(local), 1)
        return text

    def service(self, name: str, instance: int = 0) -> tuple[list[str], dict[str, str]]:
        svc = self.doc["services"][name]
        env = {**os.environ, **DOTENV}
        cmd = [self.localize(interpolate(a, env), instance) for a in svc["command"]]
        cmd = [sys.executable, "-m", SCRIPTS[cmd[0]], *cmd[1:]]
        for k, v in (svc.get("environment") or {}).items():
            env[k] = self.localize(interpolate(str(v), env), instance)
        if env.get("HINTED_PREVIEW_PORT") == "8000":  # each process its own port on one host
            env["HINTED_PREVIEW_PORT"] = str(
                self.ports["preview"] if name == "preview" else self.ports[f"health-{instance}"]
            )
        if env.get("HINTED_PREVIEW_HOST") == "0.0.0.0":
            env["HINTED_PREVIEW_HOST"] = "127.0.0.1"
        return cmd, env

    def start(self, name: str, instance: int = 0, tag: str | None = None) -> str:
        tag = tag or f"{name}-{instance}"
        cmd, env = self.service(name, instance)
        log = self.tmp / f"{tag}.log"
        self.logs[tag] = log
        with log.open("ab") as fh:
            self.procs[tag] = subprocess.Popen(
                cmd, env=env, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT
            )
        return tag

    def log(self, tag: str) -> str:
        return self.logs[tag].read_text(errors="replace")

    def wait_for(self, cond: Callable[[], bool], what: str, timeout: float = 240.0) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            for tag, p in self.procs.items():
                if p.poll() is not None and p.returncode not in (0, -9, -15):
                    raise AssertionError(f"{tag} exited with {p.returncode}:\n{self.log(tag)}")
            if time.monotonic() > deadline:
                tails = "\n".join(f"--- {t}\n{self.log(t)[-3000:]}" for t in self.logs)
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{tails}")
            time.sleep(0.2)

    def kill(self, tag: str) -> None:
        self.procs[tag].send_signal(signal.SIGKILL)
        self.procs[tag].wait(30)

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()


def steps(run: Path) -> int:
    log = run / "train_log.csv"
    if not log.exists():
        return 0
    with log.open() as fh:
        rows = list(csv.DictReader(fh))
    return max((int(r["step"]) for r in rows if r.get("step")), default=0)


def answers(url: str) -> bool:
    try:
        return httpx.get(url, timeout=5).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.mark.slow
def test_compose_services_as_processes_survive_a_lost_replica_and_a_killed_trainer(
    tmp_path: Path,
) -> None:
    farm = Farm(tmp_path)
    run = tmp_path / "runs" / "hinted_residual"
    try:
        # compose starts the generators first (the trainer depends on them): they wait for it
        g0, g1 = farm.start("generator", 0), farm.start("generator", 1)
        preview = farm.start("preview")
        farm.wait_for(lambda: "stream synthetic: replica" in farm.log(g1), "generator-1 to start")
        trainer = farm.start("trainer", tag="trainer")
        farm.wait_for(lambda: steps(run) >= 20, "20 training steps")
        assert farm.log(trainer).count("joined") == 2  # both replicas feed it

        health = f"http://127.0.0.1:{farm.ports['preview']}"
        farm.wait_for(lambda: answers(health + "/health"), "the preview")
        r = httpx.get(health + "/preview", params={"seed": 3}, timeout=30)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        stats = httpx.get(f"http://127.0.0.1:{farm.ports['health-0']}/health", timeout=10).json()
        assert "crops_sent" in str(stats)  # a replica's /health shows its stream

        # a replica dies: a warning, and training goes on with the other
        farm.kill(g1)
        farm.wait_for(
            lambda: "has sent nothing for" in farm.log(trainer), "the lost-replica warning"
        )
        assert "training goes on with 1 other replica(s)" in farm.log(trainer)
        assert "a generator disconnected from" in farm.log(trainer)
        after_loss = steps(run)
        farm.wait_for(lambda: steps(run) >= after_loss + 20, "training to go on")
        # a restarted replica (a new identity) rejoins
        farm.start("generator", 1, tag="generator-1-again")
        farm.wait_for(lambda: farm.log(trainer).count("joined") == 3, "the replica to rejoin")

        # the trainer is killed; restarted with the same command it resumes from its checkpoint
        farm.wait_for(lambda: (run / "checkpoint.pt").exists(), "a checkpoint")
        farm.kill(trainer)
        killed_at = steps(run)
        trainer2 = farm.start("trainer", tag="trainer-again")
        farm.wait_for(lambda: "resumed from" in farm.log(trainer2), "the resume")
        m = re.search(r"resumed from .* at step (\d+)", farm.log(trainer2))
        assert m is not None
        resumed = int(m.group(1))
        # checkpoints every 20 steps; a kill between a log row and its checkpoint loses 20
        assert 20 <= resumed <= killed_at and resumed >= killed_at - 20
        assert "fitting the whitening" not in farm.log(trainer2)
        farm.wait_for(lambda: steps(run) >= killed_at + 20, "the resumed run to train on")
        assert farm.procs[g0].poll() is None and farm.procs[preview].poll() is None
    finally:
        farm.stop_all()


def test_the_interpolation_is_compose_s() -> None:
    """The file's nested defaults (the kind's older variable) read as compose reads them."""
    kind = "${HINTED_TRAINER_KIND:-${HINTED_TRAINER_MODEL:-hinted_residual}}"
    assert interpolate(kind, {}) == "hinted_residual"
    assert interpolate(kind, {"HINTED_TRAINER_MODEL": "posenet2"}) == "posenet2"
    assert (
        interpolate(kind, {"HINTED_TRAINER_MODEL": "posenet2", "HINTED_TRAINER_KIND": "x"}) == "x"
    )
    assert interpolate("/runs/$${A:-b}/${A}", {"A": ""}) == "/runs/${A:-b}/"
