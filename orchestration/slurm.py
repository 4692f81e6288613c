"""``hinted-farm slurm``: the training farm as one SLURM job.

``batch_script`` writes the job; ``hinted-farm slurm`` writes it (and, with ``--submit``,
submits it with ``sbatch``). The job is one homogeneous allocation of ``--nodes`` nodes,
with job steps inside it:

- a generator step: ``--generators`` tasks, one CPU each and no GPU (``--gres=none``),
  spread over the nodes in blocks; task i feeds trainer rank ``i % world`` (every rank
  binds its own port, as ``hinted-train`` does under torchrun), and task 0 also serves the
  evaluation set. Each task restarts its generator when it dies (``restart: on-failure``
  in the compose farm); the trainer goes on with the others meanwhile;
- a trainer step: one task per node, ``torchrun`` with a static rendezvous on the first node
  (node rank from the node's place in the allocation, so rank r lives on node r // procs);
  each model kind in turn;
- after training, an evaluation step (``hinted-eval`` of every kind's checkpoint against the
  render server), then the generators are stopped.

Why steps in one allocation, not a heterogeneous job (``#SBATCH hetjob``): SLURM schedules
heterogeneous jobs with its backfill scheduler alone, which reserves whole nodes, so two
components never share a node (a one-node cluster, like the one the tests start, can never
run one), and many sites restrict them. Steps run anywhere; the generators take CPUs of the
GPU nodes. A site with a separate CPU partition can still add generators there as their
own job pointed at the trainer's ports.

Addresses come from SLURM's environment (``SLURM_JOB_NODELIST`` through ``scontrol show
hostnames``, ``SLURM_PROCID``, ``SLURMD_NODENAME``), the ports from the job id. CURVE keys
(``hinted-farm keys``) are made in the run folder and used when the job spans nodes.

Failure: ``--signal=B:TERM@LEAD`` gives the batch shell SIGTERM before the time limit; it
stops the trainer step (which saves a checkpoint), and, while training is unfinished,
resubmits the same script with ``sbatch --dependency=afterany:JOBID``: the next job resumes
from the checkpoints. ``scancel --signal=TERM`` (the steps) does the same. A failed trainer
(not a signal) is not resubmitted. A node lost mid-run: SLURM cancels the job once the node
stops answering (``SlurmdTimeout``), and with ``--requeue`` (the script asks for it)
requeues it under its own id. The trainer's step usually fails first (its peers' collective
breaks within seconds); a trainer that failed with no stop asked, on an allocation where a
one-task-a-node probe step does not answer, waits up to ``SlurmdTimeout`` plus a minute for
that verdict (the signal the controller then sends is not a stop to resubmit after). The
script sees its ``Restarts`` count past its run's and
resubmits nothing, and the requeued job resumes from the last checkpoint once the
allocation's nodes are back (the rendezvous is static: the job waits for as many nodes as
it asked for, it does not shrink to the ones left).

The tasks' own logic is this module's ``task`` commands (``python -m orchestration.slurm
generator|trainer|evaluate``), run by the job's steps; they read the job's settings from
``HINTED_SLURM_*`` variables the script exports.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from protocols.defaults import MODEL_KINDS

RESUMABLE = 3  # the trainer step's exit status when a signal stopped it with checkpoints
# hinted-eval by the job's interpreter (a console script may not be beside it in a container)
EVAL = (
    "import sys; from orchestration.train_cli import eval_main; sys.exit(eval_main(sys.argv[1:]))"
)


@dataclass(frozen=True)
class SlurmJob:
    """What ``hinted-farm slurm`` writes into a batch script."""

    out: Path  # the run folder, absolute, on a filesystem every node sees
    kinds: tuple[str, ...] = ("hinted_residual", "posenet2")
    steps: int = 500_000
    generators: int = 8
    nodes: int = 1
    gpus_per_node: int = 0
    procs_per_node: int | None = None  # trainer processes a node; unset: GPUs, or 1
    trainer_cpus: int = 8  # CPUs of each node's trainer task
    generator_cpus: int = 1
    mem_per_cpu: str | None = None
    time: str = "24:00:00"
    signal_lead_s: int = 120
    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    container: str | None = None  # pyxis/enroot image: srun --container-image
    python: str = sys.executable
    curve: str = "auto"  # auto: when the job spans nodes; on; off
    resubmits: int = 20
    port: int | None = None  # the first stream port; unset: from the job id
    train_args: tuple[str, ...] = ()
    generator_args: tuple[str, ...] = ()
    eval_args: tuple[str, ...] = ()
    job_name: str = "hinted-farm"
    extra_sbatch: tuple[str, ...] = field(default=())

    @property
    def procs(self) -> int:
        return self.procs_per_node or max(1, self.gpus_per_node)

    @property
    def world(self) -> int:
        return self.nodes * self.procs

    @property
    def generators_per_node(self) -> int:
        return -(-self.generators // self.nodes)

    @property
    def script_path(self) -> Path:
        return self.out / "farm.sbatch"

    def check(self) -> None:
        """Refuse what no cluster could run, naming the option."""
        bad = [k for k in self.kinds if k not in MODEL_KINDS]
        if bad:
            raise ValueError(f"--kind {bad[0]}: one of {', '.join(MODEL_KINDS)}")
        if not self.kinds:
            raise ValueError("--kind: give at least one model kind")
        for name in ("steps", "generators", "nodes", "trainer_cpus", "generator_cpus"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')}: give at least 1")
        if self.gpus_per_node < 0 or self.procs < 1:
            raise ValueError("--gpus-per-node and --procs-per-node: give 0 or more, and 1 or more")
        if self.gpus_per_node and self.procs > self.gpus_per_node:
            raise ValueError(
                f"--procs-per-node {self.procs}: at most one trainer process per GPU "
                f"({self.gpus_per_node} a node)"
            )
        if self.generators < self.world:
            raise ValueError(
                f"--generators {self.generators}: every trainer rank needs one at least "
                f"({self.world} ranks: {self.nodes} node(s) x {self.procs})"
            )
        if self.curve not in ("auto", "on", "off"):
            raise ValueError(f"--curve {self.curve}: auto, on or off")
        if not self.out.is_absolute():
            raise ValueError(f"--out {self.out}: give an absolute path (every node reads it)")


def batch_script(job: SlurmJob, command: Sequence[str] = ()) -> str:
    """The job's batch script (bash with ``#SBATCH`` lines), in its parts: the allocation,
    the environment, the addresses, the signals, the steps and the ending."""
    job.check()
    parts = (
        _allocation(job, command),
        _environment(job),
        _addresses(job),
        _SIGNALS,
        _steps(job),
        _ending(job),
    )
    return "\n".join(line for part in parts for line in part) + "\n"


def _allocation(job: SlurmJob, command: Sequence[str]) -> list[str]:
    """The ``#SBATCH`` lines: nodes, CPUs, time, the signal before the limit, the log."""
    per_node_cpus = job.trainer_cpus + job.generators_per_node * job.generator_cpus
    head = [
        "#!/bin/bash",
        "# The training farm as one SLURM job: generators, the trainer, its evaluation.",
        f"# Written by: {shlex.join(command) if command else 'hinted-farm slurm'}",
        "# (orchestration/slurm.py says what each part does and why)",
        f"#SBATCH --job-name={job.job_name}",
        f"#SBATCH --nodes={job.nodes}",
        "#SBATCH --ntasks-per-node=1",
        f"#SBATCH --cpus-per-task={per_node_cpus}",
        f"#SBATCH --time={job.time}",
        f"#SBATCH --signal=B:TERM@{job.signal_lead_s}",
        f"#SBATCH --output={job.out}/logs/slurm-%j.out",
        "#SBATCH --open-mode=append",
        "#SBATCH --requeue",
    ]
    if job.gpus_per_node:
        head.append(f"#SBATCH --gpus-per-node={job.gpus_per_node}")
    for flag, value in (
        ("partition", job.partition),
        ("account", job.account),
        ("qos", job.qos),
        ("mem-per-cpu", job.mem_per_cpu),
    ):
        if value:
            head.append(f"#SBATCH --{flag}={value}")
    head += [f"#SBATCH {a}" for a in job.extra_sbatch]
    return head


