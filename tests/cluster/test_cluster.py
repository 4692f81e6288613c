"""hinted-farm slurm across hosts: the job it writes, submitted unchanged on a cluster of
containers (a controller and two compute nodes, each its own hostname and address on a
private network, tests/cluster/run.sh), trains its two ranks on the two nodes over gloo with
generators on both, CURVE on, and evaluates; a client without the keys is refused by a
generator on the other node; a generator killed on the second node is restarted.

Run by tests/cluster/run.sh (which builds and starts the cluster and exports
HINTED_CLUSTER_PREFIX and HINTED_CLUSTER_SHARED), not by the unit tests: the marker
``cluster`` is deselected by default. Everything runs inside the containers through
``docker exec``; the shared folder (``/shared`` in them) is read from this side.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

pytestmark = pytest.mark.cluster
PREFIX = os.environ.get("HINTED_CLUSTER_PREFIX", "")
SHARED = Path(os.environ.get("HINTED_CLUSTER_SHARED", "/nonexistent"))
PY = "/opt/hinted/bin/python"
SMALL = [
    "--kind", "hinted_residual", "--nodes", "2", "--generators", "4", "--procs-per-node", "1",
    "--trainer-cpus", "1", "--time", "20",
    "--train-arg=--backbone=small", "--train-arg=--eval-count=64", "--train-arg=--eval-every=0",
    "--train-arg=--log-every=20", "--train-arg=--checkpoint-every=40",
    "--train-arg=--whitening-poses=500", "--train-arg=--threads=1",
    "--generator-arg=--width=32", "--generator-arg=--height=32", "--generator-arg=--batch-size=16",
    "--generator-arg=--synthetic-size=1024", "--eval-arg=--eval-count=64",
]  # fmt: skip


@pytest.fixture(autouse=True, scope="module")
def _cluster() -> None:
    if not PREFIX or not SHARED.is_dir():
        pytest.skip("no container cluster: run tests/cluster/run.sh")


def dexec(role: str, *cmd: str, timeout: float = 60, check: bool = True) -> str:
    """``cmd`` in the container of ``role`` (ctl, node1, node2); its standard output."""
    r = subprocess.run(
        ["docker", "exec", f"{PREFIX}-{role}", *cmd],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check and r.returncode != 0:
        raise AssertionError(f"{role}: {' '.join(cmd)}: status {r.returncode}\n{r.stderr}")
    return r.stdout


def wait(cond: Callable[[], bool], what: str, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(1.0)


def submit(out: str, *extra: str) -> str:
    cmd = [PY, "-m", "orchestration.farm", "slurm", "--out", out, *SMALL, *extra, "--submit"]
    return dexec("ctl", *cmd).strip().splitlines()[-1]


def queued(job: str) -> bool:
    return bool(dexec("ctl", "squeue", "-h", "-j", job, check=False).strip().startswith(job))


def job_state(job: str) -> str:
    m = re.search(r"JobState=(\S+)", dexec("ctl", "scontrol", "show", "job", job, check=False))
    return m[1] if m else "?"


def address_of(role: str) -> str:
    """The container's own address on the cluster's network, as another node resolves it."""
    other = "node2" if role != "node2" else "node1"
    return dexec(other, "getent", "hosts", role).split()[0]


def connected(sockets: str, local: str, port: int, peer: str) -> bool:
    """Whether ``ss -Htn`` output holds a connection from ``peer`` to ``local:port`` (either
    written as IPv4 or IPv4-mapped IPv6)."""

    def ip(a: str) -> str:
        return rf"(?:\[::ffff:)?{re.escape(a)}\]?"

    return re.search(rf"\s{ip(local)}:{port}\s+{ip(peer)}:\d+", sockets) is not None


def farm_processes(role: str) -> list[str]:
    lines = dexec(role, "ps", "-eo", "args").splitlines()
    return [
        line for line in lines
        if any(k in line for k in ("orchestration.slurm", "generator.cli", "torch.distributed",
                                   "orchestration.train_cli"))
    ]  # fmt: skip


def generator_pid(role: str, procid: int) -> int | None:
    """The pid, in its container, of generator task ``procid``'s generator process."""
    script = (
        "import os, pathlib\n"
        "for p in pathlib.Path('/proc').iterdir():\n"
        "    try:\n"
        "        args = (p / 'cmdline').read_bytes().split(b'\\0')\n"
        "        env = (p / 'environ').read_bytes().split(b'\\0')\n"
        "    except OSError:\n"
        "        continue\n"
        f"    if b'generator.cli' in args and b'SLURM_PROCID={procid}' in env:\n"
        "        print(p.name)\n"
    )
    found = dexec(role, PY, "-c", script).split()
    return int(found[0]) if found else None


