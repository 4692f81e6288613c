"""``hinted-farm up``: the training farm as local processes, without Docker.

Trains a Hinted Residual network and a PoseNet2 baseline on the configured
region (by default the built-in synthetic one), each for a wall-clock budget,
fed by ``--generators`` local generator processes, then evaluates both on the
test scenes and prints two tables: from an uninformed first hint, beside the
mean pose, and from a noisy position fix (``--fix-sigma`` metres,
``--fix-heading`` degrees), beside the fix itself; where look-alike places make
the image alone many-valued, the fix is what lets a hinted network pick the
right one. The same settings as ``docker-compose.yml`` (``HINTED_*`` variables
reach the generators, ``HINTED_TRAINER_*`` the trainer). Ctrl-C stops every
process; a rerun resumes the checkpoints in ``--out``.

``hinted-farm keys DIR`` makes the CURVE key pairs for a farm on an untrusted
network: DIR/trainer for the trainer, DIR/generator for every replica.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from orchestration.processes import spawn_viewer, stop
from orchestration.train_cli import eval_main, train_main
from protocols.curve import CurveError, create_keys
from protocols.defaults import FIX_NAME, REPLY_ADDRESS, STREAM_ADDRESS, TRIVIAL_NAME

MODELS = ("hinted_residual", "posenet2")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hinted-farm",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    up = sub.add_parser(
        "up",
        help="train Hinted Residual and PoseNet2 with local generators, then evaluate both",
        description="Train Hinted Residual and PoseNet2 for a wall-clock budget each, fed by "
        "local generator processes, then evaluate both on the test scenes. HINTED_* variables "
        "reach the generators, HINTED_TRAINER_* the trainer.",
    )
    up.add_argument(
        "--generators", type=int, default=2, help="local generator processes (default 2)"
    )
    up.add_argument(
        "--minutes", type=float, default=3.0, help="training budget per model (default 3)"
    )
    up.add_argument("--out", type=Path, default=Path("runs/farm"), help="default runs/farm")
    up.add_argument(
        "--backbone", default="small", help="default small, for the CPU; googlenet as in the paper"
    )
    up.add_argument(
        "--size", type=int, default=64, help="crop side, pixels (default 64; the paper: 224)"
    )
    up.add_argument("--batch-size", type=int, default=64, help="default 64")
    up.add_argument("--eval-count", type=int, default=500, help="default 500")
    up.add_argument("--lr", type=float, default=1e-4, help="default 1e-4")
    up.add_argument(
        "--fix-sigma",
        type=float,
        default=300.0,
        metavar="M",
        help="the second evaluation's position fix: metres of error in each of x and y, one "
        "sd (default 300)",
    )
    up.add_argument(
        "--fix-heading",
        type=float,
        default=30.0,
        metavar="DEG",
        help="the position fix's heading error, degrees, one sd (default 30)",
    )
    up.add_argument("--stream-address", default=STREAM_ADDRESS, help=f"default {STREAM_ADDRESS}")
    up.add_argument("--eval-address", default=REPLY_ADDRESS, help=f"default {REPLY_ADDRESS}")
    up.add_argument(
        "--generator-arg", action="append", default=[], help="passed to hinted-generator run"
    )
    up.add_argument(
        "--view",
        type=int,
        nargs="?",
        const=8000,
        default=None,
        metavar="PORT",
        help="afterwards, serve the viewer over the results on 127.0.0.1:PORT (8000) until Ctrl-C",
    )
    _slurm_parser(sub)
    keys = sub.add_parser(
        "keys",
        help="make the CURVE key pairs for a farm on an untrusted network",
        description="Write DIR/trainer and DIR/generator key pairs (secret files mode 600).",
    )
    keys.add_argument("folder", type=Path, help="where to write them")
    return p


class _Defaults(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults in the help where there is one to show (not None, not a flag's False, not
    where the help already says it)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default is None or action.default is False or action.default == []:
            return text
        if "default:" in text:
            return text
        return super()._get_help_string(action)


def _slurm_parser(sub: Any) -> None:
    from orchestration.slurm import SlurmJob

    d = SlurmJob(out=Path("/"))
    sl = sub.add_parser(
        "slurm",
        help="write (and with --submit, submit) the farm as one SLURM batch job",
        description="Write OUT/farm.sbatch: one SLURM job of --nodes nodes whose steps are "
        "--generators generator tasks (a CPU each, no GPU), a trainer on every node (torchrun "
        "across them) for each --kind in turn, then hinted-eval of every checkpoint. Before the "
        "time limit (--signal-lead) the trainer saves and the job resubmits itself with "
        "--dependency=afterany, and the next job resumes. orchestration/slurm.py says how.",
        formatter_class=_Defaults,
    )
    sl.add_argument("--out", type=Path, required=True, help="run folder, on a shared filesystem")
    sl.add_argument(
        "--kind", action="append", default=None, help="model kind, repeatable (default: "
        "hinted_residual and posenet2, as hinted-farm up)",
    )  # fmt: skip
    sl.add_argument("--steps", type=int, default=d.steps, help="training steps per kind")
    sl.add_argument("--generators", type=int, default=d.generators, help="generator tasks")
    sl.add_argument("--nodes", type=int, default=d.nodes, help="nodes of the allocation")
    sl.add_argument("--gpus-per-node", type=int, default=d.gpus_per_node, help="0: a CPU trainer")
    sl.add_argument(
        "--procs-per-node", type=int, default=None, help="trainer processes a node (default: "
        "one per GPU, or 1)",
    )  # fmt: skip
    sl.add_argument("--trainer-cpus", type=int, default=d.trainer_cpus, help="a node's trainer")
    sl.add_argument("--generator-cpus", type=int, default=d.generator_cpus, help="per generator")
    sl.add_argument(
        "--mem-per-cpu", default=None, help="e.g. 4G; needed where the site tracks memory, so "
        "that the job's steps can run side by side",
    )  # fmt: skip
    sl.add_argument("--time", default=d.time, help="the job's time limit")
    sl.add_argument(
        "--signal-lead", type=int, default=d.signal_lead_s, help="seconds before the limit "
        "that SIGTERM reaches the job (the trainer saves, the job resubmits)",
    )  # fmt: skip
    sl.add_argument("--partition", default=None, help="#SBATCH --partition (default: the site's)")
    sl.add_argument("--account", default=None, help="#SBATCH --account (default: the site's)")
    sl.add_argument("--qos", default=None, help="#SBATCH --qos (default: the site's)")
    sl.add_argument(
        "--container", default=None, help="an image for sites with pyxis/enroot (srun "
        "--container-image; not tested here); the run folder is mounted at its own path",
    )  # fmt: skip
    sl.add_argument(
        "--python", default=None, help="the interpreter on the nodes (default: this one; inside "
        "--container: python)",
    )  # fmt: skip
    sl.add_argument(
        "--curve", choices=["auto", "on", "off"], default=d.curve,
        help="CURVE keys (made in OUT/keys): auto uses them when the job spans nodes",
    )  # fmt: skip
    sl.add_argument("--resubmits", type=int, default=d.resubmits, help="most resubmissions")
    sl.add_argument("--port", type=int, default=None, help="first port (default: from job id)")
    for name, what in (
        ("train", "hinted-train"), ("generator", "hinted-generator run"), ("eval", "hinted-eval")
    ):  # fmt: skip
        sl.add_argument(
            f"--{name}-arg", action="append", default=[], metavar="ARG",
            help=f"passed to {what} (repeatable; --{name}-arg=--flag=value)",
        )  # fmt: skip
    sl.add_argument("--sbatch", action="append", default=[], help="another #SBATCH line")
    sl.add_argument("--submit", action="store_true", help="submit it with sbatch")
    sl.add_argument(
        "--print", action="store_true", help="print the script instead of writing OUT/farm.sbatch"
    )


def slurm_job(args: argparse.Namespace) -> Any:
    """The ``SlurmJob`` that ``hinted-farm slurm``'s parsed flags describe."""
    from orchestration.slurm import SlurmJob

    out = args.out.resolve()
    python = args.python or ("python" if args.container else sys.executable)
    return SlurmJob(
        out=out, kinds=tuple(args.kind or MODELS), steps=args.steps, generators=args.generators,
        nodes=args.nodes, gpus_per_node=args.gpus_per_node, procs_per_node=args.procs_per_node,
        trainer_cpus=args.trainer_cpus, generator_cpus=args.generator_cpus,
        mem_per_cpu=args.mem_per_cpu, time=args.time, signal_lead_s=args.signal_lead,
        partition=args.partition, account=args.account, qos=args.qos, container=args.container,
        python=python, curve=args.curve, resubmits=args.resubmits, port=args.port,
        train_args=tuple(args.train_arg), generator_args=tuple(args.generator_arg),
        eval_args=tuple(args.eval_arg), extra_sbatch=tuple(args.sbatch),
    )  # fmt: skip