def _environment(job: SlurmJob) -> list[str]:
    """The job's settings as ``HINTED_SLURM_*`` variables (the tasks read them), and srun."""
    q = shlex.quote
    container = (
        f"--container-image={q(job.container)} --container-mounts={q(str(job.out))}:"
        f"{q(str(job.out))}"
        if job.container
        else ""
    )
    mem = f"--mem-per-cpu={q(job.mem_per_cpu)}" if job.mem_per_cpu else ""
    env = {
        "HINTED_SLURM_OUT": str(job.out),
        "HINTED_SLURM_SCRIPT": str(job.script_path),
        "HINTED_SLURM_KINDS": " ".join(job.kinds),
        "HINTED_SLURM_STEPS": str(job.steps),
        "HINTED_SLURM_PROCS": str(job.procs),
        "HINTED_SLURM_GPUS": str(job.gpus_per_node),
        "HINTED_SLURM_WORLD": str(job.world),
        "HINTED_SLURM_TRAIN_ARGS": shlex.join(job.train_args),
        "HINTED_SLURM_GENERATOR_ARGS": shlex.join(job.generator_args),
        "HINTED_SLURM_EVAL_ARGS": shlex.join(job.eval_args),
        "HINTED_SLURM_RESUBMITS": str(job.resubmits),
        "HINTED_SLURM_PYTHON": job.python,
    }
    return [
        "",
        "set -uo pipefail",
        "unset HINTED_SLURM_KEYS  # a resubmitted job inherits its parent's environment",
        *[f"export {k}={q(v)}" for k, v in env.items()],
        'PY="$HINTED_SLURM_PYTHON"',
        f"SRUN=(srun --kill-on-bad-exit=0 {container} {mem})".replace("  ", " "),
        'say() { echo "hinted-farm slurm [job $SLURM_JOB_ID $(date +%H:%M:%S)]: $*"; }',
        'mkdir -p "$HINTED_SLURM_OUT/logs"',
    ]