HANDSHAKE = """
import sys, zmq, zmq.auth
from zmq.utils.monitor import recv_monitor_message
address, key = sys.argv[1], sys.argv[2]
ctx = zmq.Context()
s = ctx.socket(zmq.REQ)
if key != "none":
    public, secret = zmq.auth.load_certificate(key)
    server, _ = zmq.auth.load_certificate(sys.argv[3])
    s.curve_publickey, s.curve_secretkey, s.curve_serverkey = public, secret, server
mon = s.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_AUTH
                           | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_CONNECTED)
s.connect(address)
names = {zmq.EVENT_HANDSHAKE_SUCCEEDED: "succeeded", zmq.EVENT_HANDSHAKE_FAILED_AUTH: "refused",
         zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "protocol", zmq.EVENT_CONNECTED: "connected"}
seen = []
while mon.poll(8000):
    seen.append(names.get(recv_monitor_message(mon)["event"], "other"))
    if seen[-1] in ("succeeded", "refused", "protocol"):
        break
print(" ".join(seen) or "silent")
"""


def handshake(role: str, address: str, key: str, server_key: str = "") -> str:
    """What a CURVE client in ``role`` with the key pair ``key`` (a ``.key_secret`` file;
    "none": a plain client) sees of ``address``: its handshake events, ``succeeded`` or
    ``refused`` last, or ``silent``."""
    return dexec(role, PY, "-c", HANDSHAKE, address, key, server_key, timeout=60).strip()


def test_the_farm_spans_both_nodes_and_a_killed_generator_is_restarted() -> None:
    out = "/shared/two"
    host = SHARED / "two"
    job = submit(out, "--steps", "400")
    ckpt = host / "hinted_residual" / "checkpoint.pt"
    wait(lambda: ckpt.exists(), "a first checkpoint", 420)
    log = (host / "logs" / f"slurm-{job}.out").read_text()
    assert "hosts node1 node2 " in log and "CURVE /shared/two/keys" in log, log
    port = int(re.search(r"stream ports from (\d+)", log)[1])  # type: ignore[index]

    # the rendezvous and the generators' addresses are the nodes' own, not loopback
    n1, n2 = address_of("node1"), address_of("node2")
    assert not n1.startswith("127.") and not n2.startswith("127.") and n1 != n2
    trainer = [(host / "logs" / f"slurm-{job}-trainer-{i}.log").read_text() for i in (0, 1)]
    assert "--master_addr=node1" in trainer[0] and "--node_rank=0" in trainer[0]
    assert "--master_addr=node1" in trainer[1] and "--node_rank=1" in trainer[1]
    streams = dexec("node1", "ss", "-Htn", "state", "established")
    # rank 0 (node1) takes generators from node2, and node2 reaches the rendezvous on node1
    assert connected(streams, n1, port, n2), streams
    assert connected(streams, n1, port + 2, n2), streams
    streams2 = dexec("node2", "ss", "-Htn", "state", "established")
    assert connected(streams2, n2, port + 1, n1), streams2
    for i, node in ((0, "node1"), (1, "node2"), (2, "node1"), (3, "node2")):
        glog = (host / "logs" / f"slurm-{job}-generator-{i}.log").read_text()
        assert f"connected to tcp://node{i % 2 + 1}:{port + i % 2}" in glog, (i, glog)
        assert dexec(node, "hostname").strip() == node

    # the render server on node1 (generator task 0): a client on node2 with the keys gets
    # through; a plain client and one with a key pair of its own are refused
    render = f"tcp://node1:{port + 3}"
    keys = "/shared/two/keys/trainer"
    ok = handshake("node2", render, f"{keys}/trainer.key_secret", f"{keys}/peers/generator.key")
    assert ok.endswith("succeeded"), ok
    dexec("node2", PY, "-m", "orchestration.farm", "keys", "/tmp/foreign")
    foreign = handshake(
        "node2", render, "/tmp/foreign/trainer/trainer.key_secret", f"{keys}/peers/generator.key"
    )
    assert foreign.endswith("refused"), foreign
    assert not handshake("node2", render, "none").endswith("succeeded")

    # a generator killed on node2 (task 3) is restarted by its task; the job goes on
    pid = generator_pid("node2", 3)
    assert pid is not None, "generator task 3 runs no generator on node2"
    dexec("node2", "kill", "-KILL", str(pid))

    wait(lambda: not queued(job), f"job {job} to end", 600)
    log = (host / "logs" / f"slurm-{job}.out").read_text()
    assert job_state(job) == "COMPLETED", log
    assert "training done; evaluating" in log and "exit 0" in log
    restarted = (host / "logs" / f"slurm-{job}-generator-3.log").read_text()
    assert "the generator exited with status -9; restarting it" in restarted, restarted
    # each rank took batches from generators on both nodes
    trainer = [(host / "logs" / f"slurm-{job}-trainer-{i}.log").read_text() for i in (0, 1)]
    joined = set(re.findall(r"replica (node\d)-\S+ joined", "\n".join(trainer)))
    assert joined == {"node1", "node2"}, trainer[0][-3000:]
    table = (host / "logs" / f"slurm-{job}-evaluate.log").read_text()
    assert "mean pose (trivial)" in table and "hinted_residual" in table
    assert (host / "eval" / "results.json").is_file()
    for node in ("node1", "node2"):
        wait(lambda n=node: not farm_processes(n), f"the tasks on {node} to be gone", 60)


