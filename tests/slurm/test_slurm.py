"""hinted-farm slurm on a real SLURM: the job it writes trains, evaluates and leaves no task
behind; stopped by SIGTERM (scancel, or the batch shell's signal before the time limit) it
saves, resubmits itself with afterany and the next job resumes; the committed 2-node example
passes ``sbatch --test-only``.

Run by tests/slurm/run.sh (which starts the cluster and exports SLURM_CONF), not by the unit
tests: the marker ``slurm`` is deselected by default. A CPU trainer of two processes (torchrun,
gloo), two generator tasks, the small CNN at 32 x 32.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "slurm" / "farm-2x4gpu.sbatch"
pytestmark = pytest.mark.slurm

SMALL = [
    "--kind", "hinted_residual", "--generators", "2", "--procs-per-node", "2",
    "--trainer-cpus", "1", "--time", "15",
    "--train-arg=--backbone=small", "--train-arg=--eval-count=64", "--train-arg=--eval-every=0",
    "--train-arg=--log-every=20", "--train-arg=--checkpoint-every=40",
    "--train-arg=--whitening-poses=500",
    "--generator-arg=--width=32", "--generator-arg=--height=32", "--generator-arg=--batch-size=16",
    "--eval-arg=--eval-count=64",
]  # fmt: skip


def _wait(cond: Callable[[], bool], what: str, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(1.0)


def submit(out: Path, *extra: str) -> str:
    cmd = [sys.executable, "-m", "orchestration.farm", "slurm", "--out", str(out), *SMALL, *extra]
    r = subprocess.run([*cmd, "--submit"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def queued(job: str) -> bool:
    r = subprocess.run(["squeue", "-h", "-j", job], capture_output=True, text=True)
    return bool(r.stdout.strip())


def job_state(job: str) -> str:
    r = subprocess.run(["scontrol", "show", "job", job], capture_output=True, text=True)
    m = re.search(r"JobState=(\S+)", r.stdout)
    return m[1] if m else "?"


def step_of(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=False)["step"])


def leftovers(out: Path) -> list[str]:
    """Processes of this job's run folder still alive (tasks SLURM should have reaped)."""
    r = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True)
    return [
        line
        for line in r.stdout.splitlines()
        if ("orchestration.slurm" in line or "generator.cli" in line or str(out) in line)
        and "pytest" not in line
    ]


def generator_of(job: str, procid: int) -> int | None:
    """The pid of generator task ``procid``'s generator process in ``job``, if it runs."""
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
            env = dict(
                kv.split(b"=", 1)
                for kv in (proc / "environ").read_bytes().split(b"\0")
                if b"=" in kv
            )
        except (OSError, ValueError):
            continue
        if (
            b"generator.cli" in args
            and env.get(b"SLURM_JOB_ID") == job.encode()
            and env.get(b"SLURM_PROCID") == str(procid).encode()
        ):
            return int(proc.name)
    return None


def test_a_small_farm_job_trains_evaluates_and_leaves_no_task(tmp_path: Path) -> None:
    """Also: CURVE on (as across nodes: keys made in the run folder, both sides use them);
    a generator killed mid-run is restarted by its task, and training goes on."""
    out = tmp_path / "farm"
    job = submit(out, "--steps", "160", "--curve", "on")
    _wait(lambda: (out / "hinted_residual" / "checkpoint.pt").exists(), "a first checkpoint", 300)
    pid = generator_of(job, 1)
    assert pid is not None, "generator task 1 runs no generator"
    os.kill(pid, signal.SIGKILL)
    _wait(lambda: not queued(job), f"job {job} to end", 420)
    restarted = (out / "logs" / f"slurm-{job}-generator-1.log").read_text()
    assert "the generator exited with status -9; restarting it" in restarted, restarted
    log = (out / "logs" / f"slurm-{job}.out").read_text()
    assert job_state(job) == "COMPLETED", log
    assert "training done; evaluating" in log and "exit 0" in log
    assert step_of(out / "hinted_residual" / "checkpoint.pt") == 160
    table = (out / "logs" / f"slurm-{job}-evaluate.log").read_text()
    assert "mean pose (trivial)" in table and "hinted_residual" in table
    assert (out / "eval" / "results.json").is_file()
    # two ranks (torchrun), each fed by its own generator on its own port
    trainer = (out / "logs" / f"slurm-{job}-trainer-0.log").read_text()
    assert "torch.distributed.run" in trainer and "--nproc_per_node=2" in trainer
    assert f"--curve-keys {out}/keys/trainer" in trainer and f"CURVE {out}/keys" in log
    assert (out / "keys" / "generator").is_dir()
    ports = {
        re.search(r"connected to tcp://\S+:(\d+)", (out / "logs" / f"slurm-{job}-generator-{i}.log").read_text())[1]  # type: ignore[index]
        for i in (0, 1)
    }  # fmt: skip
    assert len(ports) == 2
    assert not subprocess.run(["squeue", "-h", "-s"], capture_output=True, text=True).stdout.strip()
    _wait(lambda: not leftovers(out), "the tasks to be gone", 30)


@pytest.mark.parametrize("how", ["steps", "batch"])
def test_a_stopped_job_leaves_a_checkpoint_and_its_resubmission_resumes(
    tmp_path: Path, how: str
) -> None:
    """``steps``: scancel --signal=TERM (the job's steps). ``batch``: the signal to the batch
    shell alone, which is what --signal=B:TERM@LEAD sends before the time limit."""
    out = tmp_path / "farm"
    ckpt = out / "hinted_residual" / "checkpoint.pt"
    job = submit(out, "--steps", "1200")
    _wait(lambda: ckpt.exists(), "a first checkpoint", 300)
    signal = ["scancel", "--signal=TERM", *(["--batch"] if how == "batch" else []), job]
    subprocess.run(signal, check=True)
    _wait(lambda: not queued(job), f"job {job} to end", 180)
    log = (out / "logs" / f"slurm-{job}.out").read_text()
    m = re.search(r"resubmitted as job (\d+)", log)
    assert m, log
    nxt = m[1]
    trainer = (out / "logs" / f"slurm-{job}-trainer-0.log").read_text()
    saved = re.search(r"stopped by signal 15 at step (\d+); the checkpoint is saved", trainer)
    assert saved, trainer
    assert step_of(ckpt) == int(saved[1]) < 1200
    _wait(lambda: not queued(nxt), f"the resubmitted job {nxt} to end", 420)
    resumed = (out / "logs" / f"slurm-{nxt}-trainer-0.log").read_text()
    assert f"resumed from {ckpt} at step {saved[1]}" in resumed
    assert "resubmission 1 of" in (out / "logs" / f"slurm-{nxt}.out").read_text()
    assert job_state(nxt) == "COMPLETED"
    assert step_of(ckpt) == 1200
    assert (out / "eval" / "results.json").is_file()
    _wait(lambda: not leftovers(out), "the tasks to be gone", 30)


def test_the_committed_example_passes_sbatch_test_only() -> None:
    """The 2 nodes x 4 GPUs, 32 generators example against the local controller, which
    declares a second node and four GPUs a node for this (its own partition named instead of
    the example's)."""
    r = subprocess.run(
        ["sbatch", "--test-only", "--partition=debug", str(EXAMPLE)],
        capture_output=True,
        text=True,
        env={**os.environ},
    )
    assert r.returncode == 0, r.stderr
    assert re.search(r"to start at .* using 64 processors on nodes", r.stderr), r.stderr