def _addresses(job: SlurmJob) -> list[str]:
    """The hosts from SLURM's node list, the ports from the job id, CURVE keys if on."""
    return [
        "",
        "# addresses from SLURM's environment: the allocation's hosts, the ports from the job id",
        'HINTED_SLURM_HOSTS="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | tr "\\n" " ")"',
        "export HINTED_SLURM_HOSTS",
        (
            f"export HINTED_SLURM_PORT={job.port}"
            if job.port
            # each job its own block of world + 2 ports: streams, torchrun, the render server
            else f"export HINTED_SLURM_PORT=$((20000 + (SLURM_JOB_ID % "
            f"{40000 // (job.world + 2)}) * {job.world + 2}))"
        ),
        "nodes=$(echo $HINTED_SLURM_HOSTS | wc -w)",
        f"curve={shlex.quote(job.curve)}",
        'if [ "$curve" = on ] || { [ "$curve" = auto ] && [ "$nodes" -gt 1 ]; }; then',
        '    if [ ! -d "$HINTED_SLURM_OUT/keys/trainer" ]; then',
        '        "$PY" -m orchestration.farm keys "$HINTED_SLURM_OUT/keys" >/dev/null || exit 1',
        "    fi",
        '    export HINTED_SLURM_KEYS="$HINTED_SLURM_OUT/keys"',
        "fi",
        'say "hosts $HINTED_SLURM_HOSTS; stream ports from $HINTED_SLURM_PORT; '
        "CURVE ${HINTED_SLURM_KEYS:-off}; resubmission ${HINTED_SLURM_RESUBMIT:-0} of "
        '$HINTED_SLURM_RESUBMITS"',
        "",
    ]


_SIGNALS = [
    "# SIGTERM to a step's tasks alone (scancel of a step id sends the signal and nothing",
    "# else; SIGTERM to srun would end the step after KillWait, saved or not)",
    "signal_step() {",
    "    local step",
    '    step=$(squeue -h -s -j "$SLURM_JOB_ID" -o "%i %j" | awk -v n="$1" \'$2 == n {print $1}\')',
    '    [ -n "$step" ] && scancel --signal=TERM "$step"',
    "}",
    "stopping=0",
    "on_term() {",
    "    stopping=1",
    '    say "SIGTERM (the time limit is near, or scancel): stopping the trainer, which '
    'saves a checkpoint"',
    "    signal_step hinted-trainer",
    "}",
    "trap on_term TERM INT",
    "",
]
"""SIGTERM (the time limit near, or scancel) stops the trainer's step, which saves."""