def step_of(path: Path) -> int:
    import torch

    return int(torch.load(path, map_location="cpu", weights_only=False)["step"])


def test_a_node_lost_mid_run_ends_the_job_and_its_requeue_resumes_from_the_checkpoint() -> None:
    """Node 2's container killed mid-run (a node failure): SLURM cancels the job once the
    node stops answering (SlurmdTimeout, 30 s here) and requeues it (the script's --requeue);
    node1 is let go in a bounded time, the last checkpoint is on the shared folder, the script
    resubmits nothing (a second job on the same folder), and once node 2 is back the requeued
    job resumes at the saved step and completes."""
    out = "/shared/lost"
    host = SHARED / "lost"
    ckpt = host / "hinted_residual" / "checkpoint.pt"
    job = submit(out, "--steps", "600")
    wait(lambda: ckpt.exists() and step_of(ckpt) >= 80, "a second checkpoint", 420)
    subprocess.run(["docker", "kill", f"{PREFIX}-node2"], check=True, capture_output=True)
    lost = time.monotonic()
    wait(lambda: job_state(job) != "RUNNING" and not farm_processes("node1"), "node1 let go", 180)
    print(f"node1 let go {time.monotonic() - lost:.0f} s after node 2 was lost")
    saved = step_of(ckpt)
    assert 80 <= saved < 600
    shown = dexec("ctl", "scontrol", "show", "job", job)
    assert "Restarts=1" in shown and "Requeue=1" in shown, shown
    subprocess.run(["docker", "start", f"{PREFIX}-node2"], check=True, capture_output=True)
    wait(lambda: job_state(job) == "COMPLETED", f"the requeued job {job} to complete", 600)
    log = (host / "logs" / f"slurm-{job}.out").read_text()
    assert "SLURM requeued this job: it resumes" in log and "resubmitted as job" not in log, log
    assert dexec("ctl", "squeue", "-h").strip() == ""  # no second job waits on this one
    trainer = (host / "logs" / f"slurm-{job}-trainer-0.log").read_text()
    assert f"resumed from {out}/hinted_residual/checkpoint.pt at step {saved}" in trainer
    assert step_of(ckpt) == 600
    assert (host / "eval" / "results.json").is_file()
    for node in ("node1", "node2"):
        wait(lambda n=node: not farm_processes(n), f"the tasks on {node} to be gone", 60)


def test_a_real_time_limit_saves_resubmits_and_the_next_job_resumes_at_the_saved_step() -> None:
    """A two-minute job whose signal comes a minute before the limit: SLURM itself sends the
    batch shell SIGTERM (no scancel), the trainer saves, the script resubmits, and the next
    job resumes exactly at the saved step (then is cancelled: one resubmission allowed)."""
    out = "/shared/limit"
    host = SHARED / "limit"
    ckpt = host / "hinted_residual" / "checkpoint.pt"
    job = submit(out, "--steps", "100000", "--time", "2", "--signal-lead", "60", "--resubmits", "1")
    wait(lambda: not queued(job), f"job {job} to reach its signal and end", 240)
    log = (host / "logs" / f"slurm-{job}.out").read_text()
    assert "SIGTERM (the time limit is near, or scancel)" in log, log
    assert job_state(job) == "COMPLETED", log  # ended before the limit, not TIMEOUT
    m = re.search(r"resubmitted as job (\d+)", log)
    assert m, log
    nxt = m[1]
    trainer = (host / "logs" / f"slurm-{job}-trainer-0.log").read_text()
    saved = re.search(r"stopped by signal 15 at step (\d+); the checkpoint is saved", trainer)
    assert saved, trainer[-3000:]
    assert step_of(ckpt) == int(saved[1])
    resumed = host / "logs" / f"slurm-{nxt}-trainer-0.log"
    line = f"resumed from {out}/hinted_residual/checkpoint.pt at step {saved[1]}"
    wait(lambda: resumed.exists() and line in resumed.read_text(), "the next job to resume", 300)
    assert "resubmission 1 of 1" in (host / "logs" / f"slurm-{nxt}.out").read_text()
    dexec("ctl", "scancel", nxt)
    wait(lambda: not queued(nxt), f"job {nxt} to end", 180)
    assert "none left" in (host / "logs" / f"slurm-{nxt}.out").read_text()
    assert dexec("ctl", "squeue", "-h").strip() == ""
    for node in ("node1", "node2"):
        wait(lambda n=node: not farm_processes(n), f"the tasks on {node} to be gone", 60)
