"""Each role's extra, installed alone in a clean virtual environment, runs its own entry points,
and every other script there says in one line which extra to install.

Slow (two venvs; the trainer's installs PyTorch from the machine's wheels, about a minute
here), so both run once per session and share nothing with the development venv.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _venv(where: Path, *requirements: str) -> Path:
    subprocess.run([sys.executable, "-m", "venv", str(where)], check=True, timeout=300)
    pip = [str(where / "bin" / "python"), "-m", "pip", "install", "-q"]
    r = subprocess.run([*pip, *requirements], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return where / "bin"


def _run(bin_dir: Path, *cmd: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HINTED_")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run(
        [str(bin_dir / cmd[0]), *cmd[1:]],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
        env=env,
    )


def _torch_requirement() -> list[str]:
    """The PyTorch this machine's set-up installed (its local build), so no other is fetched."""
    from importlib.metadata import version

    return [
        f"torch=={version('torch').split('+')[0]}",
        f"torchvision=={version('torchvision').split('+')[0]}",
    ]


@pytest.fixture(scope="session")
def generator_venv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    where = tmp_path_factory.mktemp("venv-generator") / "v"
    yield _venv(where, f"{ROOT}[generator]")
    shutil.rmtree(where, ignore_errors=True)  # about 0.5 GB


@pytest.fixture(scope="session")
def trainer_venv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    where = tmp_path_factory.mktemp("venv-trainer") / "v"
    _venv(where, *_torch_requirement())
    yield _venv(where, f"{ROOT}[trainer]")
    shutil.rmtree(where, ignore_errors=True)  # PyTorch's CUDA build: several GB