def _steps(job: SlurmJob) -> list[str]:
    """The generator step and the trainer step, and the wait for the trainer."""
    return [
        "# the generators: no GPU, one CPU each, in blocks over the nodes (task 0 on the first,",
        "# which also serves the evaluation set); each restarts its generator when it dies",
        f'"${{SRUN[@]}}" --ntasks={job.generators} --ntasks-per-node={job.generators_per_node} '
        f"--cpus-per-task={job.generator_cpus} --gres=none --distribution=block \\",
        "    --job-name=hinted-generators \\",
        '    --output="$HINTED_SLURM_OUT/logs/slurm-%j-generator-%t.log" \\',
        '    "$PY" -m orchestration.slurm generator &',
        "generators=$!",
        "",
        "# the trainer: one task a node, torchrun inside it; each kind in turn",
        f'"${{SRUN[@]}}" --kill-on-bad-exit=1 --ntasks-per-node=1 '
        f"--cpus-per-task={job.trainer_cpus} --job-name=hinted-trainer \\",
        '    --output="$HINTED_SLURM_OUT/logs/slurm-%j-trainer-%n.log" \\',
        '    "$PY" -m orchestration.slurm trainer &',
        "trainer=$!",
        'wait "$trainer"; rc=$?',
        'while kill -0 "$trainer" 2>/dev/null; do wait "$trainer"; rc=$?; done',
        "asked=$stopping  # a stop asked before the trainer ended: the time limit, or scancel",
        'say "the trainer step ended with status $rc"',
        "",
    ]


def _ending(job: SlurmJob) -> list[str]:
    """Evaluate after training, resubmit after a stop with checkpoints, else fail; always
    stop the generators first."""
    return [
        "finish() {",
        "    signal_step hinted-generators",
        '    for _ in $(seq 60); do kill -0 "$generators" 2>/dev/null || break; sleep 0.5; done',
        '    kill -TERM "$generators" 2>/dev/null  # srun ends what is left',
        '    wait "$generators" 2>/dev/null',
        '    say "the generators are stopped; exit $1"',
        '    exit "$1"',
        "}",
        'if [ "$rc" = 0 ]; then',
        '    say "training done; evaluating"',
        f'    "${{SRUN[@]}}" --nodes=1 --ntasks=1 --cpus-per-task={job.trainer_cpus} \\',
        '        --output="$HINTED_SLURM_OUT/logs/slurm-%j-evaluate.log" \\',
        '        "$PY" -m orchestration.slurm evaluate',
        "    finish $?",
        "fi",
        "# a job SLURM itself requeued (a node failed, or scontrol requeue) runs again under its",
        "# own id, its Restarts count past this run's: a resubmission would be a second job on",
        "# the same run folder, and the trainer's failure is the lost node's",
        "requeued() {",
        "    local shown restarts",
        '    shown=$(scontrol show job "$SLURM_JOB_ID" 2>/dev/null)',
        '    restarts=$(grep -o "Restarts=[0-9]*" <<<"$shown")',
        '    [ "${restarts#Restarts=}" -gt "${SLURM_RESTART_COUNT:-0}" ] 2>/dev/null && return 0',
        '    grep -Eq "JobState=(NODE_FAIL|REQUEUE[A-Z_]*)|Reason=NodeDown" <<<"$shown"',
        "}",
        "# the controller requeues a job only once the lost node has been silent for its",
        "# SlurmdTimeout, and then signals every process of this script (the check in flight",
        "# dies with it): a trainer that failed unasked, on an allocation with a node that does",
        "# not answer, waits for that verdict rather than resubmitting or failing early",
        f'if [ "$rc" != {RESUMABLE} ] && [ "$asked" = 0 ] && ! requeued; then',
        '    if ! timeout 45 srun --overlap --gres=none --nodes="$nodes" --ntasks="$nodes" \\',
        "        --ntasks-per-node=1 --cpus-per-task=1 true >/dev/null 2>&1; then",
        "        limit=$(scontrol show config 2>/dev/null | awk '$1 == \"SlurmdTimeout\" {print $3}')",
        "        limit=$(( ${limit:-300} + 60 ))",
        '        say "a node of the allocation does not answer: waiting up to $limit s for SLURM to '
        'requeue the job"',
        '        for _ in $(seq "$limit"); do requeued && break; sleep 1; done',
        "    fi",
        "fi",
        "# a stop the trainer did not end with its own status may be the requeue's signal",
        f'for _ in $(seq $([ "$rc" = {RESUMABLE} ] && echo 1 || echo 5)); do',
        "    if requeued; then",
        '        say "the trainer step ended (status $rc) and SLURM requeued this job: it resumes '
        'from the checkpoints when its nodes are back; no resubmission"',
        "        finish 0",
        "    fi",
        f'    [ "$rc" = {RESUMABLE} ] || sleep 1',
        "done",
        "# resubmitted after a stop asked before the trainer ended (a signal after its failure",
        "# is the requeue's, or a scancel of a failed run)",
        f'if [ "$rc" = {RESUMABLE} ] || [ "$asked" = 1 ]; then',
        "    n=${HINTED_SLURM_RESUBMIT:-0}",
        '    if [ "$n" -lt "$HINTED_SLURM_RESUBMITS" ]; then',
        "        # the next job starts once this one has ended, however it ends, and resumes",
        "        next=$(sbatch --parsable --dependency=afterany:$SLURM_JOB_ID \\",
        '            --export=ALL,HINTED_SLURM_RESUBMIT=$((n + 1)) "$HINTED_SLURM_SCRIPT")',
        '        say "stopped with checkpoints; resubmitted as job $next, which resumes"',
        "    else",
        '        say "stopped with checkpoints; $n resubmissions made, none left: submit '
        '$HINTED_SLURM_SCRIPT again to resume"',
        "    fi",
        "    finish 0",
        "fi",
        'say "the trainer failed (status $rc; not a signal): not resubmitted, see '
        '$HINTED_SLURM_OUT/logs"',
        "finish 1",
    ]


