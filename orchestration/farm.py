"""``hinted-farm up``: the training farm as local processes, without Docker.

Trains a Hinted Residual network and a PoseNet2 baseline on the configured
region (by default the built-in synthetic one), each for a wall-clock budget,
fed by ``--generators`` local generator processes, then evaluates both on the
test scenes and prints the table. The same settings as ``docker-compose.yml``
(``HINTED_*`` variables reach the generators, ``HINTED_TRAINER_*`` the trainer). Ctrl-C stops every process; a
rerun resumes the checkpoints in ``--out``.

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

from orchestration.processes import spawn_viewer, stop
from orchestration.train import eval_main, train_main
from protocols.curve import CurveError, create_keys
from protocols.defaults import REPLY_ADDRESS, STREAM_ADDRESS, TRIVIAL_NAME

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
    keys = sub.add_parser(
        "keys",
        help="make the CURVE key pairs for a farm on an untrusted network",
        description="Write DIR/trainer and DIR/generator key pairs (secret files mode 600).",
    )
    keys.add_argument("folder", type=Path, help="where to write them")
    return p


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
        print("hinted-farm: evaluating on the test scenes", file=sys.stderr)
        rc = eval_main([*checkpoints, f"--out={args.out / 'eval'}", *common])
        if rc == 0 and (line := _best(args.out / "eval" / "results.json")) is not None:
            print(f"hinted-farm: {line}", file=sys.stderr)
        if rc == 0 and args.view is None:
            # run from `make farm`, `make view` serves these runs with the same settings
            how = (
                "make view"
                if os.environ.get("MAKELEVEL")
                else f"hinted-generator preview --runs {args.out} (the same HINTED_* settings)"
            )
            print(
                f"hinted-farm: results, predictions and plots in {args.out / 'eval'}; on the "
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


def _best(results: Path) -> str | None:
    """'best: posenet2 at 0.23 x the mean pose's median lateral error (1,180 m against
    5,091 m)', from hinted-eval's results.json; None where it cannot be read."""
    try:
        rows = json.loads(results.read_text())
        lateral = {r["name"]: float(r["median"]["lateral_m"]) for r in rows}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    trivial = lateral.pop(TRIVIAL_NAME, None)
    if not lateral or not trivial:
        return None
    name, best = min(lateral.items(), key=lambda kv: kv[1])
    return (
        f"best: {name.split(' (')[0]} at {best / trivial:.2f} x the mean pose's median lateral "
        f"error ({best:,.0f} m against {trivial:,.0f} m)"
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