def test_the_generator_extra_alone_renders_and_names_the_missing_extras(
    generator_venv: Path, tmp_path: Path
) -> None:
    small = ["--synthetic-size", "256", "--cache-dir", str(tmp_path / "cache")]
    r = _run(generator_venv, "hinted-generator", "scenes", *small, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "region synthetic: 256 x 256 px" in r.stdout
    r = _run(generator_venv, "hinted-crops", "--out", str(tmp_path / "c"), "--count", "1",
             "--width", "32", "--height", "32", "--altitude", "300", "400", *small, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "c" / "sheet.png").is_file()
    r = _run(generator_venv, "python", "-c", "import torch", cwd=tmp_path)
    assert r.returncode != 0  # a generator install pulls in no torch
    for script, extra, module in [
        ("hinted-train", "trainer", "torch"),
        ("hinted-eval", "trainer", "torch"),
        ("hinted-experiment", "trainer", "torch"),
        ("hinted-locate", "trainer", "torch"),
        ("sentinel-fetch", "fetch", "httpx"),
    ]:
        r = _run(generator_venv, script, "--help", cwd=tmp_path)
        assert r.returncode == 1, (script, r.stdout, r.stderr)
        assert r.stderr.splitlines() == [
            f"{script}: needs the [{extra}] extra (no module {module!r} here): "
            f"pip install 'hinted-networks[{extra}]'"
        ]


def test_the_trainer_extra_alone_trains_evaluates_and_names_the_missing_extras(
    trainer_venv: Path, tmp_path: Path
) -> None:
    r = _run(trainer_venv, "hinted-train", "--help", cwd=tmp_path)
    assert r.returncode == 0 and "HINTED_TRAINER_STEPS" in r.stdout, r.stderr
    r = _run(
        trainer_venv,
        "hinted-experiment",
        "table",
        str(ROOT / "results/oscd-pisa"),
        "--check",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    # a local generator needs the generator's extra: one clear line, before anything starts
    r = _run(
        trainer_venv,
        "hinted-train",
        "--out",
        str(tmp_path / "r"),
        "--generators",
        "1",
        cwd=tmp_path,
    )
    assert r.returncode == 1
    assert "--generators needs the generator, which this installation lacks" in r.stderr
    assert "pip install 'hinted-networks[generator]'" in r.stderr
    for script, extra in [("hinted-generator", "generator"), ("hinted-crops", "generator"),
                          ("hinted-farm", "generator"), ("sentinel-fetch", "fetch")]:  # fmt: skip
        r = _run(trainer_venv, script, "--help", cwd=tmp_path)
        assert r.returncode == 1 and f"needs the [{extra}] extra" in r.stderr, (script, r.stderr)
        assert len(r.stderr.splitlines()) == 1
    # the library: a training loop from frames made here, through the dataset adapter
    code = textwrap.dedent(
        """
        import numpy as np, torch
        from pathlib import Path
        from torch.utils.data import DataLoader
        from protocols import Batch, BatchHeader, Camera, SampleInfo
        from trainer.data.stream import BatchDataset, LocalSource
        from trainer.infer.hints import RefineConfig
        from trainer.nets.models import ModelConfig
        from trainer.train import TrainConfig, Trainer

        def make(i):
            rng = np.random.default_rng(i)
            poses = np.column_stack([rng.uniform(0, 4000, (8, 2)), rng.uniform(300, 400, 8),
                                     rng.uniform(-3, 3, 8)])
            header = BatchHeader(region="r", replica="t", sequence=i, batch_size=8,
                                 camera=Camera(width=32, height=32), image_shape=(8, 32, 32, 3),
                                 samples=tuple(SampleInfo(scene_id="s", seed=k) for k in range(8)))
            return Batch(header, rng.integers(0, 256, (8, 32, 32, 3), dtype=np.uint8), poses)

        shapes = [tuple(x.shape) for x, _ in DataLoader(BatchDataset(LocalSource(make), 2), batch_size=None)]
        assert shapes == [(8, 32, 32, 3)] * 2, shapes
        cfg = TrainConfig(model=ModelConfig(kind="hinted_residual", backbone="small"), steps=3,
                          whitening_poses=1000, eval_every=0, checkpoint_every=3, log_every=1,
                          refine=RefineConfig(max_iter=2))
        Trainer(cfg, LocalSource(make), Path("run")).train()
        assert Path("run/checkpoint.pt").is_file()
        print("trained")
        """
    )
    r = _run(trainer_venv, "python", "-c", code, cwd=tmp_path)
    assert r.returncode == 0 and "trained" in r.stdout, r.stdout + r.stderr
    # localizing a frame needs no generator; serving it needs FastAPI, and says so
    frame = "from PIL import Image; Image.new('RGB', (48, 40), (90, 120, 60)).save('f.png')"
    assert _run(trainer_venv, "python", "-c", frame, cwd=tmp_path).returncode == 0
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    r = _run(trainer_venv, "hinted-locate", "f.png", "--checkpoint", ckpt, cwd=tmp_path)
    assert r.returncode == 0 and "f.png: x " in r.stdout, r.stdout + r.stderr
    assert "give --crs" in r.stderr  # the frames said no CRS: no latitude, and how to get it
    r = _run(trainer_venv, "hinted-locate", "serve", "--checkpoint", ckpt, cwd=tmp_path)
    assert r.returncode == 1 and "serving needs FastAPI and uvicorn" in r.stderr, r.stderr


def test_the_extras_table_is_pyprojects() -> None:
    """protocols/extras.py lists, per extra, the distributions pyproject's extra installs (the
    development and benchmark tools aside: dev, bench), and each module it names is what that
    distribution installs."""
    import importlib.metadata
    import re
    import tomllib

    from protocols.extras import EXTRAS, PACKAGE, modules

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    assert set(declared) - {"dev", "bench"} == set(EXTRAS)
    for extra, deps in EXTRAS.items():
        names = set()
        for req in declared[extra]:
            m = re.fullmatch(rf"{PACKAGE}\[(\w+)\]", req)
            names.add(f"[{m.group(1)}]" if m else re.split(r"[<>=!~; \[]", req, maxsplit=1)[0])
        assert names == {dist for dist, _ in deps}, extra
        for dist, module in deps:
            if dist.startswith("["):
                continue
            files = importlib.metadata.files(dist) or []
            tops = {f.parts[0].removesuffix(".py") for f in files}
            assert module in tops, (extra, dist, module)
    assert modules("fetch")[: len(modules("generator"))] == modules("generator")
    assert "torchvision" not in modules("trainer")  # the small CNN starts without it