# -- the tasks -------------------------------------------------------------------------------


def _hosts() -> list[str]:
    hosts = os.environ.get("HINTED_SLURM_HOSTS", "").split()
    if not hosts:
        raise SystemExit("orchestration.slurm: HINTED_SLURM_HOSTS is unset; run it from the job")
    return hosts


def _env(name: str) -> str:
    value = os.environ.get(name)
    if value is None:
        raise SystemExit(f"orchestration.slurm: {name} is unset; run it from the job script")
    return value


def rank_address(rank: int, hosts: Sequence[str], procs: int, port: int) -> str:
    """Where trainer rank ``rank`` binds its stream: its node's host, the port plus the rank."""
    return f"tcp://{hosts[rank // procs]}:{port + rank}"


def reply_port(port: int, world: int) -> int:
    """The render server's port: past every rank's stream port and torchrun's."""
    return port + world + 1


def generator_command(procid: int, env: dict[str, str]) -> list[str]:
    """``hinted-generator run`` for generator task ``procid``."""
    hosts = env["HINTED_SLURM_HOSTS"].split()
    procs, world, port = (
        int(env[k]) for k in ("HINTED_SLURM_PROCS", "HINTED_SLURM_WORLD", "HINTED_SLURM_PORT")
    )
    rank = procid % world
    reply = f"tcp://*:{reply_port(port, world)}" if procid == 0 else ""
    return [
        env.get("HINTED_SLURM_PYTHON", sys.executable), "-m", "generator.cli", "run",
        "--stream-address", rank_address(rank, hosts, procs, port),
        "--reply-address", reply,
        *shlex.split(env.get("HINTED_SLURM_GENERATOR_ARGS", "")),
    ]  # fmt: skip


class _Forward:
    """SIGTERM and SIGINT to the child in hand, and remembered."""

    def __init__(self) -> None:
        self.child: subprocess.Popen[bytes] | None = None
        self.got = 0
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on)

    def _on(self, signum: int, _frame: object) -> None:
        self.got = signum
        if self.child is not None and self.child.poll() is None:
            self.child.send_signal(signal.SIGTERM)

    def run(self, cmd: list[str], env: dict[str, str] | None = None) -> int:
        self.child = subprocess.Popen(cmd, env=env)
        while True:
            try:
                return self.child.wait()
            except KeyboardInterrupt:  # pragma: no cover - the handler is installed
                continue


def generator_task(max_restarts: int = 20, backoff_s: float = 5.0) -> int:
    """One generator task: run the generator; when it dies, start it again (after a pause),
    up to ``max_restarts`` times; SIGTERM stops it and ends the task."""
    env = dict(os.environ)
    procid = int(env.get("SLURM_PROCID", "0"))
    if env.get("HINTED_SLURM_KEYS"):
        env["HINTED_CURVE_KEYS"] = f"{env['HINTED_SLURM_KEYS']}/generator"
    fwd = _Forward()
    cmd = generator_command(procid, env)
    print(f"generator task {procid}: {shlex.join(cmd)}", flush=True)
    for attempt in range(max_restarts + 1):
        rc = fwd.run(cmd, env)
        if fwd.got:
            return 0
        if rc == 0:
            return 0
        print(
            f"generator task {procid}: the generator exited with status {rc}; restarting it "
            f"in {backoff_s:g} s ({attempt + 1} of {max_restarts})",
            flush=True,
        )
        deadline = time.monotonic() + backoff_s
        while time.monotonic() < deadline and not fwd.got:
            time.sleep(0.1)
        if fwd.got:
            return 0
    print(f"generator task {procid}: gave up after {max_restarts} restarts", flush=True)
    return 1


