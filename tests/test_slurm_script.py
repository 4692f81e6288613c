"""hinted-farm slurm without a cluster: the script it writes, each task's addresses and the
generator task's restarts. (tests/slurm/ runs the job on a real SLURM.)"""

from __future__ import annotations

import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from orchestration.farm import _parser, slurm_job
from orchestration.slurm import (
    SlurmJob,
    batch_script,
    generator_command,
    rank_address,
    reply_port,
    trainer_command,
)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "slurm" / "farm-2x4gpu.sbatch"


def _env(job: SlurmJob, hosts: str, port: int = 30000) -> dict[str, str]:
    """What the batch script exports, for ``job`` on ``hosts``."""
    env = {"HINTED_SLURM_HOSTS": hosts, "HINTED_SLURM_PORT": str(port), "SLURM_JOB_ID": "7"}
    for line in batch_script(job).splitlines():
        if line.startswith("export HINTED_SLURM_") and "=" in line and "$" not in line:
            name, _, value = line.removeprefix("export ").partition("=")
            env[name] = shlex.split(value)[0] if value else ""
    return env


def test_the_committed_example_is_what_its_command_writes() -> None:
    text = EXAMPLE.read_text()
    command = text.splitlines()[2].removeprefix("# Written by: ")
    argv = shlex.split(command)[1:]
    job = slurm_job(_parser().parse_args(argv))
    assert batch_script(job, shlex.split(command)) == text  # rerun the command after a change
    assert subprocess.run(["bash", "-n", str(EXAMPLE)]).returncode == 0
    for line in ("--nodes=2", "--gpus-per-node=4", "--signal=B:TERM@120", "--cpus-per-task=32"):
        assert f"#SBATCH {line}" in text
    assert "--ntasks=32 --ntasks-per-node=16" in text and "--gres=none" in text
    assert "--dependency=afterany:$SLURM_JOB_ID" in text


def test_every_generator_feeds_one_rank_and_task_0_serves_the_evaluation_set() -> None:
    job = SlurmJob(out=Path("/runs/x"), nodes=2, gpus_per_node=4, generators=32)
    env = _env(job, "gpu-a gpu-b ")
    fed: dict[str, int] = {}
    for task in range(32):
        cmd = generator_command(task, env)
        address = cmd[cmd.index("--stream-address") + 1]
        fed[address] = fed.get(address, 0) + 1
        reply = cmd[cmd.index("--reply-address") + 1]
        assert reply == (f"tcp://*:{reply_port(30000, 8)}" if task == 0 else "")
    # rank r binds port + r on node r // 4: four generators each
    assert fed == {rank_address(r, ["gpu-a", "gpu-b"], 4, 30000): 4 for r in range(8)}
    assert rank_address(5, ["gpu-a", "gpu-b"], 4, 30000) == "tcp://gpu-b:30005"


def test_the_trainer_of_each_node_is_its_torchrun_node_rank() -> None:
    job = SlurmJob(out=Path("/runs/x"), nodes=2, gpus_per_node=4, generators=8)
    env = {**_env(job, "gpu-a gpu-b"), "HINTED_SLURM_KEYS": "/runs/x/keys"}
    cmd = trainer_command("posenet2", env, "gpu-b")
    assert "torch.distributed.run" in cmd and "--node_rank=1" in cmd
    assert "--nnodes=2" in cmd and "--nproc_per_node=4" in cmd
    assert "--master_addr=gpu-a" in cmd and "--master_port=30008" in cmd
    assert cmd[cmd.index("--eval-address") + 1] == "tcp://gpu-a:30009"
    assert cmd[cmd.index("--curve-keys") + 1] == "/runs/x/keys/trainer"
    assert cmd[cmd.index("--out") + 1] == "/runs/x/posenet2"
    one = SlurmJob(out=Path("/runs/y"), generators=2)  # one process: hinted-train itself
    plain = trainer_command("hinted_residual", _env(one, "cpu-a"), "cpu-a")
    assert "torch.distributed.run" not in plain and "orchestration.train_cli" in plain


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"generators": 3, "nodes": 1, "gpus_per_node": 4}, "every trainer rank needs one"),
        ({"out": Path("runs/x")}, "give an absolute path"),
        ({"procs_per_node": 8, "gpus_per_node": 4}, "at most one trainer process per GPU"),
        ({"kinds": ("resnet",)}, "--kind resnet"),
        ({"curve": "maybe"}, "--curve maybe"),
    ],
)
def test_what_no_cluster_could_run_is_refused(change: dict[str, object], message: str) -> None:
    job = SlurmJob(**{"out": Path("/runs/x"), **change})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=message):
        batch_script(job)


def test_a_generator_task_restarts_its_generator_and_stops_on_sigterm(tmp_path: Path) -> None:
    """The task as SLURM runs it, with a stand-in generator that fails twice, then runs."""
    runs = tmp_path / "runs"
    stand_in = tmp_path / "generator.py"
    stand_in.write_text(
        "import pathlib, sys, time\n"
        f"p = pathlib.Path({str(runs)!r})\n"
        "n = len(p.read_text()) if p.exists() else 0\n"
        "p.write_text('x' * (n + 1))\n"
        "if n < 2:\n    sys.exit(1)\n"
        "time.sleep(60)\n"
    )
    code = (
        "import sys, orchestration.slurm as s\n"
        f"s.generator_command = lambda i, env: [sys.executable, {str(stand_in)!r}]\n"
        "sys.exit(s.generator_task(max_restarts=5, backoff_s=0.1))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout or []), daemon=True)
    reader.start()
    deadline = time.monotonic() + 30
    while not (runs.exists() and len(runs.read_text()) == 3) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert runs.read_text() == "xxx"  # two failures, two restarts, then it runs
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 0  # stopped, not restarted
    reader.join(5)
    assert sum("restarting it" in line for line in lines) == 2
    assert runs.read_text() == "xxx"


def test_the_help_lists_the_site_options_and_their_sbatch_lines() -> None:
    """What a site sets (partition, account, time, GPUs a node, CPUs a task, a container)
    is an option, and each reaches the script."""
    r = subprocess.run(
        [sys.executable, "-m", "orchestration.farm", "slurm", "--help"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    for option in (
        "--partition", "--account", "--qos", "--time", "--gpus-per-node", "--trainer-cpus",
        "--generator-cpus", "--mem-per-cpu", "--container", "--nodes", "--generators", "--submit",
    ):  # fmt: skip
        assert option in r.stdout, option
    argv = [
        "slurm", "--out", "/r", "--partition", "p1", "--account", "a1", "--qos", "q1",
        "--time", "2:00:00", "--gpus-per-node", "2", "--trainer-cpus", "6",
        "--container", "nvcr.io/x:1",
    ]  # fmt: skip
    text = batch_script(slurm_job(_parser().parse_args(argv)))
    for line in ("--partition=p1", "--account=a1", "--qos=q1", "--time=2:00:00",
                 "--gpus-per-node=2"):  # fmt: skip
        assert f"#SBATCH {line}" in text, line
    assert "--cpus-per-task=6" in text and "--container-image=nvcr.io/x:1" in text