def _slurm(args: argparse.Namespace, argv: list[str]) -> int:
    import shutil
    import subprocess

    from orchestration.slurm import batch_script

    job = slurm_job(args)
    out = job.out
    command = ["hinted-farm", *(a for a in argv if a not in ("--print", "--submit"))]
    try:
        text = batch_script(job, command)
    except ValueError as e:
        print(f"hinted-farm slurm: {e}", file=sys.stderr)
        return 2
    if args.print:
        print(text, end="")
        return 0
    (out / "logs").mkdir(parents=True, exist_ok=True)
    tmp = job.script_path.with_name(job.script_path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(job.script_path)
    print(f"hinted-farm slurm: wrote {job.script_path}", file=sys.stderr)
    if not args.submit:
        print(f"submit it with: sbatch {job.script_path}", file=sys.stderr)
        return 0
    if shutil.which("sbatch") is None:
        print("hinted-farm slurm: no sbatch here; run it on a SLURM login node", file=sys.stderr)
        return 1
    r = subprocess.run(
        ["sbatch", "--parsable", str(job.script_path)], capture_output=True, text=True
    )
    if r.returncode != 0:
        print(f"hinted-farm slurm: sbatch refused it: {r.stderr.strip()}", file=sys.stderr)
        return 1
    job_id = r.stdout.strip().split(";")[0]
    print(job_id)
    print(
        f"hinted-farm slurm: submitted job {job_id}; its log: {out}/logs/slurm-{job_id}.out, "
        f"the tasks' beside it",
        file=sys.stderr,
    )
    return 0


def _quiet_terminal() -> None:
    """Warnings and errors only on the terminal; every record goes to each run folder's
    train.log (and the generators' to logs/generator-I.log) as hinted-train writes them."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))
        handler.setLevel(logging.WARNING)
        root.addHandler(handler)
    root.setLevel(logging.INFO)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "keys":
        return _keys(args.folder)
    if args.command == "slurm":
        return _slurm(args, list(sys.argv[1:] if argv is None else argv))
    _quiet_terminal()
    gen_args = [
        f"--width={args.size}",
        f"--height={args.size}",
        f"--batch-size={args.batch_size}",
        *args.generator_arg,
    ]
    common = [
        f"--generators={args.generators}", f"--stream-address={args.stream_address}",
        f"--eval-address={args.eval_address}", f"--eval-count={args.eval_count}",
        *[f"--generator-arg={a}" for a in gen_args],
    ]  # fmt: skip
    checkpoints = []
    print(
        f"hinted-farm: logs in {args.out}/MODEL/train.log and {args.out}/MODEL/logs/; a first "
        "run also prepares the region (a minute or so) before the first step",
        file=sys.stderr,
    )
    try:
        for model in MODELS:
            print(
                f"hinted-farm: training {model} for {args.minutes:g} min ({args.generators} generators)",
                file=sys.stderr,
            )
            rc = train_main(
                [
                    f"--out={args.out / model}",
                    f"--kind={model}",
                    f"--backbone={args.backbone}",
                    "--steps=100000000",
                    f"--max-minutes={args.minutes}",
                    f"--lr={args.lr}",
                    "--eval-every=0",
                    "--log-every=50",
                    "--checkpoint-every=200",
                    *common,
                ]
            )
            if rc != 0:
                return rc
            checkpoints.append(str(args.out / model / "checkpoint.pt"))
        print(
            "hinted-farm: evaluating on the test scenes from an uninformed first hint (a unit "
            "normal draw), refined until it converges",
            file=sys.stderr,
        )
        rc = eval_main([*checkpoints, f"--out={args.out / 'eval'}", *common])
        if rc == 0 and (line := _best(args.out / "eval" / "results.json")) is not None:
            print(f"hinted-farm: {line}", file=sys.stderr)
        if rc == 0:
            print(
                f"hinted-farm: evaluating the same test scenes from a position fix "
                f"({args.fix_sigma:,.0f} m in x and y, {args.fix_heading:g} degrees in heading, "
                "one sd), the fix itself its own row",
                file=sys.stderr,
            )
            fix = [
                "--start=informed",
                f"--informed-sigma={args.fix_sigma}",
                f"--informed-heading={args.fix_heading}",
            ]
            rc = eval_main([*checkpoints, f"--out={args.out / 'eval-fix'}", *fix, *common])
            results = args.out / "eval-fix" / "results.json"
            if rc == 0 and (line := _best(results, FIX_NAME, "the fix's own")) is not None:
                print(f"hinted-farm: from the fix, {line}", file=sys.stderr)
        if rc == 0 and args.view is None:
            # run from `make farm`, `make view` serves these runs with the same settings
            how = (
                "make view"
                if os.environ.get("MAKELEVEL")
                else f"hinted-generator preview --runs {args.out} (the same HINTED_* settings)"
            )
            print(
                f"hinted-farm: results, predictions and plots in {args.out / 'eval'} and "
                f"{args.out / 'eval-fix'}; on the "
                f"map: {how}, then open http://127.0.0.1:8000/viewer (or rerun with --view)",
                file=sys.stderr,
            )
        if rc == 0 and args.view is not None:
            return _view(args.out, args.view, [f"--width={args.size}", f"--height={args.size}"])
        return rc
    except KeyboardInterrupt:
        print(
            "hinted-farm: interrupted; every process stopped. Rerun to resume from the checkpoints.",
            file=sys.stderr,
        )
        return 130


def _best(results: Path, against: str = TRIVIAL_NAME, whose: str = "the mean pose's") -> str | None:
    """'best: posenet2 at 0.23 x the mean pose's median lateral error (1,180 m against
    5,091 m)', from hinted-eval's results.json, against its row ``against`` (the mean pose,
    or the fix); None where it cannot be read."""
    try:
        rows = json.loads(results.read_text())
        lateral = {r["name"]: float(r["median"]["lateral_m"]) for r in rows}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    base = lateral.pop(against, None)
    lateral = {k: v for k, v in lateral.items() if k not in (TRIVIAL_NAME, FIX_NAME)}
    if not lateral or not base:
        return None
    name, best = min(lateral.items(), key=lambda kv: kv[1])
    return (
        f"best: {name.split(' (')[0]} at {best / base:.2f} x {whose} median lateral "
        f"error ({best:,.0f} m against {base:,.0f} m)"
    )


def _view(out: Path, port: int, camera: list[str]) -> int:
    """Serve the viewer over ``out`` until Ctrl-C (or the viewer exits)."""
    proc = spawn_viewer(out, port, camera)
    print(
        f"hinted-farm: the viewer is at http://127.0.0.1:{port}/viewer (runs from {out}; "
        f"Ctrl-C stops it; its log: {out / 'logs' / 'viewer.log'})",
        file=sys.stderr,
        flush=True,
    )
    try:
        return proc.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        stop([proc])


def _keys(folder: Path) -> int:
    try:
        sides = create_keys(folder)
    except CurveError as e:
        print(f"hinted-farm: {e}", file=sys.stderr)
        return 1
    print(
        f"wrote CURVE keys (secret files are mode 600; never commit them):\n"
        f"  trainer:    {sides['trainer']}  ->  hinted-train --curve-keys {sides['trainer']}\n"
        f"  generators: {sides['generator']}  ->  HINTED_CURVE_KEYS={sides['generator']}\n"
        "Copy each folder only to the hosts of that side."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