def trainer_command(kind: str, env: dict[str, str], node: str) -> list[str]:
    """This node's trainer for ``kind``: ``hinted-train`` itself for one process, else
    ``torchrun`` with a static rendezvous on the first host."""
    hosts = env["HINTED_SLURM_HOSTS"].split()
    procs, world, port = (
        int(env[k]) for k in ("HINTED_SLURM_PROCS", "HINTED_SLURM_WORLD", "HINTED_SLURM_PORT")
    )
    out = Path(env["HINTED_SLURM_OUT"])
    python = env.get("HINTED_SLURM_PYTHON", sys.executable)
    train = [
        "--out", str(out / kind), "--kind", kind, "--steps", env["HINTED_SLURM_STEPS"],
        "--stream-address", f"tcp://*:{port}",
        "--eval-address", f"tcp://{hosts[0]}:{reply_port(port, world)}",
        *(["--curve-keys", f"{env['HINTED_SLURM_KEYS']}/trainer"] if env.get("HINTED_SLURM_KEYS") else []),
        *shlex.split(env.get("HINTED_SLURM_TRAIN_ARGS", "")),
    ]  # fmt: skip
    if world == 1:
        return [python, "-m", "orchestration.train_cli", *train]
    if node not in hosts:
        raise SystemExit(f"orchestration.slurm: this node {node!r} is not in {hosts}")
    return [
        python, "-m", "torch.distributed.run", f"--nnodes={len(hosts)}",
        f"--nproc_per_node={procs}", f"--node_rank={hosts.index(node)}",
        f"--master_addr={hosts[0]}", f"--master_port={port + world}",
        "-m", "orchestration.train_cli", *train,
    ]  # fmt: skip


def trainer_task() -> int:
    """This node's part of training every kind in turn: 0 when all are trained, ``RESUMABLE``
    when a signal stopped it (the checkpoints are saved), 1 when a trainer failed."""
    env = dict(os.environ)
    node = env.get("SLURMD_NODENAME") or os.uname().nodename.split(".")[0]
    fwd = _Forward()
    for kind in env["HINTED_SLURM_KINDS"].split():
        cmd = trainer_command(kind, env, node)
        print(f"trainer on {node}: {shlex.join(cmd)}", flush=True)
        rc = fwd.run(cmd)
        if fwd.got:
            print(f"trainer on {node}: stopped by signal {fwd.got} (status {rc})", flush=True)
            return RESUMABLE
        if rc != 0:
            print(f"trainer on {node}: {kind} failed with status {rc}", flush=True)
            return 1
    return 0


def evaluate_task() -> int:
    """``hinted-eval`` of every kind's checkpoint against the job's render server."""
    env = dict(os.environ)
    hosts, out = env["HINTED_SLURM_HOSTS"].split(), Path(env["HINTED_SLURM_OUT"])
    port, world = int(env["HINTED_SLURM_PORT"]), int(env["HINTED_SLURM_WORLD"])
    checkpoints = [str(out / k / "checkpoint.pt") for k in env["HINTED_SLURM_KINDS"].split()]
    cmd = [
        env.get("HINTED_SLURM_PYTHON", sys.executable), "-c", EVAL, *checkpoints, "--out", str(out / "eval"),
        "--eval-address", f"tcp://{hosts[0]}:{reply_port(port, world)}",
        *(["--curve-keys", f"{env['HINTED_SLURM_KEYS']}/trainer"] if env.get("HINTED_SLURM_KEYS") else []),
        *shlex.split(env.get("HINTED_SLURM_EVAL_ARGS", "")),
    ]  # fmt: skip
    print(f"evaluate: {shlex.join(cmd)}", flush=True)
    return _Forward().run(cmd)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m orchestration.slurm",
        description="The farm job's tasks (run by the script hinted-farm slurm writes).",
    )
    p.add_argument("task", choices=["generator", "trainer", "evaluate"])
    args = p.parse_args(argv)
    return {"generator": generator_task, "trainer": trainer_task, "evaluate": evaluate_task}[
        args.task
    ]()


if __name__ == "__main__":
    raise SystemExit(main())
