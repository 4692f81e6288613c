"""docker compose on a real engine: the images build, the farm trains, scales, survives a killed
replica and a restarted trainer, speaks CURVE and refuses a foreign key, and `down -v` leaves
nothing behind.

Run by tests/engine/run.sh (which provides the engine, the bases and torch), not by the unit
tests: the marker `engine` is deselected by default. The tests run in file order on one farm.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROJECT = f"hinted-engine-{os.getpid()}"
pytestmark = pytest.mark.engine

# small settings: a 1024 px synthetic region (its cache builds in a second), 64 x 64 crops,
# the small CNN, frequent logs and checkpoints, no periodic evaluation
SMALL = {
    "HINTED_SYNTHETIC_SIZE": "1024",
    "HINTED_WIDTH": "64",
    "HINTED_HEIGHT": "64",
    "HINTED_BATCH_SIZE": "16",
    "HINTED_TRAINER_BACKBONE": "small",
    "HINTED_TRAINER_STEPS": "1000000",
    "HINTED_TRAINER_LOG_EVERY": "10",
    "HINTED_TRAINER_CHECKPOINT_EVERY": "20",
    "HINTED_TRAINER_EVAL_EVERY": "0",
    "HINTED_TRAINER_WHITENING_POSES": "500",
    "HINTED_TRAINER_REPLICA_TIMEOUT": "15",
}
STEP = re.compile(r"\] step (\d+)/\d+ loss=")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Farm:
    """One compose project on the engine, with the files it is run with."""

    def __init__(self, tmp: Path, project: str = PROJECT) -> None:
        self.tmp = tmp
        self.project = project
        self.port = free_port()
        self.env = {**os.environ, **SMALL, "PREVIEW_PORT": str(self.port)}
        self.files = ["docker-compose.yml"]

    def compose(self, *args: str, timeout: float = 600, check: bool = True) -> str:
        files = [a for f in self.files for a in ("-f", f)]
        cmd = ["docker", "compose", "-p", self.project, *files, *args]
        r = subprocess.run(
            cmd, cwd=ROOT, env=self.env, capture_output=True, text=True, timeout=timeout
        )
        if check and r.returncode != 0:
            raise AssertionError(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stdout}\n{r.stderr}")
        return r.stdout + r.stderr

    def logs(self, service: str) -> str:
        return self.compose("logs", "--no-color", "--no-log-prefix", service, timeout=60)

    def containers(self, service: str) -> list[str]:
        return self.compose("ps", "-q", service, timeout=60).split()

    def step(self) -> int:
        return max((int(m) for m in STEP.findall(self.logs("trainer"))), default=0)

    def wait_for(self, cond: Callable[[], bool], what: str, timeout: float = 240) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                tails = "\n".join(
                    f"--- {s}\n{self.logs(s)[-4000:]}" for s in ("trainer", "generator")
                )
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{tails}")
            time.sleep(2)

    def trains_on(self, what: str, steps: int = 30) -> None:
        """The trainer logs ``steps`` more steps (with their loss) from now."""
        start = self.step()
        self.wait_for(lambda: self.step() >= start + steps, f"{steps} more steps {what}")

    def leftovers(self) -> dict[str, list[str]]:
        label = f"label=com.docker.compose.project={self.project}"
        found = {}
        for kind, cmd in {
            "containers": ["ps", "-aq"],
            "networks": ["network", "ls", "-q"],
            "volumes": ["volume", "ls", "-q"],
        }.items():
            out = subprocess.run(
                ["docker", *cmd, "--filter", label], capture_output=True, text=True, timeout=60
            )
            found[kind] = out.stdout.split()
        return found


def get(url: str, timeout: float = 10) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except OSError:
        return 0, b""


@pytest.fixture(scope="module")
def farm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Farm]:
    if (
        shutil.which("docker") is None
        or subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode
    ):
        pytest.fail("no Docker engine answers: run tests/engine/run.sh, which starts one")
    f = Farm(tmp_path_factory.mktemp("engine"))
    yield f
    f.files = ["docker-compose.yml", "docker-compose.curve.yml"]
    f.compose("down", "-v", "--remove-orphans", "--timeout", "20", check=False)
    subprocess.run(["docker", "rm", "-f", f"{PROJECT}-foreign"], capture_output=True, timeout=60)


def test_the_gpu_override_reserves_a_gpu_in_the_resolved_config(farm: Farm) -> None:
    farm.files = ["docker-compose.yml", "docker-compose.gpu.yml"]
    try:
        config = json.loads(farm.compose("config", "--format", "json", timeout=60))
    finally:
        farm.files = ["docker-compose.yml"]
    devices = config["services"]["trainer"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    plain = json.loads(farm.compose("config", "--format", "json", timeout=60))
    assert "resources" not in (plain["services"]["trainer"].get("deploy") or {})


def test_the_images_build_without_wheels_in_them(farm: Farm) -> None:
    farm.compose("build", timeout=900)
    for image in ("hinted-networks/generator:latest", "hinted-networks/trainer:latest"):
        history = subprocess.run(
            ["docker", "history", "--no-trunc", "--format", "{{.CreatedBy}}", image],
            capture_output=True, text=True, timeout=60, check=True,
        ).stdout  # fmt: skip
        assert "/wheels" not in history, history  # the final stage copies one venv, nothing else
        r = subprocess.run(
            ["docker", "run", "--rm", image, "sh", "-c", "test ! -e /wheels && id -u"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0 and r.stdout.strip() == "1000", r.stdout + r.stderr
    # the generator image has no torch; the trainer's runs every trainer-side command
    r = subprocess.run(
        ["docker", "run", "--rm", "hinted-networks/generator:latest", "python", "-c", "import torch"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode != 0 and "torch" in r.stderr
    for script in ("hinted-train", "hinted-experiment", "hinted-eval", "hinted-locate"):
        r = subprocess.run(
            ["docker", "run", "--rm", "hinted-networks/trainer:latest", script, "--help"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0, (script, r.stdout, r.stderr)


def test_up_serves_the_preview_and_trains_with_two_replicas(farm: Farm) -> None:
    farm.compose("up", "-d", timeout=300)
    base = f"http://127.0.0.1:{farm.port}"
    farm.wait_for(lambda: get(base + "/health")[0] == 200, "the preview's /health")
    status, png = get(base + "/preview/random?seed=3")
    assert status == 200 and png.startswith(b"\x89PNG\r\n\x1a\n")
    farm.wait_for(lambda: "(2 sending)" in farm.logs("trainer"), "2 replicas to join")
    farm.trains_on("with 2 replicas")
    # healthy by the compose file's own checks, within its start periods
    farm.wait_for(
        lambda: all(
            "(healthy)" in farm.compose("ps", s, timeout=60) for s in ("generator", "preview")
        ),
        "the generators and the preview to report healthy",
    )


def test_scale_to_three_replicas(farm: Farm) -> None:
    farm.compose("up", "-d", "--no-recreate", "--scale", "generator=3", timeout=300)
    assert len(farm.containers("generator")) == 3
    farm.wait_for(lambda: "(3 sending)" in farm.logs("trainer"), "the third replica to join")
    farm.trains_on("with 3 replicas")


def test_a_killed_generator_leaves_training_going(farm: Farm) -> None:
    victim = farm.containers("generator")[0]
    joined = farm.logs("trainer").count(" joined (")
    subprocess.run(["docker", "kill", victim], check=True, capture_output=True, timeout=60)
    farm.trains_on("after a generator was killed")
    # the trainer names the lost replica (its connection closing, or its silence while the
    # trainer waits for data: HINTED_TRAINER_REPLICA_TIMEOUT, 15 s here) ...
    farm.wait_for(
        lambda: any(
            w in farm.logs("trainer") for w in ("a generator disconnected", "has sent nothing")
        ),
        "the trainer to warn about the killed replica",
        timeout=120,
    )
    # ... and, started again (a kill counts as a manual stop: no restart policy brings it back),
    # it joins as a new replica
    subprocess.run(["docker", "start", victim], check=True, capture_output=True, timeout=60)
    farm.wait_for(
        lambda: farm.logs("trainer").count(" joined (") > joined, "the killed replica to rejoin"
    )
    farm.trains_on("with the replica back")


def test_a_restarted_trainer_resumes_from_its_checkpoint(farm: Farm) -> None:
    before = farm.step()
    farm.compose("restart", "trainer", timeout=120)
    farm.wait_for(lambda: "resumed from" in farm.logs("trainer"), "the trainer to resume")
    m = re.search(r"resumed from (\S+) at step (\d+)", farm.logs("trainer"))
    assert m is not None and m.group(1).startswith("/runs/")
    # saved on SIGTERM at the step it had reached, not an older periodic checkpoint
    assert int(m.group(2)) >= before
    farm.trains_on("after the restart")


def test_curve_trains_and_refuses_a_foreign_key(farm: Farm) -> None:
    keys, foreign = farm.tmp / "keys", farm.tmp / "foreign"
    farm_cli = str(Path(sys.executable).parent / "hinted-farm")
    for d in (keys, foreign):
        subprocess.run([farm_cli, "keys", str(d)], check=True, capture_output=True, timeout=60)
    # a generator with its own key pair, not one the trainer knows, but the right trainer key
    shutil.rmtree(foreign / "generator" / "peers")
    shutil.copytree(keys / "generator" / "peers", foreign / "generator" / "peers")
    subprocess.run(["chown", "-R", "1000", str(keys), str(foreign)], check=True)

    farm.compose("down", "-v", "--timeout", "20", timeout=180)
    farm.env["HINTED_KEYS"] = str(keys)
    farm.files = ["docker-compose.yml", "docker-compose.curve.yml"]
    farm.compose("up", "-d", timeout=300)
    farm.wait_for(lambda: "(2 sending)" in farm.logs("trainer"), "2 CURVE replicas to join")
    farm.trains_on("over CURVE")

    network = f"{PROJECT}_default"
    env = [a for k, v in SMALL.items() if not k.startswith("HINTED_TRAINER_")
           for a in ("-e", f"{k}={v}")]  # fmt: skip
    subprocess.run(
        ["docker", "run", "-d", "--name", f"{PROJECT}-foreign", "--network", network,
         "-v", f"{foreign / 'generator'}:/keys:ro", "-e", "HINTED_CURVE_KEYS=/keys",
         "-e", "HINTED_STREAM_ADDRESS=tcp://trainer:5555", "-e", "HINTED_STREAM_BIND=false",
         *env, "hinted-networks/generator:latest", "hinted-generator", "run"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip

    def foreign_log() -> str:
        r = subprocess.run(
            ["docker", "logs", f"{PROJECT}-foreign"], capture_output=True, text=True, timeout=60
        )
        return r.stdout + r.stderr

    farm.wait_for(lambda: "refused this generator's key" in foreign_log(), "the refusal")
    assert "(3 sending)" not in farm.logs("trainer")
    farm.trains_on("beside the refused generator")
    subprocess.run(["docker", "rm", "-f", f"{PROJECT}-foreign"], capture_output=True, timeout=60)


def test_curve_across_hosts_through_published_ports_only(farm: Farm) -> None:
    """The README's replicas on other hosts: the trainer in one compose project, the
    generators in a second one on another Docker network, reaching each other only through
    ports published on the host (each side's other host is ``host-gateway``: the host's
    address as a container sees it), CURVE on both. It trains, and a foreign key is refused."""
    keys, foreign = farm.tmp / "keys", farm.tmp / "foreign"
    farm.compose("down", "-v", "--timeout", "20", timeout=180)  # the one-project farm
    stream, reply = free_port(), free_port()
    (farm.tmp / "trainer-host.yml").write_text(
        "services:\n"
        "  trainer:\n"
        f'    ports: ["{stream}:5555"]\n'
        '    extra_hosts: ["generators-host:host-gateway"]\n'
        f"    environment: {{HINTED_TRAINER_EVAL_ADDRESS: 'tcp://generators-host:{reply}'}}\n"
    )
    (farm.tmp / "generator-host.yml").write_text(
        "services:\n"
        "  generator:\n"
        "    deploy: {replicas: 1}\n"
        f'    ports: ["{reply}:5554"]\n'
        '    extra_hosts: ["trainer-host:host-gateway"]\n'
        f"    environment: {{HINTED_STREAM_ADDRESS: 'tcp://trainer-host:{stream}'}}\n"
    )
    hosts = {
        side: Farm(farm.tmp, f"{PROJECT}-{side}") for side in ("trainers", "generators")
    }  # fmt: skip
    for side, f in hosts.items():
        f.env["HINTED_KEYS"] = str(keys)
        f.files = ["docker-compose.yml", "docker-compose.curve.yml",
                   str(farm.tmp / ("trainer-host.yml" if side == "trainers" else "generator-host.yml"))]  # fmt: skip
    trainers, generators = hosts["trainers"], hosts["generators"]
    try:
        generators.compose("up", "-d", "generator", timeout=300)
        trainers.compose("up", "-d", "--no-deps", "trainer", timeout=300)
        networks = {
            side: subprocess.run(
                ["docker", "network", "ls", "-q", "--filter",
                 f"label=com.docker.compose.project={f.project}"],
                capture_output=True, text=True, timeout=60,
            ).stdout.split()
            for side, f in hosts.items()
        }  # fmt: skip
        assert networks["trainers"] and networks["generators"]
        assert not set(networks["trainers"]) & set(networks["generators"])
        trainers.wait_for(lambda: "(1 sending)" in trainers.logs("trainer"), "the replica to join")
        trainers.trains_on("across the two projects")
        subprocess.run(
            ["docker", "run", "-d", "--name", f"{PROJECT}-foreign", "--network",
             networks["generators"][0], "--add-host", "trainer-host:host-gateway",
             "-v", f"{foreign / 'generator'}:/keys:ro", "-e", "HINTED_CURVE_KEYS=/keys",
             "-e", f"HINTED_STREAM_ADDRESS=tcp://trainer-host:{stream}",
             "-e", "HINTED_STREAM_BIND=false",
             *[a for k, v in SMALL.items() if not k.startswith("HINTED_TRAINER_")
               for a in ("-e", f"{k}={v}")],
             "hinted-networks/generator:latest", "hinted-generator", "run"],
            check=True, capture_output=True, timeout=60,
        )  # fmt: skip

        def foreign_log() -> str:
            r = subprocess.run(["docker", "logs", f"{PROJECT}-foreign"], capture_output=True,
                               text=True, timeout=60)  # fmt: skip
            return r.stdout + r.stderr

        trainers.wait_for(lambda: "refused this generator's key" in foreign_log(), "the refusal")
        assert "(2 sending)" not in trainers.logs("trainer")
        trainers.trains_on("beside the refused generator")
    finally:
        subprocess.run(
            ["docker", "rm", "-f", f"{PROJECT}-foreign"], capture_output=True, timeout=60
        )
        for f in hosts.values():
            f.compose("down", "-v", "--timeout", "20", timeout=180, check=False)
    for f in hosts.values():
        assert f.leftovers() == {"containers": [], "networks": [], "volumes": []}


def test_down_leaves_no_container_network_or_volume(farm: Farm) -> None:
    farm.compose("down", "-v", "--timeout", "20", timeout=180)
    assert farm.leftovers() == {"containers": [], "networks": [], "volumes": []}
