"""Local generator processes: started as ``hinted-generator`` commands, stopped on exit.

The generator runs in its own process (its own interpreter, its own dependencies), so
nothing here imports it: a trainer-only install can import this module, and only asking
for local generators needs the generator's extra.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from orchestration.errors import MissingExtraError
from protocols.extras import install_hint, missing

PR_SET_PDEATHSIG = 1


def require_generator(why: str) -> None:
    """Raise ``MissingExtraError`` unless the generator can run in this environment (the
    modules of its extra, ``protocols/extras.py``)."""
    gap = missing(("generator",))
    if gap is not None:
        raise MissingExtraError(
            f"{why} needs the generator, which this installation lacks (no module "
            f"{gap[1]!r}): {install_hint('generator')}, or start generators elsewhere and "
            "point them at this trainer"
        )


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the parent dies, however it dies (Linux's
    parent-death signal; a SIGKILLed trainer leaves no orphan generator holding its ports)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the children still get SIGTERM from stop()
        pass


QUIET_LEVELS = (b" INFO ", b" DEBUG ")


def _tee(pipe: IO[bytes], log: IO[bytes], prefix: bytes) -> None:
    """Every line of a child's output into its log file; to the terminal, all but its INFO
    and DEBUG log lines (warnings, errors and anything unformatted, such as a traceback)."""
    with pipe, log:
        for line in pipe:
            log.write(line)
            if not any(q in line[:80] for q in QUIET_LEVELS):
                sys.stderr.buffer.write(prefix + line)
                sys.stderr.flush()


def _generator(
    command: str, args: Sequence[str], log: Path | None = None
) -> subprocess.Popen[bytes]:
    """A ``hinted-generator`` child; with ``log``, its output goes to that file (appended)
    and only its warnings and errors reach the terminal."""
    cmd = [sys.executable, "-m", "generator.cli", command, *args]
    preexec = _die_with_parent if sys.platform.startswith("linux") else None
    if log is None:
        return subprocess.Popen(cmd, preexec_fn=preexec)
    log.parent.mkdir(parents=True, exist_ok=True)
    fh = log.open("ab", buffering=0)
    p = subprocess.Popen(cmd, preexec_fn=preexec, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert p.stdout is not None
    prefix = f"[{log.stem}] ".encode()
    threading.Thread(target=_tee, args=(p.stdout, fh, prefix), daemon=True).start()
    return p


def spawn_generators(
    n: int, stream: str, reply: str, extra: Sequence[str] = (), log_dir: Path | None = None
) -> list[subprocess.Popen[bytes]]:
    """``n`` local ``hinted-generator run`` processes connecting to ``stream``; the first also
    serves render requests on ``reply`` (when it is not empty). With ``log_dir``, each logs
    to ``log_dir/generator-I.log`` and only warnings and errors reach the terminal."""
    if n <= 0:
        return []
    require_generator("--generators")
    procs = []
    for i in range(n):
        args = ["--stream-address", stream, *extra, "--reply-address", reply if i == 0 else ""]
        log = log_dir / f"generator-{i}.log" if log_dir is not None else None
        procs.append(_generator("run", args, log))
    return procs


def spawn_render_server(
    reply: str, extra: Sequence[str] = (), log_dir: Path | None = None
) -> subprocess.Popen[bytes]:
    """A local ``hinted-generator serve`` on ``reply`` (evaluation sets, overviews)."""
    require_generator("a local render server")
    log = log_dir / "render-server.log" if log_dir is not None else None
    return _generator("serve", ["--reply-address", reply, *extra], log)


def spawn_viewer(runs: Path, port: int, extra: Sequence[str] = ()) -> subprocess.Popen[bytes]:
    """A local ``hinted-generator preview --runs RUNS`` on 127.0.0.1:``port`` (the viewer)."""
    require_generator("the viewer")
    args = ["--runs", str(runs), "--preview-port", str(port), *extra]
    return _generator("preview", args, runs / "logs" / "viewer.log")


def stop(procs: Sequence[subprocess.Popen[bytes]], timeout_s: float = 20.0) -> None:
    """SIGTERM every process, then SIGKILL any that has not exited after ``timeout_s``."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def generator_flags(settings: Mapping[str, Any]) -> list[str]:
    """Generator settings (``{"synthetic_size": 512, "altitude": [300, 400]}``) as the flags
    of ``hinted-generator run``."""
    out: list[str] = []
    for k, v in settings.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, list | tuple):
            out += [flag, *map(str, v)]
        elif isinstance(v, bool):
            out.append(flag if v else "--no-" + k.replace("_", "-"))
        else:
            out.append(f"{flag}={v}")
    return out


def exited(procs: Sequence[subprocess.Popen[bytes]], what: str) -> Callable[[], str | None]:
    """A check that says when every one of ``procs`` has exited (None while one runs)."""

    def check() -> str | None:
        if procs and all(p.poll() is not None for p in procs):
            codes = ", ".join(str(p.returncode) for p in procs)
            return f"{what} exited (status {codes}); its error is above"
        return None

    return check


def tail(path: Path, lines: int = 5) -> list[str]:
    """The last ``lines`` lines of a log file (none where it cannot be read)."""
    try:
        with path.open("rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - 16384))
            text = fh.read().decode("utf-8", "replace")
    except OSError:
        return []
    return [line for line in text.splitlines() if line.strip()][-lines:]


def any_exited(
    procs: Sequence[subprocess.Popen[bytes]], what: str, log_dir: Path | None = None
) -> Callable[[], str | None]:
    """A check that says when any one of ``procs`` has exited, with the last lines of its log
    (``log_dir/generator-I.log``, as ``spawn_generators`` writes them); None while all run."""

    def check() -> str | None:
        for i, p in enumerate(procs):
            if p.poll() is not None:
                last = tail(log_dir / f"generator-{i}.log") if log_dir is not None else []
                shown = "; its last lines:\n  " + "\n  ".join(last) if last else ""
                return f"{what} {i} exited (status {p.returncode}){shown}"
        return None

    return check


@contextlib.contextmanager
def stop_signals(handler: Callable[[int], None]) -> Iterator[None]:
    """SIGTERM and SIGINT call ``handler(signum)`` inside the block (the previous handlers come
    back after it). Outside the main thread, where Python allows no handlers, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = (signal.SIGTERM, signal.SIGINT)
    old = {s: signal.getsignal(s) for s in sigs}
    for s in sigs:
        signal.signal(s, lambda signum, _frame: handler(signum))
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
